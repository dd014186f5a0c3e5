"""The simulator backend of the learner's trial channel: our ``simulator`` node's protocol.

A trial is one ``feedforward`` (trajectory_msgs/JointTrajectory, its ``header.stamp`` the trial
id); the simulator answers with ``endpoint``, ``trial_state``, ``trial_record`` and a signed
``simulator/status`` (:mod:`.trial_auth`). :class:`TrialCheck` picks the replies that belong to
the trial and agree with each other; a trial sent to a simulator that was replaced meanwhile is
sent again once the new one is matched.
"""

import itertools
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.qos import QoSCompatibility, qos_check_compatible
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from ..core.sim.closed_loop import ControllerSettings
from ..core.learning.results import TrialResult
from ..core.sim.simulation import reference_from_theta
from . import cdr
from .ros_common import (TRIAL_REPLY_QOS, diagnostic_values, joint_state_vectors,
                         message_from_bytes, record_from_bytes, stamp_id, stamp_key, task_point,
                         trajectory_bytes)
from .trial_auth import REPLY_KINDS, digest, trial_key, verified
from .trial_channel import TrialChannel, TrialFailure

MAX_CANDIDATES = 64  # replies kept per kind and trial; more are dropped
MATCH_GRACE_S = 2.0  # [s] a trial waits at most this long, from when its wait sees the
# simulator on the graph, for every other endpoint on the trial topics that can match ours
# to be matched (a restarted simulator is matched milliseconds after it is discovered, on a
# loaded machine later; one never matched only delays, never stops, a trial: the replies are
# transient-local and an unanswered trial is sent again)


