"""Learning a robot that differs from its model: identify, predict, plan.

The controller applies computed torque with its own (nominal) model; the robot it drives
differs (heavier links, a payload, friction). Every trial records the measured motion and
the applied torques, and the joint-torque regressor makes the torques linear in the
inertial parameters, ``tau = Y(q, qd, qdd) pi + diag(qd) b`` (``b`` viscous friction). So:

1. trial 1 is the model optimum (:func:`~paramlearn_ros.core.learning.plan_optimal` on eqn 18);
2. the plant is identified from all trials by least squares regularised towards the nominal
   parameters (:class:`Identification`);
3. the closed loop — the nominal controller on the identified plant (with its identified
   actuator lag), simulated — predicts
   ``q_T(theta)``; anchored at the *measured* final joints of the last trial it is
   linearised exactly (a tangent-linear pass along the simulation) and the reduced problem
   (:class:`~paramlearn_ros.core.learning.ReducedProblem`) solved on it, repeatedly, until the
   plan is a fixed point (model iterations, no trials);
4. the plan is executed unless its predicted path leaves the joint limits, and 2-4 repeat
   until the measured endpoint meets the goal.

An :class:`Identification` may be kept across the tasks of one robot: later tasks are then
planned on the identified plant from their first trial.

:func:`true_optimum` is the yardstick: the least ``J_c`` that reaches the goal on the true
closed loop, computed offline with the true plant. :func:`scenario_report` measures both.
Pure numpy, scipy and Pinocchio: no ROS here.
"""

import hashlib
import time
import zipfile
from dataclasses import dataclass, fields

import numpy as np
import pinocchio as pin
from scipy.optimize import minimize

from .learning import (LinearEndpoint, ModelExecutor, TrialBudgetExceeded, TrialResult,
                       _plan, _Session, continue_plain, estimated_error, find_feasible,
                       learn_optimal, plain_step, plan_optimal, plan_seeds,
                       random_final_joints, rms_error)
from .files import replace_atomically
from .identification import Identification
from .model.robot import RobotModel
from .config import node_parameters
from .sim.simulation import TrialRecord, reference_from_theta
from .sim.true_robot import TrueRobot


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
        reference = reference_from_theta(problem, theta, self.period)
        return true_robot.run(self.controller, reference, problem.q0, problem.qd0, self.dt,
                              self.kp, self.kd, record_every, trial_index=trial_index)


class SimulatedTrials:
    """A trial executor on a simulated true robot (a TrueRobot, or a RobotModel run
    exactly), like the simulator node: reports what was measured (the trajectory recorded
    every ``record_every`` steps) and keeps the ground truth of each trial in
    :attr:`true_endpoints` [m], :attr:`true_final_joints` [rad] and :attr:`violations`
    (the limit violations). Trial k draws the noise of ``trial_index`` k."""

    def __init__(self, problem, settings, true_robot, record_every=1):
        self.problem, self.settings = problem, settings
        self.true_robot = (true_robot if isinstance(true_robot, TrueRobot)
                           else TrueRobot(true_robot))
        self.record_every = record_every
        self.violations, self.true_endpoints, self.true_final_joints = [], [], []

    @property
    def count(self):
        return len(self.violations)

    def __call__(self, theta):
        run = self.settings.run(self.problem, self.true_robot, theta, self.record_every,
                                trial_index=self.count)
        self.violations.append(run.limit_violations)
        self.true_endpoints.append(run.true_endpoint)
        self.true_final_joints.append(run.true_q_final)
        return TrialResult(np.asarray(theta, float).copy(), run.endpoint, run.q_final,
                           run.qd_final, run.record)


def _reference_samples(problem, settings, theta, t):
    """q_ref, qd_ref and the held feedforward at the step times ``t`` for ``theta``."""
    q_ref, qd_ref = reference_from_theta(problem, theta, settings.period).sample(t)
    return q_ref, qd_ref, np.diff(qd_ref, axis=0) / np.diff(t)[:, None]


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


