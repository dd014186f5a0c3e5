"""The paper's example (Lunde & Balchen 1989, §5): its goals and its published figures.

The figures are documentation of the paper and of a reference optimum (docs/method.md,
"Ours: the global plan"), to print beside measured results; no computation uses them.
"""

TABLE2_GOALS = ((2.0, 1.5), (2.0, 1.0), (1.5, 1.2), (1.0, 1.5), (1.5, 1.8))
NEW_GOAL = (1.7, 1.6)
FIGURE4_GOAL = (2.0, 1.5)
PAPER_TOLERANCE = 1e-4  # the paper's feasibility criterion J_f < 1e-4 [m^2] (§5)


# Published and reference figures, only to compare against: never used to compute results.
# 'paper' is Lunde & Balchen (1989) §5 and Table 2; 'reference' is the best J_c found by a
# many-start SQP (docs/method.md, "Ours: the global plan").
PUBLISHED = {
    'source': 'Lunde & Balchen (1989) §5, Table 2; reference optimum: a many-start SQP',
    'paper_cost': {TABLE2_GOALS[0]: 7.43, TABLE2_GOALS[1]: 5.39, TABLE2_GOALS[2]: 2.78,
                   TABLE2_GOALS[3]: 3.23, TABLE2_GOALS[4]: 6.49},
    'reference_cost': {TABLE2_GOALS[0]: 6.942, TABLE2_GOALS[1]: 4.686,
                       TABLE2_GOALS[2]: 2.650, TABLE2_GOALS[3]: 2.742,
                       TABLE2_GOALS[4]: 5.582},
    'theta0_endpoint': [1.89, -0.74],
    'figure4': {'goal': list(FIGURE4_GOAL), 'feasible_trials': 19, 'optimization_steps': 11},
    'interpolation': {'goal': list(NEW_GOAL), 'weighted_endpoint': [1.67, 1.65],
                      'weighted_error': 0.05, 'unweighted_endpoint': [1.62, 1.44],
                      'unweighted_error': 0.18},
}
