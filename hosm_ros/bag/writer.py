"""An MCAP writer for CDR bytes that rclpy already serialized, in rosbag2's layout.

The file is what ``ros2 bag record -s mcap`` (Jazzy) writes, so rosbag2, Foxglove,
PlotJuggler, ``mcap_ros2`` and ``rosbags`` open it:

* header profile ``ros2``;
* per topic one schema (``name`` = ``pkg/msg/Type``, encoding ``ros2msg``, the text of
  :func:`hosm_ros.bag.schema.message_definition`) and one channel (message encoding
  ``cdr``, metadata ``offered_qos_profiles``, the publishers' QoS as rosbag2 v9 YAML,
  and ``topic_type_hash``, ``RIHS01_...``);
* messages with ``log_time`` = receive time and ``publish_time`` = source time, in
  integer nanoseconds;
* chunked, uncompressed (rosbag2's default; it also reads zstd chunks, see
  ``compression``), with message indexes, chunk indexes and a Statistics record;
* metadata record ``hosm_ros`` (the run settings, written at once) and, on
  :meth:`BagWriter.close`, ``rosbag2`` / ``serialized_metadata`` (BagMetadata v9 YAML,
  :meth:`BagWriter.rosbag2_info`; in v9 ``offered_qos_profiles`` is a YAML sequence
  there, while the channel metadata keeps it as YAML text).

Crash safety: a file path is written unbuffered, so each chunk reaches the operating
system the moment it closes. A killed process loses only the open chunk, at most
:data:`CHUNK_SIZE` bytes or :data:`MAX_CHUNK_AGE_S` seconds of data; the closed chunks
can be read back with ``mcap.stream_reader.StreamReader``.

Write failures (a full disk, ``ENOSPC``; a file size limit, ``EFBIG``; an I/O error):
the first ``OSError`` from the file ends the writer. It raises :class:`BagWriteError`
(an ``OSError`` with the path and :attr:`BagWriter.messages_on_disk`, the messages
of the chunks that were closed before it), closes the file without trying to write
anything more, and refuses further writes; ``close()`` is then a no-op. What reached
the disk is a file without summary: ``hosm-bag recover`` rewrites its closed chunks.

This module imports no ROS package.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Iterable, Mapping, Sequence, Union

import yaml
from mcap.writer import CompressionType, IndexType, Writer

from .schema import SCHEMA_ENCODING, message_definition, normalize_type

__all__ = [
    "CHUNK_SIZE",
    "MAX_CHUNK_AGE_S",
    "PROFILE",
    "MESSAGE_ENCODING",
    "SETTINGS_METADATA",
    "ROSBAG2_METADATA",
    "DURATION_INFINITE_NS",
    "CompressionType",
    "BagWriteError",
    "QosProfile",
    "qos_profiles_yaml",
    "BagWriter",
]

# Chunk size, bytes. The hosm topics carry 5 x 1 kHz messages of 50-140 bytes of CDR,
# about 600 kB/s with the 31-byte MCAP message record header. A 32 KiB chunk closes
# every ~55 ms of that traffic (still < 100 ms if messages were half as big), so a
# SIGKILL loses ~55 ms; closing one costs ~0.5 ms (CRC, message index in Python).
# rosbag2's default, 768 KiB, would be ~1.3 s of data per lost chunk.
CHUNK_SIZE = 32 * 1024
# A chunk older than this, s, is closed on the next add() or flush_stale(): the loss at a
# kill is then at most ~50 ms of data at any rate (one 1 kHz topic fills 32 KiB in
# ~330 ms; a quiet topic could keep a chunk open for minutes). Cost: at most 20 chunk
# closes a second (~1 % of a core) and ~0.9 kB of chunk index in memory per chunk
# (~65 MB per hour at that pace) until close() writes the summary.
MAX_CHUNK_AGE_S = 0.05

PROFILE = "ros2"  # MCAP header profile rosbag2 writes and checks
MESSAGE_ENCODING = "cdr"
LIBRARY = "hosm_ros.bag"
SETTINGS_METADATA = "hosm_ros"  # metadata record with the caller's run settings
ROSBAG2_METADATA = "rosbag2"  # metadata record rosbag2 reads, key "serialized_metadata"
ROSBAG2_METADATA_VERSION = 9  # BagMetadata version of Jazzy (QoS policies as strings)
ROS_DISTRO = "jazzy"

# RMW_DURATION_INFINITE, ns: what Jazzy RMWs report for "no deadline/lifespan/lease".
DURATION_INFINITE_NS = 2**63 - 1
# Bytes a message adds to the file besides its data: its Message record's opcode 1,
# length 8, channel id 2, sequence 4, log and publish time 8 + 8, and its entry in the
# chunk's message index, 16 (log time, offset). Used to count the open chunk's size.
MESSAGE_RECORD_OVERHEAD = 31 + 16

Output = Union[str, os.PathLike, IO[bytes]]


@dataclass(frozen=True)
class QosProfile:
    """One publisher's offered QoS, as rosbag2 v9 stores it (policy names as strings).

    Policy values are the short names rmw and rclpy use (``QoS*Policy.short_key``):
    history ``keep_last``/``keep_all``/``system_default``/``unknown``; reliability
    ``reliable``/``best_effort``/...; durability ``volatile``/``transient_local``/...;
    liveliness ``automatic``/``manual_by_topic``/.... Durations in ns.
    Remote publishers report history ``unknown`` and depth 0; rosbag2 stores that as is.
    """

    history: str = "keep_last"
    depth: int = 0
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = DURATION_INFINITE_NS
    lifespan_ns: int = DURATION_INFINITE_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = DURATION_INFINITE_NS
    avoid_ros_namespace_conventions: bool = False


def _duration_yaml(ns: int, indent: str) -> str:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return f"\n{indent}  sec: {sec}\n{indent}  nsec: {nsec}"


def qos_profiles_yaml(profiles: Sequence[QosProfile]) -> str:
    """``offered_qos_profiles`` text: a YAML list as rosbag2 v9 dumps it with yaml-cpp.

    >>> print(qos_profiles_yaml([QosProfile(history='unknown')]).splitlines()[0])
    - history: unknown
    """
    if not profiles:
        return "[]"
    items = []
    for p in profiles:
        items.append(
            f"- history: {p.history}\n"
            f"  depth: {int(p.depth)}\n"
            f"  reliability: {p.reliability}\n"
            f"  durability: {p.durability}\n"
            f"  deadline:{_duration_yaml(p.deadline_ns, '  ')}\n"
            f"  lifespan:{_duration_yaml(p.lifespan_ns, '  ')}\n"
            f"  liveliness: {p.liveliness}\n"
            f"  liveliness_lease_duration:{_duration_yaml(p.liveliness_lease_duration_ns, '  ')}\n"
            f"  avoid_ros_namespace_conventions: {'true' if p.avoid_ros_namespace_conventions else 'false'}")
    return "\n".join(items)


class BagWriteError(OSError):
    """Writing the bag failed (disk full, file too large, I/O error); the writer is closed.

    An ``OSError`` with the ``errno`` and ``strerror`` of the cause, ``filename`` the
    file being written, and ``messages_on_disk``: messages in the chunks closed before
    the failure (what ``hosm-bag recover`` gets back; more if the cut chunk is salvaged).
    """

    def __init__(self, cause: OSError, filename: str, messages_on_disk: int, messages: int):
        super().__init__(cause.errno, cause.strerror or str(cause), filename)
        self.cause = cause
        self.messages_on_disk = int(messages_on_disk)
        self.messages = int(messages)  # given to the writer, including the lost ones


def _qos_sequence(qos_text: str) -> list:
    """The channel's ``offered_qos_profiles`` text as the YAML sequence v9 metadata holds."""
    value = yaml.safe_load(qos_text) if qos_text.strip() else []
    return value if isinstance(value, list) else []


