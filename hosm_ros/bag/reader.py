"""Read hosm_ros recordings back: decoded messages, metadata and aligned signals.

Decoding uses ``mcap`` with the ``mcap_ros2`` decoder (imported on first use:
:func:`decoder_factory`), from the schema text stored in the file, so no ROS
installation is needed. :func:`signals_from_bag` turns a run into
the per-sample arrays :func:`hosm_ros.core.metrics.compute_metrics` takes.

A file whose writer was killed has no summary; ``recover=True`` then reads, in file
order, every record of its closed chunks (the open chunk at the kill is lost).

Every function that takes a path also takes a rosbag2 bag directory (``metadata.yaml``
beside the ``.mcap`` files, :mod:`hosm_ros.bag.directory`): the files it names are read
one after the other, as one recording.
"""

from __future__ import annotations

import heapq
import os
import struct
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Iterable, Iterator

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from .optional import import_optional

__all__ = [
    "STATE_TOPIC",
    "COMMAND_TOPIC",
    "REFERENCE_TOPIC",
    "STATUS_TOPIC",
    "TRUTH_TOPIC",
    "DIAGNOSTICS_TOPIC",
    "CLOCK_TOPIC",
    "DEFAULT_TOPICS",
    "BagReadError",
    "BagTopic",
    "bag_topics",
    "decoder_factory",
    "iter_raw_messages",
    "read_bag",
    "read_metadata",
    "sample_from_cdr",
    "signals_from_bag",
]

# The topic contract of hosm_ros.
STATE_TOPIC = "/actuator/state"  # hosm_ros_msgs/ActuatorState
COMMAND_TOPIC = "/actuator/command"  # hosm_ros_msgs/ValveCommand
REFERENCE_TOPIC = "/reference"  # hosm_ros_msgs/Reference
STATUS_TOPIC = "/controller/status"  # hosm_ros_msgs/ControllerStatus
TRUTH_TOPIC = "/plant/truth"  # hosm_ros_msgs/PlantTruth
DIAGNOSTICS_TOPIC = "/diagnostics"  # diagnostic_msgs/DiagnosticArray
CLOCK_TOPIC = "/clock"  # rosgraph_msgs/Clock, lock-step runs only
DEFAULT_TOPICS = (STATE_TOPIC, COMMAND_TOPIC, REFERENCE_TOPIC, STATUS_TOPIC, TRUTH_TOPIC,
                  DIAGNOSTICS_TOPIC, CLOCK_TOPIC)

_NS = 1_000_000_000
_U32 = struct.Struct("<I")
_U64 = {1: struct.Struct("<Q"), 0: struct.Struct(">Q")}  # by CDR endianness flag
_U32_BY_FLAG = {1: _U32, 0: struct.Struct(">I")}
_TIME = {1: struct.Struct("<iI"), 0: struct.Struct(">iI")}  # int32 sec, uint32 nanosec


class BagReadError(McapError):
    """The file cannot be read as asked (no summary, truncated, not MCAP)."""


def time_from_cdr(data: bytes) -> int:
    """ns of the ``builtin_interfaces/Time`` a serialized message starts with: the
    ``header.stamp`` of a message with a std_msgs/Header first, the time of a
    ``rosgraph_msgs/Clock``. Read from the CDR bytes (4-byte encapsulation, ``int32
    sec``, ``uint32 nanosec``) without decoding the message."""
    sec, nanosec = _TIME[data[1] & 1].unpack_from(data, 4)
    return sec * _NS + nanosec


def sample_from_cdr(data: bytes) -> int:
    """The ``sample`` field of a serialized ``header, uint64 sample, ...`` message.

    Reads it from the CDR bytes without decoding the message: 4-byte encapsulation,
    ``int32 sec``, ``uint32 nanosec``, ``string frame_id`` (``uint32`` length with the
    NUL, then the characters), padding to 8 bytes from the start of the payload, then
    the ``uint64``. Valid for every hosm_ros_msgs type
    (:func:`hosm_ros.bag.schema.has_header_and_sample`).
    """
    flag = data[1] & 1  # encapsulation kind: 0x0001 CDR_LE, 0x0000 CDR_BE
    length = _U32_BY_FLAG[flag].unpack_from(data, 12)[0]
    offset = (12 + length + 7) & ~7  # payload offset of the end of frame_id, aligned to 8
    return _U64[flag].unpack_from(data, 4 + offset)[0]


