"""How well the identification does, per scenario.

``python -m paramlearn_ros.bench.identification [--arms planar4 panda] [--json F]``.

For each scenario of ``config/scenarios.yaml`` (or ``--scenarios FILE``) the plant is
identified from two trials on the true robot (the model optimum for the goal and a blend
of it with a second theta), then measured against the truth on a held-out theta:

- ``torque``: RMS inverse-dynamics error along the true held-out path, relative to the true
  RMS torque, worst joint (identified / nominal); ``inertia``: worst relative Frobenius
  error of M(q) along that path; ``viscous``, ``coulomb``: worst absolute friction error.
  These need the true plant's dynamics: Pinocchio engine only (MuJoCo: None);
- ``validation``: the RMS joint path errors [rad] of :func:`validate` on the two trials
  and whether the identified plant is accepted;
- ``endpoint``: the held-out endpoint prediction error [m] of the nominal controller on the
  identified plant and on the nominal model, against the true endpoint.

Pure numpy, scipy and Pinocchio: no ROS here.
"""

import argparse
import json
import time

import numpy as np

from ..core.sim.closed_loop import ControllerSettings
from ..core.learning.closed_loop_planning import SimulatedTrials
from ..core.identification.regression import Identification
from ..core.learning.results import ModelExecutor
from ..core.learning.planning import learn_optimal
from ..core.config import build_setup, node_parameters
from ..core.sim.true_robot import TrueRobot, load_scenarios

ARMS = {'planar4': ('planar4.yaml', (2.0, 1.5)), 'panda': ('panda.yaml', None)}
PANDA_OFFSET = np.array([0.1, 0.2, -0.1])  # [m] goal from the start posture's tip


def _worst_relative(errors, truths):
    """Worst per-joint RMS of ``errors`` relative to the RMS of ``truths``."""
    return float(np.max(np.sqrt(np.mean(errors ** 2, axis=0) / np.mean(truths ** 2, axis=0))))


def dynamics_errors(model, plant, record):
    """(torque, inertia) errors of ``model`` against ``plant`` along a record's path."""
    samples = list(zip(record.q[:-1], record.qd[:-1], record.qdd[:-1]))
    truth = np.array([plant.inverse_dynamics(*sample) for sample in samples])
    predicted = np.array([model.inverse_dynamics(*sample) for sample in samples])
    inertia = max(np.linalg.norm(model.inertia(q) - plant.inertia(q))
                  / np.linalg.norm(plant.inertia(q)) for q in record.q[::10])
    return _worst_relative(predicted - truth, truth), float(inertia)


def scenario_row(problem, settings, thetas, held_out, true_robot):
    """One scenario's figures (module doc)."""
    identification = Identification(settings.controller, period=settings.dt)
    execute = SimulatedTrials(problem, settings, true_robot)
    trials = [(problem, execute(theta)) for theta in thetas]
    started = time.perf_counter()
    for _, trial in trials:
        identification.add(trial.record)
    estimate, model = identification.estimate(), identification.model()
    seconds = time.perf_counter() - started
    check = identification.validated_model(settings, trials)
    truth = settings.run(problem, true_robot, held_out, trial_index=len(thetas))
    row = {'signals': estimate.signals, 'reason': estimate.reason, 'identify_s': seconds,
           'accepted': check.plant is not None,
           'validation': [check.identified_error, check.nominal_error],
           'endpoint': [float(np.linalg.norm(settings.run(problem, plant, held_out).endpoint
                                             - truth.true_endpoint))
                        for plant in (model, settings.controller)]}
    if true_robot.engine is None:
        plant = true_robot.plant
        path = settings.run(problem, plant, held_out).record
        pairs = [dynamics_errors(m, plant, path) for m in (model, settings.controller)]
        row.update(torque=[p[0] for p in pairs], inertia=[p[1] for p in pairs],
                   viscous=float(np.max(np.abs(estimate.viscous - plant.viscous_friction))),
                   coulomb=float(np.max(np.abs(estimate.coulomb - plant.coulomb_friction))))
    else:
        row.update(torque=None, inertia=None, viscous=None, coulomb=None)
    return row


def report(arm, scenarios):
    """Rows (dicts with ``arm`` and ``scenario``) of every scenario on ``arm``."""
    params_file, goal = ARMS[arm]
    values = node_parameters(params_file, 'learner')
    setup = build_setup(values)
    settings = ControllerSettings.from_config(setup.robot, params_file)
    if goal is None:
        goal = setup.robot.fk(setup.problem(np.zeros(3)).q0) + PANDA_OFFSET
    problem = setup.problem(goal)
    optimum = learn_optimal(problem, setup.criterion(problem), ModelExecutor(problem)).theta
    thetas = (optimum, 0.8 * optimum + 0.2 * np.ones_like(optimum))
    held_out = 1.2 * thetas[0] - 0.1 * thetas[1]
    rows = []
    for name, scenario in scenarios.items():
        true_robot = TrueRobot.from_scenario(setup.robot, scenario)
        rows.append({'arm': arm, 'scenario': name,
                     **scenario_row(problem, settings, thetas, held_out, true_robot)})
    return rows


def _pair(values, unit=''):
    return 'n/a' if values is None else f'{values[0]:.2g} / {values[1]:.2g}{unit}'


def main(argv=None):
    parser = argparse.ArgumentParser(description='How well the identification does, '
                                                 'per scenario.')
    parser.add_argument('--arms', nargs='+', default=['planar4'], choices=sorted(ARMS))
    parser.add_argument('--scenarios', default='scenarios.yaml')
    parser.add_argument('--only', nargs='*', help='scenario names to run (default: all)')
    parser.add_argument('--json', help='write the rows to this file')
    args = parser.parse_args(argv)
    scenarios = load_scenarios(args.scenarios)
    if args.only:
        scenarios = {name: scenarios[name] for name in args.only}
    rows = [row for arm in args.arms for row in report(arm, scenarios)]
    print(f'{"arm":8} {"scenario":20} {"signals":8} {"torque id/nom":14} '
          f'{"M(q) id/nom":14} {"visc":>7} {"coul":>7} {"path id/nom [rad]":18} '
          f'{"endpoint id/nom [m]":20} used')
    for row in rows:
        friction = ['n/a' if row[key] is None else f'{row[key]:.2g}'
                    for key in ('viscous', 'coulomb')]
        print(f'{row["arm"]:8} {row["scenario"]:20} {row["signals"]:8} '
              f'{_pair(row["torque"]):14} {_pair(row["inertia"]):14} {friction[0]:>7} '
              f'{friction[1]:>7} {_pair(row["validation"]):18} {_pair(row["endpoint"]):20} '
              f'{"yes" if row["accepted"] else "no"}')
    if args.json:
        with open(args.json, 'w') as stream:
            json.dump(rows, stream, indent=1)


if __name__ == '__main__':
    main()