def closed_loop_sensitivity(problem, settings, plant, theta):
    """The simulated closed loop (a SimulationResult) and its exact d q_T / d theta (n x d).

    A tangent-linear pass along the simulated run: the step map of simulation.simulate
    (torque held over a step, ``q += h qd + h^2/2 qdd``, ``qd += h qdd``) differentiated with
    Pinocchio's RNEA derivatives (the controller's ``tau = M^ u + n^``) and ABA derivatives
    (the plant's ``qdd``, its Coulomb friction implicit at the step's end velocity);
    saturated torques do not vary. The reference is affine in theta. ``plant`` is a
    RobotModel or a TrueRobot with a torque lag (:func:`_lagged_plant`): the applied torque
    ``a tau_a + (1 - a) tau`` per step (``a = exp(-h / lag)``, from the controller's holding
    torque, as simulate) and its derivative likewise. A plant integrated by RK4 (its
    ``integrator``) is run so, and differentiated along that run as the step above (a
    derivative to O(h)).
    """
    theta = problem.structure.check_theta(theta)
    model, lag = _lagged_plant(plant)
    run = settings.run(problem, plant, theta)
    plant = model
    t, q, qd, tau = run.record.t, run.record.q, run.record.qd, run.record.tau
    qdd, lead = run.record.qdd, plant.coulomb_lead
    q_ref, qd_ref, feedforward = _reference_samples(problem, settings, theta, t)
    zero = _reference_samples(problem, settings, np.zeros_like(theta), t)
    units = [_reference_samples(problem, settings, e, t) for e in np.eye(len(theta))]
    d_q_ref, d_qd_ref, d_feedforward = (
        np.stack([unit[i] - zero[i] for unit in units], axis=-1) for i in range(3))
    controller = settings.controller
    effort = np.where(plant.effort_limit > 0, plant.effort_limit, np.inf)
    n = plant.nq
    dq, dqd = np.zeros((n, len(theta))), np.zeros((n, len(theta)))
    applied, d_applied = controller.inverse_dynamics(q[0], qd[0], np.zeros(n)), 0.0
    for k in range(len(t) - 1):
        h = t[k + 1] - t[k]
        u = feedforward[k] + settings.kp * (q_ref[k] - q[k]) + settings.kd * (qd_ref[k] - qd[k])
        du = (d_feedforward[k] + settings.kp * (d_q_ref[k] - dq)
              + settings.kd * (d_qd_ref[k] - dqd))
        tau_q, tau_v, mass = pin.computeRNEADerivatives(controller.model, controller.data,
                                                        q[k], qd[k], u)
        dtau = (tau_q @ dq + (tau_v + np.diag(_friction_slope(controller, qd[k]))) @ dqd
                + mass @ du)
        dtau[np.abs(tau[k]) >= effort] = 0.0  # held at the effort limit
        torque = tau[k]
        if lag > 0:  # the actuator's first-order lag
            a = np.exp(-h / lag)
            applied = a * applied + (1.0 - a) * tau[k]
            d_applied = a * d_applied + (1.0 - a) * dtau
            torque, dtau = applied, d_applied
        # the plant's Coulomb friction acts at the step's end velocity and its lead l
        # (backward Euler, as simulation.simulate): M a + n + b qd + c s((qd_end + l a) / v)
        # = tau, differentiated
        y = (qd[k + 1] + lead * qdd[k]) / plant.coulomb_velocity
        stiffness = plant.coulomb_friction / plant.coulomb_velocity * plant.coulomb_slope(y)
        qdd_q, qdd_v, inverse_mass = pin.computeABADerivatives(
            plant.model, plant.data, q[k], qd[k],
            torque - plant.viscous_friction * qd[k]
            - plant.coulomb_friction * plant.coulomb_shape(y))
        dqdd = np.linalg.solve(
            np.eye(n) + (h + lead) * inverse_mass * stiffness,
            qdd_q @ dq + (qdd_v - inverse_mass * (plant.viscous_friction + stiffness)) @ dqd
            + inverse_mass @ dtau)
        dq = dq + h * dqd + 0.5 * h * h * dqdd
        dqd = dqd + h * dqdd
    return run, dq


def path_excursion(problem, record, bias=None):
    """Largest excursion [rad] of a recorded path beyond the joint limits (0 inside); a
    final-joint ``bias`` [rad] is blended in linearly in time, as the prediction shifts q_T."""
    q = record.q if bias is None else record.q + np.outer(record.t / problem.structure.T, bias)
    robot = problem.robot
    return float(max(np.max(q - robot.upper), np.max(robot.lower - q), 0.0))


