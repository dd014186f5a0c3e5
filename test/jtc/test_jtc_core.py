"""paramlearn_ros.jtc against closed forms and the Jazzy JTC's rules (fast, no ROS)."""

import numpy as np
import pytest

from paramlearn_ros.jtc import control, limits, tolerances as tol
from paramlearn_ros.jtc.interpolation import (NS, Trajectory, TrajectoryPoints, Waypoint,
                                              hold_points, interpolate)
from paramlearn_ros.jtc.validation import FINAL_VELOCITY_TOLERANCE, validate_trajectory

JOINTS = ['j1', 'j2']


def polynomial_reference(T, s, start, end):
    """Position, velocity, acceleration at s of the polynomial of least degree meeting the
    boundary derivatives ``start``, ``end`` (lists of derivatives 0, 1, ...), by solving
    the linear conditions on its monomial coefficients."""
    order = len(start)
    degree = 2 * order - 1
    rows, rhs = [], []
    for t, values in ((0.0, start), (T, end)):
        for k, value in enumerate(values):
            row = [0.0] * (degree + 1)
            for p in range(k, degree + 1):
                row[p] = np.prod(range(p - k + 1, p + 1)) * t ** (p - k)
            rows.append(row)
            rhs.append(value)
    c = np.linalg.solve(np.array(rows), np.array(rhs))
    poly = np.polynomial.Polynomial(c)
    return poly(s), poly.deriv(1)(s), poly.deriv(2)(s)


# ------------------------------------------------------------------ interpolation
def test_linear_with_positions_only():
    q, qd, qdd, effort = interpolate(2.0, 0.5, Waypoint(np.array([1.0, -1.0])),
                                     Waypoint(np.array([3.0, 1.0])))
    assert np.allclose(q, [1.5, -0.5]) and np.allclose(qd, [1.0, 1.0])
    assert np.allclose(qdd, 0) and np.allclose(effort, 0)


def test_cubic_with_velocities_matches_the_hermite_polynomial():
    a = Waypoint(np.array([0.2]), np.array([0.5]))
    b = Waypoint(np.array([1.0]), np.array([-0.3]))
    for s in (0.0, 0.3, 0.7, 1.2):
        q, qd, qdd, _ = interpolate(1.2, s, a, b)
        ref = polynomial_reference(1.2, s, [0.2, 0.5], [1.0, -0.3])
        assert np.allclose([q[0], qd[0], qdd[0]], ref, atol=1e-12)


def test_quintic_with_accelerations_matches_the_polynomial():
    a = Waypoint(np.array([0.1]), np.array([0.4]), np.array([-2.0]))
    b = Waypoint(np.array([-0.7]), np.array([0.2]), np.array([1.5]))
    for s in (0.0, 0.25, 0.6, 0.9):
        q, qd, qdd, _ = interpolate(0.9, s, a, b)
        ref = polynomial_reference(0.9, s, [0.1, 0.4, -2.0], [-0.7, 0.2, 1.5])
        assert np.allclose([q[0], qd[0], qdd[0]], ref, atol=1e-10)


def test_out_of_segment_times_are_clamped_and_linear():
    a = Waypoint(np.array([0.0]), np.array([1.0]))
    b = Waypoint(np.array([2.0]), np.array([0.0]))
    q, qd, qdd, _ = interpolate(1.0, 1.5, a, b)
    assert q[0] == 2.0 and qd[0] == 2.0 and qdd[0] == 0.0  # the slope, as the JTC has it


def test_accelerations_without_velocities_give_zero_as_the_jtc():
    a = Waypoint(np.array([1.0]), None, np.array([0.0]))
    b = Waypoint(np.array([2.0]), None, np.array([0.0]))
    q, qd, qdd, _ = interpolate(1.0, 0.5, a, b)
    assert q[0] == 0.0 and qd[0] == 0.0 and qdd[0] == 0.0


def test_effort_is_linear():
    a = Waypoint(np.array([0.0]), effort=np.array([1.0]))
    b = Waypoint(np.array([0.0]), effort=np.array([3.0]))
    assert np.allclose(interpolate(2.0, 0.5, a, b)[3], [1.5])


