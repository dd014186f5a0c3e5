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
    predicts the trials best is the candidate). The plants and the nominal model are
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
    best, failure = None, None
    for plant in plants:
        try:
            error = _rms_path_error(settings, plant, trials)
        except failures as exception:
            failure = failure or exception
            continue
        if best is None or error < best[0]:
            best = (error, plant)
    if best is None:
        return Validation(None, f'the identified closed loop fails on the recorded trials: '
                                f'{failure}', np.nan, nominal)
    identified, plant = best
    if not identified < nominal:
        return Validation(None, f'the identified plant predicts the recorded trials no better '
                                f'than the nominal model (RMS joint error {identified:.3g} '
                                f'rad against {nominal:.3g} rad)', identified, nominal)
    return Validation(plant, '', identified, nominal)


def _rms_path_error(settings, plant, trials):
    """RMS joint error [rad] of the closed loop on ``plant`` over all recorded positions of
    ``trials`` (a floating-point overflow raises)."""
    with np.errstate(over='raise', invalid='raise', divide='raise'):
        parts = [_path_error(settings, problem, plant, trial) for problem, trial in trials]
    return float(np.sqrt(sum(s for s, _ in parts) / sum(c for _, c in parts)))
