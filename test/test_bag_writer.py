"""hosm_ros.bag without a ROS graph: schema text, BagWriter, read_bag, signals_from_bag.

Messages are serialized by rclpy (the bytes a raw subscription hands over) and read
back with two independent readers: ``mcap`` + ``mcap_ros2`` and ``rosbags``.
"""

import io
import re
import shutil
import types
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hosm_ros_msgs.msg import ActuatorState, ControllerStatus, PlantTruth, Reference, ValveCommand
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosgraph_msgs.msg import Clock

from hosm_ros.bag import (
    CHUNK_SIZE,
    BagReadError,
    CompressionType,
    BagWriter,
    QosProfile,
    SchemaNotFoundError,
    has_header_and_sample,
    message_definition,
    qos_profiles_yaml,
    read_bag,
    read_metadata,
    sample_from_cdr,
    signals_from_bag,
)
from hosm_ros.bag.schema import SEPARATOR, msg_fields

HOSM = {
    '/actuator/state': ActuatorState,
    '/actuator/command': ValveCommand,
    '/reference': Reference,
    '/controller/status': ControllerStatus,
    '/plant/truth': PlantTruth,
}
OTHER = {'/diagnostics': DiagnosticArray, '/clock': Clock}
ALL = {**HOSM, **OTHER}
PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
              'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'}
NS = 1_000_000_000


def type_name(cls):
    """``pkg/msg/Type`` of an rclpy message class (from the class, not from our code)."""
    return cls.__module__.split('.')[0] + '/msg/' + cls.__name__


