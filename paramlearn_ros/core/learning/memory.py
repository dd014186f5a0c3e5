"""What a robot taught: its trials, the plant identified from them (:class:`Identification`)
and the predictors planned on, kept across the goals of one robot and saved to a file.

An :class:`RobotMemory` kept across the tasks of one robot lets later tasks be planned on
the identified plant from their first trial. Pure numpy, scipy and Pinocchio: no ROS here."""

import hashlib
import zipfile
from dataclasses import dataclass, fields

import numpy as np

from .results import TrialResult
from ..files import replace_atomically
from ..identification.regression import Identification
from ..sim.simulation import TrialRecord
from .closed_loop_planning import NUMERICAL_ERRORS
from .timing import NO_TIMES


MEMORY_FORMAT = 1  # RobotMemory.save's file format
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
    predicts them better than the nominal model); and per learned goal the aim offset [m]
    (where the predictor had to aim so that the robot reached it) and the learned theta.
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
        problems = [learned.problem for learned in self.learned] + [p for p, _ in self.trials]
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
        except (KeyError, ValueError, TypeError) as error:
            raise ValueError(f'{path}: a damaged robot memory ({error})') from error
        memory.pending = bool(memory.trials)
        memory.refresh()
        return memory

    def predict(self, problem, theta):
        """The endpoint [m] the predictor expects of ``theta``: eqn (18) on the nominal
        model, or the nominal controller driving the identified plant, simulated."""
        if self.plant is None:
            return _nominal_prediction(problem, theta)
        endpoint = problem.robot.fk(self.settings.run(problem, self.plant, theta).q_final)
        if not np.all(np.isfinite(endpoint)):
            raise ValueError('the identified closed loop diverges')
        return endpoint

    def reject_plant(self, reason):
        """Stop using the identified plant (back to the nominal model), saying why."""
        self.plant, self.note = None, f'identified plant not used: {reason}'
        self._offsets = {}

    def observe(self, problem, measured, adopt=True, timings=NO_TIMES):
        """Add a trial (a TrialResult with its record) to the identification; with
        ``adopt``, identify the plant from every record and keep it only if validated on
        the recent trials (else the predictor stays as it is until :meth:`refresh`).
        ``timings`` (a :class:`~.timing.PhaseTimes`) records ``'identification'`` and
        ``'validation'``."""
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