class Replies:
    """Replies that arrive on several topics for one request id, awaited by a worker."""

    def __init__(self):
        self._lock = threading.Condition()
        self._waiting = {}
        self.cancelled = False

    def cancel(self):
        """End every wait now (shutdown): they return None."""
        with self._lock:
            self.cancelled = True
            self._lock.notify_all()

    def expect(self, key, kinds, check=None):
        """Await ``kinds`` for ``key``. With ``check``, every delivery is kept (a list per
        kind, at most MAX_CANDIDATES) and the wait ends when ``check(lists)`` returns
        something other than None, which is then its result."""
        with self._lock:
            self._waiting[key] = {'kinds': set(kinds), 'got': {}, 'check': check}

    def deliver(self, key, kind, value):
        with self._lock:
            slot = self._waiting.get(key)
            if slot is None:
                return
            if slot['check'] is None:
                slot['got'][kind] = value
            else:
                kept = slot['got'].setdefault(kind, [])
                if len(kept) < MAX_CANDIDATES:
                    kept.append(value)
            self._lock.notify_all()

    def wait(self, key, timeout, stop_kinds=(), keep=False):
        """The replies for ``key`` once all kinds arrived (or one of ``stop_kinds``);
        None on timeout. With ``keep`` a timeout leaves ``key`` expected (wait again)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            slot = self._waiting[key]
            done = True
            try:
                while not self.cancelled:
                    got = slot['got']
                    if slot['check'] is not None:
                        result = slot['check'](got)
                        if result is not None:
                            return result
                    elif slot['kinds'] <= set(got) or any(k in got for k in stop_kinds):
                        return dict(got)
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        done = not keep
                        return None
                    self._lock.wait(remaining)
                return None
            finally:
                if done:
                    del self._waiting[key]


class TrialCheck:
    """Picks a trial's replies among everything that arrived for its id (a ``check`` of
    :meth:`Replies.expect`): with the system's key, only those a correctly signed
    ``simulator/status`` vouches for (:mod:`.trial_auth`); and only a set that agrees with
    itself: the record ends in the reported final state, and the endpoint lies within
    ``tolerance`` [m] of the model's FK of the reported final joints (the true robot may
    differ from the model by a few % of its reach). Whatever is not taken is ignored with a
    warning, except a status without a valid signature while ``sole_source()`` says that
    every publisher of ``simulator/status`` that reaches us is the simulator: it then came
    from the simulator, which has no key or another one, and no reply of it will ever
    count: the trial is refused at once ({'refused': reason}) instead of timing out (with
    another publisher on the graph it may be a forgery: ignored, the wait goes on).
    Returns None (keep waiting), {'rejected': reason}, {'refused': reason} or the parsed
    replies."""

    def __init__(self, trial_id, key, robot, tolerance, logger, sole_source=lambda: False):
        self.trial_id, self.key, self.robot = trial_id, key, robot
        self.tolerance, self.logger = tolerance, logger
        self.sole_source = sole_source
        self.seen = set()  # ids of statuses and reply sets already judged
        self.digests = {}  # id of a reply -> its digest
        self.doubts = []  # why candidates were ignored, for a timeout's reason

    def __call__(self, got):
        for status in got.get('status', []):
            if id(status) in self.seen:
                continue
            self.seen.add(id(status))
            result = self._from_status(status, got)
            if result is not None:
                return result
        if self.key is None:
            for replies in itertools.product(*(got.get(k, []) for k in REPLY_KINDS)):
                result = self._consistent(replies)
                if result is not None:
                    return result
        return None

    def _from_status(self, status, got):
        """The trial's outcome if ``status`` is one the simulator signed, else None."""
        text = status.status[0].message if status.status else ''
        values = diagnostic_values(status)
        if self.key is None:
            return {'rejected': values.get('reason', 'rejected')} if text == 'rejected' else None
        digests = verified(self.key, self.trial_id, text, values)
        if digests is None:
            what = 'an unsigned' if 'signature' not in values else 'a wrongly signed'
            if self.sole_source():
                return {'refused': f'{what} simulator/status {text!r} from the simulator '
                                   f'(this learner has PARAMLEARN_TRIAL_KEY; the simulator '
                                   'has none or another key): its replies cannot be trusted'}
            self._ignore(f'{what} simulator/status {text!r}')
            return None
        if text == 'rejected':
            return {'rejected': values.get('reason', 'rejected by the simulator')}
        if len(digests) != len(REPLY_KINDS):
            self._ignore('a signed simulator/status that names no replies')
            return None
        chosen = []
        for kind, wanted in zip(REPLY_KINDS, digests):
            match = [m for m in got.get(kind, []) if self._digest(m) == wanted]
            if not match:
                self.seen.discard(id(status))  # its replies may still be on their way
                return None
            chosen.append(match[0])
        extra = sum(len(got.get(k, [])) for k in REPLY_KINDS) - len(REPLY_KINDS)
        if extra:
            self._ignore(f'{extra} replies the simulator did not sign')
        return self._consistent(chosen)

    def _digest(self, data):
        if id(data) not in self.digests:
            self.digests[id(data)] = digest(data)
        return self.digests[id(data)]

    def _consistent(self, replies):
        """Parsed replies (serialized record, state, endpoint) if they agree with each
        other."""
        judged = tuple(id(data) for data in replies)
        if judged in self.seen:
            return None
        self.seen.add(judged)
        record, state, endpoint = replies
        names = self.robot.joint_names
        try:
            q_final, qd_final = joint_state_vectors(message_from_bytes(state, JointState), names)
            parsed = record_from_bytes(record, names)
            point = task_point(message_from_bytes(endpoint, PointStamped), self.robot.task_axes)
        except ValueError as error:
            self._ignore(f'malformed replies ({error})')
            return None
        model_tip = self.robot.fk(q_final)
        miss = float(np.linalg.norm(model_tip - point))
        if not (np.allclose(parsed.q[-1], q_final, rtol=0, atol=1e-9)
                and np.allclose(parsed.qd[-1], qd_final, rtol=0, atol=1e-9)):
            self._ignore('a trial_record that does not end in the reported trial_state')
        elif not miss <= self.tolerance:
            self._ignore(f'an endpoint {miss:.3g} m from the model FK of the reported final '
                         f'joints (reply_tolerance {self.tolerance:.3g} m)')
        else:
            return {'endpoint': point, 'q': q_final, 'qd': qd_final, 'record': parsed}
        return None

    def _ignore(self, what):
        self.doubts.append(what)
        self.logger.warning(f'trial {self.trial_id}: ignored {what}')


