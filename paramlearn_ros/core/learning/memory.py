"""What a robot taught: its trials, the plant identified from them (:class:`Identification`)
or, where the trials report joint states but no torques (a joint_trajectory_controller),
the closed loop learned from them (:mod:`.tracking`), and the predictors planned on, kept
across the goals of one robot and saved to a file.

An :class:`RobotMemory` kept across the tasks of one robot lets later tasks be planned on
the identified plant, or the learned closed loop, from their first trial. Pure numpy,
scipy and Pinocchio: no ROS here."""

import hashlib
import zipfile
from dataclasses import dataclass, fields

import numpy as np

from .results import TrialResult
from ..files import replace_atomically
from ..identification.regression import Identification
from ..sim.simulation import TrialRecord
from .closed_loop_planning import NUMERICAL_ERRORS
from .planning import LinearEndpoint
from .timing import NO_TIMES
from . import tracking
from .tracking import TrackingRecord, fit_tracking


MEMORY_FORMAT = 1  # RobotMemory.save's file format
# An aim gain carried to the next goal is at most this ill-conditioned: ours' secant keeps
# B below 1e3; a gain that far from the identity is a local fit, not the arm's residual.
AIM_GAIN_COND = 10.0
RECORD_FIELDS = tuple(field.name for field in fields(TrialRecord))


def _task_class(problem):
    """What the thetas of a problem mean: its basis structure and start state."""
    return (f'{problem.structure.key}, q0 {np.round(problem.q0, 12).tolist()}, '
            f'qd0 {np.round(problem.qd0, 12).tolist()}')


def _nominal_prediction(problem, theta):
    """The endpoint [m] eqn (18) predicts for ``theta`` on the nominal model."""
    return problem.endpoint(theta)


