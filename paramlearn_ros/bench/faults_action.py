"""``paramlearn bench ros --parts faults``, the action stages: a burst of learn_goal goals,
a learner killed during an action goal, and the cancel of queued goals.

- **burst** — ``paramlearn up`` (the configuration as given); one goal learned first (so
  that every accepted goal of the burst is known: one trial), then ``BURST_GOALS`` action
  goals at once from ``BURST_CLIENTS`` client processes (LearnerClient's action client, all
  sent in one go from each): how many got their goal response and their result, the states,
  and the times from the send to each response and each result (median, p99, max).
- **kill** — ``paramlearn up`` with a simulator replaying each trial in real time (T = 1 s of
  trial in flight): an action goal in its first trial, a second action goal and a topic goal
  queued behind it; SIGKILL of the learner during the next trial sent (the first goal's, or
  the second's when the first converged in one): each goal's result (state, action status,
  reason) and how long after the kill it came; once ``up`` has restarted the learner (a new
  ``learner/instance``), the next action goal's state.
- **cancel** — on the same paced system, an action goal in flight and, ``CANCEL_ROUNDS``
  times, an action goal and a topic goal queued then canceled (the action's cancel; the
  ``learner/cancel`` service): the time from the cancel to the goal's result (action) or its
  final ``learner/status`` (topic); then the cancel of the goal in flight: the time to the
  cancel's answer and to the result, after the trial in flight.

Times in s. Registered in :mod:`.faults` by :func:`extend`; runs alone too:
``python -m paramlearn_ros.bench.faults_action [config] [report.json]``.
"""

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..cli.client import LearnerClient
from ..core.config import config_path
from ..nodes.dds_profile import use_discovery_profile
from .standalone import extended, finish, judged

BURST_GOALS = 1000  # target: every one of these answered and given its result
BURST_CLIENTS = 4
BURST_TIMEOUT = 600.0  # [s] a burst client gives up waiting for its answers
GOAL = [1.7, 1.4]  # [m] the burst's goal (learned first: one trial per accepted goal)
KILL_RESULT_WITHIN = 10.0  # [s] target: a killed learner's goals have their result
CANCEL_WITHIN = 0.2  # [s] target: a queued goal's cancel takes effect
CANCEL_ROUNDS = 5
START_TIMEOUT = 60.0  # [s] the system (or a restarted learner) is up
MODULE = f'{__package__}.faults_action'  # for -m (a burst client), also when run as __main__


def _base():
    """:mod:`.faults` (imported when used: it imports this module to register it)."""
    from . import faults
    return faults


def _spread(values):
    """Median, p99 and max of ``values`` [s] (None when there are none)."""
    if not values:
        return {'median': None, 'p99': None, 'max': None}
    median, p99, top = np.percentile(values, [50, 99, 100])
    return {'median': float(median), 'p99': float(p99), 'max': float(top)}


