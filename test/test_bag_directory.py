"""rosbag2 bag directories (hosm_ros.bag.directory) and what the recorder writes to disk.

Every file written here, and every file the ``bag_recorder`` process writes, is read
with two independent readers: rosbags (``AnyReader``, on the bag directory through its
``metadata.yaml`` and on each ``.mcap`` alone) and ``mcap`` (``make_reader`` with its
summary, and the ``mcap_ros2`` decoder). A full disk is simulated with
``RLIMIT_FSIZE`` in the recorder's process (writes past the limit fail with EFBIG,
"File too large", as they would with ENOSPC).
"""

import contextlib
import errno
import io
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
from hosm_ros_msgs.msg import ActuatorState, ValveCommand
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from std_msgs.msg import String

from hosm_ros import qos
from hosm_ros.bag import BagWriter, QosProfile, read_bag, read_metadata
from hosm_ros.bag.directory import MIN_SPLIT_SIZE, BagDirectoryWriter, bag_files, read_bag_info, unlisted_files
from hosm_ros.bag.writer import BagWriteError
from hosm_ros.bag.recover import recover
from hosm_ros.cli import bag as bag_cli
from recording import RECORDER, STOP_TIMEOUT, Recorder
from messages import NS, stamped

STATE = 'hosm_ros_msgs/msg/ActuatorState'
COMMAND = 'hosm_ros_msgs/msg/ValveCommand'


# --- the two readers -------------------------------------------------------------------

