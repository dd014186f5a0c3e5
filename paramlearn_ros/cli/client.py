"""LearnerClient: the learner and the knowledge store as a library, and the client commands.

In the manner of nav2_simple_commander's ``BasicNavigator``::

    with LearnerClient(namespace='/arm1') as learner:
        learner.learn([1.7, 1.6])            # the learn_goal action; True once accepted
        while not learner.is_done():         # spins the client for up to 0.1 s
            print(learner.feedback())        # the last trial: trial, phase, error, cost
        print(learner.result()['state'])     # converged, failed, canceled or rejected
        print(learner.query([1.7, 1.6]))     # the store's first theta (None: nothing known)

The client is a node in a private context; every wait has a timeout. Nothing here imports
Pinocchio, SciPy or matplotlib, so ``paramlearn goal | query | save | load | summary`` start
fast. What a command waits for is discovery: until its own side has matched the servers it
calls (graph state, polled every :data:`GRAPH_POLL`; messages and answers wake the spin at
once). A service that has not matched the client's reader yet drops its answer after the
writer's ``max_blocking_time`` (1 s with the package's Fast DDS profile, 0.1 s by default),
and a request sent before the server matched the client's writer is lost: a service call
is sent again every :data:`RESEND_S` until answered (the store's services are idempotent).
A topic goal is published once the client's goal writer has matched the goal reader the
serving learner's heartbeat names (:meth:`LearnerClient.takes_goals`): ``goal`` is volatile,
and a goal published before that reader matched reaches no learner. An action goal likewise
waits for the goal request reader of the learner's action server that the heartbeat names
(:meth:`LearnerClient.takes_action_goals`): ``server_is_ready`` alone is also true through a
dead learner's server, listed and matched until its lease ends.

A goal is never left waiting on a learner that died: the client follows the learners'
heartbeats on ``learner/instance`` (each process's instance id, start time and the beat's send
time, every HEARTBEAT_S) and ends a goal ``failed`` (action status ``aborted``) with the
reason when the learner that has it is replaced by one started later (a restart) or has sent
no beat for :data:`SILENT_S` (:class:`LearnerWatch` judges; no ROS in it). Which learner has
a goal: the one its own statuses on ``learner/status`` name (their ``instance``), else the one
started last before the goal was sent, counting as started before it every learner heard
before it, whatever its clock says (start times on the learner's wall clock, the send on the
client's: one machine, or clocks in step to well under a restart's seconds), whatever order
the beats arrive in; so one client lives through any number of learner restarts. A learner
that is known to have the goal and beat after the later one started is alive: its goal is
not given up for the later one (two learners on one namespace, or a clock behind).
"""

import collections
import json
import math
import time

import rclpy
from action_msgs.msg import GoalStatus
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from paramlearn_interfaces.action import LearnGoal
from paramlearn_interfaces.srv import CancelGoal, QueryKnowledge
from rclpy.action import ActionClient
from rclpy.context import Context
from rclpy.duration import Infinite
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import (DurabilityPolicy, LivelinessPolicy, QoSCompatibility, QoSProfile,
                       qos_check_compatible)
from std_srvs.srv import Trigger

from ..nodes.ros_messages import (ACTION_CLIENT_QOS, DUPLICATE, FINAL_STATES, GOAL_QOS,
                                  HEARTBEAT_S, INSTANCE_QOS, SERVICE_QOS, STATUS_QOS,
                                  StampSequence, diagnostic_values, fast_executor,
                                  goal_request_topic, point_message, stamp_id, status_fields)