# --------------------------------------------------------------------- burst
def burst(config, work, log_dir, goals=BURST_GOALS, clients=BURST_CLIENTS):
    """``goals`` action goals at once from ``clients`` processes; what came back."""
    faults = _base()
    up = faults.Up(config_path(config), Path(work) / 'action_burst.db',
                   Path(log_dir) / 'action_burst')
    try:
        with LearnerClient(name='bench_action_warm') as client:
            client.wait_for_system(timeout=START_TIMEOUT)
            client.learn(GOAL)
            warm = client.wait(faults.GOAL_TIMEOUT)['state']
        start_at = time.time() + 5.0 + clients  # every client up and matched by then
        environment = use_discovery_profile(dict(os.environ))
        processes = [subprocess.Popen(
            [sys.executable, '-m', MODULE, '--burst-client', str(goals // clients),
             str(start_at), f'bench_burst{k}'], stdout=subprocess.PIPE, text=True,
            env=environment) for k in range(clients)]
        rows = []
        for process in processes:
            try:
                output, _ = process.communicate(timeout=BURST_TIMEOUT + 60.0)
            except subprocess.TimeoutExpired:
                process.kill()
                output, _ = process.communicate()
            lines = output.strip().splitlines()
            rows.append(json.loads(lines[-1]) if lines else {'goals': [], 'sent': 0})
        alive = up.alive()
        same = up.pids == up.first_pids
    finally:
        up.stop()
    answers = [g for row in rows for g in row['goals']]
    states = {}
    for g in answers:
        if g.get('state') is not None:
            states[g['state']] = states.get(g['state'], 0) + 1
    reasons = sorted({g['reason'] for g in answers if g.get('state') == 'rejected'})
    return {'goals': goals, 'clients': clients, 'warm_goal': warm,
            'sent': sum(row['sent'] for row in rows),
            'responses': sum(g['response_s'] is not None for g in answers),
            'accepted': sum(bool(g['accepted']) for g in answers),
            'results': sum(g['result_s'] is not None for g in answers),
            'states': states, 'rejected_reasons': reasons[:3],
            'response_s': _spread([g['response_s'] for g in answers
                                   if g['response_s'] is not None]),
            'result_s': _spread([g['result_s'] for g in answers if g['result_s'] is not None]),
            'each_client_own_results': all(row.get('own', False) for row in rows),
            'nodes_alive': alive, 'same_processes': same}


def burst_client(count, start_at, name):
    """One burst client (a process of its own): ``count`` action goals sent at once at the
    epoch ``start_at`` [s]; per goal the seconds from the send to its goal response and to
    its result, its state and reason (JSON on stdout)."""
    from paramlearn_interfaces.action import LearnGoal
    from ..nodes.ros_messages import point_message
    with LearnerClient(name=name) as client:
        client.wait_for_system(timeout=START_TIMEOUT)
        while time.time() < start_at:
            client.spin_until(lambda: False, min(0.05, max(start_at - time.time(), 0.0)))
        started = time.monotonic()
        sent = [client.action.send_goal_async(LearnGoal.Goal(
            goal=point_message(GOAL, '', client.ids.next()))) for _ in range(count)]
        goals = [{'response_s': None, 'accepted': None, 'result_s': None, 'state': None,
                  'reason': None, 'goal_id': None} for _ in sent]
        results = {}

        def answered():
            now = time.monotonic() - started
            for k, future in enumerate(sent):
                goal = goals[k]
                if goal['response_s'] is None and future.done():
                    handle = future.result()
                    goal.update(response_s=now, accepted=bool(handle.accepted),
                                goal_id=bytes(handle.goal_id.uuid).hex())
                    if handle.accepted:
                        results[k] = handle.get_result_async()
                    else:
                        goal['result_s'] = now
                if k in results and goal['result_s'] is None and results[k].done():
                    result = results[k].result().result
                    goal.update(result_s=now, state=result.state, reason=result.reason,
                                result_id=result.goal_id)
            return all(g['result_s'] is not None for g in goals)
        client.spin_until(answered, BURST_TIMEOUT, step=0.01)
    own = all(g.get('result_id') == g['goal_id'] for g in goals if g['state'] is not None)
    print(json.dumps({'sent': len(sent), 'goals': goals, 'own': own}))


# ---------------------------------------------------------------- paced system
class _Paced:
    """``paramlearn up`` with the real-time simulator, and the bench's clients."""

    def __init__(self, config, work, log_dir):
        faults = _base()
        self.up = faults.Up(faults.paced_config(config, Path(work) / 'action_paced.yaml'),
                            Path(work) / 'action_paced.db', Path(log_dir) / 'action_paced')
        try:
            self.watch = faults.Watch('bench_action_watch')  # topic goals, feedforwards
            self.watch.client.wait_for_system(timeout=START_TIMEOUT)
            self.clients = [LearnerClient(name=f'bench_action{k}') for k in range(2)]
            for client in self.clients:
                client.wait_for_system(timeout=START_TIMEOUT)
        except Exception:
            self.up.stop()
            raise

    def in_flight(self, client, goal):
        """``client``'s action goal accepted and its first trial sent."""
        sent = set(self.watch.feedforwards)
        if not client.learn(goal):
            raise RuntimeError(f'goal {goal} rejected: {client.result()}')
        if not self.watch.spin_until(lambda: set(self.watch.feedforwards) - sent, 10.0):
            raise RuntimeError(f'no trial of goal {goal} within 10 s')

    def close(self):
        for client in self.clients:
            client.close()
        self.watch.close()
        return self.up.stop()


def _until(client, predicate, timeout):
    """Spin ``client`` until ``predicate()``; the monotonic time it held, or None."""
    return time.monotonic() if client.spin_until(predicate, timeout, step=0.001) else None


def cancel(paced, goal=(1.9, 1.2), queued=(1.8, 1.1)):
    """The cancels of queued goals (action and topic) behind a goal in flight, then of the
    goal in flight."""
    head, other = paced.clients
    watch = paced.watch.client
    paced.in_flight(head, goal)
    rows = []
    for _ in range(CANCEL_ROUNDS):
        other.learn(queued)
        topic_id = watch.send_goal(list(queued), wait=False)
        asked = time.monotonic()
        other.cancel()
        done = _until(other, other.is_done, 5.0)
        action = other.result()
        asked_topic = time.monotonic()
        accepted, reason = watch.cancel_goal(topic_id)
        final = paced.watch.final(topic_id, 5.0)
        rows.append({'action_s': None if done is None else done - asked,
                     'action_state': (action or {}).get('state'),
                     'action_status': (action or {}).get('status'),
                     'topic_s': None if final[1] is None else final[1] - asked_topic,
                     'topic_state': (final[0] or {}).get('state'),
                     'topic_cancel_accepted': accepted, 'topic_cancel_reason': reason})
    head.is_done(spin=0.0)
    trials = len(head.trials())  # done when the cancel is sent; the next one is in flight
    asked = time.monotonic()
    future = head._handle.cancel_goal_async()
    answered = _until(head, future.done, 5.0)
    done = _until(head, head.is_done, 30.0)
    result = head.result() or {}
    return {'rounds': rows,
            'queued_action_s': _spread([r['action_s'] for r in rows
                                        if r['action_s'] is not None]),
            'queued_topic_s': _spread([r['topic_s'] for r in rows if r['topic_s'] is not None]),
            'all_canceled': all(r['action_state'] == 'canceled' and r['topic_state']
                                == 'canceled' for r in rows),
            'in_flight_cancel_answer_s': None if answered is None else answered - asked,
            'in_flight_result_s': None if done is None else done - asked,
            'in_flight_state': result.get('state'), 'in_flight_trials': result.get('trials'),
            'in_flight_trials_at_cancel': trials}


def kill(paced, goal=(1.9, 1.2), queued=(1.8, 1.1), topic=(1.7, 1.0), after=(1.6, 1.1)):
    """SIGKILL of the learner with an action goal in flight, an action goal and a topic goal
    queued: what each client got and when; then the next action goal on the restarted
    learner."""
    head, other = paced.clients
    up = paced.up
    topic_client = LearnerClient(name='bench_action_topic')  # send_goal waits in a thread
    topic_client.wait_for_system(timeout=START_TIMEOUT)
    topic_result = {}

    def topic_goal():
        topic_result.update(topic_client.send_goal(list(topic), timeout=60.0))
        topic_result['at'] = time.monotonic()
    paced.in_flight(head, goal)
    other.learn(queued)
    waiter = threading.Thread(target=topic_goal, daemon=True)
    waiter.start()
    time.sleep(0.2)  # the topic goal queued
    sent = set(paced.watch.feedforwards)  # the kill during the next trial, whichever goal's
    paced.watch.spin_until(lambda: set(paced.watch.feedforwards) - sent, 10.0)
    old, instance = up.pids['learner'], head.instance
    os.kill(old, signal.SIGKILL)
    killed = time.monotonic()
    ended = {}
    for name, client in (('action_1', head), ('action_2', other)):
        done = _until(client, client.is_done, KILL_RESULT_WITHIN + 20.0)
        result = client.result() or {}
        ended[name] = {'after_kill_s': None if done is None else done - killed,
                       'state': result.get('state'), 'status': result.get('status'),
                       'reason': result.get('reason', 'no result')}
    waiter.join(KILL_RESULT_WITHIN + 20.0)
    ended['topic'] = {
        'after_kill_s': topic_result['at'] - killed if 'at' in topic_result else None,
        'state': topic_result.get('state'), 'status': None,
        'reason': topic_result.get('reason', 'no final status')}
    topic_client.close()
    back = _until(head, lambda: head.instance not in (None, instance)  # the new one announced
                  and head.action.server_is_ready(), START_TIMEOUT)
    next_state = None
    if back is not None:
        head.wait_for_system(timeout=START_TIMEOUT)
        head.learn(list(after))
        next_state = head.wait(_base().GOAL_TIMEOUT)['state']
    return {'goals': ended, 'learner_back_s': None if back is None else back - killed,
            'next_goal_state': next_state, 'up_lines': up.lines[-8:]}


def paced_stages(config, work, log_dir):
    """The cancel and kill stages on one paced system."""
    paced, report = _Paced(config, work, log_dir), {}
    try:
        report['cancel'] = cancel(paced)
        report['kill'] = kill(paced)
    finally:
        report['stop_s'] = paced.close()
    return report


# ----------------------------------------------------------------------- run
def run(config, work, log_dir, goals=BURST_GOALS):
    """The three stages; the report (dict); ``goals`` 0: no burst."""
    report = {'burst': burst(config, work, log_dir, goals)} if goals else {}
    return {**report, **paced_stages(config, work, log_dir)}


def targets(report):
    """{name: (measured, target, met)} of these stages."""
    checks = {}
    b = report.get('burst')
    if b:
        checks['action_burst_responses'] = (b['responses'], b['goals'],
                                            b['responses'] == b['goals'])
        checks['action_burst_results'] = (b['results'], b['goals'], b['results'] == b['goals']
                                          and b['each_client_own_results'])
        checks['action_burst_p99_result_s'] = (b['result_s']['p99'], 'stated',
                                               b['result_s']['p99'] is not None)
        checks['action_burst_learner_alive'] = (all(b['nodes_alive'].values()), True,
                                                all(b['nodes_alive'].values())
                                                and b['same_processes'])
    k = report.get('kill')
    if k:
        for name, goal in k['goals'].items():  # the first may have converged before
            after = goal['after_kill_s']
            checks[f'action_kill_{name}_result_s'] = (
                after, KILL_RESULT_WITHIN, after is not None and after <= KILL_RESULT_WITHIN
                and (goal['state'] == 'failed' and bool(goal['reason'])
                     or goal['state'] == 'converged' and name == 'action_1'))
        checks['action_kill_goals_failed_with_reason'] = (
            sum(g['state'] == 'failed' for g in k['goals'].values()), '>= 2',
            sum(g['state'] == 'failed' and bool(g['reason'])
                for g in k['goals'].values()) >= 2)
        checks['action_kill_next_goal'] = (k['next_goal_state'], 'converged',
                                           k['next_goal_state'] == 'converged')
    c = report.get('cancel')
    if c:
        for kind in ('action', 'topic'):
            worst = c[f'queued_{kind}_s']['max']
            checks[f'action_cancel_queued_{kind}_s'] = (
                worst, CANCEL_WITHIN, worst is not None and worst <= CANCEL_WITHIN
                and c['all_canceled'] and len(c['rounds']) == CANCEL_ROUNDS)
        checks['action_cancel_in_flight_after_its_trial'] = (
            f'{c["in_flight_state"]} after {c["in_flight_trials"]} trials '
            f'({c["in_flight_trials_at_cancel"]} done at the cancel)',
            'canceled (or converged) after the trial in flight',
            c['in_flight_state'] in ('canceled', 'converged') and c['in_flight_trials']
            is not None and c['in_flight_trials'] <= c['in_flight_trials_at_cancel'] + 1)
    return checks


def _s(value, digits=3):
    return '-' if value is None or (isinstance(value, float) and math.isnan(value)) else (
        f'{value:.{digits}f}')


def print_summary(report):
    b = report.get('burst')
    if b:
        r, q = b['result_s'], b['response_s']
        print(f'faults, action burst: {b["goals"]} goals from {b["clients"]} clients: '
              f'{b["responses"]} goal responses ({b["accepted"]} accepted), {b["results"]} '
              f'results {b["states"]}; to the response median {_s(q["median"], 2)} s, p99 '
              f'{_s(q["p99"], 2)}, max {_s(q["max"], 2)}; to the result median '
              f'{_s(r["median"], 2)} s, p99 {_s(r["p99"], 2)}, max {_s(r["max"], 2)}; learner '
              f'the same process {b["same_processes"]}')
    c = report.get('cancel')
    if c:
        a, t = c['queued_action_s'], c['queued_topic_s']
        print(f'faults, cancel of a queued goal ({len(c["rounds"])} of each): action median '
              f'{_s(a["median"])} s, max {_s(a["max"])}; topic (learner/cancel) median '
              f'{_s(t["median"])} s, max {_s(t["max"])} (target {CANCEL_WITHIN:g}); in flight: '
              f'answered {_s(c["in_flight_cancel_answer_s"])} s, {c["in_flight_state"]} after '
              f'{_s(c["in_flight_result_s"], 2)} s, {c["in_flight_trials"]} trials')
    k = report.get('kill')
    if k:
        for name, goal in k['goals'].items():
            print(f'faults, SIGKILL learner, {name} goal: {goal["state"]} ({goal["status"]}) '
                  f'{_s(goal["after_kill_s"], 2)} s after the kill (target '
                  f'{KILL_RESULT_WITHIN:g}) "{str(goal["reason"])[:110]}"')
        print(f'faults, SIGKILL learner: back after {_s(k["learner_back_s"], 2)} s, next goal '
              f'{k["next_goal_state"]}')


def extend(faults, targets_of, print_summary_of):
    """The three entry points of :mod:`.faults` (``faults``, ``targets``,
    ``print_summary``) with these stages added: the report's ``action`` part."""
    return extended((faults, targets_of, print_summary_of), 'action',
                    (run, targets, print_summary))


def main(argv=None):
    """Run these stages alone: ``python -m paramlearn_ros.bench.faults_action [config]
    [report.json] [--goals N]``; ``--burst-client count start_at name`` is one burst
    client."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ['--burst-client']:
        burst_client(int(argv[1]), float(argv[2]), argv[3])
        return 0
    goals = BURST_GOALS
    if '--goals' in argv:
        index = argv.index('--goals')
        goals = int(argv[index + 1])
        del argv[index:index + 2]
    config = argv[0] if argv else 'planar4.yaml'
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    use_discovery_profile()
    with tempfile.TemporaryDirectory(prefix='paramlearn-faults-action-') as work:
        report = run(config, work, Path(work) / 'logs', goals)
        report = judged(report, targets)
    return finish(report, argv[1] if len(argv) > 1 else None, print_summary)


if __name__ == '__main__':
    sys.exit(main())