# ------------------------------------------------------------------- planning
def plan_closed_loop(problem, criterion, settings, plant, theta, seeds, measured=None,
                     endpoint_tolerance=1e-6, cost_tolerance=1e-6, max_iterations=20,
                     accept_error=0.0, linearised=None):
    """The optimum of ``criterion`` reaching the goal on the predicted closed loop.

    The prediction of q_T(theta) is the controller on ``plant`` simulated, shifted through
    ``measured`` (the final joints [rad] measured for the given ``theta``, if any). Each
    iteration linearises it at the current theta (:func:`closed_loop_sensitivity`) and
    solves the reduced problem on the linear map, seeded by ``seeds`` the first time and by
    the last solution after; its fixed point is a KKT point of the nonlinear problem. Stops
    when the prediction at the current theta meets the goal to ``endpoint_tolerance`` [m]
    and the last step changed the cost by less than ``cost_tolerance`` relative, or after
    ``max_iterations`` linearisations. A plan predicted farther from the goal than the
    iterate it was planned from (beyond ``endpoint_tolerance``) is back-tracked: halved
    towards that iterate, down to MIN_STEP_FRACTION of it (Newton's line search on the
    endpoint error: the linearisation of a steep friction law holds only near the iterate,
    and full steps cycle). Without a fixed point the iterate predicted closest to the goal
    is kept if that is within ``accept_error`` [m]. ``linearised`` is the
    closed_loop_sensitivity at ``theta`` when the caller has it. Returns (theta, model
    iterations, '')
    or, when there is no plan, or it is predicted to miss the goal or to leave the joint
    limits, (None, its, reason).
    """
    theta = problem.structure.check_theta(theta).copy()
    bias, previous_cost, iterations, closest = None, np.inf, 0, None
    base, fraction, planned = None, 1.0, None  # the iterate last planned from (error,
    # theta), the fraction of the step to ``planned`` taken from it
    for count in range(max_iterations + 1):
        run, gain = (linearised if count == 0 and linearised is not None
                     else closed_loop_sensitivity(problem, settings, plant, theta))
        if bias is None:
            bias = np.zeros_like(run.q_final) if measured is None else measured - run.q_final
        predicted = run.q_final + bias
        cost = criterion.value(theta)
        error = np.linalg.norm(problem.robot.fk(predicted) - problem.goal)
        if closest is None or error < closest[0]:
            closest = (error, theta, run)
        if count == max_iterations:
            break
        if (base is not None and error >= max(base[0], endpoint_tolerance)
                and fraction > MIN_STEP_FRACTION):
            fraction *= 0.5  # the plan moved the prediction away: back-track towards base
            theta = base[1] + fraction * (planned - base[1])
            continue
        if error < endpoint_tolerance and abs(previous_cost - cost) <= cost_tolerance * cost:
            break
        endpoint_map = LinearEndpoint(predicted - gain @ theta, gain)
        planned, planning = plan_optimal(problem, criterion, endpoint_map, seeds)
        iterations += planning + 1
        if planned is None:
            return None, iterations, 'the goal is not reachable on the identified model'
        base, fraction = (error, theta), 1.0
        theta, previous_cost, seeds = planned, cost, [endpoint_map(planned)]
    if error >= endpoint_tolerance:
        error, theta, run = closest
        if error >= max(accept_error, endpoint_tolerance):
            return None, iterations, (f'no plan found on the identified closed loop in '
                                      f'{max_iterations} iterations (predicted endpoint '
                                      f'error {error:.3g} m)')
    excursion = path_excursion(problem, run.record, bias)
    if excursion > 0:
        return None, iterations, (f'the predicted path leaves the joint limits by '
                                  f'{excursion:.3g} rad')
    return theta, iterations, ''


MIN_STEP_FRACTION = 1.0 / 16  # plan_closed_loop back-tracks a step at most four times


# Failures of model computations (a garbage identified plant, a diverging prediction, an
# infeasible plan): caught, reported and replaced by a safer predictor, never raised.
NUMERICAL_ERRORS = (ArithmeticError, ValueError, np.linalg.LinAlgError)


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

    The :class:`~paramlearn_ros.core.identification.Identification` of its plant from every
    trial record; the identified plant, kept as the predictor only while its validation on
    the ``keep_trials`` most recent trials accepts it (``validated_model``: it predicts them
    better than the nominal model); and per learned goal the aim offset [m] (where the
    predictor had to aim so that the robot reached it) and the learned theta.
    """

    def __init__(self, settings, identification=None, keep_trials=4):
        self.settings = settings
        self.identification = identification or Identification(settings.controller,
                                                               step=settings.dt)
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

    def observe(self, problem, measured, adopt=True):
        """Add a trial (a TrialResult with its record) to the identification; with
        ``adopt``, identify the plant from every record and keep it only if validated on
        the recent trials (else the predictor stays as it is until :meth:`refresh`)."""
        if measured.record is None:
            return self.reject_plant('the trial reported no trajectory record')
        self.trials = (self.trials + [(problem, measured)])[-self.keep_trials:]
        try:
            self.identification.add(measured.record)
        except NUMERICAL_ERRORS as error:
            return self.reject_plant(f'identification failed ({error})')
        self.pending = True
        if adopt:
            self.refresh()

    def refresh(self):
        """Identify and validate the plant from every trial added (if any is new)."""
        if not self.pending:
            return
        self.pending = False
        try:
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


class _AimLearning:
    """The aim -> measured endpoint map F(a) of one goal, learned from its trials.

    ``a`` is where the predictor expects the tip; the residual ``p_measured - a`` is what it
    does not know. Near a trial, F(a) ~ F(a_k) + B (a - a_k) with B updated by the secant
    (Broyden) rule from the initial I ("remove the residual"), skipping steps below the
    noise level ``noise_step`` [m]; the next aim solves F(a) = p*. With sensor noise, the
    residuals of trials aimed within ``noise_step`` of each other are averaged.
    """

    def __init__(self, goal, noise, noise_step):
        self.goal, self.noise, self.noise_step = goal, noise, noise_step
        self.B = np.eye(len(goal))
        self.trials = []  # (theta, measured endpoint [m])
        self.previous = None  # (theta, estimated endpoint [m]) of the last secant point

    def add(self, theta, endpoint):
        self.trials.append((np.asarray(theta, float).copy(), np.asarray(endpoint, float)))

    def estimate(self, memory, problem):
        """(aim a_k [m], estimated endpoint [m], trials averaged) of the last trial. With
        sensor noise, the trials aimed within ``noise_step`` of a_k are averaged, each moved
        to a_k by the secant model: p_j + B (a_k - a_j) (the residual p - a is not constant
        where B is not I)."""
        theta, endpoint = self.trials[-1]
        aim = memory.predict(problem, theta)
        moved = [endpoint]
        if self.noise > 0:  # average the trials aimed here, within the noise
            for th, measured in reversed(self.trials[:-1]):
                earlier = memory.predict(problem, th)
                if np.linalg.norm(earlier - aim) >= self.noise_step:
                    break
                moved.append(measured + self.B @ (aim - earlier))
        return aim, np.mean(moved, axis=0), len(moved)

    def secant(self, memory, problem, aim, estimate):
        """Broyden's update of B from the previous secant point to this one."""
        if self.previous is not None:
            step = aim - memory.predict(problem, self.previous[0])
            if float(step @ step) > max(self.noise_step, 1e-12) ** 2:
                change = estimate - self.previous[1]
                B = self.B + np.outer(change - self.B @ step, step) / float(step @ step)
                self.B = B if np.linalg.cond(B) < 1e3 else np.eye(len(step))
        self.previous = (self.trials[-1][0], estimate)

    def next_aim(self, aim, estimate):
        """The aim [m] that the secant model says reaches the goal."""
        return aim - np.linalg.solve(self.B, estimate - self.goal)


