"""The ``bag_recorder`` node as a process, fed by real publishers in this test process
(one case runs it in a process of its own making: its stop's drain).

Each recorder runs as ``.venv/bin/bag_recorder`` with the environment conftest.py set
(LOCALHOST discovery, a domain of this run). The test publishes only after the
recorder's subscription has matched (``get_subscription_count() > 0``), so every
count must be exact.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hosm_ros_msgs.msg import ActuatorState, ValveCommand
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock

from hosm_ros import qos
from hosm_ros.bag import BagReadError, read_bag, read_metadata, sample_from_cdr, signals_from_bag
from recording import MATCH_TIMEOUT, RECORDER, STOP_TIMEOUT, Recorder
from messages import stamped

PERIOD = 0.001  # s, 1 kHz
SETTINGS = {'mode': 'siso', 'mass': 32, 'note': 'bench 1'}


def publish_at_1khz(samples, tick):
    """Call ``tick(k)`` for each k, paced at 1 kHz on the wall clock."""
    start = time.perf_counter()
    for i, k in enumerate(samples):
        delay = start + i * PERIOD - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        tick(k)


def stamped_now(cls, k, **fields):
    """A ``cls`` message with ``sample`` k, stamped now (system clock)."""
    return stamped(cls(sample=k, **fields), time.time_ns())


def read_with_mcap(path):
    out = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message, decoded))
    return summary, out


# --- a recording, start to end -----------------------------------------------------

@pytest.fixture(scope='module')
def recording(node, tmp_path_factory):
    """2 s of state and command at 1 kHz, 5 state samples left out, one diagnostics message."""
    tmp = tmp_path_factory.mktemp('rec')
    env = dict(os.environ)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    recorder = Recorder(tmp, '-p', f"settings:='{json.dumps(SETTINGS)}'")
    state_pub = node.create_publisher(ActuatorState, '/actuator/state', qos.STATE)
    command_pub = node.create_publisher(ValveCommand, '/actuator/command', qos.COMMAND)
    diag_pub = node.create_publisher(DiagnosticArray, '/diagnostics', QoSProfile(depth=10))
    try:
        recorder.wait_matched([state_pub, command_pub, diag_pub])
        hole = set(range(1000, 1005))
        sent_states, sent_commands = [], []

        def tick(k):  # state k, then the command answering it
            if k not in hole:
                sent_states.append(stamped_now(ActuatorState, k, position=k * 1e-4,
                                           pressure_p=3e5 + k))
                state_pub.publish(sent_states[-1])
            sent_commands.append(stamped_now(ValveCommand, k, u_p=k * 1e-3, u_n=-k * 1e-3))
            command_pub.publish(sent_commands[-1])

        publish_at_1khz(range(2000), tick)
        diag = DiagnosticArray(status=[DiagnosticStatus(
            level=DiagnosticStatus.WARN, name='bag_recorder test', message='hello',
            hardware_id='bench', values=[KeyValue(key='run', value='1')])])
        diag_pub.publish(diag)
        hashes = {t: str(node.get_publishers_info_by_topic(t)[0].topic_type_hash)
                  for t in ('/actuator/state', '/actuator/command', '/diagnostics')}
        time.sleep(0.5)  # let the last messages arrive
        rc = recorder.stop(signal.SIGINT)
    finally:
        recorder.stop(signal.SIGKILL, timeout=5)
        for p in (state_pub, command_pub, diag_pub):
            node.destroy_publisher(p)
    return dict(rc=rc, path=recorder.path, log=recorder.log, states=sent_states,
                commands=sent_commands, diag=diag, hole=hole, hashes=hashes)


def own_reports(recording) -> int:
    """/diagnostics messages of the recorder itself (once a second: at least one in 2 s)."""
    _, got = read_with_mcap(recording['path'])
    own = [d for _, d in got['/diagnostics'] if d.status[0].name == 'bag_recorder: recording']
    assert own
    return len(own)


def test_sigint_ends_with_status_0_and_a_valid_file(recording):
    assert recording['rc'] == 0, recording['log']
    summary, _ = read_with_mcap(recording['path'])
    assert summary is not None and summary.statistics is not None


def test_every_message_published_is_recorded_once_in_order(recording):
    summary, got = read_with_mcap(recording['path'])
    states = [d for _, d in got['/actuator/state']]
    commands = [d for _, d in got['/actuator/command']]
    assert [m.sample for m in states] == [m.sample for m in recording['states']]
    assert len(states) == 1995
    assert sorted(m.sample for m in commands) == list(range(2000))
    assert [(m.position, m.pressure_p) for m in states] == [
        (m.position, m.pressure_p) for m in recording['states']]
    ours = [d for _, d in got['/diagnostics'] if d.status[0].name != 'bag_recorder: recording']
    assert len(ours) == 1
    status = ours[0].status[0]
    assert (status.level, status.name, status.values[0].value) == (1, 'bag_recorder test', '1')
    counts = {summary.channels[c].topic: n
              for c, n in summary.statistics.channel_message_counts.items()}
    assert counts == {'/actuator/state': 1995, '/actuator/command': 2000, '/diagnostics': 1 + own_reports(recording)}


def test_times_are_reception_and_source(recording):
    _, got = read_with_mcap(recording['path'])
    for message, decoded in got['/actuator/state']:
        stamp = decoded.header.stamp.sec * 1_000_000_000 + decoded.header.stamp.nanosec
        # header stamp (before publish) <= source time <= receive time, all system clock
        assert 0 <= message.publish_time - stamp < 1_000_000_000
        assert 0 <= message.log_time - message.publish_time < 1_000_000_000


def test_rosbags_reads_the_recording(recording):
    with AnyReader([recording['path']]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {'/actuator/state': 1995, '/actuator/command': 2000,
                          '/diagnostics': 1 + own_reports(recording)}
        conn = [c for c in reader.connections if c.topic == '/actuator/command']
        samples = [reader.deserialize(raw, c.msgtype).sample
                   for c, _, raw in reader.messages(connections=conn)]
    assert sorted(samples) == list(range(2000))


def test_channels_carry_the_publishers_qos_and_type_hash(recording):
    with open(recording['path'], 'rb') as f:
        summary = make_reader(f).get_summary()
    channels = {c.topic: c for c in summary.channels.values()}
    for topic, expected_qos in (('/actuator/state', qos.STATE), ('/actuator/command', qos.COMMAND)):
        offers = yaml.safe_load(channels[topic].metadata['offered_qos_profiles'])
        assert len(offers) == 1
        assert offers[0]['reliability'] == expected_qos.reliability.short_key == 'reliable'
        assert offers[0]['durability'] == expected_qos.durability.short_key
        assert set(offers[0]) == {'history', 'depth', 'reliability', 'durability', 'deadline',
                                  'lifespan', 'liveliness', 'liveliness_lease_duration',
                                  'avoid_ros_namespace_conventions'}
    for topic, type_hash in recording['hashes'].items():
        assert channels[topic].metadata['topic_type_hash'] == type_hash
        assert type_hash.startswith('RIHS01_')


def test_settings_and_counts_are_stored_as_metadata(recording):
    meta = read_metadata(recording['path'])
    assert meta['hosm_ros'] == {'mode': 'siso', 'mass': '32', 'note': 'bench 1'}
    counts = {t: json.loads(v) for t, v in meta['hosm_ros_recording'].items() if t.startswith('/')}
    assert counts['/actuator/state']['messages'] == 1995
    assert counts['/actuator/state']['missed_gaps'] == len(recording['hole'])
    assert counts['/actuator/command']['missed_gaps'] == 0
    assert counts['/diagnostics']['missed_gaps'] is None  # no sample field to count gaps on
    assert meta['hosm_ros_recording']['stop'] == 'SIGINT'
    info = yaml.safe_load(meta['rosbag2']['serialized_metadata'])['rosbag2_bagfile_information']
    assert info['message_count'] == 1995 + 2000 + 1 + own_reports(recording)


def test_summary_line_per_topic_in_the_log(recording):
    log = recording['log']
    assert re.search(r'/actuator/state: 1995 messages, 5 missed \(gaps\), 0 lost \(QoS\)', log), log
    assert re.search(r'/actuator/command: 2000 messages, 0 missed \(gaps\), 0 lost \(QoS\)', log), log
    diagnostics = rf'/diagnostics: {1 + own_reports(recording)} messages, n/a missed \(gaps\), 0 lost \(QoS\)'
    assert re.search(diagnostics, log), log
    assert re.search(r'/clock: 0 messages, not subscribed', log), log
    assert 'Failed to publish log message' not in log


def test_signals_from_the_recording(recording):
    s = signals_from_bag(recording['path'])
    assert s['missing_commands'] == 0  # the 5 left-out states have no state to drop
    assert len(s['t']) == 1995 and 1000 not in s['sample']
    assert s['u_p'].tolist() == [k * 1e-3 for k in s['sample']]


# --- other ends ----------------------------------------------------------------------

def test_sigterm_closes_the_file_and_best_effort_clock_is_matched(node, tmp_path):
    recorder = Recorder(tmp_path, '-p', 'topics:=[/actuator/state, /clock]')
    pub = node.create_publisher(ActuatorState, '/actuator/state', qos.STATE)
    # What simulators usually offer on /clock: a reliable request would never match it.
    clock_pub = node.create_publisher(Clock, '/clock', QoSProfile(
        depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    try:
        recorder.wait_matched([pub, clock_pub])
        publish_at_1khz(range(300), lambda k: pub.publish(stamped_now(ActuatorState, k)))
        for k in range(50):
            clock_pub.publish(Clock(clock=Time(sec=k)))
            time.sleep(0.01)
        time.sleep(0.3)
        rc = recorder.stop(signal.SIGTERM)
    finally:
        recorder.stop(signal.SIGKILL, timeout=5)
        node.destroy_publisher(pub)
        node.destroy_publisher(clock_pub)
    assert rc == 0, recorder.log
    with open(recorder.path, 'rb') as f:
        summary = make_reader(f).get_summary()
    counts = {summary.channels[c].topic: n
              for c, n in summary.statistics.channel_message_counts.items()}
    assert counts == {'/actuator/state': 300, '/clock': 50}
    clock = [c for c in summary.channels.values() if c.topic == '/clock'][0]
    assert yaml.safe_load(clock.metadata['offered_qos_profiles'])[0]['reliability'] == 'best_effort'
    assert '/clock: recording rosgraph_msgs/msg/Clock (best_effort' in recorder.log
    assert read_metadata(recorder.path)['hosm_ros_recording']['stop'] == 'SIGTERM'
    assert '/actuator/state: 300 messages, 0 missed (gaps)' in recorder.log


@pytest.mark.parametrize('topics', ['[/actuator/state, /clock]', '[/actuator/state]'],
                         ids=['clock recorded', 'clock not recorded'])
def test_on_sim_time_a_message_is_logged_at_the_last_clock_received_before_it(node, tmp_path, topics):
    """Log time on sim time: the /clock value in force when the message arrived (batched
    takes must not change it), whether /clock is recorded or only listened to."""
    recorder = Recorder(tmp_path, '-p', 'use_sim_time:=true', '-p', f'topics:={topics}')
    pub = node.create_publisher(ActuatorState, '/actuator/state', qos.STATE)
    clock_pub = node.create_publisher(Clock, '/clock', qos.CLOCK)
    try:
        recorder.wait_matched([pub])
        deadline = time.monotonic() + MATCH_TIMEOUT
        while clock_pub.get_subscription_count() < 2:  # the node's TimeSource and the recorder's
            assert time.monotonic() < deadline, recorder.log
            time.sleep(0.05)

        def tick(k):
            if k % 3 == 0:  # a clock every third sample: the others are logged at the last one
                clock_pub.publish(Clock(clock=Time(nanosec=k * 1_000_000)))
            pub.publish(stamped(ActuatorState(sample=k), k * 1_000_000))
        publish_at_1khz(range(300), tick)
        time.sleep(0.3)
        rc = recorder.stop()
    finally:
        recorder.stop(signal.SIGKILL, timeout=5)
        node.destroy_publisher(pub)
        node.destroy_publisher(clock_pub)
    assert rc == 0, recorder.log
    with open(recorder.path, 'rb') as f:
        logged = [(sample_from_cdr(m.data), m.log_time) for _, c, m in make_reader(f).iter_messages()
                  if c.topic == '/actuator/state']
    assert len(logged) == 300, recorder.log
    assert logged == [(k, (k - k % 3) * 1_000_000) for k in range(300)]


def test_exception_in_a_callback_still_leaves_a_valid_file(node, tmp_path):
    """A callback that raises ends the process (status 1) with the file closed."""
    path = tmp_path / 'crash.mcap'
    boom = ('import sys, hosm_ros.nodes.bag_recorder as r\n'
            'def broken(data):\n'
            '    raise RuntimeError("boom in callback")\n'
            'r.sample_from_cdr = broken\n'
            f'sys.exit(r.main(["bag_recorder", "--ros-args", "-p", "path:={path}",'
            ' "-p", "topics:=[/actuator/state]"]))\n')
    log = open(tmp_path / 'crash.log', 'wb')
    proc = subprocess.Popen([sys.executable, '-c', boom], env=dict(os.environ), stdout=log,
                            stderr=subprocess.STDOUT)
    pub = node.create_publisher(ActuatorState, '/actuator/state', qos.STATE)
    try:
        deadline = time.monotonic() + MATCH_TIMEOUT
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        pub.publish(stamped_now(ActuatorState, 7))
        rc = proc.wait(timeout=STOP_TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
        node.destroy_publisher(pub)
    text = (tmp_path / 'crash.log').read_text()
    assert rc == 1 and 'boom in callback' in text, text
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == 1  # written before the counter raised
    assert read_metadata(path)['hosm_ros_recording']['stop'] == 'exception'


QUEUED_AT_STOP = 900  # more than one drain takes (DRAIN_MAX), less than the queue keeps (queue_depth)
DRAIN_STUB = """
import sys, time
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from hosm_ros_msgs.msg import ActuatorState
from hosm_ros.nodes import bag_recorder as r
from hosm_ros.nodes.spinning import bounded_teardown

