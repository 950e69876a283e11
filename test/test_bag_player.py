"""``bag_player`` (hosm_ros.nodes.bag_player) and ``hosm-analyze --compare``.

The bags are built here with BagWriter from a ``simulate`` run (deterministic, like a
lock-step recording: log times are simulated time). The player runs as a process
(``python -m hosm_ros.nodes.bag_player``), on the domain conftest.py chose, and what
it publishes is received by raw subscriptions of this process. The end-to-end test
replays a bag through a ``controller`` with another tuning, records its remapped
output with ``bag_recorder`` and compares it with ``hosm-analyze --compare``.
"""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rclpy
from hosm_ros_msgs.msg import ActuatorState, ControllerStatus, PlantTruth, Reference, ValveCommand
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock

from hosm_ros import qos
from hosm_ros.analysis import analyze_bag, compare_bags
from hosm_ros.bag import BagWriter, QosProfile
from hosm_ros.bag.directory import BagDirectoryWriter
from hosm_ros.cli.sim import gains_path
from hosm_ros.core.closedloop import simulate
from hosm_ros.core.control import PAPER_LAW, ControllerParams, SlidingModeController
from hosm_ros.core.gains import load_gain_table
from hosm_ros.core.nominal import fit_nominal_model
from hosm_ros.core.plant import PlantParams
from hosm_ros.core.trajectory import Trajectory, TrajectoryParams
from hosm_ros.nodes.bag_player import DEFAULT_DEPTH, UNKNOWN_DEPTH, parse_remap, qos_from_offers
from recording import TYPES
from messages import NS, stamped

T0 = 5 * NS  # ns, stamp of sample 0 (simulated time, as a lock-step bag has)
DURATION = 1.0  # s: the first rest and the start of the first move
LOOKAHEAD = 20  # samples: references logged this far ahead of their instant
PLAYER = [sys.executable, '-m', 'hosm_ros.entry', 'bag_player']
PY = sys.executable
MATCH_TIMEOUT = 30.0
END_TIMEOUT = 60.0


def bag_qos(profile, history='keep_last'):
    return [QosProfile(history=history, depth=profile.depth, reliability=profile.reliability.short_key,
                       durability=profile.durability.short_key)]


OFFERS = {'/actuator/state': bag_qos(qos.STATE), '/reference': bag_qos(qos.REFERENCE),
          '/actuator/command': [QosProfile(history='unknown', depth=0, reliability='best_effort')],
          '/controller/status': bag_qos(qos.STATUS), '/plant/truth': bag_qos(qos.TRUTH)}


def references(result):
    """The full reference of each sample (acceleration, jerk, pressure rate), as the
    reference node publishes it."""
    trajectory = Trajectory(TrajectoryParams())
    return [trajectory.sample(t) for t in result.signals['t']]


def write_run(bag, result, refs, commands=None, status_topic='/controller/status',
              command_topic='/actuator/command', topics=TYPES):
    """A lock-step recording of a run: log time = simulated time, references ahead."""
    s = result.signals
    for topic, typ in topics.items():
        bag.add_topic({'/actuator/command': command_topic, '/controller/status': status_topic}.get(topic, topic),
                      typ, qos_profiles=OFFERS[topic])
    n = len(s['t'])
    for k in range(n):
        ns = T0 + k * 1_000_000
        if '/reference' in topics:
            if k == 0:  # the look-ahead, published at start
                for j in range(min(LOOKAHEAD, n)):
                    bag.add('/reference', ns, serialize_message(reference_msg(refs, j)), ns)
            if k + LOOKAHEAD < n:
                bag.add('/reference', ns, serialize_message(reference_msg(refs, k + LOOKAHEAD)), ns)
        if '/actuator/state' in topics:
            state = ActuatorState(sample=k, position=s['position'][k], velocity=s['velocity'][k],
                                  pressure_p=s['pressure_p'][k], pressure_n=s['pressure_n'][k])
            bag.add('/actuator/state', ns + 100_000, serialize_message(stamped(state, ns)), ns)
        if '/plant/truth' in topics:
            truth = PlantTruth(sample=k, position=s['true_position'][k], pressure_p=s['true_pressure_p'][k],
                               pressure_n=s['true_pressure_n'][k], air_consumed=s['air_consumed'][k],
                               u_p_applied=s['u_p_applied'][k], u_n_applied=s['u_n_applied'][k])
            bag.add('/plant/truth', ns + 100_000, serialize_message(stamped(truth, ns)), ns)
        c = commands[k] if commands is not None else {
            'u_p': s['u_p'][k], 'u_n': s['u_n'][k], 'phase': int(s['phase'][k]), 'surface': s['surface'][k],
            'sigma_2': s['sigma_2'][k], 'saturated': bool(s['saturated'][k])}
        if '/actuator/command' in topics:
            bag.add(command_topic, ns + 400_000,
                    serialize_message(stamped(ValveCommand(sample=k, u_p=c['u_p'], u_n=c['u_n']), ns)), ns)
        if '/controller/status' in topics:
            status = ControllerStatus(sample=k, mode=ControllerStatus.MODE_SISO, phase=c['phase'],
                                      surface=c['surface'], sigma_2=c['sigma_2'], saturated=c['saturated'],
                                      compute_time=50e-6)
            bag.add(status_topic, ns + 450_000, serialize_message(stamped(status, ns)), ns)