def _iter_records_recovering(stream) -> Iterator[Any]:
    """Records of a possibly truncated file, in file order, up to the first broken one."""
    try:
        yield from StreamReader(stream, skip_magic=False).records
    except (McapError, EOFError, ValueError, struct.error, MemoryError):
        return


def _iter_raw(path: str | os.PathLike, topics: Iterable[str] | None,
              recover: bool) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """``(schema, channel, message)`` in file order (chunk by chunk).

    The reader's log-time ordering costs ~50 us a message (a heap in Python); callers
    sort per topic instead.
    """
    wanted = None if topics is None else set(topics)
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        try:
            summary = reader.get_summary()
        except (McapError, EOFError, ValueError, struct.error) as exc:
            summary = None
            error: Exception | None = exc
        else:
            error = None
        if summary is not None:
            yield from reader.iter_messages(topics=None if wanted is None else sorted(wanted),
                                            log_time_order=False)
            return
        if not recover:
            raise BagReadError(
                f"{os.fspath(path)}: no MCAP summary (was the recorder killed?"
                f"{' ' + str(error) if error else ''}); pass recover=True to read its "
                "closed chunks")
        stream.seek(0)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for record in _iter_records_recovering(stream):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or (wanted is not None and channel.topic not in wanted):
                    continue
                yield schemas.get(channel.schema_id), channel, record


def _files(path: str | os.PathLike) -> list:
    from .directory import bag_files  # the directory module imports this one's package

    return bag_files(path)


def _iter_decoded(path, topics, recover) -> Iterator[tuple[str, int, Any]]:
    for file in _files(path):
        yield from _iter_decoded_file(file, topics, recover)


def decoder_factory():
    """``mcap_ros2.decoder.DecoderFactory()``: the decoder of ``ros2msg``/``cdr`` channels.

    Imported here, on first use, so that writing a bag needs only ``mcap``; raises
    :class:`~hosm_ros.bag.optional.MissingModuleError` (naming ``mcap-ros2-support``)
    when it is not installed.
    """
    return import_optional("mcap_ros2.decoder", "decoding a bag's messages").DecoderFactory()


def _iter_decoded_file(path, topics, recover) -> Iterator[tuple[str, int, Any]]:
    factory = decoder_factory()
    decoders: dict[int, Any] = {}  # by channel id: one file's ids only
    for schema, channel, message in _iter_raw(path, topics, recover):
        decode = decoders.get(channel.id)
        if decode is None:
            decode = factory.decoder_for(channel.message_encoding, schema)
            if decode is None:
                raise BagReadError(f"topic {channel.topic}: no decoder for message encoding "
                                   f"{channel.message_encoding!r} with schema "
                                   f"{getattr(schema, 'encoding', None)!r}")
            decoders[channel.id] = decode
        yield channel.topic, message.log_time, decode(message.data)


def read_bag(path: str | os.PathLike, topics: Iterable[str] | None = None, *,
             recover: bool = False) -> dict[str, list]:
    """Every message of the file, decoded, per topic, in log-time order.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.mcap`` file, or a bag directory.
    topics : iterable of str, optional
        Only these topics (default: all).
    recover : bool
        Read a file without summary (writer killed) from its closed chunks, in file
        order, instead of raising :class:`BagReadError`.

    Returns
    -------
    dict of str to list
        Topic to its messages, as ``mcap_ros2`` decodes them (attribute access as on
        rclpy messages: ``m.header.stamp.sec``, ``m.sample``).
    """
    timed: dict[str, list] = defaultdict(list)
    for topic, log_time, message in _iter_decoded(path, topics, recover):
        timed[topic].append((log_time, message))
    out = {}
    for topic, items in timed.items():
        items.sort(key=lambda item: item[0])  # stable: file order among equal times
        out[topic] = [message for _, message in items]
    return out


def read_metadata(path: str | os.PathLike, *, recover: bool = False) -> dict[str, dict[str, str]]:
    """The MCAP metadata records of the file (or of the files of a bag directory, in
    order): name to key/value map (last record wins)."""
    out: dict[str, dict[str, str]] = {}
    for file in _files(path):
        out.update(_read_metadata_file(file, recover))
    return out


def _read_metadata_file(path, recover: bool) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as stream:
        try:
            reader = make_reader(stream)
            if reader.get_summary() is not None:
                for record in reader.iter_metadata():
                    out[record.name] = dict(record.metadata)
                return out
        except (McapError, EOFError, ValueError, struct.error) as exc:
            if not recover:
                raise BagReadError(f"{os.fspath(path)}: {exc}") from exc
        if not recover:
            raise BagReadError(f"{os.fspath(path)}: no MCAP summary; pass recover=True")
        stream.seek(0)
        for record in _iter_records_recovering(stream):
            if isinstance(record, Metadata):
                out[record.name] = dict(record.metadata)
    return out