rclpy.init(args=["--ros-args", "-p", "path:={path}", "-p", "topics:=[/drain/state]"])
publisher = rclpy.create_node("drain_publisher")
# a history for all of them: nothing relies on the in-process delivery at the publish
pub = publisher.create_publisher(ActuatorState, "/drain/state",
                                 QoSProfile(depth={n}, reliability=ReliabilityPolicy.RELIABLE))
recorder = r.BagRecorder()
executor = SingleThreadedExecutor()
executor.add_node(recorder)
deadline = time.monotonic() + 20
while not (pub.get_subscription_count() and recorder.count_publishers("/drain/state")) \\
        or "/drain/state" not in recorder._stats:
    assert time.monotonic() < deadline, "the recorder did not subscribe"
    executor.spin_once(timeout_sec=0.05)
time.sleep(0.5)  # the match both ways
for k in range({n}):
    pub.publish(ActuatorState(sample=k))
time.sleep(0.5)  # in the recorder's queue (this process: delivered at the publish)
r.spin_batched(executor, recorder, ["SIGINT"])  # stopped before its first wait
recorder.close()
with bounded_teardown():
    recorder.destroy_node()
    publisher.destroy_node()
    rclpy.try_shutdown()
"""


def test_a_stop_records_every_message_already_queued(tmp_path):
    """At a stop the recorder empties its queues, not one drain's worth: a recorder behind
    the loop holds up to ``queue_depth`` messages per topic that the middleware delivered
    before the stop (one drain took :data:`~hosm_ros.nodes.bag_recorder.DRAIN_MAX`, 500,
    and lost the rest). Counted back with the mcap library."""
    from hosm_ros.nodes.bag_recorder import DRAIN_MAX, SPECS
    path = tmp_path / 'drain.mcap'
    assert DRAIN_MAX < QUEUED_AT_STOP < next(spec.default for spec in SPECS if spec.name == 'queue_depth')
    done = subprocess.run([sys.executable, '-c', DRAIN_STUB.format(path=path, n=QUEUED_AT_STOP)],
                          env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    _, messages = read_with_mcap(path)
    samples = [decoded.sample for _, decoded in messages['/drain/state']]
    assert samples == list(range(QUEUED_AT_STOP)), (len(samples), samples[:3], samples[-3:])


def test_sigkill_leaves_the_closed_chunks_readable(node, tmp_path):
    recorder = Recorder(tmp_path, '-p', 'topics:=[/actuator/state]')
    pub = node.create_publisher(ActuatorState, '/actuator/state', qos.STATE)
    try:
        recorder.wait_matched([pub])
        publish_at_1khz(range(1200), lambda k: pub.publish(stamped_now(ActuatorState, k)))
        time.sleep(0.3)
        recorder.proc.kill()
        recorder.proc.wait(timeout=10)
    finally:
        recorder.stop(signal.SIGKILL, timeout=5)
        node.destroy_publisher(pub)
    with pytest.raises(BagReadError):
        read_bag(recorder.path)
    samples = []
    with open(recorder.path, 'rb') as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Message):
                    samples.append(sample_from_cdr(record.data))
        except Exception:  # the chunk open at the kill is cut short
            pass
    # Chunks close at 32 KiB (~330 of these messages) or 1 s: only the open one is lost.
    assert len(samples) >= 800 and samples == list(range(len(samples)))
    recovered = read_bag(recorder.path, recover=True)['/actuator/state']
    assert [m.sample for m in recovered] == samples


@pytest.mark.parametrize('args, name, why', [
    (['-p', 'queue_depth:=0'], 'queue_depth', ''),
    # A folder that cannot be created, even by root (sysfs refuses mkdir).
    (['-p', 'path:=/sys/hosm_nope/x.mcap'], 'path', 'cannot create folder /sys/hosm_nope: Operation not permitted'),
    (['-p', 'path:=FILE/x.mcap'], 'path', 'is a file, not a folder'),
    (['-p', 'path:=FILE/deeper/x.mcap'], 'path', 'is a file, not a folder'),
    # Unwritable even for root (these machines run as root: a chmod would not stop it).
    (['-p', 'path:=/sys/x.mcap'], 'path', 'Permission denied'),
    (['-p', "settings:='[1, 2]'"], 'settings', ''),
    (['-p', "cpu_affinity:='99999'"], 'cpu_affinity', 'this process'),  # checked before the bag is created
])
def test_bad_parameter_exits_2_naming_it(tmp_path, args, name, why):
    (tmp_path / 'afile').write_text('')
    args = [a.replace('FILE', str(tmp_path / 'afile')) for a in args]
    result = subprocess.run([str(RECORDER), '--ros-args', '-p', f'path:={tmp_path}/y.mcap', *args],
                            env=dict(os.environ), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert re.search(rf'invalid parameter {name}: ', result.stderr), result.stderr
    assert why in result.stderr
    assert not (tmp_path / 'y.mcap').exists()


def _record_until_file(cwd, args, expect, env, wrapper=None):
    """Start a recorder in ``cwd`` with ``args``, wait for ``expect`` (a glob under cwd) to
    appear, stop it with SIGINT; return (exit status, log, the file)."""
    cmd = [str(RECORDER)] if wrapper is None else [sys.executable, '-c', wrapper]
    proc = subprocess.Popen([*cmd, '--ros-args', *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + MATCH_TIMEOUT
        while not list(cwd.glob(expect)) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=STOP_TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    found = sorted(cwd.glob(expect))
    return proc.returncode, out, found


def _complete(path):
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    return summary is not None and summary.statistics is not None


def test_the_output_folder_is_created(tmp_path):
    rc, log, found = _record_until_file(tmp_path, ['-p', 'path:=new/deeper/run1.mcap'],
                                        'new/deeper/run1.mcap', dict(os.environ))
    assert rc == 0, log
    assert found == [tmp_path / 'new' / 'deeper' / 'run1.mcap'] and _complete(found[0]), log


def test_without_path_it_records_to_bags_run_time(tmp_path):
    """As rosbag2 records to a time-stamped default: bags/run-YYYYmmdd-HHMMSS.mcap, in the
    working directory, its folder created."""
    before = time.strftime('%Y%m%d-%H%M%S')
    rc, log, found = _record_until_file(tmp_path, ['-p', 'topics:=[/actuator/state]'],
                                        'bags/*.mcap', dict(os.environ))
    after = time.strftime('%Y%m%d-%H%M%S')
    assert rc == 0, log
    assert len(found) == 1, (found, log)
    match = re.fullmatch(r'run-(\d{8}-\d{6})\.mcap', found[0].name)
    assert match and before <= match.group(1) <= after, found
    assert _complete(found[0])
    assert f'recording to bags/{found[0].name}' in log, log


def test_a_default_name_taken_gets_a_suffix(tmp_path, monkeypatch):
    from hosm_ros.nodes.bag_recorder import default_path

    monkeypatch.chdir(tmp_path)
    now = __import__('datetime').datetime(2026, 1, 2, 3, 4, 5)
    first = default_path('file', now)
    assert first == Path('bags/run-20260102-030405.mcap')
    first.parent.mkdir()
    first.write_bytes(b'')
    assert default_path('file', now) == Path('bags/run-20260102-030405-2.mcap')
    assert default_path('directory', now) == Path('bags/run-20260102-030405')


# Blocks mcap_ros2 (the reader's decoder) in a child interpreter, as in an install that
# has mcap but not mcap-ros2-support; then runs ARGV's tool.
NO_MCAP_ROS2 = (
    'import sys\n'
    'sys.modules["mcap_ros2"] = None  # import mcap_ros2 now raises ModuleNotFoundError\n'
    'sys.modules["mcap_ros2.decoder"] = None\n'
    'from {module} import main\n'
    'sys.exit(main([{prog}*sys.argv[1:]]))\n')


def test_writing_a_bag_needs_only_mcap(node, tmp_path):
    wrapper = NO_MCAP_ROS2.format(module='hosm_ros.nodes.bag_recorder', prog='"bag_recorder", ')
    path = tmp_path / 'plain.mcap'
    log_path = tmp_path / 'recorder.log'
    pub = node.create_publisher(ActuatorState, '/actuator/state', qos.STATE)
    with open(log_path, 'wb') as log_file:
        proc = subprocess.Popen([sys.executable, '-c', wrapper, '--ros-args', '-p', f'path:={path}',
                                 '-p', 'topics:=[/actuator/state]'], env=dict(os.environ),
                                stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        # Its own log says it subscribed (a publisher's match count may still hold a
        # recorder an earlier test killed, until the middleware's lease runs out).
        deadline = time.monotonic() + MATCH_TIMEOUT
        while ('/actuator/state: recording' not in log_path.read_text(errors='replace')
               and proc.poll() is None and time.monotonic() < deadline):
            time.sleep(0.05)
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # the subscription's side of the match
        for k in range(20):
            pub.publish(stamped_now(ActuatorState, k))
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=STOP_TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        node.destroy_publisher(pub)
    log = log_path.read_text(errors='replace')
    assert proc.returncode == 0, log
    assert 'Traceback' not in log, log
    _, got = read_with_mcap(path)  # this process has mcap_ros2: decode what was written
    assert [m.sample for _, m in got['/actuator/state']] == list(range(20))


def test_reading_without_mcap_ros2_names_its_package(recording):
    """hosm-analyze needs the decoder: without it, one line naming the PyPI package, exit 2."""
    wrapper = NO_MCAP_ROS2.format(module='hosm_ros.cli.analyze', prog='')
    result = subprocess.run([sys.executable, '-c', wrapper, str(recording['path'])], env=dict(os.environ),
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    assert 'Traceback' not in result.stderr, result.stderr
    assert 'pip install mcap-ros2-support' in result.stderr, result.stderr


def test_import_optional_names_the_package(monkeypatch):
    from hosm_ros.bag.optional import MissingModuleError, import_optional
    from hosm_ros.core.errors import HosmError

    monkeypatch.setitem(sys.modules, 'mcap_ros2.decoder', None)  # as if not installed
    with pytest.raises(MissingModuleError, match='pip install mcap-ros2-support') as caught:
        import_optional('mcap_ros2.decoder', 'decoding')
    assert isinstance(caught.value, HosmError)
    # A module that is no optional dependency of hosm_ros is not explained away.
    with pytest.raises(ModuleNotFoundError) as other:
        import_optional('hosm_no_such_module', 'nothing')
    assert not isinstance(other.value, MissingModuleError)