def reference_msg(refs, j):
    r = refs[j]
    msg = Reference(sample=j, position=r.position, velocity=r.velocity, acceleration=r.acceleration,
                    jerk=r.jerk, pressure_p=r.pressure_p, pressure_p_rate=r.pressure_p_rate)
    return stamped(msg, T0 + j * 1_000_000)


# The runs are the paper's law (explicit): alpha scales its relay at every sample (the implicit
# law's input does not depend on alpha inside its band, so alpha would change little there).
PAPER_ARGS = [a for name, value in PAPER_LAW.items() for a in ('-p', f'{name}:={value}')]


def replay_offline(result, refs, alpha):
    """What a controller with ``alpha`` answers to the recorded states (open loop)."""
    table = load_gain_table(gains_path('default'))
    ctrl = SlidingModeController(ControllerParams(**{**PAPER_LAW, "alpha": alpha}), fit_nominal_model(PlantParams()), table)
    s = result.signals
    out = []

    class Meas:
        pass

    for k in range(len(s['t'])):
        m = Meas()
        m.position, m.velocity, m.pressure_p, m.pressure_n = (
            s['position'][k], s['velocity'][k], s['pressure_p'][k], s['pressure_n'][k])
        o = ctrl.update(s['t'][k], m, refs[k])  # the instant simulate gave the law
        out.append({'u_p': o.u_p, 'u_n': o.u_n, 'phase': o.phase, 'surface': o.surface,
                    'sigma_2': o.sigma_2, 'saturated': bool(o.saturated)})
    return out


@pytest.fixture(scope='module')
def run():
    table = load_gain_table(gains_path('default'))
    result = simulate(PlantParams(), ControllerParams(**PAPER_LAW), table, Trajectory(TrajectoryParams()),
                      duration=DURATION)
    return result, references(result)


@pytest.fixture(scope='module')
def original(run, tmp_path_factory):
    path = tmp_path_factory.mktemp('orig') / 'original.mcap'
    with BagWriter(path, settings={'mode': 'siso', 'alpha': '520', 'timing': 'lockstep'}) as bag:
        write_run(bag, *run)
    return path


# --- rclpy side of the tests --------------------------------------------------------------

@pytest.fixture(scope='module')
def node():
    context = rclpy.Context()
    rclpy.init(context=context)
    n = rclpy.create_node('test_bag_player', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(n)
    stop = threading.Event()

    def spin():
        while not stop.is_set() and context.ok():
            executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    yield n
    stop.set()
    thread.join(timeout=5)
    executor.shutdown()
    n.destroy_node()
    rclpy.shutdown(context=context)


class Inbox:
    """Raw subscriptions of the test node: (reception time, bytes) per topic."""

    def __init__(self, node, topics):
        self.node = node
        self.got = {t: [] for t in topics}
        self.subs = []
        for topic, (cls, profile) in topics.items():
            # A deep queue: the Python executor of this process may fall behind for a while.
            deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000, reliability=profile.reliability,
                              durability=profile.durability)
            # (time of reception by the middleware, s of system time; bytes)
            self.subs.append(node.create_subscription(
                cls, topic, lambda data, info, t=topic: self.got[t].append(
                    ((info['received_timestamp'] or time.time_ns()) / NS, data)), deep, raw=True))

    def close(self):
        for sub in self.subs:
            self.node.destroy_subscription(sub)


