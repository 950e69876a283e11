"""rosbag2 bag directories: ``metadata.yaml`` (v9) beside the ``.mcap`` files, split by size or time.

What ``ros2 bag record -s mcap -b BYTES -d SECONDS -o DIR`` (Jazzy) writes, and what
``ros2 bag info/play DIR``, rosbags' ``AnyReader([DIR])`` and hosm_ros read:

* the directory ``DIR`` (created; it must not exist) holds ``DIR_0.mcap``,
  ``DIR_1.mcap``, ... (rosbag2's names: the directory's base name, ``_``, the index)
  and ``metadata.yaml``;
* every file is a complete :class:`~hosm_ros.bag.writer.BagWriter` file on its own:
  header, all the schemas and channels known when it was opened (and those added
  while it was the current file), the run settings (metadata record ``hosm_ros``), its
  messages, summary with Statistics, and its own ``rosbag2`` metadata record;
* ``metadata.yaml`` is ``rosbag2_bagfile_information`` version 9: ``relative_file_paths``,
  ``files`` (per file: starting time, duration, message count), the topics with their
  total message counts, offered QoS (a YAML sequence, v9) and type hash, storage
  ``mcap``, starting time, duration and message count of the whole bag, compression
  ``""`` (none), ``ros_distro: jazzy`` and ``custom_data`` (the run settings).

``metadata.yaml`` is kept valid while recording: written when the directory is made
(naming no file), rewritten at each split (naming the files closed so far) and at
:meth:`BagDirectoryWriter.close` (naming all of them). A recorder killed or stopped by
a full disk thus leaves a bag of its finished files that every reader opens; the file
it was writing is left beside them, unnamed, for ``hosm-bag recover``.

Splitting is checked before each message, as rosbag2 does: a new file is started when
the current one holds at least one message and either its size (bytes on disk plus the
messages of the open chunk) has reached ``max_bag_size`` or the message's log time is
``max_bag_duration`` or more after the file's first. A file thus ends a little above
``max_bag_size``: by its last message, the chunk's message index and the summary.

This module imports no ROS package.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Iterable, Mapping, Sequence

import yaml
from mcap.reader import make_reader

from .recover import BagFileError, BagInfo, Progress, RecoveryReport, inspect_bag, recover
from .writer import (
    CHUNK_SIZE,
    MAX_CHUNK_AGE_S,
    MESSAGE_ENCODING,
    ROS_DISTRO,
    ROSBAG2_METADATA_VERSION,
    BagWriteError,
    BagWriter,
    CompressionType,
    QosProfile,
    _qos_sequence,
    dump_rosbag2_metadata,
)

__all__ = [
    "METADATA_FILE",
    "MIN_SPLIT_SIZE",
    "BagDirectoryWriter",
    "DirectoryInfo",
    "DirectoryRecovery",
    "bag_files",
    "bag_information",
    "default_directory_output",
    "directory_files",
    "file_name",
    "information_of_files",
    "inspect_directory",
    "is_bag_directory",
    "read_bag_info",
    "recover_directory",
    "unlisted_files",
    "write_bag_info",
]

METADATA_FILE = "metadata.yaml"
# Smallest max_bag_size, bytes: two chunks. Below that a file would hold a chunk or
# less and the split would cost more (a summary, the schemas again) than it saves.
MIN_SPLIT_SIZE = 2 * CHUNK_SIZE
_NS = 1_000_000_000


def file_name(directory: str | os.PathLike, index: int) -> str:
    """rosbag2's name of file ``index`` of the bag directory: ``<dir name>_<index>.mcap``."""
    return f"{Path(directory).name}_{int(index)}.mcap"


def is_bag_directory(path: str | os.PathLike) -> bool:
    """True for a directory holding a ``metadata.yaml``."""
    p = Path(path)
    return p.is_dir() and (p / METADATA_FILE).is_file()


def read_bag_info(directory: str | os.PathLike) -> dict:
    """The ``rosbag2_bagfile_information`` mapping of the bag directory's ``metadata.yaml``.

    Raises
    ------
    BagFileError
        Naming the file: missing, unreadable, not YAML, or without the mapping.
    """
    path = Path(directory) / METADATA_FILE
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise BagFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise BagFileError(f"{path}: not valid YAML ({exc})") from None
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise BagFileError(f"{path}: no 'rosbag2_bagfile_information' mapping; not a rosbag2 bag")
    return info


def write_bag_info(directory: str | os.PathLike, info: Mapping) -> Path:
    """Write ``metadata.yaml`` atomically (a temporary file, then a rename); its path."""
    path = Path(directory) / METADATA_FILE
    tmp = path.with_name(METADATA_FILE + ".tmp")
    tmp.write_text(dump_rosbag2_metadata(info), encoding="utf-8")
    os.replace(tmp, path)
    return path