def _estimate(aims, memory, problem):
    """:meth:`_AimLearning.estimate`, on the nominal model when the identified one fails."""
    try:
        return aims.estimate(memory, problem)
    except NUMERICAL_ERRORS as error:
        memory.reject_plant(f'its prediction failed ({error})')
        aims.B = np.eye(len(aims.goal))
        return aims.estimate(memory, problem)


def _next_plan(problem, criterion, memory, aims, aim, estimate, measured, seeds, tolerance,
               session):
    """The next trial, (theta or None, phase, reason when None). With a validated
    identified plant that predicts the last trial to better than its error: the local plan
    to the secant model's aim (:func:`_local_plan`) unless the plant's J_c optimum on the
    closed loop at that aim is cheaper by more than LOCAL_COST_MARGIN (a new path changes
    the residual the aim removes; Panda on MuJoCo: 4 trials against plain's 2 before);
    that optimum seeded only locally (the last
    plan's and the measured final joints: the plant is validated on the recorded paths,
    not in another basin, where a cheaper plan on it once missed by 2.3 m on MuJoCo); a
    plan predicted to reduce the error to STALL_RATIO of it will do (the progress the stall
    rule asks), else (neither plan converges there) the local step below.
    With a plant whose residual is the error or more: the minimum-norm step on its
    closed-loop sensitivity (times the aim secant), as a new path would change the
    residual by more than it corrects. On the nominal model (no validated plant, or one
    whose sensitivity failed, then dropped): its J_c optimum at the aim, seeded locally
    near the goal (error < ADOPT_ABOVE x tolerance), by every seed too when far or when
    the local seeds give no plan."""
    error = float(np.linalg.norm(estimate - aims.goal))
    theta = aims.trials[-1][0]
    reason, linearised = '', None
    if memory.plant is not None and np.linalg.norm(estimate - aim) < error:
        starts = [problem.final_joints(theta), measured.q_final]
        target = aims.next_aim(aim, estimate)
        local, planned, failures = None, None, []
        try:  # both plans start from the closed loop linearised at theta
            linearised = closed_loop_sensitivity(problem, memory.settings, memory.plant, theta)
            local, iterations = _local_plan(problem, criterion, memory, theta, target,
                                            tolerance, linearised)
            session.result.model_iterations += iterations
        except NUMERICAL_ERRORS as failure:
            failures.append(f'the local plan failed ({failure})')
        try:
            planned, iterations, reason = _plan_for_aim(problem, criterion, memory, target,
                                                        theta, starts, tolerance,
                                                        STALL_RATIO * error, linearised)
            session.result.model_iterations += iterations
        except NUMERICAL_ERRORS as failure:
            failures.append(f'the plan failed ({failure})')
        reason = '; '.join(filter(None, failures + [reason]))
        if local is not None and (planned is None or criterion.value(local) <= (
                1.0 + LOCAL_COST_MARGIN) * criterion.value(planned)):
            return local, 'learning', ''
        if planned is not None:
            return planned, 'optimizing', ''
    if memory.plant is not None:
        try:  # a local step, not a new path
            _, gain = linearised or closed_loop_sensitivity(problem, memory.settings,
                                                            memory.plant, theta)
            session.result.model_iterations += 1
            H = aims.B @ problem.robot.jacobian(measured.q_final) @ gain
            return theta - np.linalg.pinv(H) @ (estimate - aims.goal), 'learning', ''
        except NUMERICAL_ERRORS as failure:
            memory.reject_plant('; '.join(filter(None, [
                reason, f'its sensitivity failed ({failure})'])))
        aims.B = np.eye(len(aims.goal))
        aim, estimate, _ = aims.estimate(memory, problem)
        error = float(np.linalg.norm(estimate - aims.goal))
    local = [problem.final_joints(theta), measured.q_final]
    near = error < ADOPT_ABOVE * tolerance
    for starts in ((local, local + list(seeds)) if near else (local + list(seeds),)):
        planned, iterations, reason = _plan_for_aim(problem, criterion, memory,
                                                    aims.next_aim(aim, estimate), theta,
                                                    starts, tolerance)
        session.result.model_iterations += iterations
        if planned is not None:
            return planned, 'optimizing', ''
    return None, '', reason


