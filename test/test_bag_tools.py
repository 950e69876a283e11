"""``hosm-bag info`` and ``hosm-bag recover`` (hosm_ros.bag.recover), on whole and cut files.

The bags are written with BagWriter from bytes rclpy serialized. What a recovery must
return is computed apart from hosm_ros.bag.recover: from the original file's chunk
indexes (its summary), each chunk read back with mcap's StreamReader, and for the chunk
the cut goes through, its records walked by their lengths. The recovered files are read
with two independent readers, ``mcap.reader.make_reader`` (summary) and rosbags.
"""

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from hosm_ros_msgs.msg import ActuatorState, ValveCommand
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from std_msgs.msg import String

from hosm_ros import qos
from hosm_ros.bag import BagWriter, CompressionType, QosProfile
from hosm_ros.bag.recover import (
    RECOVERY_METADATA,
    BagFileError,
    McapScan,
    check_bag_file,
    default_output,
    inspect_bag,
    read_summary,
    recover,
)
from hosm_ros.cli import bag as bag_cli
from recording import MATCH_TIMEOUT, RECORDER
from messages import NS, stamped

T_NS = 1_000_000  # 1 kHz
N = 1500  # samples per topic: ~14 chunks of 32 KiB
SETTINGS = {'mode': 'mimo', 'mass_kg': '17', 'gains': 'default'}


def write_bag(path, compression=CompressionType.NONE, n=N):
    """State, command and a foreign /chatter at 1 kHz, like a recorder writes them."""
    with BagWriter(path, settings=SETTINGS, compression=compression) as bag:
        bag.add_topic('/actuator/state', 'hosm_ros_msgs/msg/ActuatorState', type_hash='RIHS01_state',
                      qos_profiles=[QosProfile(depth=10)])
        bag.add_topic('/actuator/command', 'hosm_ros_msgs/msg/ValveCommand', type_hash='RIHS01_cmd',
                      qos_profiles=[QosProfile(depth=10, reliability='best_effort')])
        bag.add_topic('/chatter', 'std_msgs/msg/String', type_hash='RIHS01_chatter')
        for k in range(n):
            ns = 100 * NS + k * T_NS
            bag.add('/actuator/state', ns + 50_000, serialize_message(stamped(
                ActuatorState(sample=k, position=k * 1e-5, pressure_p=3e5 + k), ns)), ns, sequence=k)
            bag.add('/actuator/command', ns + 400_000, serialize_message(stamped(
                ValveCommand(sample=k, u_p=k * 1e-3, u_n=-k * 1e-3), ns)), ns, sequence=k)
            if k % 10 == 0:
                bag.add('/chatter', ns + 1000, serialize_message(String(data=f'hello {k}')), ns)
        bag.add_metadata('extra', {'note': 'kept by recover'})
    return Path(path)


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp('bags')
    return {'none': write_bag(d / 'run.mcap'),
            'zstd': write_bag(d / 'zrun.mcap', CompressionType.ZSTD)}


# --- what must come back, computed without hosm_ros.bag.recover -------------------------

def file_order_messages(path):
    """(topic, log_time, publish_time, sequence, data) of every message, in file order."""
    out = []
    with open(path, 'rb') as f:
        reader = make_reader(f)
        for _, channel, m in reader.iter_messages(log_time_order=False):
            out.append((channel.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data)))
    return out


def messages_before(path, cut):
    """Messages of the chunks wholly before byte ``cut``, plus, in an uncompressed chunk
    the cut goes through, those whose record ends before it."""
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
        count = 0
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            start, length = index.chunk_start_offset, index.chunk_length
            if start >= cut:
                break
            f.seek(start)
            chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
            assert isinstance(chunk, Chunk)
            if start + length <= cut:
                count += sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            elif chunk.compression == '':
                # records start after opcode, length, 3 x u64, crc, compression, records length
                at = start + 9 + 8 * 3 + 4 + 4 + len(chunk.compression) + 8
                pos = 0
                while pos + 9 <= len(chunk.data):
                    opcode, size = struct.unpack_from('<BQ', chunk.data, pos)
                    if at + pos + 9 + size <= cut and opcode == Opcode.MESSAGE:
                        count += 1
                    pos += 9 + size
    return count