# --- raw messages, for playback ---------------------------------------------------------

@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag, from its files' summaries."""

    topic: str
    type: str  # pkg/msg/Type (the schema name)
    offered_qos_profiles: str  # YAML text of the channel metadata ("" if none)
    type_hash: str  # RIHS01_... ("" if none)
    message_count: int  # over all files
    message_encoding: str


def _summary_of(path) -> Any:
    with open(path, "rb") as stream:
        try:
            summary = make_reader(stream).get_summary()
        except (McapError, EOFError, ValueError, struct.error) as exc:
            raise BagReadError(f"{os.fspath(path)}: no readable MCAP summary ({exc}); "
                               f"hosm-bag recover {os.fspath(path)} makes a complete file") from None
    if summary is None or summary.statistics is None:
        raise BagReadError(f"{os.fspath(path)}: no MCAP summary (was the recorder killed?); "
                           f"hosm-bag recover {os.fspath(path)} makes a complete file")
    return summary


def bag_topics(path: str | os.PathLike) -> tuple[dict[str, BagTopic], int | None, int | None]:
    """The topics of a bag (file or bag directory) and its first and last log times, ns.

    Every file must be complete (summary with statistics). The first file that has a
    topic gives its type, QoS and hash. Times are None for a bag without messages.

    Raises
    ------
    BagReadError
        A file has no summary (``hosm-bag recover`` makes one).
    """
    topics: dict[str, BagTopic] = {}
    counts: dict[str, int] = defaultdict(int)
    start = end = None
    for file in _files(path):
        summary = _summary_of(file)
        stats = summary.statistics
        for channel in summary.channels.values():
            counts[channel.topic] += stats.channel_message_counts.get(channel.id, 0)
            if channel.topic not in topics:
                schema = summary.schemas.get(channel.schema_id)
                topics[channel.topic] = BagTopic(
                    channel.topic, schema.name if schema is not None else "",
                    channel.metadata.get("offered_qos_profiles", ""),
                    channel.metadata.get("topic_type_hash", ""), 0, channel.message_encoding)
        if stats.message_count:
            start = stats.message_start_time if start is None else min(start, stats.message_start_time)
            end = stats.message_end_time if end is None else max(end, stats.message_end_time)
    out = {t: BagTopic(i.topic, i.type, i.offered_qos_profiles, i.type_hash, counts[t],
                       i.message_encoding) for t, i in topics.items()}
    return out, start, end


def _iter_file_raw(path, topics: list[str] | None, start_ns: int | None):
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        for _, channel, message in reader.iter_messages(topics=topics, start_time=start_ns,
                                                        log_time_order=True):
            yield message.log_time, channel.topic, message.publish_time, message.data


def iter_raw_messages(path: str | os.PathLike, topics: Iterable[str] | None = None,
                      start_ns: int | None = None) -> Iterator[tuple[int, str, int, bytes]]:
    """``(log_time, topic, publish_time, data)`` of a bag in log-time order, undecoded.

    Streams (a chunk at a time per file); the files of a bag directory are merged by log
    time. ``start_ns``: only messages logged at or after it. Files must be complete.
    """
    wanted = None if topics is None else sorted(set(topics))
    files = _files(path)
    for file in files:
        _summary_of(file)  # a clear error before the first message, not in the middle
    streams = [_iter_file_raw(f, wanted, start_ns) for f in files]
    if len(streams) == 1:
        yield from streams[0]
    else:
        yield from heapq.merge(*streams, key=lambda item: item[0])


# --- signals -----------------------------------------------------------------------

def _stamp_ns(message) -> int:
    return int(message.header.stamp.sec) * _NS + int(message.header.stamp.nanosec)


def _first_by_sample(messages: list) -> tuple[np.ndarray, list]:
    """Sorted unique samples and, for each, the first message that carried it."""
    if not messages:
        return np.zeros(0, dtype=np.uint64), []
    samples = np.fromiter((m.sample for m in messages), dtype=np.uint64, count=len(messages))
    unique, first = np.unique(samples, return_index=True)
    return unique, [messages[i] for i in first]