def player(bag, *params, log=None):
    args = [*PLAYER, '--ros-args', '-p', f'bag:={bag}', *params]
    return subprocess.Popen(args, env=dict(os.environ), stdout=log or subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)


def finish(proc, timeout=END_TIMEOUT):
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, (out or b'').decode(errors='replace')


def recorded(path, topic):
    """(log_time, data) of a topic of a bag, in log-time order."""
    from hosm_ros.bag.reader import iter_raw_messages
    return [(t, d) for t, _, _, d in iter_raw_messages(path, [topic])]


# --- pure functions ---------------------------------------------------------------------

def test_qos_from_recorded_offers():
    p = qos_from_offers('- history: keep_last\n  depth: 200\n  reliability: reliable\n  durability: transient_local\n')
    assert (p.history, p.depth, p.reliability, p.durability) == (
        HistoryPolicy.KEEP_LAST, 200, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
    p = qos_from_offers('- history: unknown\n  depth: 0\n  reliability: best_effort\n  durability: volatile\n')
    assert (p.history, p.depth, p.reliability) == (HistoryPolicy.KEEP_LAST, UNKNOWN_DEPTH,
                                                   ReliabilityPolicy.BEST_EFFORT)
    for text in ('', '[]', 'not: [yaml', '- 3'):
        p = qos_from_offers(text)
        assert (p.history, p.depth, p.reliability, p.durability) == (
            HistoryPolicy.KEEP_LAST, DEFAULT_DEPTH, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
    assert qos_from_offers('- history: keep_all\n  reliability: reliable\n').history == HistoryPolicy.KEEP_ALL


def test_remap_entries():
    assert parse_remap(['/a:=/b', 'c:=d/e'], {'/a', '/c'}) == {'/a': '/b', '/c': '/d/e'}
    from hosm_ros.core.errors import ParameterError
    for bad in (['/a'], ['/a:=/b:=/c'], ['/a:='], ['/x:=/y'], ['/a:=/b', '/a:=/c'], ['/a:=/z', '/c:=/z']):
        with pytest.raises(ParameterError, match='remap'):
            parse_remap(bad, {'/a', '/c'})


# --- the player ----------------------------------------------------------------------------

def test_plays_the_selected_topics_remapped_with_their_timing_and_clock(node, original):
    inbox = Inbox(node, {'/actuator/state': (ActuatorState, qos.STATE),
                         '/old/reference': (Reference, qos.REFERENCE),
                         '/actuator/command': (ValveCommand, qos.COMMAND),
                         '/clock': (Clock, QoSProfile(depth=1000))})
    rate = 2.0
    try:
        proc = player(original, '-p', f'rate:={rate}', '-p', 'topics:=[/actuator/state, /reference]',
                      '-p', "remap:=['/reference:=/old/reference']", '-p', 'wait_for_subscribers:=1',
                      '-p', 'delay:=0.3')
        rc, log = finish(proc)
        time.sleep(0.3)
    finally:
        inbox.close()
    assert rc == 0, log
    got = inbox.got
    states, refs = recorded(original, '/actuator/state'), recorded(original, '/reference')
    assert [d for _, d in got['/actuator/state']] == [d for _, d in states]  # same bytes, same order
    assert [d for _, d in got['/old/reference']] == [d for _, d in refs]
    assert got['/actuator/command'] == []  # not selected
    # timing: the arrival spacing is the recorded spacing / rate. Never faster in all; over
    # windows of 100 messages (50 ms here: the middleware delivers in bursts of a few ms),
    # the typical (median) window as scheduled. A stall of the machine (seconds, seen on a
    # loaded host) lengthens the windows it falls in and the total, not the median.
    arrivals = np.array([t for t, _ in got['/actuator/state']])
    logged = np.array([t for t, _ in states]) / NS
    span = (logged[-1] - logged[0]) / rate
    assert arrivals[-1] - arrivals[0] > span * 0.9
    ratio = (arrivals[100:] - arrivals[:-100]) / ((logged[100:] - logged[:-100]) / rate)
    assert np.median(ratio) == pytest.approx(1.0, rel=0.2), np.percentile(ratio, [5, 50, 95])
    # /clock: the log times of the messages, never backwards, ending at the last one
    clock = [rclpy.serialization.deserialize_message(d, Clock).clock for _, d in got['/clock']]
    clock_ns = [c.sec * NS + c.nanosec for c in clock]
    assert clock_ns == sorted(clock_ns) and clock_ns[-1] == max(states[-1][0], refs[-1][0])
    # (keep last 1: a value may be overwritten before it is delivered, the last one never is)
    assert len(set(t for t, _ in states) & set(clock_ns)) >= 0.8 * len(states)
    assert re.search(r'played 1 pass\(es\): /actuator/state: 1001, /reference -> /old/reference: 1001', log), log


def test_start_offset_skips_the_beginning(node, original):
    inbox = Inbox(node, {'/actuator/state': (ActuatorState, qos.STATE)})
    try:
        rc, log = finish(player(original, '-p', 'rate:=4.0', '-p', 'start_offset:=0.5',
                                '-p', 'topics:=[/actuator/state]', '-p', 'wait_for_subscribers:=1',
                                '-p', 'delay:=0.3'))
        time.sleep(0.3)
    finally:
        inbox.close()
    assert rc == 0, log
    samples = [rclpy.serialization.deserialize_message(d, ActuatorState).sample
               for _, d in inbox.got['/actuator/state']]
    # the bag starts with the references' look-ahead at T0; states are logged 0.1 ms later
    assert samples == list(range(500, 1001))


def test_loop_plays_again_until_stopped_and_qos_is_the_recorded_one(node, run, tmp_path):
    result, refs = run
    path = tmp_path / 'short.mcap'
    short = simulate(PlantParams(), ControllerParams(), load_gain_table(gains_path('default')),
                     Trajectory(TrajectoryParams()), duration=0.2)
    with BagWriter(path) as bag:
        write_run(bag, short, refs[:201])
    inbox = Inbox(node, {'/actuator/state': (ActuatorState, qos.STATE),
                         '/reference': (Reference, qos.REFERENCE),
                         '/actuator/command': (ValveCommand, QoSProfile(
                             depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))})
    try:
        proc = player(path, '-p', 'loop:=true', '-p', 'topics:=[/actuator/state, /actuator/command, /reference]',
                      '-p', 'wait_for_subscribers:=1', '-p', 'delay:=0.3')
        deadline = time.monotonic() + END_TIMEOUT
        while len(inbox.got['/actuator/state']) < 3 * 201 and time.monotonic() < deadline:
            assert proc.poll() is None, finish(proc)[1]
            time.sleep(0.05)
        offered = {t: node.get_publishers_info_by_topic(t)[0].qos_profile
                   for t in ('/actuator/state', '/actuator/command', '/reference')}
        proc.send_signal(signal.SIGINT)
        rc, log = finish(proc, timeout=20)
    finally:
        inbox.close()
    assert rc == 0, log
    samples = [rclpy.serialization.deserialize_message(d, ActuatorState).sample
               for _, d in inbox.got['/actuator/state']]
    assert samples[:3 * 201] == list(range(201)) * 3
    assert re.search(r'played \d+ pass\(es\)', log) and 'stopped by SIGINT' in log, log
    assert offered['/actuator/command'].reliability == ReliabilityPolicy.BEST_EFFORT
    assert offered['/actuator/state'].reliability == ReliabilityPolicy.RELIABLE
    assert offered['/reference'].durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert offered['/actuator/state'].durability == DurabilityPolicy.VOLATILE


def test_plays_a_bag_directory(node, run, tmp_path):
    path = tmp_path / 'split'
    with BagDirectoryWriter(path, max_bag_size=100_000) as bag:
        write_run(bag, *run, topics={t: TYPES[t] for t in ('/actuator/state', '/actuator/command')})
    assert len(bag.files) >= 2
    inbox = Inbox(node, {'/actuator/state': (ActuatorState, qos.STATE)})
    try:
        rc, log = finish(player(path, '-p', 'rate:=4.0', '-p', 'wait_for_subscribers:=1',
                                '-p', 'topics:=[/actuator/state]', '-p', 'delay:=0.3',
                                '-p', 'publish_clock:=false'))
        time.sleep(0.3)
    finally:
        inbox.close()
    assert rc == 0, log
    samples = [rclpy.serialization.deserialize_message(d, ActuatorState).sample
               for _, d in inbox.got['/actuator/state']]
    assert samples == list(range(1001))


@pytest.mark.parametrize('params, name', [
    (['-p', 'rate:=0.0'], 'rate'),
    (['-p', 'rate:=-1.0'], 'rate'),
    (['-p', 'bag:=/nonexistent/run.mcap'], 'bag'),
    (['-p', 'bag:={tmp}'], 'bag'),  # a directory without metadata.yaml
    (['-p', 'remap:=[/reference]'], 'remap'),
    (['-p', "remap:=['/nope:=/x']"], 'remap'),
    (['-p', 'topics:=[/nope]'], 'topics'),
    (['-p', 'start_offset:=100.0'], 'start_offset'),
])
def test_bad_parameters_exit_2_naming_them(original, tmp_path, params, name):
    params = [p.replace('{tmp}', str(tmp_path)) for p in params]
    result = subprocess.run([*PLAYER, '--ros-args', '-p', f'bag:={original}', *params],
                            env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert re.search(rf'invalid parameter {name}: ', result.stderr), result.stderr


def test_valve_commands_are_played_only_when_named(node, original):
    # A driver listening on /actuator/command would apply the recorded run's voltages: by
    # default the player leaves that topic out (and says so); named in topics, it plays it.
    args = ['-p', 'wait_for_subscribers:=1', '-p', 'wait_timeout:=0.5']
    default = subprocess.run([*PLAYER, '--ros-args', '-p', f'bag:={original}', *args],
                             env=dict(os.environ), capture_output=True, text=True, timeout=60)
    log = default.stdout + default.stderr
    assert 'not played: /actuator/command (hosm_ros_msgs/msg/ValveCommand' in log, log
    played = {line.split(': ')[1] for line in log.splitlines() if ' messages (' in line}
    assert played == {'/actuator/state', '/reference', '/controller/status', '/plant/truth'}, log
    named = subprocess.run([*PLAYER, '--ros-args', '-p', f'bag:={original}', *args,
                            '-p', 'topics:=[/actuator/command]'],
                           env=dict(os.environ), capture_output=True, text=True, timeout=60)
    log = named.stdout + named.stderr
    assert 'not played' not in log and '/actuator/command: hosm_ros_msgs/msg/ValveCommand' in log, log


def test_no_subscriber_within_the_timeout_exits_1(original):
    result = subprocess.run([*PLAYER, '--ros-args', '-p', f'bag:={original}', '-p', 'wait_for_subscribers:=3',
                             '-p', 'wait_timeout:=0.5', '-p', 'topics:=[/plant/truth]'],
                            env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert result.returncode == 1, result.stdout + result.stderr
    assert 'no 3 subscriber(s) on /plant/truth' in result.stderr


# --- the comparison, off-line -----------------------------------------------------------------

@pytest.fixture(scope='module')
def replays(run, tmp_path_factory):
    """Off-line replays of the original's states: same tuning, and alpha = 400."""
    result, refs = run
    d = tmp_path_factory.mktemp('replays')
    out = {}
    for alpha in (520.0, 400.0):
        path = d / f'replay_{alpha:.0f}'
        with BagDirectoryWriter(path, settings={'mode': 'siso', 'alpha': f'{alpha:.0f}'}) as bag:
            write_run(bag, result, refs, commands=replay_offline(result, refs, alpha),
                      command_topic='/replay/command', status_topic='/replay/status',
                      topics={t: TYPES[t] for t in ('/actuator/state', '/reference', '/actuator/command',
                                                     '/controller/status')})
        out[alpha] = path
    return out


def test_replay_with_the_same_tuning_gives_the_same_commands(original, replays):
    c = compare_bags(original, replays[520.0])
    assert c.command_topics == ('/actuator/command', '/replay/command')
    assert c.status_topics == ('/controller/status', '/replay/status')
    assert c.matched == c.samples_original == c.samples_replayed == 1001
    assert c.max_abs_du_p_v == 0.0 and c.max_abs_du_n_v == 0.0
    assert c.corr_u_p == pytest.approx(1.0) and c.corr_u_n == pytest.approx(1.0)
    assert c.chattering_original_v == c.chattering_replayed_v
    assert c.surface_rms_original == c.surface_rms_replayed


def test_replay_with_another_alpha(run, original, replays):
    result, _ = run
    s = result.signals
    c = compare_bags(original, replays[400.0])
    offline = replay_offline(*run, 400.0)
    u_p = np.array([o['u_p'] for o in offline])
    u_n = np.array([o['u_n'] for o in offline])
    du_p, du_n = u_p - s['u_p'], u_n - s['u_n']
    assert c.matched == 1001
    assert c.mean_abs_du_p_v == pytest.approx(np.mean(np.abs(du_p)), rel=1e-12) and c.mean_abs_du_p_v > 0.1
    assert c.max_abs_du_n_v == pytest.approx(np.max(np.abs(du_n)), rel=1e-12)
    assert c.corr_u_p == pytest.approx(np.corrcoef(u_p, s['u_p'])[0, 1], rel=1e-9)
    assert c.chattering_original_v == pytest.approx(analyze_bag(original).metrics.chattering_v, rel=1e-12)
    assert c.chattering_replayed_v == pytest.approx(
        np.mean((np.abs(np.diff(u_p)) + np.abs(np.diff(u_n))) / 2), rel=1e-12)
    assert c.saturated_original == pytest.approx(np.mean(s['saturated']))
    assert c.saturated_replayed == pytest.approx(np.mean([o['saturated'] for o in offline]))
    # Open loop: the surface depends on the recorded states only, not on alpha.
    assert c.surface_rms_replayed == c.surface_rms_original
    phases = np.array([o['phase'] for o in offline])
    assert c.phases_replayed['holding'] == pytest.approx(np.mean(phases == 2))
    assert sum(c.phases_replayed.values()) == pytest.approx(1.0) and c.faults_replayed == 0
    assert c.settings_original['alpha'] == 520 and c.settings_replayed['alpha'] == 400


def test_cli_compare_prints_the_table_and_plots(original, replays, tmp_path):
    figs = tmp_path / 'figs'
    result = subprocess.run([PY, '-m', 'hosm_ros.cli.analyze', '--compare', str(original), str(replays[400.0]),
                             '--plot', str(figs)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    out = result.stdout
    assert 'samples:  1001 original, 1001 replayed, 1001 in both' in out
    assert re.search(r'alpha\s+520\s+400', out), out
    for label in ('mean |du| (V)', 'max |du| (V)', 'correlation', 'chattering (V)', 'saturated (%)',
                  'surface RMS (m/s^2)', 'replayed controller (/replay/status): reaching'):
        assert label in out, out
    assert sorted(p.name for p in figs.iterdir()) == ['compare_difference.png', 'compare_inputs.png',
                                                      'compare_surface.png']
    js = subprocess.run([PY, '-m', 'hosm_ros.cli.analyze', '--compare', str(original), str(replays[400.0]),
                         '--json'], capture_output=True, text=True, timeout=120)
    data = json.loads(js.stdout)
    assert data['matched'] == 1001 and data['command_topics'] == ['/actuator/command', '/replay/command']
    bad = subprocess.run([PY, '-m', 'hosm_ros.cli.analyze', '--compare', str(original), str(tmp_path / 'none')],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and 'no such file' in bad.stderr and 'Traceback' not in bad.stderr


def test_a_bag_directory_is_analysed_like_its_single_file(run, original, tmp_path):
    path = tmp_path / 'as_dir'
    with BagDirectoryWriter(path, settings={'mode': 'siso', 'alpha': '520', 'timing': 'lockstep'},
                            max_bag_size=150_000) as bag:
        write_run(bag, *run)
    assert len(bag.files) >= 3
    a, b = analyze_bag(original), analyze_bag(path)
    same = lambda x, y: json.dumps(x, sort_keys=True) == json.dumps(y, sort_keys=True)  # NaN == NaN
    assert same(a.metrics.to_dict(), b.metrics.to_dict()) and same(a.loop.to_dict(), b.loop.to_dict())
    assert a.topics == b.topics and a.settings == b.settings and b.complete and not b.warnings


# --- end to end: player -> controller (another tuning) -> recorder -> compare ---------------------

def test_replay_through_a_controller_with_another_tuning(original, replays, tmp_path):
    """Lock-step replay (each state waits for its answer): the controller node's commands
    are those of the control law run off-line on the same states, to the last bit."""
    env = dict(os.environ)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    replay = tmp_path / 'replay.mcap'
    logs = {name: open(tmp_path / f'{name}.log', 'wb') for name in ('controller', 'recorder', 'player')}

    def start(name, argv):
        return subprocess.Popen(argv, env=env, stdout=logs[name], stderr=subprocess.STDOUT,
                                start_new_session=True)

    def text(name):
        if not logs[name].closed:
            logs[name].flush()
        return (tmp_path / f'{name}.log').read_text(errors='replace')

    procs = {}
    try:
        procs['controller'] = start('controller', [
            PY, '-m', 'hosm_ros.entry', 'controller', '--ros-args', *PAPER_ARGS, '-p', 'alpha:=400.0',
            '-p', 'use_sim_time:=true',
            '-r', 'actuator/command:=replay/command', '-r', 'controller/status:=replay/status'])
        procs['recorder'] = start('recorder', [
            PY, '-m', 'hosm_ros.entry', 'bag_recorder', '--ros-args', '-p', f'path:={replay}',
            '-p', 'use_sim_time:=true', '-p', 'queue_depth:=10000',
            '-p', 'topics:=[/replay/command, /replay/status, /actuator/state, /reference]',
            '-p', "settings:='{\"mode\": \"siso\", \"alpha\": 400, \"replay_of\": \"original.mcap\"}'"])
        # State and reference: the controller and the recorder subscribe (2 each).
        procs['player'] = start('player', [
            *PLAYER, '--ros-args', '-p', f'bag:={original}', '-p', 'rate:=2.0',
            '-p', 'topics:=[/actuator/state, /reference]', '-p', 'wait_for_subscribers:=2',
            '-p', 'wait_timeout:=60.0', '-p', 'delay:=1.0', '-p', 'lockstep_topic:=/replay/command'])
        assert procs['player'].wait(timeout=120) == 0, text('player')
        time.sleep(1.5)  # the last commands reach the recorder
        for name in ('controller', 'recorder'):
            procs[name].send_signal(signal.SIGINT)
        assert procs['recorder'].wait(timeout=30) == 0, text('recorder')
        procs['controller'].wait(timeout=30)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in logs.values():
            f.close()
    c = compare_bags(original, replay)
    print(f'replay: matched {c.matched} of {c.samples_original}; mean |du_p| {c.mean_abs_du_p_v:.3f} V, '
          f'corr {c.corr_u_p:.4f}; chattering {c.chattering_original_v:.2f} -> {c.chattering_replayed_v:.2f} V; '
          f'saturated {c.saturated_original:.3f} -> {c.saturated_replayed:.3f}')
    assert c.command_topics == ('/actuator/command', '/replay/command'), c
    assert c.matched == c.samples_original == c.samples_replayed == 1001, (c, text('controller'))
    assert c.faults_replayed == 0  # every state found its reference
    assert c.mean_abs_du_p_v > 0.1 and c.corr_u_p > 0.9
    assert c.settings_replayed['alpha'] == 400
    offline = compare_bags(original, replays[400.0])
    for key in ('u_p_replayed', 'u_n_replayed', 'surface_replayed'):
        assert np.array_equal(c.signals[key], offline.signals[key]), key
    assert 'lock-step: waited' in text('player') and '0 timeout(s)' in text('player'), text('player')
    # the replayed bag is on the recording's time (sim time from the player's /clock)
    log_times = [t for t, _ in recorded(replay, '/replay/command')]
    assert T0 <= log_times[0] and log_times[-1] <= T0 + 2 * NS
    # and the CLI says it
    cli = subprocess.run([PY, '-m', 'hosm_ros.cli.analyze', '--compare', str(original), str(replay)],
                         capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0 and 'replayed controller (/replay/status)' in cli.stdout, cli.stdout + cli.stderr