SPIN_STEP = 0.05  # [s] the longest spin while waiting for messages or answers
GRAPH_POLL = 0.005  # [s] the period of checks of what discovery has matched
RESEND_S = 0.25  # [s] a service request unanswered this long is sent again
KEPT_STATUSES = 100_000  # learner/status messages kept for send_goal and watchers
# [s] a goal's learner whose heartbeat the client, spinning, has not heard for this long is
# given up: 8 beats of HEARTBEAT_S. A false verdict fails a live learner's goal, so the
# margin is wide: a loaded machine (load 10-17 on 2 cores) delays a process by seconds (a
# live learner was seen to miss a 1 s DDS liveliness lease); a killed learner's goals still
# end about 4-5 s after the kill, half the 10 s asked (at once when it is restarted sooner:
# a later instance). Time the client does not spin (a caller busy elsewhere: beats wait
# unread) does not count: silence is measured from when it listens again.
SILENT_S = 8 * HEARTBEAT_S
# [s] a goal is sent only once the learner started last has beaten this recently (2 beats):
# one killed just now looks alive for SILENT_S, and a goal sent to it is lost; a live learner
# whose beat is late only delays the send. A beat counts from the earliest it can have come:
# the client's previous spin (a dead learner's last beat that waited unread while the client
# did not spin is no sign of life when it is taken later); 50 ms late while spinning.
FRESH_S = 2 * HEARTBEAT_S
KEPT_INSTANCES = 16  # learner instances remembered (the latest by start time)
# [s] a topic goal is published once the client's goal writer has matched the goal reader the
# serving learner names in its beats (``goal_reader``): a volatile writer delivers only to
# the readers it has matched when it publishes, and a supervisor's reader or a dead learner's
# (listed until its lease ends, ~20 s) made any-subscriber checks true while a restarted
# learner's reader had not matched yet (the goal lost, the client waiting its whole timeout).
# rclpy tells a writer's matched count, not which readers: the named reader counts as matched
# once the graph lists it and the count covers every compatible reader listed, or once it has
# been listed this long (a reader listed, never matched: the rmw's affair, not a wait forever)
MATCH_SETTLE_S = 1.0
GOAL_TYPE = 'geometry_msgs/msg/PointStamped'
# the client's goal writer as the graph lists one (GOAL_QOS, its unset policies as they are
# then: volatile, automatic liveliness, no deadline), and its learn_goal goal request writer
# (ACTION_CLIENT_QOS: GOAL_QOS too): listed readers incompatible with it (a transient local
# one) never match and are not waited for
GOAL_WRITER_QOS = QoSProfile(history=GOAL_QOS.history, depth=GOAL_QOS.depth,
                             reliability=GOAL_QOS.reliability,
                             durability=DurabilityPolicy.VOLATILE,
                             liveliness=LivelinessPolicy.AUTOMATIC, deadline=Infinite,
                             lifespan=Infinite, liveliness_lease_duration=Infinite)
# [s] the action's status is taken at most this often (on an event-driven executor): each
# status message lists every goal the server keeps, one message per goal transition, and
# converting one of a burst's 1000 goals costs ~27 ms, so a client taking them all during a
# burst does little else: without this, 1000 goals from 4 clients had their goal responses
# after a median of 69 s at load 6 (16 s with it) and, at load 15, after 189 s, when 181 of
# their goals had expired on the server (RESULT_KEEP_S) before their result was asked for.
# Nothing here reads the status (results and learner/status say what became of a goal);
# rclpy uses it only to forget the handles of finished goals.
STATUS_PERIOD_S = 0.5
ACTION_STATES = {GoalStatus.STATUS_SUCCEEDED: 'succeeded', GoalStatus.STATUS_CANCELED: 'canceled',
                 GoalStatus.STATUS_ABORTED: 'aborted'}


class _Instance:
    """What one learner process's beats said: its start (wall clock, ns), when the client
    took its last beat (monotonic: ``heard``; ``since``: the earliest that beat can have
    come, the client's spin before), when it took the first, and when the last was sent
    (``beat_ns``, the learner's wall clock; None from a learner that does not say), and the
    GIDs (hex) of its goal subscription (``goal_reader``) and of its learn_goal action's goal
    request reader (``action_reader``): None from a learner that does not say, '' while it
    has none."""

    __slots__ = ('started_ns', 'heard', 'since', 'first_heard', 'beat_ns', 'goal_reader',
                 'action_reader')

    def __init__(self, started_ns, heard):
        self.started_ns, self.heard, self.since, self.first_heard = started_ns, heard, 0.0, heard
        self.beat_ns = self.goal_reader = self.action_reader = None


