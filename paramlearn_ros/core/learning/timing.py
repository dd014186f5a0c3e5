"""Where a learning run's compute goes: wall time per phase, recorded when asked for.

A :class:`PhaseTimes` is passed down explicitly (``run_method(..., timings=...)``); the
methods enter ``timings.phase(name)`` around each phase of their work. Phases nest, and the
time is *exclusive*: a sensitivity computed inside a global plan counts for
``'sensitivity'`` only, so the phases of a run never add up to more than its wall time.
:data:`NO_TIMES` (the default everywhere) records nothing: its phase is a shared no-op
context. Recording changes nothing the methods compute. Pure Python: no ROS here.

The phases (:data:`PHASES`):

- ``'knowledge_query'``, ``'cold_start'``, ``'store'`` — the knowledge store's estimate for
  the goal, the first theta without one (the feedback controller's curve fit, §3.2.2) and
  the learned task kept (entered by the caller of the method: the learner, a bench);
- ``'global_plan'`` — the J_c optimum on a predictor (the reduced problem's multi-start SQP,
  :func:`~.planning._plan`; on the identified closed loop its iterations,
  :func:`~.closed_loop_planning.plan_closed_loop`), less its polish and sensitivities;
- ``'polish'`` — the plan polished in theta-space with the exact criterion and the joint
  limits over the whole path (:func:`~.planning._polish`);
- ``'local_plan'`` — a local step: ours' Gauss-Newton plan to the aim and its minimum-norm
  step on the sensitivity, plain endpoint learning's step (eqn 23);
- ``'identification'`` — a trial record added to the regression, and the plant estimated;
- ``'validation'`` — the identified plant checked against the recent trials;
- ``'sensitivity'`` — the closed loop on the identified plant linearised (a tangent pass);
- ``'prediction'`` — the closed loop on the predictor simulated (where it expects a theta
  to take the tip: aims, offsets, the secant model).
"""

import time

PHASES = ('knowledge_query', 'cold_start', 'global_plan', 'polish', 'local_plan',
          'identification', 'validation', 'sensitivity', 'prediction', 'store')


class PhaseTimes:
    """Exclusive wall time [s] and entries per phase name, from ``clock`` [s]."""

    def __init__(self, clock=time.perf_counter):
        self.clock = clock
        self.seconds = {}  # phase -> exclusive wall time [s]
        self.calls = {}  # phase -> times entered
        self._open = []  # names of the phases entered and not left, innermost last
        self._since = 0.0  # clock when the innermost open phase last resumed [s]

    def phase(self, name):
        """A context manager timing ``name``; an enclosing phase pauses while it runs."""
        return _Phase(self, name)

    def total(self):
        """The time [s] recorded in all phases."""
        return sum(self.seconds.values())

    def snapshot(self):
        """The seconds per phase so far (a copy; open phases up to their last change)."""
        return dict(self.seconds)

    def _enter(self, name):
        now = self.clock()
        if self._open:
            self._charge(self._open[-1], now)
        self._open.append(name)
        self.calls[name] = self.calls.get(name, 0) + 1
        self._since = now

    def _leave(self):
        now = self.clock()
        self._charge(self._open.pop(), now)
        self._since = now

    def _charge(self, name, now):
        self.seconds[name] = self.seconds.get(name, 0.0) + (now - self._since)


class GoalTimes(PhaseTimes):
    """A goal's compute: :class:`PhaseTimes` from ``started`` (on ``clock`` [s]; default
    now), and the trials of the executors that :meth:`trials` wraps: when each started and
    ended (``spans``) and the phase times at its start (``phases``). The time inside the
    trials is the robot's, not the learner's (:meth:`compute_s`)."""

    def __init__(self, clock=time.perf_counter, started=None):
        super().__init__(clock)
        self.started = clock() if started is None else started
        self.spans, self.phases = [], []

    def trials(self, execute):
        """``execute`` (a trial executor: theta -> its result) with its trials noted."""
        def timed(theta):
            self.phases.append(self.snapshot())
            begun = self.clock()
            try:
                return execute(theta)
            finally:
                self.spans.append((begun, self.clock()))
        return timed

    def in_trials(self):
        """The time [s] inside the trials so far."""
        return sum(end - start for start, end in self.spans)

    def compute_s(self):
        """The goal's time [s] so far less that inside its trials."""
        return self.clock() - self.started - self.in_trials()


class _Phase:
    __slots__ = ('times', 'name')

    def __init__(self, times, name):
        self.times, self.name = times, name

    def __enter__(self):
        self.times._enter(self.name)
        return self

    def __exit__(self, *exception):
        self.times._leave()
        return False  # an exception passes on


class _Untimed:
    """A phase that records nothing."""

    __slots__ = ()

    def __enter__(self):
        return self

    def __exit__(self, *exception):
        return False


class _NoTimes:
    """Records nothing (:data:`NO_TIMES`)."""

    __slots__ = ()
    _UNTIMED = _Untimed()

    def phase(self, name):
        return self._UNTIMED


NO_TIMES = _NoTimes()


def timed(timings):
    """``timings``, or :data:`NO_TIMES` for None."""
    return NO_TIMES if timings is None else timings
