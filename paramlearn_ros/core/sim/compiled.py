"""The core's compiled kernels, built by ``make`` from the C++ beside this module and loaded
here once, with a message that says how to build them when they are missing:
``rollout`` (``_rollout.so``: the simulator's step loop), ``tangent`` (``_tangent.so``: the
closed loop's tangent pass, the inertia diagonals, the reduced problem's Newton solver and the
cold start's feedback loop) and ``posterior`` (``_posterior.so``: the identification's MAP
minimisation, :func:`paramlearn_ros.core.identification.posterior.maximum`)."""

import importlib

import pinocchio  # noqa: F401  (registers pinocchio.Model for the kernels' bindings)


def _load(name, what):
    """The compiled module ``name`` of this package, or ImportError saying to run make."""
    try:
        return importlib.import_module(f'{__package__}.{name}')
    except ImportError as error:
        raise ImportError(
            f'paramlearn_ros.core.sim.{name}, {what}, is missing or does not load ({error}): '
            f'run `make` in the paramlearn_ros source tree (it builds '
            f'paramlearn_ros/core/sim/{name}.so from {name}.cpp)') from error


rollout = _load('_rollout', "the simulator's compiled step loop")
tangent = _load('_tangent', 'the compiled tangent pass, inertia diagonals, Newton solver and '
                            'cold start loop')
posterior = _load('_posterior', "the identification's compiled MAP minimisation")
