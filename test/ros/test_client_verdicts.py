"""LearnerClient's verdicts on goals (:class:`LearnerWatch`) from synthetic heartbeats and
statuses: which learner has a goal, whether it is serving, and when a goal is lost. No ROS
process, no DDS: the times are given (monotonic [s] for the client's, wall [ns] for the
learners' and the send's)."""

from paramlearn_ros.cli.client import FRESH_S, SILENT_S, LearnerWatch

S = 10**9  # ns in a second
WALL = 1_800_000_000 * S  # the wall clock at monotonic 0 (one machine unless told)
A, B, C = 'a' * 32, 'b' * 32, 'c' * 32  # learner instances


def wall(t):
    """The wall clock [ns] at monotonic ``t`` [s]."""
    return WALL + int(t * S)


class Learner:
    """A learner process started at monotonic ``started`` [s] whose clock is ``skew`` [s]
    ahead; its beats are taken by the client ``delay`` [s] after they are sent unless told."""

    def __init__(self, watch, instance, started, skew=0.0):
        self.watch, self.instance, self.skew = watch, instance, skew
        self.started_ns = wall(started + skew)

    def beat(self, sent, taken=None, since=None):
        """A beat sent at ``sent`` and taken at ``taken`` (default at once) in a spin that
        followed the client's spin ending at ``since`` (default just before)."""
        taken = sent + 0.001 if taken is None else taken
        since = taken - 0.005 if since is None else since
        self.watch.beat(self.instance, self.started_ns, wall(sent + self.skew), taken, since)

    def beats(self, start, end):
        """Beats every 0.5 s from ``start`` to ``end`` (both included), taken at once."""
        t = start
        while t <= end + 1e-9:
            self.beat(t)
            t += 0.5

    def status(self, goal_id):
        self.watch.status(goal_id, self.instance)


def test_a_dead_learners_beat_taken_late_does_not_make_it_serving():
    """The race of a client that did not spin for a while (a caller busy elsewhere, or a
    test waiting on a process): the learner's last beat, sent just before it was killed,
    waits unread and is taken seconds later. The old verdict took the time it was taken for
    the time it came, and a goal sent then went to a dead learner; now it counts from the
    client's spin before, and the next real beat of a live learner makes it serving."""
    watch = LearnerWatch()
    a = Learner(watch, A, 0.0)
    a.beats(0.5, 3.0)
    assert watch.serving(3.1)
    a.beat(3.4, taken=8.0, since=3.2)  # sent at 3.4 (killed at 3.45), unread until 8.0
    assert not watch.serving(8.0)
    assert not watch.serving(8.5)
    b = Learner(watch, B, 7.0)  # the restarted learner: its first beat makes it serving
    b.beat(8.6)
    assert watch.latest == B and watch.serving(8.61)


def test_a_learner_heard_before_the_send_has_the_goal_whatever_its_clock_says():
    """The restarted learner B was heard (and serving) before the goal was sent, but its
    start on its own clock is after the send on the client's (a clock 2 s ahead): it is the
    one that has the goal, not the dead A. The old verdict gave the goal to A and ended it
    ``replaced`` at once, though B was learning it."""
    watch = LearnerWatch()
    a = Learner(watch, A, 0.0)
    a.beats(0.5, 3.0)  # killed at 3.2
    b = Learner(watch, B, 4.0, skew=2.0)
    b.beats(4.5, 5.0)
    sent_at = 5.1
    sent_ns = wall(sent_at)
    assert b.started_ns > sent_ns and watch.serving(sent_at)
    assert watch.holder(sent_ns, 'g', sent_at) == B
    assert watch.lost(sent_ns, 5.2, 0.0, 'g', sent_at) is None
    b.beats(5.5, 7.0)
    assert watch.lost(sent_ns, 7.1, 0.0, 'g', sent_at) is None
    # without the send's monotonic time (the old inputs): the start times alone say A
    assert watch.holder(sent_ns) == A and 'was replaced' in watch.lost(sent_ns, 7.1, 0.0)


def test_a_learner_whose_statuses_name_it_is_not_given_up_while_it_beats():
    """A has the goal (its status of the goal names it) and beats on; another learner C
    starts on the namespace after the goal was sent. A's goal is not lost while A beats after
    C's start; once A stops beating it is lost by A's silence, SILENT_S after its last beat.
    The old verdict ended it ``replaced`` as soon as C was heard."""
    watch = LearnerWatch()
    a = Learner(watch, A, 0.0)
    a.beats(0.5, 2.0)
    sent_at = 2.1
    a.status('g')  # its first trial
    a.beat(2.5)
    c = Learner(watch, C, 3.0)
    c.beat(3.05)  # C's first beat comes before A's next (A's last: 0.5 s before C started)
    assert watch.lost(wall(sent_at), 3.06, 0.0, 'g', sent_at) is None
    a.beat(3.5)  # alive after C started: not replaced
    c.beat(3.55)
    for t in (3.6, 4.0 + FRESH_S, 6.0):
        assert watch.lost(wall(sent_at), t, 0.0, 'g', sent_at) is None, t
    assert watch.latest == C  # C serves goals sent from now on
    assert 'has not been alive' in watch.lost(wall(sent_at), 3.5 + SILENT_S + 0.1, 0.0,
                                              'g', sent_at)


