"""The closed loop a trial runs and its tangent: the controller's settings
(:class:`ControllerSettings`: its model, step, gains and feedforward period; ``run`` one
simulated trial), and :func:`closed_loop_sensitivity`, the exact d q_T / d theta of that
run by a tangent-linear pass along the step map of
:func:`~paramlearn_ros.core.sim.simulation.simulate` (the pass in C++, ``_tangent.cpp``). Numpy
and Pinocchio: no ROS here."""

import collections
import dataclasses
import threading
from dataclasses import dataclass

import numpy as np

from ..model.robot import RobotModel
from ..config import node_parameters
from .simulation import reference_from_theta
from .true_robot import TrueRobot

from .compiled import tangent as _tangent


# ------------------------------------------------------------ the closed loop
@dataclass(frozen=True, eq=False)
class ControllerSettings:
    """What is known of the simulator's controller: its model and how it runs a trial.

    ``dt`` is the integration step [s], ``kp`` [1/s^2] and ``kd`` [1/s] the PD gains on the
    reference, ``period`` [s] the knot spacing of the feedforward trajectory.
    """

    controller: RobotModel
    dt: float = 1e-3
    kp: float = 0.0
    kd: float = 0.0
    period: float = 0.01

    def __post_init__(self):
        if not isinstance(self.controller, RobotModel):
            raise ValueError('controller must be a RobotModel')
        for name in ('dt', 'period'):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be positive, got {value!r}')
        if not (np.isfinite(self.kp) and np.isfinite(self.kd) and self.kp >= 0 and self.kd >= 0):
            raise ValueError('kp and kd must be finite and non-negative')

    @classmethod
    def from_config(cls, controller, params_file):
        """Settings from a params file: the simulator's step and gains, the learner's period."""
        simulator = node_parameters(params_file, 'simulator')
        learner = node_parameters(params_file, 'learner')
        return cls(controller, float(simulator.get('step', 1e-3)),
                   float(simulator.get('kp', 0.0)), float(simulator.get('kd', 0.0)),
                   float(learner.get('feedforward_period', 0.01)))

    def run(self, problem, plant, theta, record_every=1, trial_index=0):
        """One simulated trial of ``theta`` (a SimulationResult) on ``plant``: a RobotModel
        (exact signals, as the learning code predicts) or a
        :class:`~paramlearn_ros.core.sim.true_robot.TrueRobot` (its engine, actuators and sensors;
        the noise of trial ``trial_index``)."""
        true_robot = plant if isinstance(plant, TrueRobot) else TrueRobot(plant)
        if true_robot.plant.nq != self.controller.nq or problem.robot.nq != self.controller.nq:
            raise ValueError('controller, plant and problem must have the same joints')
        key = self._run_key(problem, true_robot, theta, record_every)
        if key is not None:
            with _RUNS_LOCK:
                if key in _RUNS:
                    _RUNS.move_to_end(key)
                    return _copied(_RUNS[key])
        reference = reference_from_theta(problem, theta, self.period)
        result = true_robot.run(self.controller, reference, problem.q0, problem.qd0, self.dt,
                                self.kp, self.kd, record_every, trial_index=trial_index)
        if key is not None:
            with _RUNS_LOCK:
                _RUNS[key] = _copied(result)
                while len(_RUNS) > RUNS_KEPT:
                    _RUNS.popitem(last=False)
        return result

    def _run_key(self, problem, true_robot, theta, record_every):
        """What a noiseless Pinocchio run depends on, as a key of _RUNS (None for a run
        that is not kept: on MuJoCo, or with noise, which depends on the trial index)."""
        effects = true_robot.effects
        if true_robot.engine is not None or any(
                np.any(effects[key]) for key in ('encoder_noise', 'torque_noise',
                                                 'endpoint_noise')):
            return None
        theta = np.asarray(theta, dtype=float)
        return (true_robot.plant.simulation_key(), self.controller.simulation_key(),
                repr(sorted((key, np.asarray(value, float).tolist())
                            for key, value in effects.items())),
                self.dt, self.kp, self.kd, self.period, int(record_every), problem.structure,
                np.asarray(problem.q0, float).tobytes(), np.asarray(problem.qd0, float).tobytes(),
                theta.shape, theta.tobytes())