def check_mcap_file(path):
    """One .mcap file read with mcap (summary, statistics, decoding): topic -> count."""
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, f'{path}: no summary'
        for channel in summary.channels.values():
            assert channel.schema_id in summary.schemas, f'{path}: {channel.topic} has no schema'
            assert channel.message_encoding == 'cdr'
            assert set(channel.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert summary.schemas[channel.schema_id].encoding == 'ros2msg'
        decoded = {}
        for _, channel, _, message in reader.iter_decoded_messages(log_time_order=True):
            decoded[channel.topic] = decoded.get(channel.topic, 0) + 1
        stats = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert {t: n for t, n in stats.items() if n} == decoded
        channels = {c.topic: c for c in summary.channels.values()}
    return decoded, channels, summary


def check_rosbags(path):
    """A bag directory or an .mcap file read with rosbags: topic -> (count, QoS list, type)."""
    out = {}
    with AnyReader([Path(path)]) as reader:
        seen = {}
        for connection, _, raw in reader.messages():
            reader.deserialize(raw, connection.msgtype)  # every message decodes
            seen[connection.topic] = seen.get(connection.topic, 0) + 1
        for c in reader.connections:
            entry = out.setdefault(c.topic, [0, c.ext.offered_qos_profiles, c.msgtype])
            entry[0] += c.msgcount
    assert {t: v[0] for t, v in out.items() if v[0]} == seen
    return out


# --- BagDirectoryWriter ------------------------------------------------------------------

def write_directory(path, n=3000, **split):
    """State and command at 1 kHz (log time), n samples, into a bag directory."""
    offers = {'/actuator/state': [QosProfile(depth=10)],
              '/actuator/command': [QosProfile(depth=10, reliability='best_effort')]}
    with BagDirectoryWriter(path, settings={'mode': 'siso', 'note': 'x'}, **split) as bag:
        bag.add_topic('/actuator/state', STATE, qos_profiles=offers['/actuator/state'])
        bag.add_topic('/actuator/command', COMMAND, qos_profiles=offers['/actuator/command'])
        for k in range(n):
            ns = NS + k * 1_000_000
            bag.add('/actuator/state', ns, serialize_message(stamped(ActuatorState(sample=k), ns)))
            bag.add('/actuator/command', ns + 300_000,
                    serialize_message(stamped(ValveCommand(sample=k, u_p=k * 1e-3), ns)))
            if k == n // 2:
                mid = {'info': read_bag_info(path), 'files': list(bag.files)}
    return mid


def test_split_by_size_gives_complete_files_and_a_v9_metadata_yaml(tmp_path):
    path = tmp_path / 'run'
    limit = 100_000
    mid = write_directory(path, max_bag_size=limit)
    info = read_bag_info(path)
    names = [f'run_{i}.mcap' for i in range(len(info['files']))]
    assert len(names) >= 4 and info['relative_file_paths'] == names
    assert sorted(p.name for p in path.iterdir()) == sorted(names + ['metadata.yaml'])
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap' and info['ros_distro'] == 'jazzy'
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    assert info['custom_data'] == {'mode': 'siso', 'note': 'x'}
    assert info['message_count'] == 6000
    assert info['starting_time']['nanoseconds_since_epoch'] == NS
    assert info['duration']['nanoseconds'] == 2999 * 1_000_000 + 300_000
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert {t: v['message_count'] for t, v in topics.items()} == {'/actuator/state': 3000,
                                                                 '/actuator/command': 3000}
    command = topics['/actuator/command']['topic_metadata']
    assert command['type'] == COMMAND and command['serialization_format'] == 'cdr'
    assert command['offered_qos_profiles'][0]['reliability'] == 'best_effort'  # a sequence (v9)
    assert 'type_description_hash' in command
    total = {}
    for entry in info['files']:
        file = path / entry['path']
        counts, channels, summary = check_mcap_file(file)
        # self-contained: every topic's schema and channel, the settings, in every file
        assert set(channels) == {'/actuator/state', '/actuator/command'}
        assert read_metadata(file)['hosm_ros'] == {'mode': 'siso', 'note': 'x'}
        assert sum(counts.values()) == entry['message_count'] == summary.statistics.message_count
        assert entry['starting_time']['nanoseconds_since_epoch'] == summary.statistics.message_start_time
        assert entry['duration']['nanoseconds'] == (summary.statistics.message_end_time
                                                    - summary.statistics.message_start_time)
        assert limit <= file.stat().st_size < limit + 20_000 or file.name == names[-1]
        alone = check_rosbags(file)
        assert {t: v[0] for t, v in alone.items()} == counts
        for topic, n in counts.items():
            total[topic] = total.get(topic, 0) + n
    assert total == {'/actuator/state': 3000, '/actuator/command': 3000}
    whole = check_rosbags(path)
    assert {t: v[0] for t, v in whole.items()} == total
    assert whole['/actuator/command'][1][0].reliability.name == 'BEST_EFFORT'
    # Our reader: the files in order, as one recording.
    states = read_bag(path)['/actuator/state']
    assert [m.sample for m in states] == list(range(3000))
    # Half-way, metadata.yaml named exactly the files closed by then (not the open one).
    assert mid['info']['relative_file_paths'] == [Path(f).name for f in mid['files'][:-1]]
    assert mid['info']['message_count'] == sum(f['message_count'] for f in mid['info']['files'])


def test_split_by_duration(tmp_path):
    path = tmp_path / 'timed'
    write_directory(path, n=2500, max_bag_duration=1.0)
    info = read_bag_info(path)
    assert [f['message_count'] for f in info['files']] == [2000, 2000, 1000]
    assert [f['starting_time']['nanoseconds_since_epoch'] for f in info['files']] == [NS, 2 * NS, 3 * NS]
    assert {t: v[0] for t, v in check_rosbags(path).items()} == {'/actuator/state': 2500,
                                                                '/actuator/command': 2500}


def test_metadata_yaml_names_the_finished_files_after_a_crash(tmp_path):
    """A writer abandoned mid-file (as after SIGKILL): the bag of its finished files opens."""
    path = tmp_path / 'crash'
    bag = BagDirectoryWriter(path, max_bag_size=MIN_SPLIT_SIZE)
    bag.add_topic('/actuator/state', STATE)
    k = 0
    while len(bag.files) < 3:
        bag.add('/actuator/state', NS + k, serialize_message(ActuatorState(sample=k)))
        k += 1
    # no close(): the third file has no summary
    assert read_bag_info(path)['relative_file_paths'] == ['crash_0.mcap', 'crash_1.mcap']
    assert [f.name for f in bag_files(path)] == ['crash_0.mcap', 'crash_1.mcap']
    assert [f.name for f in unlisted_files(path)] == ['crash_2.mcap']
    counts = check_rosbags(path)
    assert counts['/actuator/state'][0] == sum(f['message_count'] for f in read_bag_info(path)['files'])
    assert [m.sample for m in read_bag(path)['/actuator/state']] == list(range(counts['/actuator/state'][0]))


def test_directory_writer_refuses_bad_limits_and_an_existing_path(tmp_path):
    with pytest.raises(ValueError, match='max_bag_size'):
        BagDirectoryWriter(tmp_path / 'a', max_bag_size=1000)
    with pytest.raises(ValueError, match='max_bag_duration'):
        BagDirectoryWriter(tmp_path / 'b', max_bag_duration=-1.0)
    (tmp_path / 'c').mkdir()
    with pytest.raises(FileExistsError):
        BagDirectoryWriter(tmp_path / 'c')
    assert not (tmp_path / 'a').exists() and not (tmp_path / 'b').exists()


class FullDisk(io.RawIOBase):
    """A stream that takes ``capacity`` bytes, writes what fits of the next write, then
    raises ENOSPC, as a full disk does."""

    def __init__(self, capacity):
        self.data = bytearray()
        self.capacity = capacity
        self.name = 'full.mcap'

    def writable(self):
        return True

    def write(self, b):
        room = self.capacity - len(self.data)
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.data += bytes(b)[:room]
        return min(len(b), room)

    def tell(self):
        return len(self.data)


def test_write_error_ends_the_writer_and_the_closed_chunks_recover(tmp_path):
    stream = FullDisk(200_000)
    bag = BagWriter(stream, settings={'mode': 'siso'})
    bag.add_topic('/actuator/state', STATE)
    with pytest.raises(BagWriteError) as info:
        for k in range(10_000):
            bag.add('/actuator/state', NS + k * 1_000_000, serialize_message(ActuatorState(sample=k)))
    error = info.value
    assert error.errno == errno.ENOSPC and isinstance(error, OSError)
    assert bag.failed is error and bag.closed
    assert 0 < error.messages_on_disk == bag.messages_on_disk < error.messages
    bag.close()  # a no-op: nothing more is written
    with pytest.raises(ValueError):
        bag.add_metadata('x', {})
    cut = tmp_path / 'full.mcap'
    cut.write_bytes(bytes(stream.data))
    report = recover(cut, salvage=False)
    assert report.messages == error.messages_on_disk
    counts, _, _ = check_mcap_file(report.output)
    assert counts == {'/actuator/state': error.messages_on_disk}
    assert check_rosbags(report.output)['/actuator/state'][0] == error.messages_on_disk


def test_hosm_bag_recovers_a_crashed_bag_directory(tmp_path):
    """``hosm-bag info`` of a crashed bag directory names the unnamed file; ``hosm-bag
    recover`` makes a new bag directory of all the files, whose metadata.yaml rosbags
    and mcap agree with, holding every message of the closed chunks in order."""
    path = tmp_path / 'crash'
    bag = BagDirectoryWriter(path, max_bag_size=MIN_SPLIT_SIZE, settings={'mode': 'siso'})
    bag.add_topic('/actuator/state', STATE, qos_profiles=[QosProfile(depth=1000)])
    bag.add_topic('/actuator/command', COMMAND)
    k = 0
    while len(bag.files) < 3 or bag.messages_on_disk < bag.message_count - 50:
        bag.add('/actuator/state', NS + k, serialize_message(ActuatorState(sample=k)))
        bag.add('/actuator/command', NS + k, serialize_message(ValveCommand(sample=k)))
        k += 1
    on_disk = bag.messages_on_disk  # no close(): the third file has no summary
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert bag_cli.main(['info', str(path)]) == 0
    assert 'crash_2.mcap' in out.getvalue() and 'status:    incomplete' in out.getvalue()

    with contextlib.redirect_stdout(io.StringIO()):
        assert bag_cli.main(['recover', str(path)]) == 0
    fixed = tmp_path / 'crash.recovered'
    info = read_bag_info(fixed)
    assert info['relative_file_paths'] == ['crash_0.mcap', 'crash_1.mcap', 'crash_2.mcap']
    assert info['custom_data'] == {'mode': 'siso'}
    counts = check_rosbags(fixed)
    per_topic = {t['topic_metadata']['name']: t['message_count'] for t in info['topics_with_message_count']}
    assert {t: v[0] for t, v in counts.items()} == per_topic
    assert info['message_count'] == sum(f['message_count'] for f in info['files']) == sum(per_topic.values())
    assert info['message_count'] >= on_disk
    samples = [m.sample for m in read_bag(fixed)['/actuator/state']]
    assert samples == list(range(len(samples)))  # in order, none missing before the cut
    offers = info['topics_with_message_count'][0]['topic_metadata']['offered_qos_profiles']
    assert offers[0]['reliability'] == 'reliable' and offers[0]['depth'] == 1000
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert bag_cli.main(['info', str(fixed), '--json']) == 0
    assert json.loads(out.getvalue())['complete'] is True
    assert bag_cli.main(['recover', str(path)]) == 2  # the output exists: refused, named


# --- the recorder's files ------------------------------------------------------------------

def record(node, tmp_path, path, *ros_args, seconds=2.0):
    """State and command at 1 kHz for ``seconds`` and a latched /note; what was sent."""
    recorder = Recorder(tmp_path, '-p', 'topics:=[/actuator/state, /actuator/command, /note]',
                        '-p', "settings:='{\"mode\": \"siso\"}'", *ros_args, path=path)
    state_pub = node.create_publisher(ActuatorState, '/actuator/state', qos.STATE)
    command_pub = node.create_publisher(ValveCommand, '/actuator/command', qos.COMMAND)
    note_pub = node.create_publisher(String, '/note', qos.REFERENCE)  # transient local
    try:
        recorder.wait_matched([state_pub, command_pub, note_pub])
        note_pub.publish(String(data='hello'))
        n = int(seconds * 1000)
        start = time.perf_counter()
        for k in range(n):
            delay = start + k * 1e-3 - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            state_pub.publish(stamped(ActuatorState(sample=k), time.time_ns()))
            command_pub.publish(stamped(ValveCommand(sample=k), time.time_ns()))
        hashes = {t: str(node.get_publishers_info_by_topic(t)[0].topic_type_hash)
                  for t in ('/actuator/state', '/actuator/command', '/note')}
        time.sleep(0.5)
        rc = recorder.stop()
    finally:
        recorder.stop(signal.SIGKILL, timeout=5)
        for p in (state_pub, command_pub, note_pub):
            node.destroy_publisher(p)
    return dict(rc=rc, log=recorder.log, sent={'/actuator/state': n, '/actuator/command': n, '/note': 1},
                hashes=hashes)


def check_recorded_channels(channels, hashes):
    for topic, expected in (('/actuator/state', qos.STATE), ('/actuator/command', qos.COMMAND),
                            ('/note', qos.REFERENCE)):
        offers = yaml.safe_load(channels[topic].metadata['offered_qos_profiles'])
        # A remote publisher's history and depth are not discovered: 'unknown', 0.
        assert [(o['reliability'], o['durability'], o['history']) for o in offers] == [
            (expected.reliability.short_key, expected.durability.short_key, 'unknown')]
        assert channels[topic].metadata['topic_type_hash'] == hashes[topic]


@pytest.mark.parametrize('storage', ['file', 'directory'])
def test_every_file_the_recorder_writes_reads_in_rosbags_and_mcap(node, tmp_path, storage):
    if storage == 'file':
        path = tmp_path / 'run.mcap'
        result = record(node, tmp_path, path)
        files = [path]
    else:
        path = tmp_path / 'run'
        result = record(node, tmp_path, path, '-p', 'storage:=directory', '-p', 'max_bag_size:=100000')
        info = read_bag_info(path)
        files = [path / f for f in info['relative_file_paths']]
        assert len(files) >= 3, info  # ~250 kB of messages
        assert sorted(p.name for p in path.iterdir()) == sorted([f.name for f in files] + ['metadata.yaml'])
    assert result['rc'] == 0, result['log']
    total = {}
    schemas = {}
    for file in files:
        counts, channels, summary = check_mcap_file(file)
        check_recorded_channels(channels, result['hashes'])  # every file: all channels, QoS
        schemas.update({c.topic: summary.schemas[c.schema_id].name for c in channels.values()})
        alone = check_rosbags(file)
        assert {t: v[0] for t, v in alone.items() if v[0]} == counts
        for topic, n in counts.items():
            total[topic] = total.get(topic, 0) + n
    assert total == result['sent']
    assert schemas == {'/actuator/state': STATE, '/actuator/command': COMMAND, '/note': 'std_msgs/msg/String'}
    whole = check_rosbags(path)
    assert {t: v[0] for t, v in whole.items()} == result['sent']
    assert whole['/note'][1][0].durability.name == 'TRANSIENT_LOCAL'
    assert {t: v[2] for t, v in whole.items()} == schemas
    if storage == 'directory':
        info = read_bag_info(path)
        topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
        assert {t: v['message_count'] for t, v in topics.items()} == result['sent']
        assert {t: v['topic_metadata']['type_description_hash'] for t, v in topics.items()} == result['hashes']
        assert topics['/note']['topic_metadata']['offered_qos_profiles'][0]['durability'] == 'transient_local'
        assert info['custom_data'] == {'mode': 'siso'} and info['message_count'] == sum(result['sent'].values())
        assert re.search(rf'closed {path} \(4001 messages in {len(files)} file\(s\)\)', result['log']), result['log']
        # the recorder's counts are in the last file
        assert 'hosm_ros_recording' in read_metadata(files[-1]) and 'hosm_ros_recording' in read_metadata(path)


@pytest.mark.parametrize('args, name', [
    (['-p', 'path:={tmp}/x.bag'], 'path'),
    (['-p', 'storage:=directory', '-p', 'path:={tmp}/x.mcap'], 'path'),
    (['-p', 'storage:=directory', '-p', 'path:={tmp}/exists'], 'path'),
    (['-p', 'storage:=directory', '-p', 'path:={tmp}/d', '-p', 'max_bag_size:=100'], 'max_bag_size'),
    (['-p', 'path:={tmp}/f.mcap', '-p', 'max_bag_duration:=10.0'], 'max_bag_duration'),
    (['-p', 'storage:=tape', '-p', 'path:={tmp}/t'], 'storage'),
])
def test_bad_storage_parameters_exit_2_naming_them(tmp_path, args, name):
    (tmp_path / 'exists').mkdir()
    args = [a.replace('{tmp}', str(tmp_path)) for a in args]
    result = subprocess.run([str(RECORDER), '--ros-args', *args], env=dict(os.environ),
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert re.search(rf'invalid parameter {name}: ', result.stderr), result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ['exists']


# --- a full disk -------------------------------------------------------------------------

BIG = 'x' * 20_000  # bytes of a /big message: the file limit is reached in ~1-2 s
FILE_LIMIT = 700_000  # bytes (>= Fast DDS's shared memory segment, created with ftruncate)


def flood(recorder, node, until, rate=40.0, timeout=30.0, first=0):
    """Publish /big, numbered from ``first``, at ``rate`` Hz until ``until()`` or the
    recorder exits; the number of the next message."""
    pub = node.create_publisher(String, '/big', QoSProfile(depth=100))
    sent = first
    try:
        recorder.wait_matched([pub])
        deadline = time.monotonic() + timeout
        while recorder.proc.poll() is None and not until() and time.monotonic() < deadline:
            pub.publish(String(data=f'{sent:06d}' + BIG))
            sent += 1
            time.sleep(1.0 / rate)
    finally:
        node.destroy_publisher(pub)
    return sent


def recorded_line(log):
    match = re.search(r'disk full / write failed: \[Errno 27\] File too large: .*stopped recording: '
                      r'(\d+) messages recorded to (\S+)', log)
    assert match, log
    return int(match.group(1)), match.group(2)


def test_full_disk_stops_with_a_clear_error_and_the_file_recovers(node, tmp_path):
    path = tmp_path / 'full.mcap'
    recorder = Recorder(tmp_path, '-p', 'topics:=[/big]', path=path, file_size_limit=FILE_LIMIT)
    try:
        sent = flood(recorder, node, until=lambda: False)
        rc = recorder.proc.wait(timeout=STOP_TIMEOUT)
    finally:
        recorder.stop(signal.SIGKILL, timeout=5)
    log = recorder.log
    assert rc == 1, log
    on_disk, where = recorded_line(log)
    assert where == str(path) and 0 < on_disk < sent
    assert f'hosm-bag recover {path}' in log and 'Traceback' not in log
    assert path.stat().st_size == FILE_LIMIT  # written up to the limit, nothing after
    # hosm-bag recover, as a user runs it
    result = subprocess.run([sys.executable, '-m', 'hosm_ros.cli.bag', 'recover', str(path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    fixed = tmp_path / 'full.recovered.mcap'
    counts, channels, _ = check_mcap_file(fixed)
    assert counts['/big'] >= on_disk  # the closed chunks, plus what is salvaged of the cut one
    assert check_rosbags(fixed)['/big'][0] == counts['/big']
    texts = [m.data[:6] for m in read_bag(fixed)['/big']]
    assert texts == [f'{k:06d}' for k in range(len(texts))]  # from the first, none skipped
    assert read_metadata(fixed)['hosm_ros'] == {}


def test_full_disk_in_a_bag_directory_keeps_the_finished_files(node, tmp_path):
    """File 0 is closed by the duration split; file 1 then hits the size limit."""
    path = tmp_path / 'bag'
    recorder = Recorder(tmp_path, '-p', 'topics:=[/big]', '-p', 'storage:=directory',
                        '-p', 'max_bag_duration:=1.0', path=path, file_size_limit=FILE_LIMIT)
    try:
        # ~30 messages a second: 600 kB in the first second, below the limit...
        slow = flood(recorder, node, until=lambda: (path / 'bag_1.mcap').exists(), rate=25.0)
        # ... then faster, so that file 1 reaches it within its second
        sent = flood(recorder, node, until=lambda: False, rate=80.0, first=slow)
        rc = recorder.proc.wait(timeout=STOP_TIMEOUT)
    finally:
        recorder.stop(signal.SIGKILL, timeout=5)
    log = recorder.log
    assert rc == 1, log
    on_disk, where = recorded_line(log)
    assert where == str(path) and 0 < on_disk < sent
    assert 'bag_0.mcap) are complete and named in metadata.yaml' in log, log
    assert f'hosm-bag recover {path / "bag_1.mcap"}' in log
    info = read_bag_info(path)
    assert info['relative_file_paths'] == ['bag_0.mcap']
    first = info['files'][0]['message_count']
    assert 0 < first <= on_disk
    assert check_rosbags(path)['/big'][0] == first  # the bag of the finished file opens
    assert check_mcap_file(path / 'bag_0.mcap')[0] == {'/big': first}
    report = recover(path / 'bag_1.mcap')
    assert first + report.messages >= on_disk
    texts = [m.data[:6] for m in read_bag(path)['/big']] + [m.data[:6] for m in read_bag(report.output)['/big']]
    assert texts == [f'{k:06d}' for k in range(len(texts))]