class LearnerWatch:
    """The learner processes a client has heard (their heartbeats), which of them has a goal
    and whether the goal is lost: the client's verdicts, without ROS (the times are given).

    A goal's learner (:meth:`holder`) is the one the goal's own statuses name, else the one
    started last before the goal was sent, a learner heard before the send counting as started
    before it (it was running, whatever its clock says). The goal is lost (:meth:`lost`) when
    that learner was replaced by one started later (a restart: at once) or was not heard for
    :data:`SILENT_S`. A learner known to have the goal (its statuses) is not replaced while it
    is alive after the later one started: a beat sent after the later one's start, or, when
    its last beat came within :data:`FRESH_S` before that start, until the later one has been
    heard for :data:`FRESH_S` without such a beat (a restart takes longer: the supervisor's
    delay and a process's start)."""

    def __init__(self, kept=KEPT_INSTANCES, goals=KEPT_STATUSES):
        self.instances = {}  # instance id -> _Instance
        self.latest = None  # the id of the learner started last, of those heard
        self._kept, self._goals = kept, goals
        self._holders = collections.OrderedDict()  # goal id -> the instance its statuses name

    def beat(self, instance, started_ns, beat_ns, heard, since, goal_reader=None,
             action_reader=None):
        """A beat of ``instance`` taken at ``heard`` (monotonic [s]) that may have waited since
        ``since`` (the client's spin before); ``beat_ns``: when it was sent (None: unknown);
        ``goal_reader``, ``action_reader``: the GIDs of its goal subscription and of its
        action's goal request reader it names (None: it does not say)."""
        known = self.instances.get(instance)
        if known is None:
            known = self.instances[instance] = _Instance(started_ns, heard)
        known.heard, known.since = max(known.heard, heard), max(known.since, since)
        if beat_ns is None or known.beat_ns is None or beat_ns >= known.beat_ns:  # not an
            if goal_reader is not None:  # older beat's
                known.goal_reader = goal_reader
            if action_reader is not None:
                known.action_reader = action_reader
        if beat_ns is not None and (known.beat_ns is None or beat_ns > known.beat_ns):
            known.beat_ns = beat_ns
        if len(self.instances) > self._kept:  # a long-lived client: the earliest go
            del self.instances[min(self.instances, key=self.order)]
        self.latest = max(self.instances, key=self.order)

    def status(self, goal_id, instance):
        """A status of ``goal_id`` from learner ``instance``: that learner has the goal."""
        if goal_id is None or not instance:
            return
        self._holders[goal_id] = instance
        self._holders.move_to_end(goal_id)
        if len(self._holders) > self._goals:
            self._holders.popitem(last=False)

    def order(self, instance):
        return self.instances[instance].started_ns, instance

    def serving(self, now, within=FRESH_S):
        """True when the learner started last has beaten within ``within`` [s] of ``now``."""
        return (self.latest is not None
                and now - self.instances[self.latest].since <= within)

    def holder(self, sent_ns, goal_id=None, sent_at=None):
        """The learner instance that has a goal sent at ``sent_ns`` (wall clock, ns) and, if
        given, ``sent_at`` (monotonic [s]): the one its statuses name, else the one started
        last before it (the earliest known when none was: clocks out of step); None when no
        learner was heard."""
        named = self._holders.get(goal_id) if goal_id is not None else None
        if named in self.instances:
            return named
        if not self.instances:
            return None
        known = sorted(self.instances, key=self.order)
        before = [i for i in known if self.instances[i].started_ns <= sent_ns
                  or (sent_at is not None and self.instances[i].first_heard < sent_at)]
        return before[-1] if before else known[0]

    def lost(self, sent_ns, now, listening, goal_id=None, sent_at=None):
        """Why a goal sent at ``sent_ns`` (None: no goal) will get no result, or None; ``now``
        and ``listening`` (since when the client has been listening) monotonic [s]."""
        holder = None if sent_ns is None else self.holder(sent_ns, goal_id, sent_at)
        if holder is None:
            return None
        if self.latest != holder and self._replaced(holder, goal_id, now):
            return (f'the learner that accepted the goal (instance {holder[:8]}) was '
                    f'replaced by another process (instance {self.latest[:8]}, started '
                    'later): it died and was restarted; the goal is lost')
        silent = now - max(self.instances[holder].heard, listening)
        if silent > SILENT_S:
            return (f'the learner that accepted the goal (instance {holder[:8]}) has '
                    f'not been alive for {silent:.1f} s (no heartbeat): it died or hangs; '
                    'the goal is lost')
        return None

    def _replaced(self, holder, goal_id, now):
        """Whether ``holder``, with learners started after it, is gone (see the class)."""
        if goal_id is None or self._holders.get(goal_id) != holder:
            return True  # not known to have the goal: the one started later serves
        mine = self.instances[holder]
        later = self.instances[min((i for i in self.instances
                                    if self.order(i) > self.order(holder)), key=self.order)]
        if mine.beat_ns is None:  # a learner that does not say when it beat
            return True
        if mine.beat_ns >= later.started_ns:  # alive after the later one started
            return False
        if later.started_ns - mine.beat_ns > FRESH_S * 1e9:  # silent well before: restarted
            return True
        return now - later.first_heard > FRESH_S


class _ActionClient(ActionClient):
    """rclpy's ActionClient that takes the status at most every :data:`STATUS_PERIOD_S`
    when ``throttled`` (the samples in between wait in the reader, which keeps the last).

    The one use of a private rclpy attribute in the package: rclpy offers no public way to
    leave an action client's status untaken, and the flag is what its own ``take_data``
    reads. Where an rclpy has no such flag, the status is taken in full (no error)."""

    def __init__(self, *args, throttled=False, **kwargs):
        super().__init__(*args, **kwargs)
        self._throttled, self._next_status = throttled, 0.0

    def take_data(self):
        if self._throttled and getattr(self, '_is_status_ready', False):
            now = time.monotonic()
            if now < self._next_status:
                self._is_status_ready = False
            else:
                self._next_status = now + STATUS_PERIOD_S
        return super().take_data()