class RobotMemory:
    """What the trials taught about one true robot, kept across its goals.

    The :class:`~paramlearn_ros.core.identification.regression.Identification` of its plant
    from every trial record; the identified plant, kept as the predictor only while its
    validation on the ``keep_trials`` most recent trials accepts it (``validated_model``: it
    predicts them better than the nominal model); for trials that report a
    :class:`~.tracking.TrackingRecord` instead (joint states, no torques), the
    :class:`~.tracking.TrackingModel` of the closed loop fitted on the most recent
    ``tracking.KEEP_RECORDS`` of them, the predictor only while it beats the nominal model
    on held-out trials (:func:`~.tracking.fit_tracking`); and per learned goal the aim offset
    [m] (where the predictor had to aim so that the robot reached it) and the learned theta.
    """

    def __init__(self, settings, identification=None, keep_trials=4):
        self.settings = settings
        self.identification = identification or Identification(settings.controller,
                                                               period=settings.dt)
        self.plant = None  # the validated identified plant; None: the nominal model
        self.trials = []  # recent (problem, TrialResult) pairs, for validation
        self.keep_trials = keep_trials
        self.learned = []  # a LearnedGoal per learned goal
        self._offsets = {}  # learned goal index -> aim offset [m] on the current predictor
        self.note = ''  # why the identified plant is not used, if it is not
        self.pending = False  # trials added since the plant was last identified
        self.tracked = []  # recent (problem, theta, TrackingRecord) of a JTC's trials
        self.closed_loop = None  # the validated TrackingModel; None: not learned
        # the aim -> measured endpoint gain (ours' secant B, isotropic: the ratio the last
        # goal's longest aim step measured, times I), on an arm of joint states (tracked
        # trials) only: a new goal starts its aim learning from it (a tracker's scale error,
        # or links uniformly longer than the model's, scale every aim correction alike)
        self.aim_gain = None

    def fingerprint(self):
        """A digest of whose memory this is: the controller (its model, step, gains, knot
        period) and the identification's data layout (:meth:`Identification.fingerprint`)."""
        settings = self.settings
        digest = hashlib.sha256(self.identification.fingerprint().encode())
        digest.update(repr((settings.dt, settings.kp, settings.kd, settings.period,
                            self.keep_trials)).encode())
        return digest.hexdigest()

    def save(self, path):
        """Write this memory to ``path`` (numpy .npz) atomically: a crash at any moment
        leaves the previous file or the new one, whole."""
        arrays = {'format': np.array(MEMORY_FORMAT), 'fingerprint': np.array(self.fingerprint()),
                  **{f'identification_{k}': v for k, v in self.identification.state().items()}}
        problems = ([learned.problem for learned in self.learned] + [p for p, _ in self.trials]
                    + [p for p, _, _ in self.tracked])
        if problems:
            arrays['task_class'] = np.array(_task_class(problems[0]))
        if self.learned:
            arrays['learned_goal'] = np.array([learned.problem.goal for learned in self.learned])
            for name in ('reached', 'offset', 'theta'):
                arrays[f'learned_{name}'] = np.array([getattr(learned, name)
                                                      for learned in self.learned])
        for i, (problem, trial) in enumerate(self.trials):
            arrays.update({f'trial{i}_goal': problem.goal, f'trial{i}_theta': trial.theta,
                           f'trial{i}_endpoint': trial.endpoint,
                           f'trial{i}_q_final': trial.q_final,
                           f'trial{i}_qd_final': trial.qd_final,
                           **{f'trial{i}_record_{name}': getattr(trial.record, name)
                              for name in RECORD_FIELDS}})

        if self.aim_gain is not None:
            arrays['aim_gain'] = self.aim_gain
        for i, (problem, theta, record) in enumerate(self.tracked):
            arrays.update({f'tracked{i}_goal': problem.goal, f'tracked{i}_theta': theta,
                           **{f'tracked{i}_{name}': np.asarray(getattr(record, name))
                              for name in tracking.RECORD_FIELDS}})

        def write(temporary):
            with open(temporary, 'wb') as stream:
                np.savez(stream, **arrays)

        replace_atomically(path, write, '.npz')

    @classmethod
    def load(cls, path, settings, problem):
        """The memory saved at ``path`` by :meth:`save`, for the controller ``settings``;
        ``problem`` (a PointToPoint of the robot's task class) gives the recent trials'
        problems (its goal replaced). ValueError when the file is not such a memory, is
        another robot's or controller's (its fingerprint differs), or holds goals of another
        task class (basis structure, start state: their thetas mean other motions)."""
        memory = cls(settings)
        try:
            with np.load(path, allow_pickle=False) as stored:
                arrays = {name: stored[name] for name in stored.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise ValueError(f'{path}: not a robot memory ({error})') from error
        if int(arrays.get('format', -1)) != MEMORY_FORMAT:
            raise ValueError(f'{path}: not a robot memory of format {MEMORY_FORMAT}')
        if str(arrays['fingerprint']) != memory.fingerprint():
            raise ValueError(f'{path}: the memory of another robot or controller (its '
                             f'model, step, gains or identification settings differ)')
        if 'task_class' in arrays and str(arrays['task_class']) != _task_class(problem):
            raise ValueError(f'{path}: goals learned on another task class '
                             f'({arrays["task_class"]}, here {_task_class(problem)})')
        prefix = 'identification_'
        try:
            memory.identification.restore({name[len(prefix):]: value for name, value
                                           in arrays.items() if name.startswith(prefix)})
            if 'learned_goal' in arrays:
                for goal, *values in zip(*(arrays[f'learned_{name}'] for name in
                                           ('goal', 'reached', 'offset', 'theta'))):
                    memory.remember(problem.with_goal(goal), *values)
            i = 0
            while f'trial{i}_goal' in arrays:
                record = TrialRecord(*(arrays[f'trial{i}_record_{name}']
                                       for name in RECORD_FIELDS))
                memory.trials.append((problem.with_goal(arrays[f'trial{i}_goal']), TrialResult(
                    *(arrays[f'trial{i}_{name}'] for name in
                      ('theta', 'endpoint', 'q_final', 'qd_final')), record)))
                i += 1
            i = 0
            while f'tracked{i}_goal' in arrays:
                record = TrackingRecord(*(arrays[f'tracked{i}_{name}']
                                          for name in tracking.RECORD_FIELDS))
                memory.tracked.append((problem.with_goal(arrays[f'tracked{i}_goal']),
                                       np.asarray(arrays[f'tracked{i}_theta'], float), record))
                i += 1
            if 'aim_gain' in arrays:
                memory.keep_aim_gain(arrays['aim_gain'])
        except (KeyError, ValueError, TypeError, np.linalg.LinAlgError) as error:
            raise ValueError(f'{path}: a damaged robot memory ({error})') from error
        memory.pending = bool(memory.trials or memory.tracked)
        memory.refresh()
        return memory

    def endpoint_map(self, problem, theta):
        """The joint-space trial map q_T = offset + gain theta of the predictor without an
        identified plant, near ``theta``: the learned closed loop's
        (:meth:`~.tracking.TrackingModel.endpoint_map`), else eqn (18)'s."""
        if self.closed_loop is None:
            return LinearEndpoint.nominal(problem)
        return self.closed_loop.endpoint_map(problem, theta)

    @property
    def nominal(self):
        """The predictor is the nominal model: no identified plant, no learned closed loop."""
        return self.plant is None and self.closed_loop is None

    def predict(self, problem, theta):
        """The endpoint [m] the predictor expects of ``theta``: eqn (18) on the nominal
        model or on the learned closed loop (:meth:`endpoint_map`), or the nominal
        controller driving the identified plant, simulated."""
        if self.plant is None:
            if self.closed_loop is None:
                return _nominal_prediction(problem, theta)
            q_final = self.endpoint_map(problem, theta)(theta)
            endpoint = problem.robot.fk(q_final)
            if not np.all(np.isfinite(endpoint)):
                raise ValueError('the learned closed loop predicts no finite endpoint')
            return endpoint
        endpoint = problem.robot.fk(self.settings.run(problem, self.plant, theta).q_final)
        if not np.all(np.isfinite(endpoint)):
            raise ValueError('the identified closed loop diverges')
        return endpoint

    def reject_plant(self, reason):
        """Stop using the identified plant or the learned closed loop (back to the nominal
        model), saying why."""
        what = 'closed loop' if self.closed_loop is not None else 'identified plant'
        self.plant, self.closed_loop = None, None
        self.note, self._offsets = f'{what} not used: {reason}', {}

    def observe(self, problem, measured, adopt=True, timings=NO_TIMES):
        """Add a trial (a TrialResult with its record) to the identification; with
        ``adopt``, identify the plant from every record and keep it only if validated on
        the recent trials (else the predictor stays as it is until :meth:`refresh`).
        ``timings`` (a :class:`~.timing.PhaseTimes`) records ``'identification'`` and
        ``'validation'``."""
        if isinstance(measured.record, TrackingRecord):
            self.tracked = (self.tracked + [(problem, np.asarray(measured.theta, float).copy(),
                                             measured.record)])[-tracking.KEEP_RECORDS:]
            self.pending = True
            if adopt:
                self.refresh(timings)
            return None
        if measured.record is None:
            return self.reject_plant('the trial reported no trajectory record')
        self.trials = (self.trials + [(problem, measured)])[-self.keep_trials:]
        try:
            with timings.phase('identification'):
                self.identification.add(measured.record)
        except NUMERICAL_ERRORS as error:
            return self.reject_plant(f'identification failed ({error})')
        self.pending = True
        if adopt:
            self.refresh(timings)

    def refresh(self, timings=NO_TIMES):
        """Identify and validate the plant from every trial added (if any is new);
        ``timings`` records ``'identification'`` (the estimate, cached for the validation)
        and ``'validation'``."""
        if not self.pending:
            return
        self.pending = False
        if self.tracked:
            return self._refresh_closed_loop(timings)
        try:
            with timings.phase('identification'):
                self.identification.estimate()
            with timings.phase('validation'):
                check = self.identification.validated_model(self.settings, self.trials)
        except NUMERICAL_ERRORS as error:
            return self.reject_plant(f'identification failed ({error})')
        if check.plant is None:
            return self.reject_plant(check.reason)
        self.plant, self.note, self._offsets = check.plant, '', {}

    def _refresh_closed_loop(self, timings):
        """Fit and validate the closed loop on the tracked trials (:func:`fit_tracking`)."""
        try:
            with timings.phase('identification'):
                model, reason = fit_tracking(self.tracked)
        except NUMERICAL_ERRORS as error:
            model, reason = None, f'its fit failed ({error})'
        self.plant, self._offsets = None, {}
        self.closed_loop = model
        self.note = (model.describe() if model is not None
                     else f'closed loop not learned: {reason}')

    def keep_aim_gain(self, gain):
        """Keep ``gain`` (m x m) as the next goal's starting aim gain, on an arm of joint
        states only (with an identified plant the predictor, and with it the gain, is
        re-identified between goals) and only if well conditioned (cond < AIM_GAIN_COND)."""
        gain = np.asarray(gain, float)
        if self.tracked and np.all(np.isfinite(gain)) and np.linalg.cond(gain) < AIM_GAIN_COND:
            self.aim_gain = gain.copy()

    def remember(self, problem, reached, offset, theta):
        """Keep a learned goal (``problem.goal``): the endpoint reached [m], its aim offset
        [m] on the predictor of the time, theta."""
        self.learned.append(LearnedGoal(problem, *(np.asarray(value, float).copy()
                                                   for value in (reached, offset, theta))))

    def learned_theta(self, goal, tolerance=1e-9):
        """The theta learned for ``goal`` (within ``tolerance`` [m]), or None."""
        for learned in reversed(self.learned):
            if np.linalg.norm(learned.problem.goal - goal) <= tolerance:
                return learned.theta
        return None

    def nearest_theta(self, goal):
        """The theta learned for the goal whose reached endpoint is nearest to ``goal`` [m],
        or None before any."""
        if not self.learned:
            return None
        distance = [np.linalg.norm(learned.reached - goal) for learned in self.learned]
        return self.learned[int(np.argmin(distance))].theta

    def offset(self, goal, neighbours=8):
        """The aim offset [m] for ``goal``: :func:`interpolate_offset` of the ``neighbours``
        learned goals nearest to it, each goal's offset that of the current predictor
        (:meth:`current_offset`: an identified plant refined since the goal was learned
        misses its theta by another amount; planar4 on MuJoCo: trial 1 of new goals 1-5 mm
        off with the offsets of the time, 0.2-3 mm with the current ones)."""
        goal = np.asarray(goal, dtype=float)
        if not self.learned:
            return np.zeros_like(goal)
        points = np.array([learned.reached for learned in self.learned])
        nearest = np.argsort(np.linalg.norm(points - goal, axis=1))[:neighbours]
        if self.plant is None and self.closed_loop is not None:  # their runs side by side
            missing = [self.learned[i] for i in nearest if i not in self._offsets]
            if missing:
                self.closed_loop.prepare(missing[0].problem,
                                         [learned.theta for learned in missing])
        offsets = np.array([self.current_offset(i) for i in nearest])
        return interpolate_offset(points[nearest], offsets, goal)

    def current_offset(self, index):
        """The aim offset [m] of learned goal ``index`` on the current predictor: where it
        expects that goal's theta to take the tip, less where the robot took it (the offset
        remembered with it when the predictor fails there). Cached until the predictor
        changes."""
        if index not in self._offsets:
            learned = self.learned[index]
            try:
                offset = self.predict(learned.problem, learned.theta) - learned.reached
            except NUMERICAL_ERRORS:
                offset = learned.offset
            self._offsets[index] = offset
        return self._offsets[index]


def interpolate_offset(points, offsets, goal):
    """The offset [m] at ``goal`` of ``offsets`` known at ``points`` [m] (rows): a weighted
    affine fit (weights 1/d^2, as eqn 13) once there are enough of them to span the task
    space, their weighted mean (eqns 11-13) before; a point's own offset at that point."""
    distance = np.linalg.norm(points - goal, axis=1)
    if np.min(distance) < 1e-12:
        return offsets[int(np.argmin(distance))]
    weight = 1.0 / distance ** 2  # eqn (13)
    if len(points) <= len(goal):
        return weight @ offsets / np.sum(weight)  # eqn (12)
    design = np.hstack([np.ones((len(points), 1)), points - goal])
    root = np.sqrt(weight)[:, None]
    return np.linalg.lstsq(root * design, root * offsets, rcond=1e-8)[0][0]


@dataclass(frozen=True, eq=False)
class LearnedGoal:
    """A goal learned on the robot: its ``problem`` (``problem.goal`` the goal), the endpoint
    ``reached`` [m], the aim ``offset`` [m] on the predictor of the time, and ``theta``."""

    problem: object
    reached: np.ndarray
    offset: np.ndarray
    theta: np.ndarray
