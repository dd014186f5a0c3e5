"""Structure identification: the candidate structures ranked by the cost of their optima."""

import numpy as np

from ..model.problem import PointToPoint, make_criterion
from .results import ModelExecutor
from .planning import learn_optimal


# ------------------------------------------------------ structure identification
def identify_structure(robot, q0, qd0, goals, candidates, weights, random_starts=16):
    """Evaluate candidate structures on sample goals (§3.3); best first.

    Returns a list of dicts with ``structure``, ``mean_cost``, ``trials`` and ``parameters``,
    sorted by mean cost (to 6 significant digits, so that equal spans tie), then by the number
    of parameters.
    """
    rows = []
    for structure in candidates:
        problem = PointToPoint(robot, structure, q0, qd0, goals[0])
        costs, trials = [], []
        for goal in goals:
            task = problem.with_goal(goal)
            result = learn_optimal(task, make_criterion(task, weights), ModelExecutor(task),
                                   random_starts=random_starts)
            costs.append(result.cost if result.converged else np.inf)
            trials.append(result.trials)
        rows.append({'structure': structure, 'mean_cost': float(np.mean(costs)),
                     'trials': float(np.mean(trials)), 'parameters': structure.dim})
    return sorted(rows, key=lambda r: (float(f"{r['mean_cost']:.6g}"), r['parameters']))