def dump_rosbag2_metadata(info: Mapping) -> str:
    """``metadata.yaml`` / ``serialized_metadata`` text of a ``rosbag2_bagfile_information``."""
    return yaml.safe_dump({"rosbag2_bagfile_information": dict(info)}, sort_keys=False,
                          default_flow_style=False, width=10**6)


class _UnbufferedSink:
    """A write-through file: every ``write`` goes to the OS at once, ``tell`` is free.

    The mcap writer wraps a raw file in a ``BufferedWriter``, which would keep the
    tail of the last closed chunk in the process after a kill; this class is not a
    ``RawIOBase``, so it is used as is.
    """

    def __init__(self, path: Path):
        self._file = open(path, "xb", buffering=0)  # x: never overwrite a recording
        self.name = str(path)
        self._position = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            written = self._file.write(view)
            view = view[written:]
        self._position += len(data)
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._file.close()


class BagWriter:
    """Write rclpy-serialized messages to an MCAP file that rosbag2 reads.

    Parameters
    ----------
    output : str, os.PathLike or binary stream
        A path (created; an existing file is never overwritten: ``FileExistsError``)
        or a writable binary stream (``io.BytesIO``), which is not closed.
    settings : mapping of str to str, optional
        Run settings, written at once as metadata record ``hosm_ros`` and, at close,
        as rosbag2's ``custom_data``.
    chunk_size : int
        Bytes per chunk (:data:`CHUNK_SIZE`).
    compression : CompressionType
        ``NONE`` (default, as rosbag2) or ``ZSTD`` (rosbag2's ``zstd_fast`` preset
        writes such chunks; rosbag2, mcap and rosbags read them). ``LZ4`` is refused:
        rosbag2 presets never write it.
    max_chunk_age_s : float
        s; a chunk open longer is closed on the next :meth:`add` or :meth:`flush_stale`.
    prefixes : iterable of str, optional
        Install prefixes for the ``.msg`` lookup (default: ``AMENT_PREFIX_PATH``).

    Examples
    --------
    >>> import io
    >>> with BagWriter(io.BytesIO(), settings={'mode': 'siso'}) as bag:  # doctest: +SKIP
    ...     bag.add_topic('/actuator/state', 'hosm_ros_msgs/msg/ActuatorState')
    ...     bag.add('/actuator/state', log_time_ns, cdr_bytes, publish_time_ns)
    """

    def __init__(
        self,
        output: Output,
        *,
        settings: Mapping[str, str] | None = None,
        chunk_size: int = CHUNK_SIZE,
        compression: CompressionType = CompressionType.NONE,
        max_chunk_age_s: float = MAX_CHUNK_AGE_S,
        prefixes: Iterable[str] | None = None,
    ):
        if not isinstance(compression, CompressionType) or compression is CompressionType.LZ4:
            raise ValueError(f"compression: must be CompressionType.NONE or ZSTD, got {compression!r}")
        if int(chunk_size) <= 0:
            raise ValueError(f"chunk_size: must be > 0 bytes, got {chunk_size}")
        if not max_chunk_age_s > 0:
            raise ValueError(f"max_chunk_age_s: must be > 0 s, got {max_chunk_age_s}")
        self._settings = {str(k): str(v) for k, v in (settings or {}).items()}
        self._prefixes = None if prefixes is None else tuple(prefixes)
        self._max_chunk_age_s = float(max_chunk_age_s)
        if isinstance(output, (str, os.PathLike)):
            self._sink = _UnbufferedSink(Path(output))
            self._owns_sink = True
            self._file_name = Path(output).name
        else:
            self._sink = output
            self._owns_sink = False
            self._file_name = Path(getattr(output, "name", "") or "recording.mcap").name
        self._writer = Writer(self._sink, chunk_size=int(chunk_size), compression=compression,
                              index_types=IndexType.ALL)
        self._compression = compression
        self._schema_ids: dict[str, int] = {}  # pkg/msg/Type -> schema id
        self._definitions: dict[str, str] = {}  # pkg/msg/Type -> schema text
        self._channels: dict[str, int] = {}  # topic -> channel id
        self._topic_info: dict[str, tuple[str, str, str]] = {}  # topic -> type, qos, hash
        self._counts: dict[str, int] = {}
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._open_since: float | None = None  # monotonic time of the open chunk's 1st msg
        self._open_bytes = 0  # bytes of the messages in the open chunk (records, no index)
        self._total = 0  # messages given to add()
        self._on_disk = 0  # messages in the chunks closed so far
        self._closed = False
        self._failed: BagWriteError | None = None
        # The hot path: bound once.
        self._add_message = self._writer.add_message
        self._tell = self._sink.tell
        self._path = str(getattr(self._sink, "name", "") or self._file_name)
        try:
            self._writer.start(profile=PROFILE, library=LIBRARY)
            self._writer.add_metadata(SETTINGS_METADATA, dict(self._settings))
        except OSError as exc:
            raise self._fail(exc) from exc
        self._mark = self._tell()  # stream position after the last record written out

    # --- topics ----------------------------------------------------------------------

    def add_topic(
        self,
        topic: str,
        type_name: str,
        *,
        qos_profiles: Sequence[QosProfile] | str = (),
        type_hash: str = "",
        definition: str | None = None,
    ) -> int:
        """Register ``topic`` with its type; return the MCAP channel id.

        Parameters
        ----------
        topic : str
            Fully qualified topic name, e.g. ``/actuator/state``.
        type_name : str
            ``pkg/msg/Type`` (``pkg/Type`` is accepted and stored as ``pkg/msg/Type``).
        qos_profiles : sequence of QosProfile, or str
            The publishers' offered QoS (or ready YAML text).
        type_hash : str
            ``RIHS01_...`` of the type, as ``get_publishers_info_by_topic`` reports it.
        definition : str, optional
            Schema text; by default built from the installed ``.msg`` files.

        Raises
        ------
        SchemaNotFoundError
            If no definition is given and the ``.msg`` files are not installed.
        ValueError
            If the topic is already registered with another type.
        """
        self._check_open()
        package, name = normalize_type(type_name)
        full_type = f"{package}/msg/{name}"
        if topic in self._channels:
            if self._topic_info[topic][0] != full_type:
                raise ValueError(f"topic {topic}: registered as {self._topic_info[topic][0]}, "
                                 f"not {full_type}")
            return self._channels[topic]
        schema_id = self._schema_ids.get(full_type)
        text = None
        if schema_id is None:
            text = definition if definition is not None else message_definition(
                full_type, self._prefixes)
        qos_text = qos_profiles if isinstance(qos_profiles, str) else qos_profiles_yaml(
            list(qos_profiles))
        try:
            # Into the open chunk (and the summary), like the messages.
            if schema_id is None:
                schema_id = self._writer.register_schema(full_type, SCHEMA_ENCODING,
                                                         text.encode("utf-8"))
                self._schema_ids[full_type] = schema_id
                self._definitions[full_type] = text
            channel_id = self._writer.register_channel(
                topic, MESSAGE_ENCODING, schema_id,
                {"offered_qos_profiles": qos_text, "topic_type_hash": str(type_hash)})
        except OSError as exc:
            raise self._fail(exc) from exc
        if self._tell() != self._mark:  # a chunk closed
            self._mark = self._tell()
            self._open_bytes = 0
            self._open_since = None
            self._on_disk = self._total
        self._channels[topic] = channel_id
        self._topic_info[topic] = (full_type, qos_text, str(type_hash))
        self._counts[topic] = 0
        return channel_id

    @property
    def topics(self) -> dict[str, str]:
        """Registered topics and their types (``pkg/msg/Type``)."""
        return {topic: info[0] for topic, info in self._topic_info.items()}

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return dict(self._counts)

    def topic_record(self, topic: str) -> dict[str, str]:
        """What :meth:`add_topic` stored for ``topic``: ``type``, ``qos`` (YAML text),
        ``type_hash`` and ``definition`` (schema text); to register it in another file."""
        type_name, qos_text, type_hash = self._topic_info[topic]
        return {"type": type_name, "qos": qos_text, "type_hash": type_hash,
                "definition": self._definitions[type_name]}

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def failed(self) -> BagWriteError | None:
        """The write error that ended the writer, or None."""
        return self._failed

    @property
    def path(self) -> str:
        """The file written (its name for a stream without one)."""
        return self._path

    @property
    def message_count(self) -> int:
        """Messages given to :meth:`add` (all topics)."""
        return self._total

    @property
    def messages_on_disk(self) -> int:
        """Messages in the chunks closed so far (all of them once :meth:`close` is done)."""
        return self._on_disk

    @property
    def start_ns(self) -> int | None:
        """ns, the earliest log time written (None before the first message)."""
        return self._first_ns

    @property
    def end_ns(self) -> int | None:
        """ns, the latest log time written."""
        return self._last_ns

    @property
    def size_bytes(self) -> int:
        """Bytes of the file so far: what is on disk plus the messages of the open chunk
        (without its message index and the summary that closing adds)."""
        return self._tell() + self._open_bytes

    def _fail(self, exc: OSError) -> BagWriteError:
        """End the writer after a write error; the exception to raise."""
        if self._failed is None:
            self._failed = BagWriteError(exc, self._path, self._on_disk, self._total)
            self._closed = True
            self._channels = {}
            if self._owns_sink:
                try:
                    self._sink.close()
                except OSError:
                    pass
        return self._failed

    # --- messages --------------------------------------------------------------------

    def add(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None,
            sequence: int = 0) -> None:
        """Append one serialized message (~10 us, mostly mcap's Python record code).

        Parameters
        ----------
        topic : str
            A topic registered with :meth:`add_topic` (``KeyError`` otherwise, and
            after :meth:`close`).
        log_time_ns : int
            ns, receive time (MCAP ``log_time``, rosbag2's ``recv_timestamp``).
        data : bytes
            The CDR bytes, encapsulation header included, as rclpy serializes them.
        publish_time_ns : int, optional
            ns, source time (``publish_time``); ``log_time_ns`` if not given.
        sequence : int
            MCAP per-publisher counter (the DDS publication sequence number), or 0.
        """
        channel_id = self._channels[topic]
        self._total += 1
        try:
            self._add_message(channel_id, log_time_ns, data,
                              log_time_ns if publish_time_ns is None else publish_time_ns,
                              sequence)
        except OSError as exc:  # the chunk this message closed did not reach the disk
            raise self._fail(exc) from exc
        self._counts[topic] += 1
        if self._first_ns is None or log_time_ns < self._first_ns:
            self._first_ns = log_time_ns
        if self._last_ns is None or log_time_ns > self._last_ns:
            self._last_ns = log_time_ns
        position = self._tell()
        if position != self._mark:  # the writer just closed a chunk (size reached)
            self._mark = position
            self._open_since = None
            self._open_bytes = 0
            self._on_disk = self._total
        else:
            self._open_bytes += len(data) + MESSAGE_RECORD_OVERHEAD
            if self._open_since is None:
                self._open_since = time.monotonic()
            elif time.monotonic() - self._open_since > self._max_chunk_age_s:
                self.flush()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (written at once, outside chunks)."""
        self._check_open()
        try:
            self._writer.add_metadata(str(name), {str(k): str(v) for k, v in data.items()})
        except OSError as exc:
            raise self._fail(exc) from exc
        self._mark = self._tell()

    def flush(self) -> None:
        """Close the open chunk and hand everything written to the operating system."""
        self._check_open()
        try:
            self._writer.flush()
        except OSError as exc:
            raise self._fail(exc) from exc
        self._mark = self._tell()
        self._open_since = None
        self._open_bytes = 0
        self._on_disk = self._total

    def flush_stale(self) -> bool:
        """Close the open chunk if it is older than ``max_chunk_age_s``; True if closed.

        Call it from a timer so that the last messages of a quiet topic do not stay in
        memory.
        """
        if (not self._closed and self._open_since is not None
                and time.monotonic() - self._open_since > self._max_chunk_age_s):
            self.flush()
            return True
        return False

    # --- end -------------------------------------------------------------------------

    def topics_with_message_count(self) -> list[dict]:
        """rosbag2 v9 ``topics_with_message_count`` entries of this file, QoS as a sequence."""
        return [
            {"topic_metadata": {"name": topic, "type": type_name, "serialization_format": MESSAGE_ENCODING,
                                "offered_qos_profiles": _qos_sequence(qos),
                                "type_description_hash": type_hash},
             "message_count": self._counts[topic]}
            for topic, (type_name, qos, type_hash) in self._topic_info.items()
        ]

    def file_information(self) -> dict:
        """rosbag2 ``files`` entry of this file: path (name), starting time, duration, count."""
        start = self._first_ns or 0
        duration = (self._last_ns - self._first_ns) if self._first_ns is not None else 0
        return {"path": self._file_name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": sum(self._counts.values())}

    @property
    def compression_format(self) -> str:
        """rosbag2's ``compression_format`` for this file's chunks ("" or "zstd")."""
        return "zstd" if self._compression is CompressionType.ZSTD else ""

    @property
    def settings(self) -> dict[str, str]:
        return dict(self._settings)

    def rosbag2_info(self) -> dict:
        """``rosbag2_bagfile_information`` (BagMetadata v9) of this file alone."""
        start = self._first_ns or 0
        duration = (self._last_ns - self._first_ns) if self._first_ns is not None else 0
        total = sum(self._counts.values())
        return {
            "version": ROSBAG2_METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": self.topics_with_message_count(),
            "compression_format": self.compression_format,
            "compression_mode": "",
            "relative_file_paths": [self._file_name],
            "files": [self.file_information()],
            "custom_data": dict(self._settings),
            "ros_distro": ROS_DISTRO,
        }

    def rosbag2_metadata(self) -> str:
        """BagMetadata v9 YAML of what was written so far (rosbag2's ``serialized_metadata``)."""
        return dump_rosbag2_metadata(self.rosbag2_info())

    def close(self) -> None:
        """Write rosbag2's metadata, the summary (with Statistics) and the footer.

        Safe to call twice; closes the file only if this writer opened it.
        """
        if self._closed:
            return
        self._closed = True
        self._channels = {}  # add() after close() raises KeyError instead of losing data
        try:
            self._writer.add_metadata(ROSBAG2_METADATA,
                                      {"serialized_metadata": self.rosbag2_metadata()})
            self._writer.finish()
        except OSError as exc:
            raise self._fail(exc) from exc
        self._on_disk = self._total
        if self._owns_sink:
            self._sink.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("BagWriter is closed")

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