def closed_chunk_messages(path, cut):
    """Messages of the chunks wholly before byte ``cut`` only."""
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
        count = 0
        for index in summary.chunk_indexes:
            if index.chunk_start_offset + index.chunk_length <= cut:
                f.seek(index.chunk_start_offset)
                chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
                count += sum(isinstance(r, Message) for r in breakup_chunk(chunk))
    return count


def cut_points(path):
    """Named cut offsets: mid-chunk (three), at a chunk's end, mid-summary, after the header."""
    data = path.read_bytes()
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    third = chunks[len(chunks) // 3]
    summary_start = struct.unpack_from('<Q', data, len(data) - 8 - 20)[0]  # footer field
    header_end = 8 + 9 + struct.unpack_from('<Q', data, 9)[0]
    return {
        'mid_chunk_third': third.chunk_start_offset + third.chunk_length // 3,
        'mid_chunk_first': chunks[0].chunk_start_offset + chunks[0].chunk_length // 2,
        'half': len(data) // 2,
        'chunk_end': third.chunk_start_offset + third.chunk_length,
        'mid_summary': summary_start + (len(data) - summary_start) // 2,
        'after_header': header_end,
    }


def cut(path, offset, tmp_path, name):
    out = tmp_path / f'{name}.mcap'
    out.write_bytes(path.read_bytes()[:offset])
    return out


def read_recovered(path):
    """Counts per topic from make_reader's summary and from rosbags, and the messages."""
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        mcap_counts = {summary.channels[c].topic: n
                       for c, n in summary.statistics.channel_message_counts.items() if n}
        decoded = sum(1 for _ in reader.iter_decoded_messages())
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert decoded == summary.statistics.message_count
    with AnyReader([Path(path)]) as r:
        rosbags_counts = {c.topic: c.msgcount for c in r.connections if c.msgcount}
        for connection, _, raw in r.messages():
            r.deserialize(raw, connection.msgtype)
    assert rosbags_counts == mcap_counts
    return summary, mcap_counts, metadata


# --- recover ---------------------------------------------------------------------------

@pytest.mark.parametrize('where', ['mid_chunk_third', 'mid_chunk_first', 'half', 'chunk_end',
                                   'mid_summary', 'after_header'])
def test_recover_returns_every_message_before_the_cut(bags, tmp_path, where):
    original = bags['none']
    offset = cut_points(original)[where]
    broken = cut(original, offset, tmp_path, where)
    assert read_summary(broken) is None  # make_reader cannot use it as it is
    expected = messages_before(original, offset)
    report = recover(broken)
    out = default_output(broken)
    assert report.output == str(out) and out.name == f'{where}.recovered.mcap'
    summary, counts, metadata = read_recovered(out)
    assert summary.statistics.message_count == report.messages == expected
    # The same messages, bytes and times, in the same order.
    assert file_order_messages(out) == file_order_messages(original)[:expected]
    if where != 'after_header':
        assert metadata['hosm_ros'] == SETTINGS
        assert metadata[RECOVERY_METADATA]['source'] == broken.name
        assert int(metadata[RECOVERY_METADATA]['messages']) == expected
    if where == 'mid_summary':
        assert expected == sum(1 for _ in file_order_messages(original))
        assert metadata['extra'] == {'note': 'kept by recover'} and 'rosbag2' in metadata
    if where == 'mid_chunk_third':
        assert report.salvaged > 0  # the complete records of the cut chunk
        assert expected > closed_chunk_messages(original, offset)


def test_recover_keeps_schemas_and_channel_metadata(bags, tmp_path):
    original = bags['none']
    broken = cut(original, cut_points(original)['half'], tmp_path, 'meta')
    out = tmp_path / 'meta_fixed.mcap'
    recover(broken, out)
    with open(original, 'rb') as f:
        before = make_reader(f).get_summary()
    with open(out, 'rb') as f:
        reader = make_reader(f)
        after = reader.get_summary()
        header = reader.get_header()
    assert header.profile == 'ros2'
    by_topic = {c.topic: c for c in before.channels.values()}
    assert {c.topic for c in after.channels.values()} == set(by_topic)
    for channel in after.channels.values():
        old = by_topic[channel.topic]
        assert channel.metadata == old.metadata and channel.message_encoding == 'cdr'
        offers = yaml.safe_load(channel.metadata['offered_qos_profiles'])
        assert offers == [] if channel.topic == '/chatter' else offers[0]['depth'] == 10
        new_schema, old_schema = after.schemas[channel.schema_id], before.schemas[old.schema_id]
        assert (new_schema.name, new_schema.encoding, new_schema.data) == (
            old_schema.name, old_schema.encoding, old_schema.data)


def test_recover_a_zstd_bag_cut_mid_chunk(bags, tmp_path):
    original = bags['zstd']
    points = cut_points(original)
    broken = cut(original, points['mid_chunk_third'], tmp_path, 'z')
    report = recover(broken)
    closed = closed_chunk_messages(original, points['mid_chunk_third'])
    summary, _, _ = read_recovered(default_output(broken))
    assert summary.statistics.message_count == report.messages >= closed > 0
    assert file_order_messages(default_output(broken)) == file_order_messages(original)[:report.messages]
    assert {ci.compression for ci in summary.chunk_indexes} == {'zstd'}


def test_recover_of_a_complete_file_is_a_copy(bags, tmp_path):
    out = tmp_path / 'copy.mcap'
    report = recover(bags['none'], out)
    assert report.source_complete and report.stop == 'complete'
    assert file_order_messages(out) == file_order_messages(bags['none'])


def test_recover_refuses_to_overwrite_and_names_the_output(bags, tmp_path):
    broken = cut(bags['none'], cut_points(bags['none'])['half'], tmp_path, 'again')
    recover(broken)
    with pytest.raises(BagFileError, match='again.recovered.mcap: exists'):
        recover(broken)
    recover(broken, overwrite=True)
    with pytest.raises(BagFileError, match='is the file being recovered'):
        recover(broken, broken, overwrite=True)
    assert not list(tmp_path.glob('*.partial'))


def test_scan_stops_at_a_zeroed_tail(bags, tmp_path):
    """A crash that leaves zeros (preallocated blocks) after the last chunk."""
    original = bags['none']
    offset = cut_points(original)['chunk_end']
    broken = tmp_path / 'zeros.mcap'
    broken.write_bytes(original.read_bytes()[:offset] + bytes(4096))
    scan = McapScan(broken)
    assert sum(1 for _ in scan.messages()) == messages_before(original, offset)
    assert 'opcode 0x00' in scan.stop and not scan.complete


# --- info ---------------------------------------------------------------------------------

def test_info_of_a_complete_file(bags, capsys):
    assert bag_cli.main(['info', str(bags['none'])]) == 0
    out = capsys.readouterr().out
    assert 'complete (summary and footer valid)' in out
    assert f'messages:  {2 * N + N // 10} ' in out
    assert 'duration:  1.499 s' in out  # first to last receive time
    for topic, typ, n in (('/actuator/state', 'hosm_ros_msgs/msg/ActuatorState', N),
                          ('/actuator/command', 'hosm_ros_msgs/msg/ValveCommand', N),
                          ('/chatter', 'std_msgs/msg/String', N // 10)):
        line = next(line for line in out.splitlines() if line.strip().startswith(topic + ' '))
        assert typ in line and f' {n} msgs' in line
    assert 'settings: mode=mimo, mass_kg=17, gains=default' in out


def test_info_of_a_cut_file_streams_it(bags, tmp_path):
    original = bags['none']
    offset = cut_points(original)['mid_chunk_third']
    broken = cut(original, offset, tmp_path, 'info_cut')
    closed = closed_chunk_messages(original, offset)
    proc = subprocess.run([sys.executable, '-m', 'hosm_ros.cli.bag', 'info', str(broken)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert (f'incomplete: {closed} messages in closed chunks readable; run hosm-bag recover'
            in proc.stdout)
    info = inspect_bag(broken)
    assert not info.complete and info.messages == closed
    assert info.salvageable == messages_before(original, offset) - closed
    assert sum(t.messages for t in info.topics) == closed
    assert info.metadata['hosm_ros'] == SETTINGS


def test_cli_recover_then_info(bags, tmp_path, capsys):
    broken = cut(bags['none'], cut_points(bags['none'])['half'], tmp_path, 'cli')
    out = tmp_path / 'fixed.mcap'
    proc = subprocess.run([sys.executable, '-m', 'hosm_ros.cli.bag', 'recover', str(broken),
                           '-o', str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert f'wrote {out}' in proc.stdout and 'was incomplete' in proc.stdout
    assert bag_cli.main(['recover', str(broken), '-o', str(out)]) == 2
    assert 'exists; choose another output (-o) or pass --force' in capsys.readouterr().err
    info = inspect_bag(out)
    assert info.complete and 'hosm_ros_recovery' in info.metadata


@pytest.mark.parametrize('command', ['info', 'recover'])
def test_bad_input_is_named(tmp_path, capsys, command):
    not_mcap = tmp_path / 'notes.mcap'
    not_mcap.write_text('just text\n')
    (tmp_path / 'dir').mkdir()
    (tmp_path / 'dir' / 'inside.mcap').write_bytes(b'')
    for target, expected in ((tmp_path / 'missing.mcap', 'no such file'),
                             (not_mcap, 'not an MCAP file'),
                             (tmp_path / 'dir', 'is a directory'),
                             (tmp_path / 'dir' / 'inside.mcap', 'is empty')):
        assert bag_cli.main([command, str(target)]) == 2
        err = capsys.readouterr().err
        assert f'hosm-bag: error: {target}: {expected}' in err
    with pytest.raises(BagFileError, match='inside.mcap'):
        check_bag_file(tmp_path / 'dir')


def test_bad_input_from_the_command_line_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, '-m', 'hosm_ros.cli.bag', 'recover', str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f'hosm-bag: error: {tmp_path}: is a directory, not an MCAP file; it holds no .mcap file'


# --- kill -9 of the recorder ---------------------------------------------------------------

LOSS_ALLOWED_S = 0.1  # the recorder may lose the open chunk: at most 100 ms of data
KILL_AFTER_S = 1.5


@pytest.mark.skipif(not RECORDER.exists(), reason='bag_recorder is not installed')
@pytest.mark.parametrize('quiet_s', [0.0, 0.2])
def test_sigkill_of_the_recorder_then_recover(node, tmp_path, quiet_s):
    """Killed while the messages flow: at most the last LOSS_ALLOWED_S lost. Killed
    ``quiet_s`` after the last message: those older than LOSS_ALLOWED_S are all on disk
    (the open chunk is closed by the recorder's timer, not only by the next message).

    The loss is judged from the first message the recorder wrote on: a participant
    started after another one was killed may get no data for 1-2 s although it is
    matched (measured here, shared memory and UDP alike; Fast-DDS issue #5053), and
    what the middleware did not deliver is not the recorder's loss. The warm-up
    publishes at the same rate until the file grows."""
    path = tmp_path / 'killed.mcap'
    log_path = tmp_path / 'recorder.log'
    topic = f'/sigkill_{round(quiet_s * 1e3)}ms/actuator/state'  # this case's alone
    with open(log_path, 'wb') as log:
        proc = subprocess.Popen([str(RECORDER), '--ros-args', '-p', f'path:={path}',
                                 '-p', f'topics:=[{topic}]'],
                                env=dict(os.environ), stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        pub = node.create_publisher(ActuatorState, topic, qos.STATE)
        try:
            deadline = time.monotonic() + MATCH_TIMEOUT
            while pub.get_subscription_count() == 0:
                assert proc.poll() is None, log_path.read_text()
                assert time.monotonic() < deadline, log_path.read_text()
                time.sleep(0.05)
            empty = path.stat().st_size  # header, schema and channel: no chunk yet
            start = time.perf_counter()
            published, first, timed = 0, None, 0.0  # first: the sample published when the file first grew
            while first is None or time.perf_counter() - timed < KILL_AFTER_S:
                delay = start + published * 1e-3 - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                pub.publish(stamped(ActuatorState(sample=published), time.time_ns()))
                published += 1
                if first is None and path.stat().st_size > empty:
                    first, timed = published, time.perf_counter()
                assert first is not None or time.perf_counter() - start < MATCH_TIMEOUT, (
                    f'nothing written after {published} messages\n{log_path.read_text()}')
            time.sleep(quiet_s)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            node.destroy_publisher(pub)
    assert read_summary(path) is None  # killed: no summary
    report = recover(path)
    read_recovered(report.output)  # valid for mcap and rosbags alike
    with open(report.output, 'rb') as f:
        samples = [m.sample for _, _, _, m in make_reader(f, decoder_factories=[DecoderFactory()])
                   .iter_decoded_messages(topics=[topic])]
    expected = published - first
    recovered = sum(s >= first for s in samples)
    rate = 1e3  # messages per second
    lost_s = (expected - recovered) / rate
    allowed_s = max(LOSS_ALLOWED_S - quiet_s, 0.0)
    print(f'SIGKILL {quiet_s * 1e3:.0f} ms after {KILL_AFTER_S} s of messages: {expected} published from the '
          f'first one written ({first} before), recovered {recovered} ({lost_s * 1e3:.0f} ms lost)')
    assert recovered >= expected - allowed_s * rate, (
        f'published {expected}, recovered {recovered}: {lost_s * 1e3:.0f} ms lost '
        f'(allowed {allowed_s * 1e3:.0f} ms)')


def test_the_bag_tools_and_the_analysis_need_no_ros():
    code = ('import sys, hosm_ros.analysis, hosm_ros.cli.analyze, hosm_ros.cli.bag\n'
            'print([m for m in sys.modules if m.split(".")[0] in '
            '("rclpy", "rosidl_runtime_py", "hosm_ros_msgs", "std_msgs")])\n')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == '[]'


def test_recover_of_a_file_without_messages_says_so(bags, tmp_path, capsys):
    broken = cut(bags['none'], cut_points(bags['none'])['after_header'], tmp_path, 'empty')
    assert bag_cli.main(['recover', str(broken)]) == 1
    assert 'no message of' in capsys.readouterr().err
    assert read_summary(default_output(broken)).statistics.message_count == 0


def test_scan_stops_at_a_corrupt_record(bags, tmp_path):
    """A record whose body is garbage ends the pass with a reason, not an exception."""
    data = bytearray(bags['none'].read_bytes())
    header_end = 8 + 9 + struct.unpack_from('<Q', data, 9)[0]
    # The next record is the settings' Metadata: give it a string length past its end.
    data[header_end + 9:header_end + 13] = struct.pack('<I', 0x7FFFFFFF)
    broken = tmp_path / 'corrupt.mcap'
    broken.write_bytes(bytes(data))
    scan = McapScan(broken)
    assert sum(1 for _ in scan.messages()) == 0
    assert scan.stop.startswith(f'corrupt Metadata record at byte {header_end}')
    assert bag_cli.main(['info', str(broken)]) == 0
