"""What a trial and a learning run report, and the bookkeeping the algorithms share.

A *trial executor* is a callable ``theta -> TrialResult`` that runs one motion and reports
what was measured. :class:`ModelExecutor` executes on the double-integrator model; the
simulator node is the other executor. Computing on the model is free; only executions
count as trials. :func:`estimated_error` and :func:`rms_error` give the true endpoint
error from measurements of a noisy sensor."""

import time
from dataclasses import dataclass, field

import numpy as np

from .timing import timed


@dataclass
class TrialResult:
    """What one executed trial reports: endpoint [m], final joints [rad] and rates [rad/s]."""

    theta: np.ndarray
    endpoint: np.ndarray
    q_final: np.ndarray
    qd_final: np.ndarray
    record: object = None  # optional executed trajectory (simulation.TrialRecord)


class ModelExecutor:
    """Executes a trial on the double-integrator model ``qdd = u`` in closed form (eqn 18)."""

    def __init__(self, problem):
        self.problem = problem
        self.count = 0

    def __call__(self, theta):
        self.count += 1
        p = self.problem
        q_final = p.final_joints(theta)
        qd_final = p.qd0 + np.kron(np.eye(p.structure.n_joints),
                                   p.structure.integral(p.structure.T)) @ theta
        return TrialResult(np.asarray(theta, float).copy(), p.robot.fk(q_final), q_final,
                           qd_final)


@dataclass
class TrialEntry:
    """One line of a learning curve."""

    trial: int
    phase: str  # 'learning' or 'optimizing'
    endpoint_error: float
    cost: float
    theta: np.ndarray
    endpoint: np.ndarray

    @property
    def J_f(self):
        return self.endpoint_error ** 2


@dataclass
class LearningResult:
    """The outcome of learning one task."""

    theta: np.ndarray
    converged: bool
    history: list = field(default_factory=list)
    model_iterations: int = 0
    compute_s: float = 0.0
    reason: str = ''
    last: TrialResult = None
    chosen: TrialEntry = None  # the trial whose theta is the result; default: the last

    @property
    def trials(self):
        return len(self.history)

    @property
    def result_entry(self):
        return self.chosen or (self.history[-1] if self.history else None)

    @property
    def endpoint_error(self):
        entry = self.result_entry
        return entry.endpoint_error if entry else float('nan')

    @property
    def cost(self):
        entry = self.result_entry
        return entry.cost if entry else float('nan')

    def keep_cheapest_within(self, tolerance, reason):
        """Make the cheapest executed trial with endpoint error below ``tolerance`` [m] the
        result (converged, with ``reason``); False when there is none."""
        within = [entry for entry in self.history if entry.endpoint_error < tolerance]
        if not within:
            return False
        self.chosen = min(within, key=lambda entry: entry.cost)
        self.theta, self.converged, self.reason = self.chosen.theta, True, reason
        return True

    def trials_in(self, phase):
        return sum(1 for h in self.history if h.phase == phase)


class TrialBudgetExceeded(RuntimeError):
    """Raised inside a learning loop when no trial is left."""


class _Session:
    """Bookkeeping shared by the algorithms: executes, logs, times the model work
    (``timings``, a :class:`~.timing.PhaseTimes` or None: where the algorithms record
    their phases)."""

    def __init__(self, problem, criterion, execute, max_trials, on_trial, result=None,
                 timings=None):
        self.problem = problem
        self.criterion = criterion
        self.execute = execute
        self.max_trials = max_trials
        self.on_trial = on_trial
        self.timings = timed(timings)
        self.result = result or LearningResult(theta=None, converged=False)
        self._model_since = time.perf_counter()

    def trial(self, theta, phase):
        if self.result.trials >= self.max_trials:
            raise TrialBudgetExceeded(f'no convergence within {self.max_trials} trials')
        self.result.compute_s += time.perf_counter() - self._model_since
        measured = self.execute(theta)
        self._model_since = time.perf_counter()
        error = float(np.linalg.norm(measured.endpoint - self.problem.goal))
        entry = TrialEntry(self.result.trials + 1, phase, error, self.criterion.value(theta),
                           np.asarray(theta, float).copy(), measured.endpoint.copy())
        self.result.history.append(entry)
        self.result.theta = entry.theta
        self.result.last = measured
        if self.on_trial is not None:
            self.on_trial(entry)
        return measured

    def finish(self, converged, reason=''):
        self.result.compute_s += time.perf_counter() - self._model_since
        self.result.converged = converged
        self.result.reason = reason
        return self.result


def estimated_error(mean_deviation, noise=0.0, count=1):
    """The true endpoint error [m] estimated from the mean of ``count`` measured deviations
    p - p* [m] whose sensor has ``noise`` [m, sigma per axis]: E|mean|^2 = e^2 + m sigma^2 /
    count, so e ~ sqrt(max(|mean|^2 - m sigma^2 / count, 0))."""
    square, floor = _square_and_floor(mean_deviation, noise, count)
    return float(np.sqrt(max(square - floor, 0.0)))


def rms_error(mean_deviation, noise=0.0, count=1):
    """The root-mean-square true endpoint error [m] given the mean of ``count`` measured
    deviations p - p* [m] whose sensor has ``noise`` [m, sigma per axis]: the true deviation
    is then N(mean, sigma^2 / count I) (a flat prior), so E e^2 = |mean|^2 + m sigma^2 /
    count. Below a tolerance, the error is within it with the measurements' confidence
    (:func:`estimated_error` only removes the floor, and is as often above it as below)."""
    square, floor = _square_and_floor(mean_deviation, noise, count)
    return float(np.sqrt(square + floor))


def _square_and_floor(mean_deviation, noise, count):
    """(|mean|^2, m sigma^2 / count) [m^2] of the mean of ``count`` deviations measured by a
    sensor of ``noise`` [m, sigma per axis] on m axes."""
    mean_deviation = np.asarray(mean_deviation, dtype=float)
    return (float(mean_deviation @ mean_deviation),
            len(mean_deviation) * noise ** 2 / max(count, 1))