def bag_files(path: str | os.PathLike) -> list[Path]:
    """The MCAP files of a bag: ``[path]`` for a file (or anything that is not a bag
    directory), the files ``metadata.yaml`` names, in its order, for a bag directory.

    Raises
    ------
    BagFileError
        ``metadata.yaml`` is unreadable, is not a v9-or-older mcap bag, or names a file
        that is missing.
    """
    p = Path(path)
    if not is_bag_directory(p):
        return [p]
    info = read_bag_info(p)
    storage = info.get("storage_identifier")
    if storage != "mcap":
        raise BagFileError(f"{p}: storage {storage!r}; only mcap bags are read here")
    names = info.get("relative_file_paths") or []
    files = [p / PurePath(str(name)).name for name in names]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise BagFileError(f"{p}: {METADATA_FILE} names file(s) that are missing: {', '.join(missing)}")
    return files


def unlisted_files(path: str | os.PathLike) -> list[Path]:
    """``.mcap`` files of the bag directory that ``metadata.yaml`` does not name (the file
    a killed recorder was writing, for instance)."""
    p = Path(path)
    if not is_bag_directory(p):
        return []
    named = {f.name for f in bag_files(p)}
    return sorted(f for f in p.glob("*.mcap") if f.name not in named)


def bag_information(files: Sequence[Mapping], topics: Mapping[str, tuple[str, str, str, int]],
                    custom_data: Mapping[str, str], compression_format: str = "") -> dict:
    """``rosbag2_bagfile_information`` (v9) of a bag directory.

    Parameters
    ----------
    files : sequence of mapping
        rosbag2 ``files`` entries, in order (``path``, ``starting_time``, ``duration``,
        ``message_count``).
    topics : mapping
        topic -> (type, ``offered_qos_profiles`` text, type hash, message count).
    custom_data : mapping of str to str
        The run settings.
    compression_format : str
        "" or "zstd".
    """
    with_messages = [f for f in files if f["message_count"]]
    if with_messages:
        start = min(f["starting_time"]["nanoseconds_since_epoch"] for f in with_messages)
        end = max(f["starting_time"]["nanoseconds_since_epoch"] + f["duration"]["nanoseconds"]
                  for f in with_messages)
    else:
        start = end = 0
    return {
        "version": ROSBAG2_METADATA_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": end - start},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(f["message_count"] for f in files),
        "topics_with_message_count": [
            {"topic_metadata": {"name": topic, "type": type_name, "serialization_format": MESSAGE_ENCODING,
                                "offered_qos_profiles": _qos_sequence(qos), "type_description_hash": type_hash},
             "message_count": count}
            for topic, (type_name, qos, type_hash, count) in topics.items()
        ],
        "compression_format": compression_format,
        "compression_mode": "",
        "relative_file_paths": [f["path"] for f in files],
        "files": list(files),
        "custom_data": {str(k): str(v) for k, v in custom_data.items()},
        "ros_distro": ROS_DISTRO,
    }


def _file_index(path: Path) -> tuple[int, str]:
    """Sort key of rosbag2's ``<name>_<index>.mcap``: by index (``_10`` after ``_9``)."""
    stem, _, index = path.stem.rpartition("_")
    return (int(index), path.name) if stem and index.isdigit() else (-1, path.name)


def directory_files(directory: str | os.PathLike) -> tuple[list[Path], list[Path]]:
    """The bag directory's files ``metadata.yaml`` names, and those it does not (the one a
    killed recorder was writing), by index."""
    return bag_files(directory), sorted(unlisted_files(directory), key=_file_index)


def information_of_files(paths: Sequence[Path], custom_data: Mapping[str, str],
                         compression_format: str = "") -> dict:
    """``rosbag2_bagfile_information`` of complete MCAP files, from their summaries."""
    files, topics = [], {}
    for path in paths:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is None or summary.statistics is None:
            raise BagFileError(f"{path}: has no summary; recover it first")
        stats = summary.statistics
        start, end = (stats.message_start_time, stats.message_end_time) if stats.message_count else (0, 0)
        files.append({"path": path.name, "starting_time": {"nanoseconds_since_epoch": start},
                      "duration": {"nanoseconds": end - start}, "message_count": stats.message_count})
        for channel_id, channel in sorted(summary.channels.items()):
            schema = summary.schemas.get(channel.schema_id)
            type_name, qos, type_hash, count = topics.get(channel.topic, (
                schema.name if schema is not None else "", channel.metadata.get("offered_qos_profiles", ""),
                channel.metadata.get("topic_type_hash", ""), 0))
            topics[channel.topic] = (type_name, qos, type_hash,
                                     count + stats.channel_message_counts.get(channel_id, 0))
    return bag_information(files, topics, custom_data, compression_format)