def _local_plan(problem, criterion, memory, theta, aim, tolerance, linearised=None,
                max_iterations=6):
    """Gauss-Newton steps from ``theta`` on the identified closed loop, of least norm in the
    metric of ``criterion``'s local quadratic model at ``theta`` (the step that changes the
    feedforward's J_c least, to second order), until it predicts the endpoint ``aim`` [m]
    to 0.01 ``tolerance`` (``linearised``: the closed_loop_sensitivity at ``theta`` if
    known): (theta, iterations), theta None when they do not get there. The path changes
    least, and with it the residual the aim has removed (a J_c re-plan takes another path,
    whose residual the trials have not measured)."""
    settings, plant = memory.settings, memory.plant
    metric = np.linalg.inv(criterion.quadratic_weight(theta))  # W^-1: min dtheta' W dtheta
    for iteration in range(1, max_iterations + 1):
        run, gain = (linearised if iteration == 1 and linearised is not None
                     else closed_loop_sensitivity(problem, settings, plant, theta))
        miss = problem.robot.fk(run.q_final) - aim
        if np.linalg.norm(miss) < 0.01 * tolerance:
            return theta, iteration
        H = problem.robot.jacobian(run.q_final) @ gain
        theta = theta - metric @ H.T @ np.linalg.lstsq(H @ metric @ H.T, miss, rcond=1e-12)[0]
    return None, max_iterations


def _plan_for_aim(problem, criterion, memory, aim, theta, seeds, tolerance, accept_error=0.0,
                  linearised=None):
    """The J_c optimum whose predicted endpoint is ``aim`` [m]: (theta, iterations, reason);
    theta None with the reason when the predictor has no plan (an aim out of its reach is
    not the goal out of reach: the reason says so). On the identified closed loop a plan
    predicted to miss the aim by less than ``accept_error`` [m] will do; ``linearised`` is
    that loop's closed_loop_sensitivity at ``theta`` if known."""
    aimed = problem.with_goal(aim)
    if memory.plant is None:
        planned, iterations, reason = _plan(aimed, criterion, LinearEndpoint.nominal(problem),
                                            seeds, 41)
    else:
        planned, iterations, reason = plan_closed_loop(
            aimed, criterion, memory.settings, memory.plant, theta, seeds,
            endpoint_tolerance=0.01 * tolerance, accept_error=accept_error,
            linearised=linearised)
    if 'not reachable' in reason:
        reason = (f'the aim point {np.round(aim, 6).tolist()} is out of the reach of the '
                  f'{"model" if memory.plant is None else "identified closed loop"}')
    return planned, iterations, reason