class LearnerClient:
    """Goals (action or topic), knowledge queries and the store's Trigger services."""

    def __init__(self, namespace='', name='paramlearn_client'):
        self.context = Context()
        rclpy.init(context=self.context)
        # no parameter services: 12 endpoints fewer for every node to discover
        self.node = rclpy.create_node(name, namespace=namespace or None, context=self.context,
                                      start_parameter_services=False)
        self.executor = fast_executor(self.context)
        self.executor.add_node(self.node)
        self.ids = StampSequence(self.node.get_clock())
        self.statuses = []
        self.goal_pub = self.node.create_publisher(PointStamped, 'goal', GOAL_QOS)
        self.node.create_subscription(DiagnosticArray, 'learner/status', self._on_status,
                                      STATUS_QOS)
        self.watch = LearnerWatch()  # the learners heard, and the verdicts on goals
        # per topic (goal, the action's goal requests): reader GID (hex) -> when the graph
        # first listed it
        self._first_listed = {}
        self._spun = self._listening = time.monotonic()  # last spin; when it listened again
        self.node.create_subscription(DiagnosticArray, 'learner/instance', self._on_instance,
                                      INSTANCE_QOS)
        self._action = self._query_client = self._cancel_client = None  # made when first
        # used: a command's client has only the endpoints it needs, every node discovers fewer
        self._handle = self._result_future = self._feedback = self._result = None
        self._trials, self._final_seen, self._final_status = [], False, None
        self._sent_ns = self._sent_at = None  # when the action goal in hand was sent (wall
        # clock, ns; monotonic, s)

    @property
    def action(self):
        """The learn_goal action client."""
        if self._action is None:
            self._action = _ActionClient(  # a wait set taking no status would wake at once
                self.node, LearnGoal, 'learn_goal', **ACTION_CLIENT_QOS,
                throttled=not isinstance(self.executor, SingleThreadedExecutor))
        return self._action

    @property
    def instance(self):
        """The id of the learner started last, of those heard (None: none)."""
        return self.watch.latest

    def _on_instance(self, message):
        """A learner's heartbeat: its instance is alive now; the latest is the one started
        last (a beat of an older one arriving late changes nothing). It was taken in this
        spin and may have waited since the spin before (:data:`FRESH_S`)."""
        values = diagnostic_values(message)
        try:
            instance, started = str(values['instance']), int(values['started_ns'])
            beat_ns = int(values['beat_ns']) if 'beat_ns' in values else None
        except (KeyError, ValueError):  # not a learner's heartbeat
            return
        self.watch.beat(instance, started, beat_ns, time.monotonic(), self._spun,
                        values.get('goal_reader'), values.get('action_reader'))

    def serving(self, within=FRESH_S):
        """True when the learner started last has beaten within ``within`` [s]."""
        return self.watch.serving(time.monotonic(), within)

    def takes_goals(self):
        """True when a goal published on ``goal`` now reaches the serving learner (the one
        started last, beating): the client's goal writer has matched the goal reader its
        beats name (see :data:`MATCH_SETTLE_S`). A learner that does not name one: any
        subscriber of ``goal`` will do (the check of old)."""
        if not self.serving():
            return False
        reader = self.watch.instances[self.watch.latest].goal_reader
        if reader is None:
            return self.goal_pub.get_subscription_count() > 0
        listed, count = self._readers(self.goal_pub.topic_name, topic_type=GOAL_TYPE)
        if reader not in listed:
            return False
        return (self.goal_pub.get_subscription_count() >= count
                or listed[reader] >= MATCH_SETTLE_S)

    def takes_action_goals(self):
        """True when a goal sent on the learn_goal action now reaches the serving learner
        (started last, beating): the action server is ready (``server_is_ready``: the
        client's request writer has matched some server's goal request reader, its response
        reader some server's writer) and the reader the learner's beats name
        (``action_reader``) is listed in the graph, the only compatible reader listed on the
        request topic, or listed for :data:`MATCH_SETTLE_S`. rclpy gives no client's matched
        count, nor which readers it matched, so with another reader listed (a dead
        learner's, until its lease ends; a second server) the match cannot be seen. A learner
        that does not name its reader: ``server_is_ready`` (the check of old)."""
        return self._action_not_taking() is None

    def _readers(self, topic, no_mangle=False, topic_type=None):
        """({GID (hex): seconds listed} of the readers the graph lists on ``topic`` (a DDS
        name with ``no_mangle``; of ``topic_type`` when given) that can match the client's
        volatile writers (GOAL_WRITER_QOS), the number of such endpoints listed)."""
        listed = [e for e in self.node.get_subscriptions_info_by_topic(topic,
                                                                       no_mangle=no_mangle)
                  if (topic_type is None or e.topic_type == topic_type)
                  and qos_check_compatible(GOAL_WRITER_QOS, e.qos_profile)[0]
                  != QoSCompatibility.ERROR]
        now, first = time.monotonic(), self._first_listed.get(topic, {})
        first = self._first_listed[topic] = {
            gid: first.get(gid, now) for gid in (bytes(e.endpoint_gid).hex() for e in listed)}
        return {gid: now - since for gid, since in first.items()}, len(listed)

    @property
    def _request_topic(self):
        """The DDS topic of the learn_goal action's goal requests (its send_goal service's
        request topic, as rmw_fastrtps names it)."""
        return goal_request_topic(self.node.resolve_topic_name('learn_goal'))

    def holder(self, sent_ns, goal_id=None, sent_at=None):
        """The learner instance that has a goal sent at ``sent_ns`` (wall clock, ns; and
        ``sent_at``, monotonic [s]): :meth:`LearnerWatch.holder`."""
        return self.watch.holder(sent_ns, goal_id, sent_at)

    def lost(self, sent_ns, goal_id=None, sent_at=None):
        """Why a goal sent at ``sent_ns`` (wall clock, ns; None: no goal) will get no result,
        or None (:meth:`LearnerWatch.lost`): the learner that has it was replaced by one
        started later, or has sent no heartbeat for :data:`SILENT_S` while the client
        listened."""
        now = time.monotonic()
        listening = now if now - self._spun > HEARTBEAT_S else self._listening
        return self.watch.lost(sent_ns, now, listening, goal_id, sent_at)

    @property
    def query_client(self):
        """The client of the store's query service."""
        if self._query_client is None:
            self._query_client = self.node.create_client(
                QueryKnowledge, 'knowledge_store/query', qos_profile=SERVICE_QOS)
        return self._query_client

    def _on_status(self, message):
        status = status_fields(message)
        instance = diagnostic_values(message).get('instance')  # the text, never parsed
        if instance:
            status['instance'] = instance
            self.watch.status(status.get('goal_id'), instance)
        self.statuses.append(status)
        if len(self.statuses) > KEPT_STATUSES:  # a long-lived client: the oldest go
            del self.statuses[:len(self.statuses) - KEPT_STATUSES]
        self._track(status)

    def _track(self, status):
        """Trials and the final status of the action goal in hand, from learner/status."""
        if self._handle is None or status.get('goal_id') != self.goal_id:
            return
        if status.get('state') in FINAL_STATES:
            self._final_seen, self._final_status = True, status
        else:  # a trial of the action goal: feedback that is never lost (reliable, in order)
            self._trials.append({'trial': status['trials'], 'phase': status['state'],
                                 'endpoint_error': status['endpoint_error'],
                                 'cost': status['cost']})
            self._feedback = self._trials[-1]

    def spin_until(self, predicate, timeout, step=SPIN_STEP):
        """Spin until ``predicate()``, checking it at least every ``step`` [s]; False after
        ``timeout`` [s]."""
        deadline = time.monotonic() + timeout
        if time.monotonic() - self._spun > HEARTBEAT_S:  # deaf since: beats may wait unread
            self._listening = time.monotonic()
        try:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.executor.spin_once(timeout_sec=min(step, remaining))
                self._spun = time.monotonic()
            return True
        finally:
            self._spun = time.monotonic()

    def wait_for_system(self, arrivals=None, timeout=30.0, topics=('goal', 'feedforward'),
                        store=True, learner=True):
        """Wait until the learner and simulator subscribe to ``topics``, the store's query
        service (``store``) and the learn_goal action (``learner``) are up, and every
        subscription of ``arrivals`` (a bench's own) has matched its publisher."""
        query_client = self.query_client if store else None
        action = self.action if learner else None

        def ready():
            return (all(self.node.count_subscribers(self.node.resolve_topic_name(t)) > 0
                        for t in topics)
                    and (query_client is None or query_client.service_is_ready())
                    and (action is None or self.takes_action_goals())
                    and (arrivals is None or arrivals.heard()))

        def missing():
            """What is not up yet, in words."""
            lacking = [f'no subscriber of {name}' for name in
                       (self.node.resolve_topic_name(t) for t in topics)
                       if self.node.count_subscribers(name) == 0]
            if query_client is not None and not query_client.service_is_ready():
                service = self.node.resolve_service_name(query_client.srv_name)
                lacking.append(f'the store\'s service {service} is not ready')
            blocked = None if action is None else self._action_not_taking()
            if blocked:
                lacking.append(blocked)
            if arrivals is not None and not arrivals.heard():
                lacking.append('a subscription of the caller has not matched its publisher')
            return lacking
        if not self.spin_until(ready, timeout, GRAPH_POLL):
            lacking = missing()
            if lacking:  # else it came up just as the wait ended
                raise RuntimeError(f'the system did not come up within {timeout:g} s: '
                                   + '; '.join(lacking))

    def _action_not_taking(self):
        """Why a learn_goal goal would not reach the serving learner now, in words; None
        when it would (:meth:`takes_action_goals`)."""
        if self.watch.latest is None:
            return 'no learner heartbeat heard'
        if not self.serving():
            return f'no learner heartbeat within {FRESH_S:g} s'
        if not self.action.server_is_ready():
            return 'the learn_goal action server is not ready'
        reader = self.watch.instances[self.watch.latest].action_reader
        if reader is None:
            return None
        listed, _ = self._readers(self._request_topic, no_mangle=True)
        if reader not in listed:
            return (f'the serving learner\'s goal request reader ({reader or "not named yet"})'
                    f' is not listed ({len(listed)} other readers are)')
        if len(listed) == 1 or listed[reader] >= MATCH_SETTLE_S:
            return None
        return (f'{len(listed)} goal request readers listed, the serving learner\'s for '
                f'{listed[reader]:.2f} s (< {MATCH_SETTLE_S:g} s)')

    # ------------------------------------------------------------ the action
    def learn(self, goal, frame_id='', timeout=10.0):
        """Send ``goal`` [m] (task coordinates) on ``learn_goal``; True once the learner took
        it. Then poll :meth:`is_done`, :meth:`feedback`, :meth:`result`, or :meth:`cancel`.
        The goal is sent once it can reach the serving learner (:meth:`takes_action_goals`),
        within ``timeout`` [s]; its answer is waited for ``timeout`` more."""
        if not self.spin_until(self.takes_action_goals, timeout, GRAPH_POLL):
            if not (self.serving() and self.action.server_is_ready()):
                raise RuntimeError('the learn_goal action server is not available (or no '
                                   f'learner sent a heartbeat within {FRESH_S:g} s)')
            reader = self.watch.instances[self.instance].action_reader
            raise RuntimeError(
                'the learn_goal goal request writer did not match the goal request reader of '
                f'the learner serving (instance {self.instance[:8]}, reader '
                f'{reader or "none yet"}) within {timeout:g} s')
        request = LearnGoal.Goal()
        request.goal = point_message([float(v) for v in goal], frame_id, self.ids.next())
        self._feedback = self._result = self._result_future = self._handle = None
        self._trials, self._final_seen, self._final_status = [], False, None
        self._sent_ns, self._sent_at = time.time_ns(), time.monotonic()
        sent = self.action.send_goal_async(request, feedback_callback=self._on_feedback)
        if not self.spin_until(lambda: sent.done() or self._lost(), timeout):
            raise RuntimeError(f'the learner did not answer the goal within {timeout:g} s')
        if not sent.done():
            raise RuntimeError(f'the learner did not answer the goal: {self._lost()}')
        self._handle = sent.result()
        if not self._handle.accepted:
            self._result = {'state': 'rejected', 'reason': 'the action server refused it'}
            return False
        self._result_future = self._handle.get_result_async()
        for status in self.statuses:  # any that came in the same spin as the acceptance
            self._track(status)
        return True

    def _lost(self):
        """Why the action goal in hand will get no result, or None (:meth:`lost`)."""
        return self.lost(self._sent_ns, self.goal_id, self._sent_at)

    @property
    def goal_id(self):
        """The id of the last action goal in ``learner/status`` (its UUID in hex)."""
        return None if self._handle is None else bytes(self._handle.goal_id.uuid).hex()

    def _on_feedback(self, message):
        f = message.feedback
        self._feedback = {'trial': f.trial, 'phase': f.phase,
                          'endpoint_error': f.endpoint_error, 'cost': f.cost}

    def is_done(self, spin=0.1):
        """True once the last goal has its result (spins the client up to ``spin`` [s]).

        rclpy drops action feedback that arrives after the result, so the trials are also
        read from ``learner/status``: done waits (up to 1 s) for the goal's final status
        there, after all its trials."""
        if self._result is None and self._result_future is not None:
            lost = self.spin_until(lambda: self._result_future.done() or self._lost(),
                                   spin) and not self._result_future.done()
            if self._result_future.done():
                self.spin_until(lambda: self._final_seen, 1.0)
                answer = self._result_future.result()
                self._result = _result_dict(answer.result, answer.status) if (
                    answer.status != GoalStatus.STATUS_UNKNOWN) else self._lost_result(
                    'the learn_goal server that answered does not know the goal (a learner '
                    'started since); the goal is lost')
            elif lost:
                self._result = self._lost_result(self._lost())
        return self._result is not None or self._result_future is None

    def _lost_result(self, reason):
        """The result of the action goal in hand, given up for ``reason``: ``failed``,
        action status ``aborted``; a final status of it seen on learner/status (the
        supervisor's, when the learner died during the goal) says why first."""
        final = self._final_status or {}
        reason = '; '.join(r for r in (final.get('reason'), reason) if r)
        trials = self._trials[-1] if self._trials else {}
        return {'goal_id': self.goal_id, 'state': 'failed', 'status': 'aborted',
                'reason': reason, 'trials': len(self._trials), 'theta': [], 'theta_names': [],
                'cost': trials.get('cost', math.nan),
                'endpoint_error': trials.get('endpoint_error', math.nan), 'knowledge': [],
                'stored': False}

    def feedback(self):
        """The last trial's feedback (trial, phase, endpoint_error [m], cost), or None."""
        return self._feedback

    def trials(self):
        """Feedback of every trial of the last goal so far (list of dicts)."""
        return list(self._trials)

    def result(self):
        """The last goal's result (dict: state, reason, trials, theta, cost, ...), or None."""
        return self._result

    def wait(self, timeout=120.0):
        """The last goal's result, waiting up to ``timeout`` [s]."""
        deadline = time.monotonic() + timeout
        while not self.is_done():
            if time.monotonic() > deadline:
                raise RuntimeError(f'goal {self.goal_id}: no result within {timeout:g} s')
        return self._result

    def cancel(self, timeout=5.0):
        """Ask the learner to end the last goal after the trial in flight; True if it will."""
        if self._handle is None or self._result is not None:
            return False
        future = self._handle.cancel_goal_async()
        if not self.spin_until(future.done, timeout):
            raise RuntimeError(f'the learner did not answer the cancel within {timeout:g} s')
        return bool(future.result().goals_canceling)

    def cancel_goal(self, goal_id, timeout=5.0):
        """Cancel any goal by its id in learner/status (a topic goal's, an action goal's)
        through ``learner/cancel``: (accepted, reason). A queued goal ends ``canceled`` at
        once, the goal being learned after the trial in flight."""
        if self._cancel_client is None:
            self._cancel_client = self.node.create_client(CancelGoal, 'learner/cancel',
                                                          qos_profile=SERVICE_QOS)
        answer = self._call(self._cancel_client, CancelGoal.Request(goal_id=str(goal_id)),
                            timeout)
        return answer.accepted, answer.reason

    # ------------------------------------------------------------ the topic
    def send_goal(self, goal, frame_id='', wait=True, timeout=120.0, on_status=None):
        """Publish a goal on ``goal`` once it can reach the serving learner
        (:meth:`takes_goals`); with ``wait`` return its final ``learner/status`` (dict;
        ``on_status`` sees every status of it), else its id."""
        deadline = time.monotonic() + timeout
        if not self.spin_until(self.serving, timeout, GRAPH_POLL):
            raise RuntimeError(f'no learner sent a heartbeat within {timeout:g} s')
        if not self.spin_until(self.takes_goals, max(deadline - time.monotonic(), 0.0),
                               GRAPH_POLL):
            reader = self.instance and self.watch.instances[self.instance].goal_reader
            raise RuntimeError(
                'no learner is subscribed to goal' if reader is None else
                f'the goal writer did not match the goal reader of the learner serving '
                f'(instance {self.instance[:8]}, reader {reader or "none yet"}) within '
                f'{timeout:g} s')
        sent_ns, sent_at = time.time_ns(), time.monotonic()
        stamp = self.ids.next()
        goal_id = stamp_id(stamp)
        self.goal_pub.publish(point_message([float(v) for v in goal], frame_id, stamp))
        if not wait:
            return goal_id
        final = {}

        def finished():
            while self.statuses:
                status = self.statuses.pop(0)
                if status.get('goal_id') != goal_id or str(status.get('reason')).startswith(
                        DUPLICATE):  # another sender's goal under our id, not ours
                    continue
                if on_status is not None:
                    on_status(status)
                if status.get('state') in FINAL_STATES:
                    final.update(status)
            lost = not final and self.lost(sent_ns, goal_id, sent_at)
            if lost:
                final.update({'goal_id': goal_id, 'goal': [float(v) for v in goal],
                              'state': 'failed', 'reason': lost, 'trials': 0,
                              'endpoint_error': math.nan, 'cost': math.nan, 'theta': []})
            return bool(final)
        if not self.spin_until(finished, timeout):
            raise RuntimeError(f'goal {goal_id}: no final status within {timeout:g} s')
        return final

    # ------------------------------------------------------------ the store
    def query(self, goal, frame_id='', timeout=5.0):
        """The store's first theta for ``goal`` [m] (dict), None when nothing is known;
        RuntimeError when the store refuses the request or does not answer."""
        request = QueryKnowledge.Request()
        request.goal = point_message([float(v) for v in goal], frame_id, self.ids.next())
        answer = self._call(self.query_client, request, timeout)
        if not answer.success:
            raise RuntimeError(f'query refused: {answer.reason}')
        if not answer.known:
            return None
        width = len(answer.theta)
        return {'weighting': answer.weighting,
                'theta': dict(zip(answer.theta_names, answer.theta)),
                'structure': {'family': answer.family, 'size': answer.size,
                              'final_time': answer.final_time},
                'neighbours': [{'task_id': task_id, 'distance': distance,
                                'theta': list(answer.neighbour_thetas[k * width:
                                                                      (k + 1) * width])}
                               for k, (task_id, distance) in enumerate(
                                   zip(answer.neighbour_ids, answer.neighbour_distances))],
                'residual': answer.residual}

    def call(self, service, timeout=10.0):
        """Call a std_srvs/Trigger service; returns (success, message)."""
        client = self.node.create_client(Trigger, service)
        try:
            answer = self._call(client, Trigger.Request(), timeout)
            return answer.success, answer.message
        finally:
            self.node.destroy_client(client)

    def save(self, timeout=10.0):
        """Snapshot the store (knowledge_store/save): (success, message)."""
        return self.call('knowledge_store/save', timeout)

    def load(self, timeout=10.0):
        """Reload the store from its file (knowledge_store/load): (success, message)."""
        return self.call('knowledge_store/load', timeout)

    def summary(self, timeout=10.0):
        """What the store holds for its knowledge key (dict)."""
        success, message = self.call('knowledge_store/summary', timeout)
        if not success:
            raise RuntimeError(f'summary failed: {message}')
        return json.loads(message)

    def _call(self, client, request, timeout):
        """The first answer to ``request``, sent again every :data:`RESEND_S` [s]."""
        deadline = time.monotonic() + timeout
        if not self.spin_until(client.service_is_ready, timeout, GRAPH_POLL):
            raise RuntimeError(f'service {client.srv_name} is not available')
        futures = []
        try:
            while True:
                futures.append(client.call_async(request))
                remaining = deadline - time.monotonic()
                if self.spin_until(lambda: any(f.done() for f in futures),
                                   min(RESEND_S, max(remaining, 0.0))):
                    return next(f for f in futures if f.done()).result()
                if remaining <= RESEND_S:
                    raise RuntimeError(f'service {client.srv_name} did not answer within '
                                       f'{timeout:g} s')
        finally:
            for future in futures:
                if not future.done():
                    client.remove_pending_request(future)

    def close(self):
        self.executor.shutdown()
        if self._action is not None:
            self._action.destroy()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _result_dict(result, status):
    return {'goal_id': result.goal_id, 'state': result.state,
            'status': ACTION_STATES.get(status, 'unknown'), 'reason': result.reason,
            'trials': result.trials, 'theta': list(result.theta),
            'theta_names': list(result.theta_names), 'cost': result.cost,
            'endpoint_error': result.endpoint_error, 'knowledge': list(result.knowledge),
            'stored': result.stored}