def _lookup(sorted_keys: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index into ``sorted_keys`` of each query, -1 where absent."""
    if sorted_keys.size == 0:
        return np.full(queries.shape, -1, dtype=np.int64)
    idx = np.searchsorted(sorted_keys, queries)
    idx_clipped = np.minimum(idx, sorted_keys.size - 1)
    found = sorted_keys[idx_clipped] == queries
    return np.where(found, idx_clipped, -1).astype(np.int64)


def _nearest(sorted_keys: np.ndarray, queries: np.ndarray, tolerance: int) -> np.ndarray:
    """Index of the nearest key within ``tolerance`` (inclusive), -1 where none."""
    if sorted_keys.size == 0:
        return np.full(queries.shape, -1, dtype=np.int64)
    right = np.clip(np.searchsorted(sorted_keys, queries), 0, sorted_keys.size - 1)
    left = np.clip(right - 1, 0, sorted_keys.size - 1)
    d_right = np.abs(sorted_keys[right] - queries)
    d_left = np.abs(sorted_keys[left] - queries)
    best = np.where(d_left <= d_right, left, right)
    distance = np.minimum(d_left, d_right)
    return np.where(distance <= tolerance, best, -1).astype(np.int64)


def _column(messages: list, idx: np.ndarray, getter, dtype=float, missing=np.nan) -> np.ndarray:
    values = np.fromiter((getter(m) for m in messages), dtype=dtype, count=len(messages))
    out = np.full(idx.shape, missing, dtype=dtype)
    hit = idx >= 0
    out[hit] = values[idx[hit]]
    return out


def signals_from_bag(path: str | os.PathLike, *, recover: bool = False,
                     command_topic: str = COMMAND_TOPIC,
                     status_topic: str = STATUS_TOPIC,
                     hold_commands: bool = False) -> dict[str, Any]:
    """Per-sample signals of a recorded run, aligned on the state's ``sample`` counter.

    One entry per ``/actuator/state`` sample that has an ``/actuator/command``
    answering it (same ``sample``), sorted by sample; a sample seen twice counts once.
    With ``hold_commands``, one per state sample: a sample no command answers gets the
    command in force at it, the last one before it, as the driver holds it (0 V before
    the first; a watchdog trip's 0 V is not in the bag), with that command's status, and
    ``answered`` (bool) says which samples had their own. ``command_topic`` and ``status_topic`` name other
    topics of those types (a controller replayed with remapped outputs, e.g.
    ``/replay/command``); the keys below are the same.

    Returns
    -------
    dict
        1-D arrays of equal length, keyed:

        * ``sample`` (int64) and ``t`` (s, the state's stamp), ``position`` (m),
          ``velocity`` (m/s), ``pressure_p``, ``pressure_n`` (Pa), from ``/actuator/state``;
        * ``position_ref`` (m), ``velocity_ref`` (m/s), ``pressure_ref`` (Pa) from the
          ``/reference`` sample whose stamp is nearest the state's, within half a
          sampling period (else NaN);
        * ``u_p``, ``u_n`` (V) from ``/actuator/command``;
        * ``saturated`` (bool, False where missing), ``surface`` (m/s^2), ``phase``
          (int16, -1 where missing), ``sigma_2`` (Pa) from ``/controller/status``;
        * ``air_consumed`` (kg), ``true_position`` (m), ``true_pressure_p``,
          ``true_pressure_n`` (Pa), ``u_p_applied``, ``u_n_applied`` (V, the valves'
          openings) from ``/plant/truth``;

        and integer counts: ``missing_commands`` (state samples without a command:
        dropped, or held with ``hold_commands``), and ``missing_reference``,
        ``missing_status``, ``missing_truth`` (kept samples with NaN/default values;
        for the status, the answered samples only). A topic absent from the file leaves its
        keys (and its count) out; without ``/actuator/state`` only
        ``missing_commands`` = 0 is returned; without ``/actuator/command`` no sample
        is dropped.
    """
    topics = (STATE_TOPIC, command_topic, REFERENCE_TOPIC, status_topic, TRUTH_TOPIC)
    bag = read_bag(path, topics, recover=recover)
    if command_topic != COMMAND_TOPIC:
        bag.pop(COMMAND_TOPIC, None)
        if command_topic in bag:
            bag[COMMAND_TOPIC] = bag.pop(command_topic)
    if status_topic != STATUS_TOPIC:
        bag.pop(STATUS_TOPIC, None)
        if status_topic in bag:
            bag[STATUS_TOPIC] = bag.pop(status_topic)
    out: dict[str, Any] = {}
    if not bag.get(STATE_TOPIC):
        out["missing_commands"] = 0
        return out

    samples, states = _first_by_sample(bag[STATE_TOPIC])
    if COMMAND_TOPIC in bag:
        cmd_samples, commands = _first_by_sample(bag[COMMAND_TOPIC])
        cmd_idx = _lookup(cmd_samples, samples)
        keep = cmd_idx >= 0
        out["missing_commands"] = int(np.count_nonzero(~keep))
        if hold_commands:
            out["answered"] = keep
            last = np.maximum.accumulate(np.where(keep, np.arange(keep.size), -1))  # last answered so far

            def held(idx: np.ndarray) -> np.ndarray:
                """Per state sample: ``idx`` of the last answered sample at or before it."""
                return np.where(last >= 0, idx[np.maximum(last, 0)], -1)

            cmd_idx = held(cmd_idx)
        else:
            samples, cmd_idx = samples[keep], cmd_idx[keep]
            states = [s for s, k in zip(states, keep) if k]
    else:
        out["missing_commands"] = 0
    state_idx = np.arange(len(states), dtype=np.int64)
    stamps = np.fromiter((_stamp_ns(m) for m in states), dtype=np.int64, count=len(states))

    out["sample"] = samples.astype(np.int64)
    out["t"] = stamps / _NS
    out["position"] = _column(states, state_idx, lambda m: m.position)
    out["velocity"] = _column(states, state_idx, lambda m: m.velocity)
    out["pressure_p"] = _column(states, state_idx, lambda m: m.pressure_p)
    out["pressure_n"] = _column(states, state_idx, lambda m: m.pressure_n)

    if REFERENCE_TOPIC in bag:
        references = bag[REFERENCE_TOPIC]
        ref_stamps = np.fromiter((_stamp_ns(m) for m in references), dtype=np.int64,
                                 count=len(references))
        ref_stamps, first = np.unique(ref_stamps, return_index=True)
        references = [references[i] for i in first]
        period_source = stamps if stamps.size >= 2 else ref_stamps
        period = int(np.median(np.diff(period_source))) if period_source.size >= 2 else 0
        ref_idx = _nearest(ref_stamps, stamps, period // 2)
        out["position_ref"] = _column(references, ref_idx, lambda m: m.position)
        out["velocity_ref"] = _column(references, ref_idx, lambda m: m.velocity)
        out["pressure_ref"] = _column(references, ref_idx, lambda m: m.pressure_p)
        out["missing_reference"] = int(np.count_nonzero(ref_idx < 0))

    if COMMAND_TOPIC in bag:
        before_first = 0.0 if hold_commands else np.nan  # (never used without hold_commands)
        out["u_p"] = _column(commands, cmd_idx, lambda m: m.u_p, missing=before_first)
        out["u_n"] = _column(commands, cmd_idx, lambda m: m.u_n, missing=before_first)

    if STATUS_TOPIC in bag:
        st_samples, statuses = _first_by_sample(bag[STATUS_TOPIC])
        st_idx = _lookup(st_samples, samples)
        out["missing_status"] = int(np.count_nonzero((st_idx < 0) & out.get("answered", True)))  # answered ones
        if "answered" in out:
            st_idx = held(st_idx)  # a held command's status: saturated or not, as it was sent
        out["saturated"] = _column(statuses, st_idx, lambda m: bool(m.saturated), bool, False)
        out["surface"] = _column(statuses, st_idx, lambda m: m.surface)
        out["phase"] = _column(statuses, st_idx, lambda m: m.phase, np.int16, -1)
        out["sigma_2"] = _column(statuses, st_idx, lambda m: m.sigma_2)

    if TRUTH_TOPIC in bag:
        tr_samples, truths = _first_by_sample(bag[TRUTH_TOPIC])
        tr_idx = _lookup(tr_samples, samples)
        out["air_consumed"] = _column(truths, tr_idx, lambda m: m.air_consumed)
        out["true_position"] = _column(truths, tr_idx, lambda m: m.position)
        out["true_pressure_p"] = _column(truths, tr_idx, lambda m: m.pressure_p)
        out["true_pressure_n"] = _column(truths, tr_idx, lambda m: m.pressure_n)
        out["u_p_applied"] = _column(truths, tr_idx, lambda m: m.u_p_applied)
        out["u_n_applied"] = _column(truths, tr_idx, lambda m: m.u_n_applied)
        out["missing_truth"] = int(np.count_nonzero(tr_idx < 0))
    return out