def _copied(result):
    """A SimulationResult whose arrays are copies (the kept runs are never handed out)."""
    record = result.record
    return dataclasses.replace(
        result, record=dataclasses.replace(record, **{
            name: getattr(record, name).copy() for name in ('t', 'q', 'qd', 'qdd', 'tau')}),
        limit_violations=list(result.limit_violations),
        **{name: np.array(getattr(result, name), copy=True) for name in (
            'q_final', 'qd_final', 'endpoint', 'tip', 'true_q_final', 'true_qd_final',
            'true_endpoint', 'true_tip')})


# ControllerSettings.run keeps the last RUNS_KEPT noiseless Pinocchio runs (a closed loop
# deterministic in its plant, controller, start and theta): one goal's learning simulates
# the same theta on the same plant again (the validation's trials, then their prediction;
# a prediction, then its linearisation; the nominal model on the recent trials at each
# validation). A Panda run is about 0.3 MB (record every step), so 64 runs are 19 MB: on
# bench compute's mild and mujoco goals of both robots 16 kept runs re-simulated 80 evicted
# ones (of 558 simulated), 64 re-simulate 42, 128 21.
RUNS_KEPT = 64
_RUNS = collections.OrderedDict()
_RUNS_LOCK = threading.Lock()


def _reference_samples(problem, settings, theta, t):
    """q_ref, qd_ref and the held feedforward at the step times ``t`` for ``theta``."""
    q_ref, qd_ref = reference_from_theta(problem, theta, settings.period).sample(t)
    return q_ref, qd_ref, np.diff(qd_ref, axis=0) / np.diff(t)[:, None]


def _reference_tangent(problem, settings, t):
    """d (q_ref, qd_ref, feedforward) / d theta at the step times ``t``, each (len(t) or
    len(t) - 1, n, d): the reference is affine in theta, and these differences of the unit
    thetas' samples from theta = 0's depend only on the structure, the start state, the
    knot period and ``t``. The last TANGENTS_KEPT of them are kept (read-only): every
    sensitivity of one goal, and of one robot's goals, has the same."""
    key = (problem.structure, np.asarray(problem.q0, float).tobytes(),
           np.asarray(problem.qd0, float).tobytes(), float(settings.period),
           np.asarray(t, float).tobytes())
    with _TANGENTS_LOCK:
        if key in _TANGENTS:
            _TANGENTS.move_to_end(key)
            return _TANGENTS[key]
    theta = np.zeros(problem.structure.dim)
    zero = _reference_samples(problem, settings, theta, t)
    units = [_reference_samples(problem, settings, e, t) for e in np.eye(len(theta))]
    tangent = tuple(np.stack([unit[i] - zero[i] for unit in units], axis=-1)
                    for i in range(3))
    for array in tangent:
        array.setflags(write=False)
    with _TANGENTS_LOCK:
        _TANGENTS[key] = tangent
        while len(_TANGENTS) > TANGENTS_KEPT:
            _TANGENTS.popitem(last=False)
    return tangent


# Reference tangents kept by _reference_tangent: one robot's task class needs one (Panda:
# 3 arrays of 1501 x 7 x 21 floats, 1.8 MB); a few more for callers that alternate.
TANGENTS_KEPT = 4
_TANGENTS = collections.OrderedDict()
_TANGENTS_LOCK = threading.Lock()


def _friction_slope(robot, qd):
    """d friction / d qd [N m s/rad] per joint: viscous b + Coulomb c/v s'(qd/v), v the
    robot's ``coulomb_velocity``, s its ``coulomb_shape``."""
    v = robot.coulomb_velocity
    return robot.viscous_friction + robot.coulomb_friction / v * robot.coulomb_slope(qd / v)


def _lagged_plant(plant):
    """(RobotModel, torque lag [s]) of a plant the sensitivity models: a RobotModel, or a
    TrueRobot on Pinocchio whose only effect is a first-order torque lag."""
    if isinstance(plant, RobotModel):
        return plant, 0.0
    others = ('torque_delay', 'encoder_noise', 'torque_noise', 'endpoint_noise')
    if plant.engine is not None or any(np.any(plant.scenario[key]) for key in others):
        raise ValueError('the closed-loop sensitivity models a Pinocchio plant with at most '
                         'a torque lag')
    return plant.plant, float(plant.scenario['torque_lag'])


def closed_loop_run(problem, settings, plant, theta):
    """The simulated closed loop (a SimulationResult) that :func:`closed_loop_sensitivity`
    linearises, without the tangent pass (ValueError, as it, for a plant it does not model);
    pass it to that function as ``run`` for the gain of this theta."""
    theta = problem.structure.check_theta(theta)
    _lagged_plant(plant)
    return settings.run(problem, plant, theta)


