"""Validation of an identified plant before use: the trials re-run in the closed loop on the
identified plant and on the nominal model, their joint paths compared with the measured
ones. Pure numpy."""

from dataclasses import dataclass

import numpy as np

from ..sim.true_robot import TrueRobot


# ------------------------------------------------------------ validation
@dataclass(frozen=True)
class Validation:
    """The outcome of :func:`validate`: ``plant`` (None when rejected), ``reason``, and the
    RMS joint path errors [rad] of the identified and the nominal closed loop."""

    plant: object
    reason: str
    identified_error: float
    nominal_error: float


def _path_error(settings, problem, plant, trial):
    """Squared joint errors [rad^2] of the closed loop on ``plant`` against the measured
    path of ``trial``, summed, and their count."""
    record = trial.record
    run = settings.run(problem, plant, trial.theta)
    predicted = np.column_stack([np.interp(record.t, run.record.t, column)
                                 for column in run.record.q.T])
    error = predicted - np.asarray(record.q, dtype=float)
    return float(np.sum(error ** 2)), error.size


def validate(settings, plants, trials):
    """Accept a plant only if it predicts the measured ``trials`` better than the nominal.

    ``trials`` are (problem, TrialResult) pairs, each with its ``record``; ``plants`` one
    plant, or a list or tuple of them (the same robot integrated otherwise: the one that
    predicts the trials best is the candidate: a plant is run on the trials only until its
    squared errors exceed the best's before it). The plants and the nominal model are
    driven by the nominal controller (``settings.run``) with the trial's theta, and the RMS
    over all recorded joint positions [rad] compared. Returns a :class:`Validation`.
    """
    trials = list(trials)
    plants = list(plants) if isinstance(plants, (list, tuple)) else [plants]
    if not trials:
        raise ValueError('validation needs at least one trial')
    for plant in plants:
        joints = (plant.plant if isinstance(plant, TrueRobot) else plant).nq
        for problem, trial in trials:
            if getattr(trial, 'record', None) is None or problem.robot.nq != joints:
                raise ValueError('every trial needs a record of the same robot')
    failures = (FloatingPointError, ValueError, np.linalg.LinAlgError)
    try:
        nominal = _rms_path_error(settings, settings.controller, trials)
    except failures as error:
        return Validation(None, f'the nominal closed loop fails on the recorded trials: '
                                f'{error}', np.nan, np.nan)
    best, failure = None, None  # best: (RMS error, plant, squared errors per trial)
    for plant in plants:
        try:
            if best is None:
                parts = _path_errors(settings, plant, trials)
            else:  # the largest errors first: a plant that cannot win is dropped sooner
                order = np.argsort([-squared for squared, _ in best[2]], kind='stable')
                parts = _path_errors(settings, plant, trials, order,
                                     _total(best[2]) * (1.0 + BOUND_ROUNDING))
        except failures as exception:
            failure = failure or exception
            continue
        if parts is None:
            continue  # its squared errors so far exceed the best's in all: it cannot win
        error = _rms(parts)
        if best is None or error < best[0]:
            best = (error, plant, parts)
    if best is None:
        return Validation(None, f'the identified closed loop fails on the recorded trials: '
                                f'{failure}', np.nan, nominal)
    identified, plant, _ = best
    if not identified < nominal:
        return Validation(None, f'the identified plant predicts the recorded trials no better '
                                f'than the nominal model (RMS joint error {identified:.3g} '
                                f'rad against {nominal:.3g} rad)', identified, nominal)
    return Validation(plant, '', identified, nominal)


def _rms_path_error(settings, plant, trials):
    """RMS joint error [rad] of the closed loop on ``plant`` over all recorded positions of
    ``trials`` (a floating-point overflow raises)."""
    return _rms(_path_errors(settings, plant, trials))


def _path_errors(settings, plant, trials, order=None, bound=np.inf):
    """:func:`_path_error` of each of ``trials`` (in their order), run in ``order`` (indices,
    default theirs); None as soon as the squared errors run exceed ``bound`` [rad^2]
    (a floating-point overflow raises)."""
    parts, total = [None] * len(trials), 0.0
    with np.errstate(over='raise', invalid='raise', divide='raise'):
        for k in range(len(trials)) if order is None else order:
            problem, trial = trials[k]
            parts[k] = _path_error(settings, problem, plant, trial)
            total += parts[k][0]
            if total > bound:
                return None
    return parts


def _total(parts):
    """The squared errors of :func:`_path_errors`, summed in the trials' order."""
    return sum(s for s, _ in parts)


def _rms(parts):
    """RMS joint error [rad] of :func:`_path_errors`."""
    return float(np.sqrt(_total(parts) / sum(c for _, c in parts)))


# validate drops a plant once its squared errors so far exceed the best plant's sum by this
# fraction: summed in another order they may differ from its own sum by rounding (a few
# ulps); a plant dropped so would have predicted worse than the best, never as well
BOUND_ROUNDING = 1e-12
