"""Whether a plan is one to send: its motion as the predictor sees it, against the robot's
velocity limits.

A plan of ours is made on a predictor (the identified plant, or the nominal model) that is
validated on the recorded trials only: from a trial whose joints dry friction held at rest
its closed-loop sensitivity is near zero, and a step on it can ask for a motion far beyond
anything recorded (planar4 with 2 N m of Coulomb friction: a step from such a trial
predicted 104 rad/s, ran the true arm to 165 rad/s and missed the goal by 3.4 m where the
first trial missed by 1.7 m). Such a plan is refused before it is tried; the learner then
takes plain endpoint learning's step (:func:`~.plain.plain_step`), which stays near the
trials measured. Pure numpy: no ROS here.
"""

import numpy as np

from .closed_loop_planning import NUMERICAL_ERRORS


# A plan is refused where its predicted joint speed exceeds this fraction of the robot's
# velocity limit (the URDF's): beyond the limit the arm's drives would refuse or saturate,
# and the predictor, validated on trials far slower, is extrapolating; 1.0 keeps every plan
# the limits allow (planar4's 20 rad/s: its trials move at 0.5-4 rad/s).
SPEED_LIMIT_FRACTION = 1.0


def implausible(problem, memory, theta):
    """Why ``theta`` is not a plan to send ('' when it is): the closed loop of the nominal
    controller on ``memory``'s predictor (its validated plant, else the nominal model)
    exceeds SPEED_LIMIT_FRACTION of a joint's velocity limit [rad/s] (joints without a
    finite positive limit are not judged), or the prediction fails."""
    plant = memory.plant if memory.plant is not None else memory.settings.controller
    limit = SPEED_LIMIT_FRACTION * np.asarray(problem.robot.velocity_limit, dtype=float)
    judged = np.isfinite(limit) & (limit > 0)
    if not np.any(judged):
        return ''
    try:
        speeds = np.max(np.abs(memory.settings.run(problem, plant, theta).record.qd), axis=0)
    except NUMERICAL_ERRORS as error:
        return f'the plan\'s predicted motion failed ({error})'
    over = judged & ~(speeds <= limit)  # a non-finite speed is over
    if not np.any(over):
        return ''
    worst = int(np.argmax(np.where(over, speeds / np.where(judged, limit, 1.0), -np.inf)))
    return (f'the plan is predicted to move joint {problem.robot.joint_names[worst]} at '
            f'{speeds[worst]:.3g} rad/s, beyond its velocity limit {limit[worst]:.3g} rad/s')