@dataclass
class DirectoryRecovery:
    """What :func:`recover_directory` wrote: one report per file, in order."""

    source: str
    output: str
    files: list[RecoveryReport]
    unlisted: list[str]  # source files metadata.yaml did not name

    @property
    def messages(self) -> int:
        return sum(r.messages for r in self.files)

    def to_dict(self) -> dict:
        return {"source": self.source, "output": self.output, "messages": self.messages,
                "unlisted": self.unlisted, "files": [r.to_dict() for r in self.files]}


def default_directory_output(directory: str | os.PathLike) -> Path:
    """``bags/run`` -> ``bags/run.recovered`` (beside it)."""
    p = Path(directory)
    return p.with_name(p.name + ".recovered")


def recover_directory(source: str | os.PathLike, output: str | os.PathLike | None = None, *,
                      salvage: bool = True, overwrite: bool = False,
                      progress: Progress | None = None) -> DirectoryRecovery:
    """A new bag directory holding every message of ``source`` that reached the disk.

    Every file of ``source`` (those ``metadata.yaml`` names and those it does not, such
    as the one a killed recorder was writing) goes through
    :func:`~hosm_ros.bag.recover.recover` into ``output`` under its own name, and
    ``output/metadata.yaml`` is made from the files written. The directory is built as
    ``output + '.partial'`` and renamed when complete.

    Raises
    ------
    BagFileError
        ``source`` is not a bag directory, or ``output`` exists (without ``overwrite``)
        or is ``source``.
    """
    src = Path(source)
    if not is_bag_directory(src):
        raise BagFileError(f"{src}: not a bag directory (no {METADATA_FILE})")
    out = Path(output) if output is not None else default_directory_output(src)
    if out.exists() and out.resolve() == src.resolve():
        raise BagFileError(f"{out}: is the bag being recovered; choose another output (-o)")
    if out.exists() and not overwrite:
        raise BagFileError(f"{out}: exists; choose another output (-o) or pass --force")
    listed, unlisted = directory_files(src)
    try:
        info = read_bag_info(src)
    except BagFileError:
        info = {}
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    try:
        reports = [recover(f, partial / f.name, salvage=salvage, progress=progress) for f in listed + unlisted]
        written = [partial / f.name for f in listed + unlisted]
        write_bag_info(partial, information_of_files(written, info.get("custom_data") or {},
                                                     info.get("compression_format") or ""))
        if out.exists():
            shutil.rmtree(out)
        os.replace(partial, out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    for r in reports:
        r.output = str(out / Path(r.output).name)
    return DirectoryRecovery(source=str(src), output=str(out), files=reports,
                             unlisted=[str(f) for f in unlisted])


@dataclass
class DirectoryInfo:
    """What ``hosm-bag info`` prints for a bag directory: each file's :class:`BagInfo`."""

    path: str
    files: list[BagInfo]  # the files metadata.yaml names, then the others
    unlisted: list[str]  # files metadata.yaml does not name

    @property
    def complete(self) -> bool:
        return not self.unlisted and all(f.complete for f in self.files)

    @property
    def messages(self) -> int:
        return sum(f.messages for f in self.files)

    def topics(self) -> dict[str, tuple[str, int]]:
        """topic -> (type, messages over every file)."""
        out: dict[str, tuple[str, int]] = {}
        for f in self.files:
            for t in f.topics:
                out[t.topic] = (t.type, out.get(t.topic, (t.type, 0))[1] + t.messages)
        return out

    def to_dict(self) -> dict:
        return {"path": self.path, "complete": self.complete, "messages": self.messages,
                "unlisted": self.unlisted, "files": [f.to_dict() for f in self.files]}


def inspect_directory(directory: str | os.PathLike, progress: Progress | None = None) -> DirectoryInfo:
    """:func:`~hosm_ros.bag.recover.inspect_bag` of every file of the bag directory."""
    listed, unlisted = directory_files(directory)
    return DirectoryInfo(path=str(directory), files=[inspect_bag(f, progress) for f in listed + unlisted],
                         unlisted=[str(f) for f in unlisted])


class BagDirectoryWriter:
    """Write a rosbag2 bag directory of MCAP files, split by size and/or duration.

    The interface of :class:`~hosm_ros.bag.writer.BagWriter` (``add_topic``, ``add``,
    ``add_metadata``, ``flush``, ``flush_stale``, ``close``, the counts), over a
    sequence of such files.

    Parameters
    ----------
    path : str or os.PathLike
        The bag directory, created here; it must not exist (``FileExistsError``), its
        parent must (``FileNotFoundError``).
    settings : mapping of str to str, optional
        Run settings: metadata record ``hosm_ros`` of every file, ``custom_data`` of
        ``metadata.yaml``.
    max_bag_size : int
        bytes; split when the current file has reached it (0: never; else at least
        :data:`MIN_SPLIT_SIZE`).
    max_bag_duration : float
        s of log time; split when a message is that much after the file's first
        (0: never).
    chunk_size, compression, max_chunk_age_s, prefixes
        As for :class:`~hosm_ros.bag.writer.BagWriter`, for every file.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        settings: Mapping[str, str] | None = None,
        max_bag_size: int = 0,
        max_bag_duration: float = 0.0,
        chunk_size: int = CHUNK_SIZE,
        compression: CompressionType = CompressionType.NONE,
        max_chunk_age_s: float = MAX_CHUNK_AGE_S,
        prefixes: Iterable[str] | None = None,
    ):
        max_bag_size = int(max_bag_size)
        max_bag_duration = float(max_bag_duration)
        if max_bag_size < 0 or 0 < max_bag_size < MIN_SPLIT_SIZE:
            raise ValueError(f"max_bag_size: must be 0 (no split) or >= {MIN_SPLIT_SIZE} bytes, "
                             f"got {max_bag_size}")
        if not max_bag_duration >= 0.0 or max_bag_duration == float("inf"):
            raise ValueError(f"max_bag_duration: must be 0 (no split) or > 0 s, got {max_bag_duration}")
        self._dir = Path(path)
        self._settings = {str(k): str(v) for k, v in (settings or {}).items()}
        self._options = dict(chunk_size=chunk_size, compression=compression,
                             max_chunk_age_s=max_chunk_age_s, prefixes=prefixes)
        self._max_size = max_bag_size
        self._max_duration_ns = int(round(max_bag_duration * _NS))
        self._splits = bool(self._max_size or self._max_duration_ns)
        self._topics: dict[str, dict[str, str]] = {}  # topic -> BagWriter.topic_record
        self._finished: list[dict] = []  # files information of the closed files
        self._finished_counts: dict[str, int] = {}  # topic -> messages in the closed files
        self._finished_messages = 0
        self._closed = False
        self._failed: BagWriteError | None = None
        self._dir.mkdir()  # FileExistsError / FileNotFoundError / PermissionError
        self._index = 0
        self._writer = self._open_file(0)
        try:
            write_bag_info(self._dir, self.rosbag2_info(include_current=False))
        except OSError as exc:
            raise self._fail(exc) from exc

    # --- files -------------------------------------------------------------------------

    def _open_file(self, index: int) -> BagWriter:
        try:
            writer = BagWriter(self._dir / file_name(self._dir, index), settings=self._settings,
                               **self._options)
        except BagWriteError as exc:
            raise self._fail(exc) from exc
        except OSError as exc:
            raise self._fail(exc, str(self._dir / file_name(self._dir, index))) from exc
        for topic, record in self._topics.items():
            writer.add_topic(topic, record["type"], qos_profiles=record["qos"],
                             type_hash=record["type_hash"], definition=record["definition"])
        return writer

    def split(self) -> None:
        """Close the current file and go on in the next one; rewrite ``metadata.yaml``."""
        self._check_open()
        old = self._writer
        try:
            old.close()
        except BagWriteError as exc:
            raise self._fail(exc) from exc
        self._finished.append(old.file_information())
        for topic, n in old.message_counts.items():
            self._finished_counts[topic] = self._finished_counts.get(topic, 0) + n
        self._finished_messages += old.message_count
        self._index += 1
        self._writer = self._open_file(self._index)
        try:
            write_bag_info(self._dir, self.rosbag2_info(include_current=False))
        except OSError as exc:
            raise self._fail(exc) from exc

    def _fail(self, exc: OSError, filename: str | None = None) -> BagWriteError:
        """End the bag after a write error: ``metadata.yaml`` names the finished files."""
        if self._failed is None:
            on_disk = self._finished_messages
            current = getattr(self, "_writer", None)
            total = self._finished_messages + (current.message_count if current is not None else 0)
            if isinstance(exc, BagWriteError):
                cause, where = exc.cause, exc.filename
                on_disk += exc.messages_on_disk
            else:
                cause, where = exc, filename or str(self._dir / METADATA_FILE)
                if current is not None and not current.closed:
                    on_disk += current.messages_on_disk
            self._failed = BagWriteError(cause, where, on_disk, total)
            self._closed = True
            if current is not None and not current.closed:
                try:
                    current.close()
                except OSError:
                    pass
            try:
                if self._dir.is_dir():
                    write_bag_info(self._dir, self.rosbag2_info(include_current=False))
            except OSError:
                pass  # the disk is full: the last metadata.yaml written stays
        return self._failed

    # --- the BagWriter interface -------------------------------------------------------

    def add_topic(self, topic: str, type_name: str, *, qos_profiles: Sequence[QosProfile] | str = (),
                  type_hash: str = "", definition: str | None = None) -> int:
        """Register ``topic`` in the current file and every later one; its channel id there."""
        self._check_open()
        try:
            channel_id = self._writer.add_topic(topic, type_name, qos_profiles=qos_profiles,
                                                type_hash=type_hash, definition=definition)
        except BagWriteError as exc:
            raise self._fail(exc) from exc
        if topic not in self._topics:
            self._topics[topic] = self._writer.topic_record(topic)
        return channel_id

    def add(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None,
            sequence: int = 0) -> None:
        """Append one serialized message (to a new file first if the current one is full)."""
        writer = self._writer
        if self._splits and writer.message_count and (
                (self._max_size and writer.size_bytes >= self._max_size)
                or (self._max_duration_ns and log_time_ns - writer.start_ns >= self._max_duration_ns)):
            if topic not in self._topics:
                raise KeyError(topic)
            self.split()
            writer = self._writer
        try:
            writer.add(topic, log_time_ns, data, publish_time_ns, sequence)
        except BagWriteError as exc:
            raise self._fail(exc) from exc

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """An MCAP metadata record in the current file."""
        self._check_open()
        try:
            self._writer.add_metadata(name, data)
        except BagWriteError as exc:
            raise self._fail(exc) from exc

    def flush(self) -> None:
        self._check_open()
        try:
            self._writer.flush()
        except BagWriteError as exc:
            raise self._fail(exc) from exc

    def flush_stale(self) -> bool:
        if self._closed:
            return False
        try:
            return self._writer.flush_stale()
        except BagWriteError as exc:
            raise self._fail(exc) from exc

    def close(self) -> None:
        """Close the current file and write the final ``metadata.yaml`` (idempotent)."""
        if self._closed:
            return
        try:
            self._writer.close()
        except BagWriteError as exc:
            raise self._fail(exc) from exc
        self._closed = True
        try:
            write_bag_info(self._dir, self.rosbag2_info(include_current=True))
        except OSError as exc:
            self._closed = False
            raise self._fail(exc) from exc

    # --- state -------------------------------------------------------------------------

    @property
    def path(self) -> str:
        """The bag directory."""
        return str(self._dir)

    @property
    def current_path(self) -> str:
        """The file being written (the last one, once closed)."""
        return self._writer.path

    @property
    def files(self) -> list[str]:
        """Every file started so far, in order."""
        return [str(self._dir / file_name(self._dir, i)) for i in range(self._index + 1)]

    @property
    def topics(self) -> dict[str, str]:
        return {topic: record["type"] for topic, record in self._topics.items()}

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic, over all files."""
        current = self._writer.message_counts
        return {topic: self._finished_counts.get(topic, 0) + current.get(topic, 0)
                for topic in self._topics}

    @property
    def message_count(self) -> int:
        return self._finished_messages + self._writer.message_count

    @property
    def messages_on_disk(self) -> int:
        """Messages in closed chunks, over all files."""
        if self._failed is not None:
            return self._failed.messages_on_disk
        return self._finished_messages + self._writer.messages_on_disk

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def failed(self) -> BagWriteError | None:
        return self._failed

    def rosbag2_info(self, include_current: bool = True) -> dict:
        """``rosbag2_bagfile_information`` of the bag: the closed files, and the current
        one if ``include_current`` (a file not closed yet is not readable: leave it out
        while recording)."""
        files = list(self._finished)
        counts = dict(self._finished_counts)
        if include_current and getattr(self, "_writer", None) is not None:
            files.append(self._writer.file_information())
            for topic, n in self._writer.message_counts.items():
                counts[topic] = counts.get(topic, 0) + n
        topics = {topic: (record["type"], record["qos"], record["type_hash"], counts.get(topic, 0))
                  for topic, record in self._topics.items()}
        compression = "zstd" if self._options["compression"] is CompressionType.ZSTD else ""
        return bag_information(files, topics, self._settings, compression)

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("BagDirectoryWriter is closed")

    def __enter__(self) -> "BagDirectoryWriter":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