def learn_adaptive(problem, criterion, execute, settings, theta_start=None, knowledge=(),
                   random_starts=32, tolerance=1e-4, max_trials=20, on_trial=None, seed=0,
                   start_learned=False, memory=None, endpoint_noise=0.0):
    """Learn the task on a robot that differs from the controller's model (module doc).

    Trial 1 is the J_c optimum on the best predictor (the validated identified plant of
    ``memory``, else the nominal model), aimed off the goal by the offset learned near it;
    a goal learned before runs its theta (so does ``theta_start`` with ``start_learned``);
    a replayed theta that converges on its first trial identifies nothing (its aim offset
    is remembered on the predictor as it is; re-identification waits for the next plan).
    After each trial the measured endpoint drives the correction (:func:`_next_plan`: a
    J_c re-plan at the aim of :class:`_AimLearning` where the plant predicts the trial,
    else a minimum-norm step on the best sensitivity known);
    the learning is converged when the mean square true error given the trials averaged
    at the last aim and the endpoint sensor's ``endpoint_noise`` [m, sigma per axis]
    (:func:`~.learning.rms_error`) is below ``tolerance``: with a sensor sigma s, at least
    m s^2 / tolerance^2 trials (m task axes) are averaged; stalls are judged on the error
    with the noise floor removed (:func:`~.learning.estimated_error`). When the
    error stops decreasing (over two trials, or a step made it worse beyond the noise) or
    the predictor has no plan, plain endpoint learning continues from the best trial
    (:func:`~.learning.continue_plain`). Every model failure is a reason, never raised.
    ``memory`` (a :class:`RobotMemory` of this robot) carries what earlier goals taught and
    is extended with this one.
    """
    if settings.controller.nq != problem.robot.nq:
        raise ValueError('the controller model does not match the problem robot')
    if not (np.isfinite(endpoint_noise) and endpoint_noise >= 0):
        raise ValueError(f'endpoint_noise must be >= 0 [m], got {endpoint_noise!r}')
    if memory is None:
        memory = RobotMemory(settings)
    elif memory.settings.controller.nq != problem.robot.nq:
        raise ValueError('the memory is of another robot')
    session = _Session(problem, criterion, execute, max_trials, on_trial)
    seeds = plan_seeds(problem, theta_start, knowledge, random_starts, seed)
    goal, notes = problem.goal, []
    learned = memory.learned_theta(goal)
    replayed = start_learned and theta_start is not None or learned is not None
    if start_learned and theta_start is not None:
        theta = problem.structure.check_theta(theta_start)
    elif learned is not None:
        theta = learned
    else:
        memory.refresh()
        theta, iterations, reason = _plan(problem, criterion, LinearEndpoint.nominal(problem),
                                          seeds, 41)  # eqn (18)
        session.result.model_iterations += iterations
        if theta is None:
            return session.finish(False, reason)
        theta = _aimed_first(problem, criterion, memory, theta, seeds, tolerance, session,
                             notes)
    noise_step = 4.0 * endpoint_noise * np.sqrt(len(goal))
    aims = _AimLearning(goal, endpoint_noise, noise_step)
    errors, best, identify = [], None, True
    try:
        measured = session.trial(theta, 'learning')
        if replayed and not rms_error(measured.endpoint - goal, endpoint_noise, 1) < tolerance:
            memory.refresh()  # the plans' predictor, as identified before this trial
        while True:  # near the goal, a predictor that changes every trial would only
            # move the plan along its null space: it is kept as it is (ADOPT_ABOVE); an
            # identified plant without a plan is not taken again for this goal
            far = np.linalg.norm(measured.endpoint - goal) > ADOPT_ABOVE * tolerance
            memory.observe(problem, measured, identify and far)
            aims.add(theta, measured.endpoint)
            aim, estimate, count = _estimate(aims, memory, problem)
            error = estimated_error(estimate - goal, endpoint_noise, count)
            errors.append(error)
            if best is None or error < best[0]:
                best = (error, theta, measured)
            if rms_error(estimate - goal, endpoint_noise, count) < tolerance:
                memory.remember(problem, estimate, aim - estimate, theta)
                return session.finish(True, _notes(notes, memory))
            planned = None
            reason = _stalled(errors, 2.0 * endpoint_noise * np.sqrt(len(goal)))
            if not reason:
                try:
                    aims.secant(memory, problem, aim, estimate)
                except NUMERICAL_ERRORS as failure:
                    memory.reject_plant(f'its prediction failed ({failure})')
                    aims.B = np.eye(len(goal))
                    aim, estimate, count = aims.estimate(memory, problem)
                identified = memory.plant is not None
                try:
                    planned, phase, reason = _next_plan(problem, criterion, memory, aims, aim,
                                                        estimate, measured, seeds, tolerance,
                                                        session)
                except NUMERICAL_ERRORS as failure:
                    reason = f'the step failed ({failure})'
                identify = identify and not (identified and memory.plant is None)
            if planned is None:
                notes.append(f'plain endpoint learning from trial {errors.index(best[0]) + 1} '
                             f'after trial {len(errors)}: {reason}')
                theta = plain_step(problem, best[1], best[2])
                result = continue_plain(session, theta, session.trial(theta, 'learning'),
                                        tolerance, endpoint_noise, _notes(notes, memory))
                if result.converged:
                    _remember_plain(memory, problem, result)
                return result
            theta = planned
            measured = session.trial(theta, phase)
    except TrialBudgetExceeded as error:
        return session.finish(False, _notes(notes, memory, str(error)))