# ------------------------------------------------------------- sub-commands
# (their arguments: .client_arguments)
def trial_line(trial):
    """One trial of ``goal --wait`` for people: number, phase, error [m], cost."""
    return (f"trial {trial['trial']:>3}  {trial['phase']:<10}  error "
            f"{trial['endpoint_error']:.3e} m  J_c {trial['cost']:.4f}")


def result_lines(result):
    """The result of ``goal --wait`` for people."""
    lines = [f"{result['state']} after {result.get('trials', 0)} trials: endpoint error "
             f"{result.get('endpoint_error', math.nan):.3e} m, J_c "
             f"{result.get('cost', math.nan):.4f}, stored {result.get('stored', False)}"]
    if result.get('reason'):
        lines.append(f"reason: {result['reason']}")
    lines.append(f"goal {result.get('goal_id')}")
    return lines


def run_goal(args):
    as_json = getattr(args, 'json', False)
    with LearnerClient(args.namespace) as client:
        accepted = client.learn(args.coordinates, args.frame)
        if not (accepted and args.wait):
            answer = {'goal_id': client.goal_id, 'accepted': accepted}
            print(json.dumps(answer) if as_json else
                  f"goal {answer['goal_id']} {'accepted' if accepted else 'rejected'}")
            return 0 if accepted else 1
        deadline, printed = time.monotonic() + args.timeout, 0
        while True:
            done = client.is_done()
            for trial in client.trials()[printed:]:
                print(json.dumps(trial) if as_json else trial_line(trial), flush=True)
                printed += 1
            if done:
                break
            if time.monotonic() > deadline:
                client.cancel()
                raise RuntimeError(f'no result within {args.timeout:g} s; goal canceled')
        result = client.result()
    print(json.dumps(result, indent=2) if as_json else '\n'.join(result_lines(result)))
    return 0 if result['state'] == 'converged' else 1


def run_cancel(args):
    with LearnerClient(args.namespace) as client:
        accepted, reason = client.cancel_goal(args.goal_id, args.timeout)
    print(f'goal {args.goal_id}: {"canceling" if accepted else "not canceled"}: {reason}')
    return 0 if accepted else 1


def run_query(args):
    with LearnerClient(args.namespace) as client:
        found = client.query(args.coordinates, args.frame, args.timeout)
    print(json.dumps(found if found is not None else {'knowledge': None}, indent=2))
    return 0


def _service_command(service):
    def run(args):
        with LearnerClient(args.namespace) as client:
            success, message = client.call(f'knowledge_store/{service}', args.timeout)
        print(message)
        return 0 if success else 1
    return run


run_save = _service_command('save')
run_load = _service_command('load')
run_summary = _service_command('summary')