def closed_loop_sensitivity(problem, settings, plant, theta, run=None):
    """The simulated closed loop (a SimulationResult) and its exact d q_T / d theta (n x d);
    ``run``: that loop already simulated (:func:`closed_loop_run` of the same arguments).

    A tangent-linear pass along the simulated run: the step map of simulation.simulate
    (torque held over a step, ``q += h qd + h^2/2 qdd``, ``qd += h qdd``) differentiated with
    Pinocchio's RNEA derivatives (the controller's ``tau = M^ u + n^``) and ABA derivatives
    (the plant's ``qdd``, its Coulomb friction implicit at the step's end velocity);
    saturated torques do not vary. The reference is affine in theta. ``plant`` is a
    RobotModel or a TrueRobot with a torque lag (:func:`_lagged_plant`): the applied torque
    ``a tau_a + (1 - a) tau`` per step (``a = exp(-h / lag)``, from the controller's holding
    torque, as simulate) and its derivative likewise. A plant integrated by RK4 (its
    ``integrator``) is run so, and differentiated along that run as the step above (a
    derivative to O(h)). The pass itself is C++ (``_tangent.cpp``, built by ``make``): what
    does not depend on the tangent is computed here for every step at once and handed to it.
    """
    theta = problem.structure.check_theta(theta)
    model, lag = _lagged_plant(plant)
    if run is None:
        run = settings.run(problem, plant, theta)
    plant = model
    t, q, qd, tau = run.record.t, run.record.q, run.record.qd, run.record.tau
    qdd, lead = run.record.qdd, plant.coulomb_lead
    q_ref, qd_ref, feedforward = _reference_samples(problem, settings, theta, t)
    d_q_ref, d_qd_ref, d_feedforward = _reference_tangent(problem, settings, t)
    controller = settings.controller
    effort = np.where(plant.effort_limit > 0, plant.effort_limit, np.inf)
    n, steps = plant.nq, len(t) - 1
    # what does not depend on the tangent, for every step at once; the pass is _tangent's
    step = np.diff(t)
    u_all = (feedforward[:steps] + settings.kp * (q_ref[:steps] - q[:steps])
             + settings.kd * (qd_ref[:steps] - qd[:steps]))
    y_all = (qd[1:steps + 1] + lead * qdd[:steps]) / plant.coulomb_velocity
    stiffness_all = (plant.coulomb_friction / plant.coulomb_velocity
                     * plant.coulomb_slope(y_all))
    spec = {
        'steps': steps, 'n': n, 'd': len(theta), 'kp': float(settings.kp),
        'kd': float(settings.kd), 'controller': controller.model, 'plant': plant.model,
        'h': step, 'q': q[:steps], 'qd': qd[:steps], 'tau': tau[:steps], 'u': u_all,
        'slope': _friction_slope(controller, qd[:steps]),  # the controller's, diagonal
        'held': (np.abs(tau[:steps]) >= effort).astype(float),  # these torques do not vary
        'stiffness': stiffness_all,
        'viscous': plant.viscous_friction * qd[:steps],
        'coulomb': plant.coulomb_friction * plant.coulomb_shape(y_all),
        'resisting': plant.viscous_friction + stiffness_all,
        'lead': np.broadcast_to(np.asarray(lead, float), n),
        'applied': controller.inverse_dynamics(q[0], qd[0], np.zeros(n)),
        'decay': np.exp(-step / lag) if lag > 0 else None,
        'd_q_ref': d_q_ref[:steps], 'd_qd_ref': d_qd_ref[:steps],
        'd_feedforward': d_feedforward[:steps]}
    spec = {key: np.ascontiguousarray(value, dtype=float) if isinstance(value, np.ndarray)
            else value for key, value in spec.items()}
    spec['dq'] = dq = np.zeros((n, len(theta)))
    _tangent.run(spec)
    return run, dq


def path_excursion(problem, record, bias=None):
    """Largest excursion [rad] of a recorded path beyond the joint limits (0 inside); a
    final-joint ``bias`` [rad] is blended in linearly in time, as the prediction shifts q_T."""
    q = record.q if bias is None else record.q + np.outer(record.t / problem.structure.T, bias)
    robot = problem.robot
    return float(max(np.max(q - robot.upper), np.max(robot.lower - q), 0.0))