def points(times, q, qd=None, qdd=None):
    return TrajectoryPoints.from_fields(times, q, qd, qdd)


def test_sample_runs_from_the_state_to_the_first_point_then_through_segments():
    p = points([1.0, 2.0], [[1.0, 1.0], [3.0, -1.0]], [[0.0, 0.0], [0.0, 0.0]])
    state = Waypoint(np.array([0.0, 0.0]), np.array([0.5, 0.0]))
    now = 5 * NS
    trajectory = Trajectory.start(p, 0, now, state)
    assert trajectory.start_ns == now and trajectory.end_ns == now + 2 * NS
    first = trajectory.sample(now + NS // 2)  # cubic from the state (0, 0.5) to (1, 0)
    ref = polynomial_reference(1.0, 0.5, [0.0, 0.5], [1.0, 0.0])
    assert np.isclose(first.positions[0], ref[0])
    assert (first.start_index, first.end_index) == (0, 0)
    middle = trajectory.sample(now + 3 * NS // 2)
    assert np.isclose(middle.positions[0], 2.0)
    assert (middle.start_index, middle.end_index) == (0, 1)
    end = trajectory.sample(now + 3 * NS)
    assert np.allclose(end.positions, [3.0, -1.0]) and np.allclose(end.velocities, 0)
    assert (end.start_index, end.end_index) == (1, 2)
    assert trajectory.sample(now - 1) is None


def test_a_stamp_sets_the_start_and_accelerations_default_to_zero():
    p = points([0.5, 1.0], [[1.0], [2.0]], [[0.0], [0.0]], [[0.0], [0.0]])
    trajectory = Trajectory.start(p, 7 * NS, 6 * NS, Waypoint(np.zeros(1), np.zeros(1)))
    assert trajectory.start_ns == 7 * NS
    assert trajectory.before.accelerations is not None  # so the first segment is quintic
    s = trajectory.sample(6 * NS + 3 * NS // 4)  # 0.75 s into the 1.5 s first segment
    ref = polynomial_reference(1.5, 0.75, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    assert np.isclose(s.positions[0], ref[0])


def test_reordered_and_partial_goals():
    p = TrajectoryPoints.from_fields([1.0], [[2.0]], [[0.0]])
    full = p.reordered(['j2'], JOINTS, hold=[0.3, 9.0])
    assert np.allclose(full.positions, [[0.3, 2.0]]) and np.allclose(full.velocities, 0)
    with pytest.raises(ValueError):
        p.reordered(['j2'], JOINTS)
    with pytest.raises(ValueError):
        p.reordered(['x'], JOINTS, hold=[0, 0])


def test_hold_and_last_point():
    hold = hold_points([0.1, 0.2], effort=True)
    assert len(hold) == 1 and not hold.has_velocities[0] and hold.has_effort[0]
    p = points([1.0, 2.0], [[1.0, 1.0], [3.0, -1.0]], [[0.0, 0.0], [0.0, 0.0]])
    last = p.last_point()
    assert last.time_from_start[0] == 0 and np.allclose(last.positions, [[3.0, -1.0]])


# ------------------------------------------------------------------ validation
def check(names=JOINTS, times=(0.5, 1.0), q=((0, 0), (1, 1)), qd=None, qdd=None,
          effort=None, **options):
    options.setdefault('controller_joints', JOINTS)
    return validate_trajectory(names, times, q, qd, qdd, effort, **options)


def test_a_valid_trajectory_is_accepted_and_joints_in_any_order():
    assert check() is None
    assert check(names=['j2', 'j1'], qd=((0, 0), (0, 0)), qdd=((), ())) is None


def test_rejections_in_the_jtc_order():
    assert 'match the controller joints' in check(names=['j1'], q=((0,), (1,)))
    assert 'Empty joint names' in check(names=[], q=((), ()), allow_partial_joints_goal=True)
    assert 'Empty trajectory' in check(times=(), q=())
    assert "Incoming joint x doesn't match" in check(names=['j1', 'x'])
    assert 'not strictly increasing' in check(times=(1.0, 1.0))
    assert 'not strictly increasing' in check(times=(1.0, 0.5))
    assert 'Mismatch between joint_names size (2) and positions (1)' in check(q=((0, 0), (1,)))
    assert 'velocities (1) at point #0' in check(qd=((0,), (0, 0)))
    assert 'effort fields' in check(effort=((1, 1), (0, 0)))
    assert check(effort=((1, 1), (0, 0)), effort_command_interface=True) is None
    # the final velocity check comes before the time check
    assert 'is not zero' in check(times=(1.0, 1.0), qd=((0, 0), (0, 0.1)))


def test_final_velocity_within_float_epsilon():
    small, large = 0.9 * FINAL_VELOCITY_TOLERANCE, 1.1 * FINAL_VELOCITY_TOLERANCE
    assert check(qd=((1, 1), (0, small))) is None
    assert 'j2 is not zero' in check(qd=((1, 1), (0, large)))
    assert check(qd=((1, 1), (0, 0.5)), allow_nonzero_velocity_at_trajectory_end=True) is None


def test_stamps_in_the_past():
    assert check(stamp=10.0, now=10.9) is None  # ends at 11.0
    assert 'ends in the past' in check(stamp=10.0, now=11.1)
    assert check(stamp=0.0, now=1e9) is None  # 0: start now


def test_partial_goals_and_the_strict_checks():
    assert check(names=['j2'], q=((0,), (1,)), allow_partial_joints_goal=True) is None
    assert 'more than once' in check(names=['j1', 'j1'])
    assert check(names=['j1', 'j1'], strict=False) is None  # the JTC accepts it
    assert 'not all finite' in check(q=((0, 0), (np.nan, 1)))
    assert check(q=((0, 0), (np.nan, 1)), strict=False) is None


# ------------------------------------------------------------------ tolerances
def test_result_codes():
    assert (tol.SUCCESSFUL, tol.INVALID_GOAL, tol.PATH_TOLERANCE_VIOLATED,
            tol.GOAL_TOLERANCE_VIOLATED) == (0, -1, -4, -5)


def test_resolve_tolerance():
    assert tol.resolve_tolerance(0.3, 0.1) == 0.1
    assert tol.resolve_tolerance(0.3, 0.0) == 0.3
    assert tol.resolve_tolerance(0.3, -1.0) == 0.0
    with pytest.raises(ValueError):
        tol.resolve_tolerance(0.3, -0.5)


def test_goal_tolerances_over_the_defaults():
    defaults = tol.default_tolerances(JOINTS, {'j1': 0.1}, {'j2': 0.05}, 2.0, 0.01)
    assert defaults.goal[0] == tol.StateTolerance(0.0, 0.01)
    assert defaults.state[0].position == 0.1
    mine, problem = tol.goal_tolerances(defaults, JOINTS, 0.5, [('j2', 0.2, 0.0, 0.0)],
                                        [('j1', 0.001, -1.0, 0.0)])
    assert problem is None and mine.goal_time == 0.5
    assert mine.state[1].position == 0.2 and mine.state[0].position == 0.1
    assert mine.goal[0] == tol.StateTolerance(0.001, 0.0, 0.0)
    same, _ = tol.goal_tolerances(defaults, JOINTS, 0.0)
    assert same.goal_time == 2.0  # 0: the controller's default
    erased, _ = tol.goal_tolerances(defaults, JOINTS, -1.0)
    assert erased.goal_time == 0.0  # -1: never checked
    dropped, problem = tol.goal_tolerances(defaults, JOINTS, -0.5, [('j2', 0.2, 0, 0)])
    assert dropped is defaults and 'illegal goal_time_tolerance' in problem
    dropped, problem = tol.goal_tolerances(defaults, JOINTS, 1.0, [('x', 0.2, 0, 0)])
    assert dropped is defaults and 'does not exist' in problem


def test_within():
    bounds = (tol.StateTolerance(0.1, 0.0), tol.StateTolerance(0.0, 0.5))
    assert list(tol.within([0.2, 5.0], [9.0, 0.4], None, bounds)) == [False, True]
    assert list(tol.within([0.05, 5.0], [9.0, 0.6], None, bounds)) == [True, False]


def test_update_outcome():
    tolerances = tol.SegmentTolerances((tol.StateTolerance(0.1),) * 2,
                                       (tol.StateTolerance(0.01, 0.01),) * 2, 0.5)

    def outcome(error, before_last, time_difference=0.0, holding=False, first=False,
                error_dot=(0.0, 0.0)):
        return tol.update_outcome(error, error_dot, tolerances,
                                  before_last_point=before_last, first_sample=first,
                                  holding=holding, time_difference=time_difference)
    assert outcome([0.05, 0], True).result is None
    assert outcome([0.2, 0], True).result == tol.PATH_TOLERANCE_VIOLATED
    assert not outcome([0.2, 0], True).commands
    assert outcome([0.2, 0], True, holding=True).result is None
    assert outcome([0.005, 0], False).result == tol.SUCCESSFUL
    assert outcome([0.05, 0], False, 0.4).result is None  # still within goal_time
    assert outcome([0.05, 0], False, 0.6).result == tol.GOAL_TOLERANCE_VIOLATED
    assert outcome([0.2, 0], False, first=True).result == tol.PATH_TOLERANCE_VIOLATED
    assert outcome([0.0, 0], False, error_dot=(0.02, 0)).result is None  # still moving
    unlimited = tol.SegmentTolerances(tolerances.state, tolerances.goal, 0.0)
    assert tol.update_outcome([0.05, 0], None, unlimited, before_last_point=False,
                              first_sample=False, holding=False,
                              time_difference=1e6).result is None


# ------------------------------------------------------------------ limits, control
def test_joint_limits_and_workspace():
    kwargs = dict(joint_names=JOINTS, lower=[-1, -1], upper=[1, 1])
    assert limits.check_joint_limits([[0, 0], [0.5, 0.9]], **kwargs) is None
    assert 'j2: position 1.1 rad at sample 1' in limits.check_joint_limits(
        [[0, 0], [0.5, 1.1]], **kwargs)
    assert 'j1: velocity -3' in limits.check_joint_limits(
        [[0, 0]], [[-3, 0]], velocity_limit=[2, 2], **kwargs)
    assert limits.check_joint_limits([[0, 0]], [[-3, 0]], velocity_limit=0, **kwargs) is None
    assert 'acceleration' in limits.check_joint_limits([[0, 0]], None, [[0, 11]],
                                                       acceleration_limit=10, **kwargs)
    box = [-1, 1, -1, 1, 0, 2]
    assert limits.check_workspace([[0, 0, 1]], box) is None
    assert 'z = -0.1' in limits.check_workspace([[0, 0, 1], [0, 0, -0.1]], box)
    assert limits.check_workspace([[9, 9, 9]], []) is None


def test_pid_and_effort_command():
    gains = control.PidGains.of(2, p=100.0, i=10.0, d=5.0, i_clamp_max=0.05,
                                i_clamp_min=-0.05, ff_velocity_scale=2.0)
    command, i_term = control.pid_command(gains, np.zeros(2), [0.01, -0.02], [0.1, 0.0], 0.01)
    assert np.allclose(i_term, [0.001, -0.002])
    assert np.allclose(command, [100 * 0.01 + 0.001 + 0.5, -2.0 - 0.002])
    _, wound = control.pid_command(gains, np.array([1.0, 0.0]), [0.0, 0.0], [0, 0], 0.01)
    command, _ = control.pid_command(gains, wound, [0.0, 0.0], [0, 0], 0.01)
    assert np.allclose(command, [0.05, 0.0])  # the integral clamp acts on the output
    effort, _ = control.effort_command(gains, np.zeros(2), [0, 0], [0, 0], 0.01, [1.0, 0.5],
                                       [0.3, 0.0])
    assert np.allclose(effort, [2.3, 1.0])
    with pytest.raises(ValueError):
        control.PidGains.of(2, u_clamp_min=1.0, u_clamp_max=0.0)