def test_a_restart_still_ends_the_goal_of_the_dead_learner_at_once():
    """Kept: a later learner's beat ends the goal of the one it replaced at once when that
    one is not known to have the goal (no status of it yet: the first trial in flight, as
    a fake announcer of test_learner_death does to a live learner), or is known to but had
    not beaten for FRESH_S when the later one started (the supervisor's delay and a start)."""
    for named in (False, True):
        watch = LearnerWatch()
        a = Learner(watch, A, 0.0)
        a.beats(0.5, 2.0)
        sent_at = 2.1
        if named:
            a.status('g')
        a.beat(2.5)  # killed at 2.6, restarted 0.5 s later, up 1.2 s after that
        assert watch.lost(wall(sent_at), 3.0, 0.0, 'g', sent_at) is None
        b = Learner(watch, B, 3.7)
        b.beat(3.8)
        reason = watch.lost(wall(sent_at), 3.81, 0.0, 'g', sent_at)
        assert f'instance {A[:8]}) was replaced by another process (instance {B[:8]}' in reason
        assert watch.lost(wall(4.0), 4.0, 0.0, 'h', 4.0) is None  # the next goal is B's


def test_a_live_learner_not_known_to_have_the_goal_is_replaced_at_once():
    """The documented restart rule, unchanged for a goal no status has named a learner of:
    a later start means the earlier learner is gone, even if it still beats."""
    watch = LearnerWatch()
    a = Learner(watch, A, 0.0)
    a.beats(0.5, 2.0)
    sent_at = 2.1
    Learner(watch, C, 2.2).beat(2.3)
    a.beat(2.5)
    assert 'was replaced' in watch.lost(wall(sent_at), 2.6, 0.0, 'g', sent_at)


def test_a_learner_named_by_its_statuses_that_dies_as_another_starts_is_given_up_soon():
    """A has the goal and beat 0.3 s before C started, then nothing: A may be alive (its
    next beat due) until C has been heard for FRESH_S without a beat of A since C's start."""
    watch = LearnerWatch()
    a = Learner(watch, A, 0.0)
    a.beats(0.5, 2.0)
    a.status('g')
    c = Learner(watch, C, 2.3)
    c.beat(2.4)
    assert watch.lost(wall(1.0), 2.4 + FRESH_S - 0.01, 0.0, 'g', 1.0) is None
    assert 'was replaced' in watch.lost(wall(1.0), 2.4 + FRESH_S + 0.01, 0.0, 'g', 1.0)


def test_a_silent_learner_is_given_up_and_time_the_client_did_not_listen_does_not_count():
    watch = LearnerWatch()
    a = Learner(watch, A, 0.0)
    a.beats(0.5, 2.0)
    assert watch.lost(wall(1.0), 2.0 + SILENT_S - 0.1, 0.0) is None
    assert 'has not been alive' in watch.lost(wall(1.0), 2.0 + SILENT_S + 0.1, 0.0)
    listening = 2.0 + SILENT_S  # deaf until then: silence counts from when it listened
    assert watch.lost(wall(1.0), listening + SILENT_S - 0.1, listening) is None


def test_statuses_and_instances_kept_are_bounded():
    watch = LearnerWatch(kept=2, goals=2)
    for k, instance in enumerate((A, B, C)):
        Learner(watch, instance, float(k)).beat(float(k) + 0.5)
        watch.status(f'g{k}', instance)
    assert set(watch.instances) == {B, C} and watch.latest == C
    assert watch.holder(wall(10.0), 'g0', 10.0) == C  # g0's holder A forgotten: inferred
    assert watch.holder(wall(0.0), 'g1', 0.0) == B  # named by its status


def test_the_goal_reader_a_learner_names_is_its_latest_beats():
    """The reader a learner's beats name (its goal subscription's GID) is kept per instance:
    a beat that does not name one (a learner of before) changes nothing, nor does an older
    beat taken late."""
    watch = LearnerWatch()
    watch.beat(A, wall(0.0), wall(0.5), 0.5, 0.49)
    assert watch.instances[A].goal_reader is None  # it does not say: any reader will do
    watch.beat(A, wall(0.0), wall(1.0), 1.0, 0.99, '')
    assert watch.instances[A].goal_reader == ''  # none yet: a goal would reach nobody
    watch.beat(A, wall(0.0), wall(1.5), 1.5, 1.49, '01ab')
    watch.beat(A, wall(0.0), wall(1.2), 1.6, 1.55, '')  # sent before the last, taken late
    watch.beat(A, wall(0.0), wall(2.0), 2.0, 1.99)
    assert watch.instances[A].goal_reader == '01ab'