def stamp(ns):
    return Time(sec=ns // NS, nanosec=ns % NS)


def make_message(cls, k):
    """A message of ``cls`` with every field set from ``k`` (distinct per field)."""
    if cls is Clock:
        return Clock(clock=stamp(k * 1_000_000))
    if cls is DiagnosticArray:
        msg = DiagnosticArray(status=[DiagnosticStatus(
            level=bytes([k % 3]), name=f'hosm/{k}', message='ok' * (k % 4), hardware_id='bench',
            values=[KeyValue(key='k', value=str(k)), KeyValue(key='x', value='')])])
        msg.header.stamp = stamp(k * 1_000_000)
        return msg
    msg = cls(sample=k)
    msg.header.stamp = stamp(1_700_000_000 * NS + k * 1_000_000)
    msg.header.frame_id = 'actuator'[:k % 9]  # every string length: every padding case
    value = float(k)
    for i, (name, kind) in enumerate(cls.get_fields_and_field_types().items()):
        if kind == 'double':
            setattr(msg, name, value + 0.001 * i)
        elif kind == 'octet' or kind == 'uint8':
            setattr(msg, name, (k + i) % 4)
        elif kind == 'boolean':
            setattr(msg, name, bool(k % 2))
    return msg


def plain(obj):
    """A message as nested dicts/lists, whichever library made it (field names from rclpy)."""
    if hasattr(obj, 'get_fields_and_field_types'):
        return {f: plain(getattr(obj, f)) for f in obj.get_fields_and_field_types()}
    if isinstance(obj, (list, tuple)):
        return [plain(x) for x in obj]
    if isinstance(obj, bytes):
        return obj[0]
    return obj


def plain_like(obj, reference):
    """``obj`` (an mcap_ros2 or rosbags message) as nested dicts keyed like ``reference``."""
    if isinstance(reference, dict):
        return {k: plain_like(getattr(obj, k), v) for k, v in reference.items()}
    if isinstance(reference, list):
        return [plain_like(x, r) for x, r in zip(obj, reference)]
    if isinstance(reference, bool):
        return bool(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def write_bag(output, n=50, settings=None, **kwargs):
    """Write ``n`` messages of every type; return what was written, per topic."""
    written = {t: [] for t in ALL}
    with BagWriter(output, settings=settings or {'mode': 'siso', 'mass': '32'}, **kwargs) as bag:
        for topic, cls in ALL.items():
            bag.add_topic(topic, type_name(cls), type_hash=f'RIHS01_{topic}',
                          qos_profiles=[QosProfile(history='unknown'),
                                        QosProfile(reliability='best_effort', depth=5)])
        for k in range(n):
            for j, (topic, cls) in enumerate(ALL.items()):
                msg = make_message(cls, k)
                log_time = 10 * NS + k * 1_000_000 + j * 1000
                bag.add(topic, log_time, serialize_message(msg), log_time - 500)
                written[topic].append((log_time, msg))
    return written


# --- schema ------------------------------------------------------------------------

@pytest.mark.parametrize('cls', list(ALL.values()), ids=lambda c: c.__name__)
def test_schema_text_defines_every_type_once(cls):
    text = message_definition(type_name(cls))
    blocks = text.split('\n' + SEPARATOR + '\n')
    # Separator lines are exactly 80 '=' and nothing else looks like one.
    assert [ln for ln in text.splitlines() if ln.startswith('===')] == [SEPARATOR] * (len(blocks) - 1)
    assert len(SEPARATOR) == 80 and set(SEPARATOR) == {'='}
    headers = [b.splitlines()[0] for b in blocks[1:]]
    assert all(re.fullmatch(r'MSG: [a-z_]+/[A-Z][A-Za-z0-9]*', h) for h in headers), headers
    defined = {type_name(cls).replace('/msg/', '/')} | {h[len('MSG: '):] for h in headers}
    assert len(defined) == len(blocks), 'a type is defined twice'
    # Every non-primitive field type of every block is defined, spelled as the field does.
    packages = [type_name(cls).split('/')[0]] + [h[5:].split('/')[0] for h in headers]
    for package, block in zip(packages, [blocks[0]] + ['\n'.join(b.splitlines()[1:]) for b in blocks[1:]]):
        for kind, _ in msg_fields(block):
            base = kind.split('[')[0]
            if base in PRIMITIVES:
                continue
            assert (base if '/' in base else f'{package}/{base}') in defined, (kind, defined)
    # The root text is the installed .msg file, verbatim (as rosbag2 stores it).
    package, name = type_name(cls).split('/msg/')
    assert blocks[0] == (Path(package_share(package)) / 'msg' / f'{name}.msg').read_text()


def package_share(package):
    from ament_index_python.packages import get_package_share_directory
    return get_package_share_directory(package)


@pytest.mark.parametrize('cls', list(HOSM.values()), ids=lambda c: c.__name__)
def test_hosm_schema_spells_header_as_rosbag2_and_parses_in_rosbags(cls):
    text = message_definition(type_name(cls))
    assert '\nMSG: std_msgs/Header\n' in text and 'MSG: std_msgs/msg/' not in text
    assert '\nMSG: builtin_interfaces/Time\n' in text
    types = get_types_from_msg(text, type_name(cls))
    assert set(types) == {type_name(cls), 'std_msgs/msg/Header', 'builtin_interfaces/msg/Time'}
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    # rosbags' field list matches rclpy's own (names in order).
    fields = [f[0] for f in store.fielddefs[type_name(cls)][1]]
    assert fields == list(cls.get_fields_and_field_types())
    assert has_header_and_sample(type_name(cls))


def test_schema_of_standard_types_matches_rosbags_jazzy_store():
    """The dependency set equals what rosbags' own Jazzy store generates for the type."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for cls in OTHER.values():
        ours = message_definition(type_name(cls))
        theirs, _ = store.generate_msgdef(type_name(cls), ros_version=2)
        names = lambda t: sorted(re.findall(r'^MSG: (\S+)$', t, flags=re.M))  # noqa: E731
        assert names(ours) == names(theirs)
    assert not has_header_and_sample('rosgraph_msgs/msg/Clock')
    assert not has_header_and_sample('diagnostic_msgs/msg/DiagnosticArray')


def test_schema_not_found_names_the_type(tmp_path):
    with pytest.raises(SchemaNotFoundError, match='hosm_ros_msgs/msg/ActuatorState'):
        message_definition('hosm_ros_msgs/msg/ActuatorState', prefixes=[str(tmp_path)])
    with pytest.raises(ValueError, match='type_name'):
        message_definition('not a type')


# --- CDR sample field ---------------------------------------------------------------

@pytest.mark.parametrize('cls', list(HOSM.values()), ids=lambda c: c.__name__)
def test_sample_from_cdr_matches_rclpy(cls):
    for frame in ('', 'a', 'abc', 'abcd', 'abcdefg', 'abcdefgh', 'x' * 13, 'ü' * 5):
        for k in (0, 1, 255, 2**32 + 7, 2**64 - 1):
            msg = cls(sample=k)
            msg.header.frame_id = frame
            data = serialize_message(msg)
            assert sample_from_cdr(data) == deserialize_message(data, cls).sample == k


# --- writer -------------------------------------------------------------------------

def test_qos_profiles_yaml_is_rosbag2_v9():
    text = qos_profiles_yaml([QosProfile(history='unknown', deadline_ns=1_500_000_000)])
    # rosbag2_storage/qos.cpp, yaml-cpp block style, version 9 (policy names as strings).
    assert text == (
        '- history: unknown\n'
        '  depth: 0\n'
        '  reliability: reliable\n'
        '  durability: volatile\n'
        '  deadline:\n'
        '    sec: 1\n'
        '    nsec: 500000000\n'
        '  lifespan:\n'
        '    sec: 9223372036\n'
        '    nsec: 854775807\n'
        '  liveliness: automatic\n'
        '  liveliness_lease_duration:\n'
        '    sec: 9223372036\n'
        '    nsec: 854775807\n'
        '  avoid_ros_namespace_conventions: false')
    assert qos_profiles_yaml([]) == '[]'


@pytest.fixture(scope='module')
def bag_file(tmp_path_factory):
    path = tmp_path_factory.mktemp('bag') / 'all.mcap'
    written = write_bag(path)
    return path, written


def test_file_layout_is_rosbag2s(bag_file):
    path, written = bag_file
    with open(path, 'rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        stats = summary.statistics
        assert stats is not None and stats.message_count == sum(map(len, written.values()))
        assert stats.channel_count == len(ALL) and stats.schema_count == len(ALL)
        assert summary.chunk_indexes and all(c.compression == '' for c in summary.chunk_indexes)
        assert all(c.message_index_offsets for c in summary.chunk_indexes)
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == set(ALL)
        for topic, channel in by_topic.items():
            assert channel.message_encoding == 'cdr'
            assert stats.channel_message_counts[channel.id] == len(written[topic])
            schema = summary.schemas[channel.schema_id]
            assert schema.name == type_name(ALL[topic]) and schema.encoding == 'ros2msg'
            assert set(channel.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert channel.metadata['topic_type_hash'] == f'RIHS01_{topic}'
            offers = yaml.safe_load(channel.metadata['offered_qos_profiles'])
            assert [o['reliability'] for o in offers] == ['reliable', 'best_effort']
            assert [o['history'] for o in offers] == ['unknown', 'keep_last']
            assert offers[1]['depth'] == 5 and offers[0]['deadline'] == {'sec': 9223372036,
                                                                        'nsec': 854775807}
        names = [m.name for m in reader.iter_metadata()]
    assert sorted(names) == ['hosm_ros', 'rosbag2']
    meta = read_metadata(path)
    assert meta['hosm_ros'] == {'mode': 'siso', 'mass': '32'}
    info = yaml.safe_load(meta['rosbag2']['serialized_metadata'])['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['ros_distro'] == 'jazzy' and info['custom_data'] == {'mode': 'siso', 'mass': '32'}
    assert info['message_count'] == stats.message_count
    assert info['relative_file_paths'] == ['all.mcap'] and info['files'][0]['path'] == 'all.mcap'
    assert info['starting_time']['nanoseconds_since_epoch'] == stats.message_start_time
    assert info['duration']['nanoseconds'] == stats.message_end_time - stats.message_start_time
    counts = {t['topic_metadata']['name']: t['message_count'] for t in info['topics_with_message_count']}
    assert counts == {t: len(v) for t, v in written.items()}
    for t in info['topics_with_message_count']:
        # BagMetadata v9 (Jazzy's yaml.hpp) holds the QoS as a YAML sequence, not as text;
        # the channel metadata keeps the text (the storage plugin's format).
        offers = t['topic_metadata']['offered_qos_profiles']
        assert isinstance(offers, list) and offers[1]['depth'] == 5
        assert offers == yaml.safe_load(by_topic[t['topic_metadata']['name']].metadata['offered_qos_profiles'])


def test_mcap_ros2_reads_back_every_field(bag_file):
    path, written = bag_file
    got = {t: [] for t in ALL}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            got[channel.topic].append((message.log_time, message.publish_time, decoded))
    for topic, items in written.items():
        assert len(got[topic]) == len(items), topic
        for (log_time, msg), (log_back, pub_back, decoded) in zip(items, got[topic]):
            assert (log_back, pub_back) == (log_time, log_time - 500)
            expected = plain(msg)
            assert plain_like(decoded, expected) == expected, topic


def test_rosbags_reads_back_every_field(bag_file):
    path, written = bag_file
    got = {t: [] for t in ALL}
    with AnyReader([path]) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == {t: len(v) for t, v in written.items()}
        for connection, log_time, raw in reader.messages():
            got[connection.topic].append((log_time, reader.deserialize(raw, connection.msgtype)))
    for topic, items in written.items():
        assert [t for t, _ in got[topic]] == [t for t, _ in items]
        for (_, msg), (_, back) in zip(items, got[topic]):
            expected = plain(msg)
            assert plain_like(back, expected) == expected, topic


def test_read_bag_and_bytesio_give_the_same_messages(bag_file):
    path, written = bag_file
    stream = io.BytesIO()
    write_bag(stream)
    assert not stream.closed  # a stream given is not closed by the writer
    copy = path.parent / 'from_bytesio.mcap'
    copy.write_bytes(stream.getvalue())
    for bag in (read_bag(path), read_bag(copy)):
        assert {t: len(v) for t, v in bag.items()} == {t: len(v) for t, v in written.items()}
        assert [m.sample for m in bag['/actuator/state']] == list(range(50))
    only = read_bag(path, topics=['/clock'])
    assert list(only) == ['/clock'] and only['/clock'][7].clock.nanosec == 7_000_000


def test_chunks_are_small_and_closed_chunks_survive_a_crash(tmp_path):
    """Without close(), the file on disk already holds every closed chunk."""
    path = tmp_path / 'killed.mcap'
    bag = BagWriter(path, settings={'run': 'crash'})
    bag.add_topic('/actuator/state', type_name(ActuatorState))
    data = [serialize_message(make_message(ActuatorState, k)) for k in range(2000)]
    for k, d in enumerate(data):
        bag.add('/actuator/state', k * 1_000_000, d)
    snapshot = tmp_path / 'snapshot.mcap'
    shutil.copy(path, snapshot)  # what a SIGKILL now would leave
    recovered = []
    with open(snapshot, 'rb') as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Message):
                    recovered.append(sample_from_cdr(record.data))
        except Exception:  # the truncated tail
            pass
    per_chunk = CHUNK_SIZE // (len(data[0]) + 31) + 1  # 31 = MCAP message record header
    assert recovered == list(range(len(recovered)))
    assert len(data) - per_chunk <= len(recovered) < len(data)
    with pytest.raises(BagReadError, match='recover=True'):
        read_bag(snapshot)
    assert [m.sample for m in read_bag(snapshot, recover=True)['/actuator/state']] == recovered
    assert read_metadata(snapshot, recover=True)['hosm_ros'] == {'run': 'crash'}
    bag.close()
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    sizes = [c.uncompressed_size for c in summary.chunk_indexes]
    assert summary.statistics.message_count == len(data)
    assert len(sizes) >= len(data) // per_chunk and max(sizes) <= CHUNK_SIZE + 200


def test_flush_stale_closes_an_old_chunk(tmp_path, monkeypatch):
    now = [100.0]  # s, the writer's steady clock, stepped by the test (a stall cannot age it)
    monkeypatch.setattr('hosm_ros.bag.writer.time', types.SimpleNamespace(monotonic=lambda: now[0]))
    path = tmp_path / 'slow.mcap'
    bag = BagWriter(path, max_chunk_age_s=0.05)
    bag.add_topic('/clock', type_name(Clock))
    bag.add('/clock', 1, serialize_message(Clock()))
    now[0] += 0.05
    assert not bag.flush_stale()  # not older than max_chunk_age_s yet
    size = path.stat().st_size
    now[0] += 0.001
    assert bag.flush_stale()
    assert path.stat().st_size > size  # the chunk is on disk
    bag.close()
    assert bag.closed
    bag.close()  # twice is fine


def test_writer_refuses_what_rosbag2_would_not_read(tmp_path):
    path = tmp_path / 'x.mcap'
    path.write_bytes(b'previous run')
    with pytest.raises(FileExistsError):
        BagWriter(path)
    with pytest.raises(ValueError, match='compression'):
        BagWriter(io.BytesIO(), compression=CompressionType.LZ4)
    with BagWriter(io.BytesIO()) as bag:
        bag.add_topic('/a', 'hosm_ros_msgs/ActuatorState')  # pkg/Type accepted
        assert bag.topics == {'/a': 'hosm_ros_msgs/msg/ActuatorState'}
        with pytest.raises(ValueError, match='registered'):
            bag.add_topic('/a', 'hosm_ros_msgs/msg/ValveCommand')
        with pytest.raises(KeyError):
            bag.add('/unknown', 0, b'')
    with pytest.raises(KeyError):  # closed: refused, not silently dropped
        bag.add('/a', 0, serialize_message(ActuatorState()))


def test_zstd_chunks_read_back(tmp_path):
    path = tmp_path / 'z.mcap'
    written = write_bag(path, n=20, compression=CompressionType.ZSTD)
    with open(path, 'rb') as f:
        assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {'zstd'}
    with AnyReader([path]) as reader:
        assert sum(c.msgcount for c in reader.connections) == sum(map(len, written.values()))


# --- signals_from_bag ---------------------------------------------------------------

T_NS = 1_000_000  # 1 kHz


def synthetic_run(path, n=100, skip_commands=(10, 11), skip_reference=(30,), skip_status=(20,),
                  with_truth=True, reference_offset_ns=300_000):
    """A run with known holes; returns the messages written, per topic and sample."""
    t0 = 5 * NS
    sent = {t: {} for t in HOSM}
    with BagWriter(path) as bag:
        for topic, cls in HOSM.items():
            if topic != '/plant/truth' or with_truth:
                bag.add_topic(topic, type_name(cls))
        # Out of order in the file, and one state sent twice: alignment is by sample.
        for k in list(range(n))[::-1] + [n // 2]:
            ts = t0 + k * T_NS
            for topic, cls in HOSM.items():
                if (topic == '/actuator/command' and k in skip_commands
                        or topic == '/reference' and k in skip_reference
                        or topic == '/controller/status' and k in skip_status
                        or topic == '/plant/truth' and not with_truth):
                    continue
                msg = make_message(cls, k)
                msg.header.stamp = stamp(ts + (reference_offset_ns if topic == '/reference' else 0))
                if topic == '/reference':
                    msg.sample = 1000 + k  # reference samples have their own counter
                bag.add(topic, ts, serialize_message(msg))
                sent[topic].setdefault(k, msg)
    return sent


def test_signals_align_by_sample_and_stamp(tmp_path):
    path = tmp_path / 'run.mcap'
    sent = synthetic_run(path)
    s = signals_from_bag(path)
    kept = [k for k in range(100) if k not in (10, 11)]
    assert s['missing_commands'] == 2
    assert s['sample'].tolist() == kept
    state = [sent['/actuator/state'][k] for k in kept]
    np.testing.assert_array_equal(s['t'], [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                                           for m in state])
    for key, field in (('position', 'position'), ('velocity', 'velocity'),
                       ('pressure_p', 'pressure_p'), ('pressure_n', 'pressure_n')):
        assert s[key].tolist() == [getattr(m, field) for m in state]
    cmd = [sent['/actuator/command'][k] for k in kept]
    assert s['u_p'].tolist() == [m.u_p for m in cmd] and s['u_n'].tolist() == [m.u_n for m in cmd]
    # Reference: matched by stamp (0.3 periods away, inside half a period), not by its counter.
    ref = [sent['/reference'].get(k) for k in kept]
    expected = [np.nan if m is None else m.position for m in ref]
    np.testing.assert_array_equal(s['position_ref'], expected)
    np.testing.assert_array_equal(s['pressure_ref'], [np.nan if m is None else m.pressure_p for m in ref])
    np.testing.assert_array_equal(s['velocity_ref'], [np.nan if m is None else m.velocity for m in ref])
    assert s['missing_reference'] == 1
    status = [sent['/controller/status'].get(k) for k in kept]
    assert s['saturated'].dtype == bool
    assert s['saturated'].tolist() == [False if m is None else m.saturated for m in status]
    assert s['phase'].tolist() == [-1 if m is None else m.phase for m in status]
    np.testing.assert_array_equal(s['surface'], [np.nan if m is None else m.surface for m in status])
    np.testing.assert_array_equal(s['sigma_2'], [np.nan if m is None else m.sigma_2 for m in status])
    assert s['missing_status'] == 1
    truth = [sent['/plant/truth'][k] for k in kept]
    assert s['air_consumed'].tolist() == [m.air_consumed for m in truth]
    assert s['true_position'].tolist() == [m.position for m in truth]
    assert s['true_pressure_p'].tolist() == [m.pressure_p for m in truth]
    assert s['true_pressure_n'].tolist() == [m.pressure_n for m in truth]
    lengths = {k: len(v) for k, v in s.items() if isinstance(v, np.ndarray)}
    assert set(lengths.values()) == {len(kept)}


def test_signals_hold_the_command_in_force_where_none_answers(tmp_path):
    # Commands 10 and 11 missing: with hold_commands every state stays, those two with
    # command 9's voltages (what the driver held), flagged unanswered.
    # Status 10 is missing too (the controller did not answer 10): not counted missing.
    path = tmp_path / 'run.mcap'
    sent = synthetic_run(path, skip_status=(10, 20))
    s = signals_from_bag(path, hold_commands=True)
    assert s['sample'].tolist() == list(range(100)) and s['missing_commands'] == 2
    assert s['answered'].tolist() == [k not in (10, 11) for k in range(100)]
    in_force = [sent['/actuator/command'][9 if k in (10, 11) else k] for k in range(100)]
    assert s['u_p'].tolist() == [m.u_p for m in in_force] and s['u_n'].tolist() == [m.u_n for m in in_force]
    assert s['position'].tolist() == [sent['/actuator/state'][k].position for k in range(100)]
    assert s['missing_status'] == 1  # 20 only: of the answered samples, as without hold_commands
    status = [sent['/controller/status'].get(9 if k in (10, 11) else k) for k in range(100)]
    assert s['saturated'].tolist() == [False if m is None else m.saturated for m in status]
    assert s['phase'].tolist() == [-1 if m is None else m.phase for m in status]
    assert s['phase'][10] == s['phase'][9] != -1  # the held command's status
    lengths = {k: len(v) for k, v in s.items() if isinstance(v, np.ndarray)}
    assert set(lengths.values()) == {100}
    # No command before the first one: 0 V, the driver's start-up command.
    first = tmp_path / 'late_start.mcap'
    synthetic_run(first, n=10, skip_commands=(0, 1))
    s = signals_from_bag(first, hold_commands=True)
    assert s['u_p'][:2].tolist() == [0.0, 0.0] and s['answered'].tolist() == [False, False] + [True] * 8


def test_signals_reference_is_the_nearest_within_half_a_period(tmp_path):
    path = tmp_path / 'late.mcap'
    sent = synthetic_run(path, n=20, skip_commands=(), skip_reference=(), skip_status=(),
                         reference_offset_ns=600_000)
    # Reference k is stamped (k + 0.6) T: state k's nearest is reference k - 1, 0.4 T
    # away; state 0 has none within T / 2.
    s = signals_from_bag(path)
    expected = [np.nan] + [sent['/reference'][k - 1].position for k in range(1, 20)]
    np.testing.assert_array_equal(s['position_ref'], expected)
    assert s['missing_reference'] == 1


def test_signals_leave_out_the_keys_of_absent_topics(tmp_path):
    path = tmp_path / 'hw.mcap'
    synthetic_run(path, n=10, skip_commands=(), with_truth=False)
    s = signals_from_bag(path)
    assert s['missing_commands'] == 0 and len(s['t']) == 10
    for key in ('air_consumed', 'true_position', 'true_pressure_p', 'true_pressure_n',
                'missing_truth'):
        assert key not in s
    empty = tmp_path / 'empty.mcap'
    with BagWriter(empty) as bag:
        bag.add_topic('/clock', type_name(Clock))
        bag.add('/clock', 1, serialize_message(Clock()))
    assert signals_from_bag(empty) == {'missing_commands': 0}
