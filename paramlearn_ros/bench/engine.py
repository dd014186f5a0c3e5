"""The simulator's MuJoCo engine against ``mujoco.rollout``, side by side in one process.

For a robot on a MuJoCo scenario of ``config/scenarios.yaml`` (``mujoco``: joint damping,
armature and friction loss), trials of random thetas around the learner's initial one run
as the simulator node runs them (:meth:`~.true_robot.TrueRobot.run`: the reference sampled,
the compiled loop's computed torque and PD on each ``mj_step``, the record decimated to
10 ms, the tip measured), timed [s] on the wall clock. Then ``mujoco.rollout.rollout``
steps the same model, integrator (RK4) and step from the same start with the generalized
forces that trial applied (``qfrc_applied``, one row per step; no controller: the least any
loop stepping this model can take), timed alike. The report gives both medians, their
ratio, and the largest difference of the final joint positions (the two integrate the same
forces, so it is round-off).

The scenario must have no actuator effects and no sensor noise (``torque_lag``,
``torque_delay``, ``torque_noise``, ``encoder_noise``): the applied force is then the
recorded torque less the engine's Coulomb friction at the recorded velocity.
"""

import time

import numpy as np

from ..core.config import node_parameters
from ..core.sim.simulation import reference_from_theta
from ..core.sim.true_robot import TrueRobot, load_scenarios
from .robust import RECORD_EVERY, load_robot

SCENARIO = 'mujoco'
TRIALS = 20
WARM_UP = 2  # trials run and not timed: the first calls fill caches (MuJoCo's, numpy's)
THETA_SPREAD = 0.1  # [rad] the random thetas' standard deviation about the initial one
UNSUPPORTED = ('torque_lag', 'torque_delay', 'torque_noise', 'encoder_noise')
TARGET_RATIO = 1.25  # issue "compute": a trial within 1.25 x mujoco.rollout


def _applied_forces(engine, record, steps):
    """(steps, nv) ``qfrc_applied`` of each step of an exactly recorded trial."""
    velocity = np.asarray(engine.coulomb_velocity, float)
    force = record.tau[:steps] - engine.coulomb * np.tanh(record.qd[:steps] / velocity)
    out = np.zeros((steps, engine.model.nv))
    out[:, list(engine.dofs)] = force
    return out


def _initial_state(mujoco, engine, q0, qd0):
    mujoco.mj_resetData(engine.model, engine.data)
    engine.data.qpos[list(engine.dofs)] = q0
    engine.data.qvel[list(engine.dofs)] = qd0
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(engine.model, spec))
    mujoco.mj_getState(engine.model, engine.data, state, spec)
    return state


def engine_ratio(params, scenario_name=SCENARIO, trials=TRIALS, seed=0):
    """The side-by-side figures for one params file, or None when its robot description is
    missing."""
    import mujoco
    from mujoco import rollout
    loaded = load_robot(params)
    if loaded is None:
        return None
    setup, settings = loaded
    scenario = load_scenarios()[scenario_name]
    if scenario.get('engine') != 'mujoco':
        raise ValueError(f'scenario {scenario_name!r} does not run on MuJoCo')
    unsupported = [key for key in UNSUPPORTED if scenario.get(key, 0.0)]
    if unsupported:
        raise ValueError(f'scenario {scenario_name!r} has {", ".join(unsupported)}: its '
                         f'applied forces are not in the record')
    true_robot = TrueRobot.from_scenario(settings.controller, scenario)
    engine = true_robot.engine
    problem = setup.problem(setup.robot.fk(setup.q0))
    learner = node_parameters(params, 'learner')
    theta0 = np.asarray(learner.get('initial_theta', np.zeros(setup.structure.dim)), float)
    rng = np.random.default_rng(seed)
    model = engine.model
    qpos = [model.jnt_qposadr[model.joint(name).id] for name in engine.joint_names]
    ours, theirs, deviation = [], [], 0.0
    for index in range(WARM_UP + trials):
        theta = theta0 + THETA_SPREAD * rng.standard_normal(theta0.shape)
        reference = reference_from_theta(problem, theta, settings.period)
        started = time.perf_counter()
        result = true_robot.run(settings.controller, reference, problem.q0, problem.qd0,
                                settings.dt, settings.kp, settings.kd, RECORD_EVERY)
        ours_s = time.perf_counter() - started
        exact = true_robot.run(settings.controller, reference, problem.q0, problem.qd0,
                               settings.dt, settings.kp, settings.kd, 1)
        steps = len(exact.record.t) - 1
        control = _applied_forces(engine, exact.record, steps)
        state = _initial_state(mujoco, engine, problem.q0, problem.qd0)
        engine.model.opt.timestep = settings.dt
        started = time.perf_counter()
        states, _ = rollout.rollout(engine.model, engine.data, state, control[None],
                                    control_spec=mujoco.mjtState.mjSTATE_QFRC_APPLIED,
                                    nstep=steps)
        theirs_s = time.perf_counter() - started
        if index < WARM_UP:
            continue
        ours.append(ours_s)
        theirs.append(theirs_s)
        final = states[0, -1, 1:1 + model.nq]  # FULLPHYSICS: time, qpos, qvel, ...
        deviation = max(deviation, float(np.max(np.abs(final[qpos] - result.true_q_final))))
    ours_ms, theirs_ms = 1e3 * float(np.median(ours)), 1e3 * float(np.median(theirs))
    return {'robot': setup.robot.name, 'scenario': scenario_name, 'trials': trials,
            'steps': steps, 'step_s': settings.dt,
            'trial_ms': ours_ms, 'rollout_ms': theirs_ms, 'ratio': ours_ms / theirs_ms,
            'target_ratio': TARGET_RATIO, 'final_q_difference_rad': deviation}


def format_engine(rows):
    lines = ['MuJoCo engine: a trial as the simulator node runs it against mujoco.rollout',
             f'{"robot":<10} {"steps":>6} {"trial [ms]":>11} {"rollout [ms]":>13} '
             f'{"ratio":>6} {"final q diff [rad]":>19}']
    for row in rows:
        lines.append(f'{row["robot"]:<10} {row["steps"]:>6d} {row["trial_ms"]:>11.2f} '
                     f'{row["rollout_ms"]:>13.2f} {row["ratio"]:>6.2f} '
                     f'{row["final_q_difference_rad"]:>19.1e}')
    return '\n'.join(lines)