class SimulatorChannel(TrialChannel):
    """Trials on this namespace's ``simulator`` node, for ``node`` (the learner).

    ``setup`` is the TaskSetup, ``backend`` the SimulatorBackend part of the LearnerConfig,
    ``period`` the feedforward's knot spacing [s], ``trial_timeout`` the wait per trial [s],
    ``ids`` the node's StampSequence (trial ids), ``reach`` the tip's reach [m]."""

    def __init__(self, node, setup, backend, period, trial_timeout, ids, reach):
        self.node, self.setup, self.period = node, setup, period
        self.trial_timeout, self.ids = trial_timeout, ids
        self.reply_tolerance = backend.reply_tolerance * reach
        self._closed_loop = ControllerSettings(setup.robot, backend.step, backend.kp,
                                               backend.kd, period)
        self.key = trial_key()  # replies count only when the simulator signed them
        self._answered_readers = set()  # simulator endpoints on the graph at the last answer
        self.replies = Replies()
        self.feedforward_pub = node.create_publisher(JointTrajectory, 'feedforward', 10)
        # A trial is sent once all of these hear the simulator. Transient-local like the
        # simulator's replies: a reply published before a (re)started simulator's publisher
        # was matched with us still arrives.
        self._trial_replies = [
            node.create_subscription(PointStamped, 'endpoint', self._reply('endpoint'),
                                     TRIAL_REPLY_QOS, raw=True),
            node.create_subscription(JointState, 'trial_state', self._reply('state'),
                                     TRIAL_REPLY_QOS, raw=True),
            node.create_subscription(JointTrajectory, 'trial_record', self._reply('record'),
                                     TRIAL_REPLY_QOS, raw=True)]  # serialized: digested as is
        self._simulator_sub = node.create_subscription(DiagnosticArray, 'simulator/status',
                                                       self.on_simulator, TRIAL_REPLY_QOS)
        if self.key is None:
            node.get_logger().warning('PARAMLEARN_TRIAL_KEY is not set: trial replies are '
                                      'checked for consistency only, not for their sender')

    @property
    def closed_loop(self):
        return self._closed_loop

    def close(self):
        self.replies.cancel()

    def _poll(self, condition, deadline, period):
        """Until ``condition()`` holds, every ``period`` [s]; False at the monotonic
        ``deadline`` [s] or when the channel closes."""
        while not condition():
            if time.monotonic() > deadline or self.replies.cancelled:
                return False
            time.sleep(period)
        return True

    def _reply(self, kind):
        def deliver(data):
            try:
                key = cdr.header_stamp(data)
            except ValueError as error:
                self.node.get_logger().warning(
                    f'a {kind} reply without a trial id ignored: {error}')
                return
            self.replies.deliver(key, kind, data)
        return deliver

    def on_simulator(self, message):
        self.replies.deliver(stamp_key(message.header.stamp), 'status', message)

    def run(self, problem, theta):
        names = self.setup.robot.joint_names
        reference = reference_from_theta(problem, theta, self.period)
        stamp = self.ids.next()
        key = stamp_key(stamp)
        check = TrialCheck(stamp_id(stamp), self.key, self.setup.robot,
                           self.reply_tolerance, self.node.get_logger(),
                           self._status_only_from_simulator)
        self.replies.expect(key, REPLY_KINDS + ('status',), check)
        if not self._wait_for_subscriber(self.feedforward_pub, self.trial_timeout,
                                         self._trial_replies, self._simulator_ready()):
            self.replies.wait(key, 0.0)
            raise TrialFailure(f'no simulator node is subscribed to feedforward '
                               f'after {self.trial_timeout:g} s')
        message = trajectory_bytes(names, reference.t, reference.q, reference.qd,
                                   reference.qdd, stamp)
        readers = self._simulator_readers()
        deadline = time.monotonic() + self.trial_timeout
        self.feedforward_pub.publish(message)
        if readers - self._answered_readers:  # a simulator that has not answered yet
            got = self._resend_if_replaced(key, message, stamp, readers, deadline)
        else:
            got = self.replies.wait(key, self.trial_timeout)
        if self.replies.cancelled:
            raise TrialFailure('the learner is shutting down')
        if got is None:
            self._answered_readers = set()  # suspect: the next trial may resend
            doubts = f' (ignored: {"; ".join(check.doubts[:3])})' if check.doubts else ''
            raise TrialFailure(f'the simulator did not answer trial {stamp_id(stamp)} '
                               f'within {self.trial_timeout:g} s{doubts}')
        self._answered_readers = readers
        if 'rejected' in got:
            raise TrialFailure(f'the simulator rejected trial {stamp_id(stamp)}: '
                               f'{got["rejected"]}')
        if 'refused' in got:
            raise TrialFailure(f'trial {stamp_id(stamp)}: {got["refused"]}')
        return TrialResult(np.asarray(theta, float), got['endpoint'], got['q'], got['qd'],
                           got['record'])

    def _resend_if_replaced(self, key, message, stamp, readers, deadline):
        """Wait for a trial sent to a simulator that has not answered yet (new, or after a
        timeout); without an answer by half of ``trial_timeout``, send it again once a
        simulator other than ``readers`` is on the graph and matched: a restarted simulator
        is seen by each node at its own time, and one matched after the send never got it.
        The replies (dict) or None at ``deadline``."""
        got = self.replies.wait(key, self.trial_timeout / 2, keep=True)
        if got is not None or self.replies.cancelled:
            return got
        on_graph = self._simulator_ready()
        replaced = self._wait_for_subscriber(
            self.feedforward_pub, deadline - time.monotonic() - self.trial_timeout / 4,
            self._trial_replies,
            lambda: self._simulator_readers() != readers and on_graph())
        if replaced:
            self.node.get_logger().warning(f'trial {stamp_id(stamp)}: no answer '
                                           'yet and the simulator was replaced; sent again')
            self.feedforward_pub.publish(message)
        return self.replies.wait(key, max(0.0, deadline - time.monotonic()))

    def _status_only_from_simulator(self):
        """Every publisher of ``simulator/status`` that can reach us (:func:`_matchable`) is
        the node ``simulator`` of this namespace (and there is one)."""
        namespace = self.node.get_namespace()
        subscription = self._simulator_sub
        writers = [e for e in self.node.get_publishers_info_by_topic(subscription.topic_name)
                   if _matchable(e, subscription.msg_type, None, subscription.qos_profile)]
        return bool(writers) and all(e.node_name == 'simulator' and e.node_namespace == namespace
                                     for e in writers)

    def _simulator_readers(self):
        """Endpoint ids of the ``feedforward`` subscriptions of this namespace's simulator
        on the graph (a dead one's stay until its lease ends)."""
        namespace = self.node.get_namespace()
        return {bytes(e.endpoint_gid) for e in self.node.get_subscriptions_info_by_topic(
            self.feedforward_pub.topic_name)
            if e.node_name == 'simulator' and e.node_namespace == namespace}

    def _simulator_ready(self):
        """A predicate for one wait: the graph shows the node ``simulator`` of this
        namespace subscribed to ``feedforward`` and publishing ``simulator/status`` (not
        merely some node), ``feedforward`` is matched, and every endpoint on the trial
        topics that could match ours is matched (a restarted simulator is discovered before
        it is matched; a trial sent between would be lost), or MATCH_GRACE_S passed since
        this wait first saw the simulator on the graph.

        Endpoints that can never match ours are not waited for: another message type, or a
        QoS incompatible with ours (a default-QoS, volatile, publisher on a reply topic: our
        subscriptions are transient-local). Other publishers on the reply topics, silent or
        not, never stop a trial: what counts is a subscriber on ``feedforward`` and a valid
        answer (:class:`TrialCheck`)."""
        namespace = self.node.get_namespace()
        seen_since = []  # time.monotonic() since this wait sees the simulator

        def ours(endpoints):
            return any(e.node_name == 'simulator' and e.node_namespace == namespace
                       for e in endpoints)

        def ready():
            readers = self.node.get_subscriptions_info_by_topic(
                self.feedforward_pub.topic_name)
            if not (ours(readers) and ours(self.node.get_publishers_info_by_topic(
                    self._simulator_sub.topic_name))):
                seen_since.clear()
                return False
            now = time.monotonic()
            if not seen_since:
                seen_since.append(now)
            if self.feedforward_pub.get_subscription_count() == 0:
                return False
            return self._all_matched(readers) or now - seen_since[0] >= MATCH_GRACE_S
        return ready

    def _all_matched(self, readers):
        """Every endpoint on the trial topics that can match ours (its type, a compatible
        QoS: :func:`_matchable`) is matched: our counts of matched endpoints are at least
        their number."""
        feedforward = self.feedforward_pub
        if feedforward.get_subscription_count() < sum(
                _matchable(e, feedforward.msg_type, feedforward.qos_profile, None)
                for e in readers):
            return False
        for subscription in [*self._trial_replies, self._simulator_sub]:
            writers = self.node.get_publishers_info_by_topic(subscription.topic_name)
            if subscription.get_publisher_count() < sum(
                    _matchable(e, subscription.msg_type, None, subscription.qos_profile)
                    for e in writers):
                return False
        return True

    def _wait_for_subscriber(self, publisher, timeout, replies=(), ready=lambda: True):
        """Until ``publisher`` reaches a subscriber and each subscription of the ``replies``
        hears a publisher (right after a start, discovery can match one way first); False
        on timeout or shutdown."""
        return self._poll(lambda: publisher.get_subscription_count() > 0 and ready() and all(
            subscription.get_publisher_count() > 0 for subscription in replies),
            time.monotonic() + timeout, 0.01)


def _type_name(message_type):
    """``package/msg/Name`` of a message class (what the graph's endpoints report)."""
    return f'{message_type.__module__.split(".")[0]}/msg/{message_type.__name__}'


def _matchable(endpoint, message_type, writer_qos, reader_qos):
    """Whether the graph's ``endpoint`` can ever match ours: the same type, and its QoS
    compatible with ours (``writer_qos`` given: ours writes and it reads; ``reader_qos``
    given: ours reads and it writes)."""
    if endpoint.topic_type != _type_name(message_type):
        return False
    if writer_qos is not None:
        compatibility, _ = qos_check_compatible(writer_qos, endpoint.qos_profile)
    else:
        compatibility, _ = qos_check_compatible(endpoint.qos_profile, reader_qos)
    return compatibility != QoSCompatibility.ERROR