def _aimed_first(problem, criterion, memory, theta, seeds, tolerance, session, notes):
    """The first trial's theta: the nominal optimum ``theta`` re-planned on the memory's
    predictor and aim offset when it has either; ``theta`` itself when that fails. On the
    identified plant the plan iterates from the theta learned for the nearest goal first
    (it reaches that goal on the robot: near the new one, the linearisation holds where the
    nominal optimum's, far from it on a robot with stiction, may not), then from ``theta``.
    Where no plan reaches the aim (to 0.01 ``tolerance``: a steep friction law can make the
    J_c iterates cycle at millimetres), the one predicted nearest to it is moved onto it by
    the local plan on the identified closed loop (:func:`_local_plan`: the least change of a
    near-optimal plan); failing that it is taken if it is predicted nearer the aim than
    ``theta`` (the trials correct the rest)."""
    aim = problem.goal + memory.offset(problem.goal)
    if memory.plant is None and not np.any(aim != problem.goal):
        return theta
    nearest, accept = None, tolerance
    if memory.plant is not None:
        nearest = memory.nearest_theta(problem.goal)
        try:  # a plan predicted nearer the aim than the nominal optimum is a better trial 1
            accept = max(tolerance, float(np.linalg.norm(memory.predict(problem, theta) - aim)))
        except NUMERICAL_ERRORS:
            pass
    closest, reason = None, ''
    for start in [theta] if nearest is None else [nearest, theta]:
        try:
            planned, iterations, reason = _plan_for_aim(problem, criterion, memory, aim,
                                                        start, seeds, tolerance, np.inf)
            session.result.model_iterations += iterations
            if planned is None:
                continue
            error = float(np.linalg.norm(memory.predict(problem, planned) - aim))
        except NUMERICAL_ERRORS as failure:
            reason = str(failure)
            continue
        if error < 0.01 * tolerance:
            return planned
        if closest is None or error < closest[0]:
            closest = (error, planned)
    if closest is not None and memory.plant is not None:
        try:
            polished, iterations = _local_plan(problem, criterion, memory, closest[1], aim,
                                               tolerance)
            session.result.model_iterations += iterations
        except NUMERICAL_ERRORS:
            polished = None
        if polished is not None:
            return polished
    if closest is not None and closest[0] < accept:
        return closest[1]
    notes.append(f'trial 1 is the nominal optimum: {reason or "no plan nearer the aim"}')
    return theta


ADOPT_ABOVE = 30.0  # a goal's trials re-identify its predictor while error > this x tolerance
LOCAL_COST_MARGIN = 0.005  # a local plan is taken over a J_c re-plan within this cost
STALL_RATIO = 0.5  # learning stalls when two trials reduce the error by less than this


def _stalled(errors, margin):
    """Why the estimated errors [m] show a stall ('' when they do not): the last step made
    it worse by more than ``margin`` [m], or the last two did not reduce it to
    STALL_RATIO of what it was (beyond ``margin``)."""
    if len(errors) >= 2 and errors[-1] > errors[-2] + margin:
        return f'the step made the error worse ({errors[-2]:.3g} -> {errors[-1]:.3g} m)'
    if len(errors) >= 3 and errors[-1] > STALL_RATIO * errors[-3] + margin:
        return (f'the error did not decrease over two trials ({errors[-3]:.3g} -> '
                f'{errors[-1]:.3g} m)')
    return ''


def _remember_plain(memory, problem, result):
    """Keep a goal that plain learning converged on, if the predictor can say its aim."""
    try:
        aim = memory.predict(problem, result.theta)
    except NUMERICAL_ERRORS as error:
        memory.reject_plant(f'its prediction failed ({error})')
        aim = memory.predict(problem, result.theta)
    memory.remember(problem, result.last.endpoint, aim - result.last.endpoint, result.theta)


def _notes(notes, memory, *more):
    """The reason of a result: what happened, and why the identified plant is not used."""
    return '; '.join(filter(None, notes + [memory.note, *more]))


# ------------------------------------------------------------------ yardstick
def _distinct_model_optima(problem, criterion, seeds, count):
    """Up to ``count`` distinct model optima (theta), cheapest first, one per seed's basin."""
    nominal_map = LinearEndpoint.nominal(problem)
    found = []
    for q_start in seeds:
        theta, _ = plan_optimal(problem, criterion, nominal_map, [q_start])
        if theta is not None and all(np.linalg.norm(theta - other) > 1e-4 * (
                1 + np.linalg.norm(theta)) for other in found):
            found.append(theta)
    return sorted(found, key=criterion.value)[:count]


def true_optimum(problem, criterion, settings, plant, theta_start=None, starts=4,
                 random_starts=32, seed=0):
    """min J_c(theta) s.t. h(q_T(theta)) = goal on the *true* closed loop, offline.

    SLSQP in theta with the endpoint Jacobian ``J(q_T) d q_T / d theta`` of the simulated
    controller on ``plant`` (:func:`closed_loop_sensitivity`), started from ``theta_start``
    and from the ``starts`` cheapest distinct optima of the model among ``random_starts``
    seeds. ``plant`` (a RobotModel, or a TrueRobot with a torque lag: :func:`_lagged_plant`)
    is the whole true robot: its kinematics (e.g. scaled links) place the tip. Joint limits
    are not imposed (check the path with :func:`path_excursion`). Returns (theta, cost) of
    the best start reaching the goal to 1e-8 m, or (None, inf).
    """
    robot, goal = _lagged_plant(plant)[0], problem.goal
    seeds = list(random_final_joints(problem, random_starts, seed)) if random_starts else []
    candidates = (_distinct_model_optima(problem, criterion, seeds, starts)
                  if seeds and starts else [])
    if theta_start is not None:
        candidates.insert(0, problem.structure.check_theta(theta_start))
    if not candidates:
        raise ValueError('no start: give theta_start or random_starts > 0')
    cache = {}

    def linearised(theta):
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            run, gain = closed_loop_sensitivity(problem, settings, plant, theta)
            cache[key] = (robot.fk(run.q_final) - goal, robot.jacobian(run.q_final) @ gain)
        return cache[key]

    best, best_cost = None, np.inf
    for start in candidates:
        result = minimize(criterion.value_and_gradient, start,
                          jac=True, method='SLSQP',
                          constraints=[{'type': 'eq', 'fun': lambda th: linearised(th)[0],
                                        'jac': lambda th: linearised(th)[1]}],
                          options={'ftol': 1e-10, 'maxiter': 60})
        error = np.linalg.norm(settings.run(problem, plant, result.x).endpoint - goal)
        cost = criterion.value(result.x)
        if error < 1e-8 and cost < best_cost:
            best, best_cost = result.x, cost
    return best, best_cost


# ------------------------------------------------------------------ scenarios
def scenario_report(setup, settings, goals, scenarios, tolerance=1e-4, max_trials=30,
                    random_starts=32, baseline_tolerance=1e-6, with_optimum=True,
                    record_every=1, share_identification=False):
    """Measure learning under plant mismatch; one dict per (scenario, goal).

    ``scenarios`` maps names to scenarios (see
    :func:`~paramlearn_ros.core.sim.true_robot.load_scenarios`; the yardstick is computed on the
    true robot's noise-free plant);
    trials run on :class:`SimulatedTrials` recording every ``record_every`` steps. Each dict
    holds the adaptive learner's ``trials``, ``cost``, ``endpoint_error`` [m] (measured),
    ``compute_s``, ``model_iterations``, ``converged``, ``reason`` and
    ``limit_violations`` (trials whose execution left a joint or effort limit); the model
    optimum's ``nominal_cost``; plain learning's (pinv feasibility from the model optimum
    until J_f < ``baseline_tolerance``) ``baseline_trials``, ``baseline_cost``,
    ``baseline_converged``; with ``with_optimum`` the yardstick ``true_cost``
    (:func:`true_optimum`, None when not found), its ``true_s`` [s], the excursion of its
    path beyond the joint limits ``true_path_excursion`` [rad] and ``cost_gap`` =
    cost / true_cost - 1. With ``share_identification`` the goals of a scenario are learned
    in turn with one :class:`Identification`, so later goals start from what earlier ones
    taught.
    """
    rows = []
    for name, perturbation in scenarios.items():
        true_robot = TrueRobot.from_scenario(settings.controller, perturbation)
        plant = true_robot.plant  # its noise-free plant: the yardstick's
        shared = RobotMemory(settings) if share_identification else None
        for goal in goals:
            problem = setup.problem(goal)
            criterion = setup.criterion(problem)
            execute = SimulatedTrials(problem, settings, true_robot, record_every)
            result = learn_adaptive(
                problem, criterion, execute, settings, random_starts=random_starts,
                tolerance=tolerance, max_trials=max_trials, memory=shared,
                endpoint_noise=float(true_robot.scenario['endpoint_noise']))
            row = {'scenario': name, 'goal': [float(g) for g in problem.goal],
                   'trials': result.trials, 'cost': result.cost,
                   'endpoint_error': result.endpoint_error, 'compute_s': result.compute_s,
                   'model_iterations': result.model_iterations,
                   'converged': result.converged, 'reason': result.reason,
                   'limit_violations': sum(1 for found in execute.violations if found)}
            nominal = learn_optimal(problem, criterion, ModelExecutor(problem),
                                    random_starts=random_starts)
            row['nominal_cost'] = nominal.cost if nominal.converged else None
            if nominal.converged:
                plain = find_feasible(problem, criterion,
                                      SimulatedTrials(problem, settings, true_robot,
                                                      record_every),
                                      nominal.theta, 'pinv', baseline_tolerance, max_trials)
                row.update(baseline_trials=plain.trials, baseline_cost=plain.cost,
                           baseline_converged=plain.converged)
            if with_optimum:
                started = time.perf_counter()
                theta, true_cost = true_optimum(problem, criterion, settings, plant,
                                                result.theta, random_starts=random_starts)
                found = theta is not None
                row.update(
                    true_cost=true_cost if found else None,
                    true_s=time.perf_counter() - started,
                    true_path_excursion=path_excursion(
                        problem, settings.run(problem, plant, theta).record) if found else None,
                    cost_gap=result.cost / true_cost - 1.0 if found else None)
            rows.append(row)
    return rows
