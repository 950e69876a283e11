# SPDX-License-Identifier: Apache-2.0
r"""``bag_recorder``: record the hosm_ros topics into an MCAP file or bag directory rosbag2 reads.

::

    bag_recorder --ros-args -p path:=bags/run1.mcap -p "settings:='{\"mode\": \"siso\"}'"
    ros2 run hosm_ros bag_recorder --ros-args -p path:=bags/run1.mcap
    bag_recorder --ros-args -p storage:=directory -p path:=bags/run2 -p max_bag_duration:=60.0
    ros2 run hosm_ros bag_recorder          # to bags/run-<YYYYmmdd-HHMMSS>.mcap

(``-p`` values are YAML: a JSON object must be quoted as a YAML string, as above, or
given in a parameter file as ``settings: '{"mode": "siso"}'``.)

Storage
    ``storage:=file`` (default): one ``.mcap`` file, ``path``; without ``path``,
    ``bags/run-<YYYYmmdd-HHMMSS>.mcap`` under the working directory (rosbag2 also
    records to a time-stamped default). The folder of ``path`` is created if missing,
    as ``ros2 bag record`` creates its output folder. ``storage:=directory``:
    a rosbag2 bag directory ``path`` (created; ``metadata.yaml`` version 9 beside
    ``<name>_0.mcap``, ``<name>_1.mcap``, ...), split into a new file when the current
    one reaches ``max_bag_size`` bytes or spans ``max_bag_duration`` s of log time
    (0: no limit); each file is complete on its own, and ``metadata.yaml`` is
    rewritten at each split, so it always names the finished files
    (:mod:`hosm_ros.bag.directory`).

What it does
    Polls the graph every :data:`GRAPH_PERIOD` s for the ``topics`` (default: the
    seven of the topic contract) and subscribes to each as soon as it has a
    publisher, with ``raw=True``: the CDR bytes go to
    :class:`hosm_ros.bag.BagWriter` unchanged (no deserialization), with the
    receive time as MCAP ``log_time`` and the DDS source timestamp as
    ``publish_time``. Receive time is the node clock at reception, from the
    middleware's reception stamp (system clock, taken when the sample arrived,
    before any queueing): the node clock itself when it is the system clock; under
    ``use_sim_time``, the simulated time at that instant, i.e. the value of the last
    ``/clock`` message received before it (:class:`SimTimeAtReception`): what the
    node's ``now()`` would read in a callback run on arrival (rosbag2 stamps with
    ``now()`` in its callback). Each channel stores the publishers' offered QoS
    (rosbag2 v9 YAML) and type hash.

Cost
    A wait of the rclpy executor costs ~0.1 ms of Python, so the recorder avoids one
    wait per message: after each wait the spin loop takes every message already
    queued on every subscription (up to :data:`DRAIN_MAX` each), then pauses
    :data:`BATCH_PAUSE` (:func:`spin_batched`). In the real-time graph (``make
    bench``, 2 cores: 5 topics at 1 kHz and ``/diagnostics``) that is 19-20 % of one
    core, with no message lost. The same under ``use_sim_time``: the log time comes
    from the reception stamp, not from the time of the take. (Until 2026-12, the
    log time there was ``now()`` at the take, so each message was taken at once: a
    lock-step run's recorder took 90 % of a core, beside a loop of 40 % each in the
    simulator and the controller, on 2 cores.)

QoS
    keep last ``queue_depth``; reliable if every publisher seen offers reliable,
    else best effort; transient local if every publisher offers it (the latched
    ``/reference`` samples), else volatile: the rule of rosbag2's
    ``adapt_request_to_offers``, so the subscription always matches. A publisher
    appearing later with an incompatible offer is reported (``incompatible_qos``).

What it counts
    per topic, the messages written; for the types with ``header, uint64 sample``
    (all of hosm_ros_msgs) the samples skipped (sum of next - last - 1 over forward
    jumps); and the ``message_lost`` events of the middleware (Fast DDS supports
    the event in Jazzy: it reports samples a reliable publisher dropped from its
    keep-last history before delivering them; those are also gaps). At the end it
    logs ``topic: N messages, M missed (gaps), L lost (QoS)`` per topic (``n/a``
    for a topic without a ``sample`` field) and writes the counts as MCAP metadata
    ``hosm_ros_recording``. Samples published before the subscription matched are
    not counted: the first sample received is stored as ``first_sample``.

Real time
    Off sim time, the real-time settings (``realtime_priority``, ``cpu_affinity``,
    ``lock_memory``, ``nice``: :data:`~hosm_ros.nodes.spinning.REALTIME_SPECS`) apply to all its
    threads, the middleware's included, once the node exists, as in the loop's
    nodes; ``config/realtime.yaml`` puts it at 20, below the loop and the
    reference, above normal work (``docs/realtime.md``). On sim time nothing is
    applied (``hosm-bringup`` and the launch file start every node of a lock-step
    run at the loop's priority).

Diagnostics
    ``/diagnostics`` once a second (:mod:`hosm_ros.diagnostics`), status
    ``bag_recorder: recording``: the message rate, the samples missed and lost
    in the last second (WARN) and in all, the topics still waiting for a
    publisher; ERROR once a write failed. The recorder records its own reports.

Stopping
    SIGINT and SIGTERM: small Python handlers note which signal came (rclpy installs
    none), so no ``KeyboardInterrupt`` can cut a callback in half; the loop stops
    within one wait (25 ms, the chunk timer), what is queued is recorded (until a pass
    finds every queue empty, at most ``STOP_DRAIN``, 2 s: a recorder behind a loaded
    loop holds up to ``queue_depth`` messages a topic), the file is closed with
    its summary while the node and the middleware still run, and only then is the node
    destroyed; exit status 0. (With rclpy's own handlers the context went down
    first and the node was destroyed before the file was closed: once, in a full
    test run, a recorder given SIGINT never logged its close and was killed 20 s
    later with its file incomplete; where it hung was not found.) An exception in a
    callback still closes the file (``finally``) and exits non-zero. Invalid
    parameters (an existing path, or a folder that cannot be created or written,
    included): exit status 2 and a message naming the parameter. A SIGKILL
    loses the open chunk only (see :mod:`hosm_ros.bag.writer`).

Write failures
    A full disk (``ENOSPC``), a file size limit (``EFBIG``) or an I/O error stops the
    recording at the first failed write: the recorder logs
    ``disk full / write failed: <error>; stopped recording: N messages recorded to
    PATH`` (N: the messages of the chunks that reached the disk) with what to do, and
    exits with status 1. Nothing more is written to the file: its closed chunks are
    intact and ``hosm-bag recover PATH`` makes a complete file of them. In a bag
    directory the files finished before stay complete and named in ``metadata.yaml``.
"""

from __future__ import annotations

import bisect
import datetime
import importlib
import json
import os
import sys
import time
from pathlib import Path

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock as ClockMessage

from hosm_ros.bag import (
    CHUNK_SIZE,
    DEFAULT_TOPICS,
    MAX_CHUNK_AGE_S,
    BagWriter,
    QosProfile as BagQos,
    SchemaNotFoundError,
    has_header_and_sample,
    sample_from_cdr,
    time_from_cdr,
)
from hosm_ros.bag.directory import MIN_SPLIT_SIZE, BagDirectoryWriter
from hosm_ros.bag.reader import CLOCK_TOPIC
from hosm_ros.bag.writer import BagWriteError
from hosm_ros.core.errors import ParameterError
from hosm_ros.diagnostics import ERROR, OK, PERIOD, WARN, Diagnostics, Report, Window
from hosm_ros.entry import note_signals
from hosm_ros.nodes.spinning import (REALTIME_SPECS, apply_realtime, bounded_teardown, check_realtime, init_rclpy,
                                     signalled_before_start)
from hosm_ros.ros_params import ParamSpec, declare, exit_on_help, format_values, unknown_overrides

NODE_NAME = "bag_recorder"
# s, steady clock: graph poll for the topics not subscribed yet (for the whole run if one
# never comes: /clock in real time), in this process alone and below the loop's priority.
# A graph query costs about 0.1 ms here; each poll is up to a period more before a new
# topic is recorded, and the simulator's wait for its subscribers and for the named
# subscriptions (wait_for_subscriptions), and hosm-bringup's graph check on the hardware
# path, wait for it (0.5 s before e98e332, docs/realtime.md)
GRAPH_PERIOD = 0.1
STATUS_PERIOD = 5.0  # s, steady clock: one status line (never per message)
RECORDING_METADATA = "hosm_ros_recording"  # MCAP metadata record with the counts
DRAIN_MAX = 500  # messages a callback takes from its queue after the one it was given
# s at most for the last drain after a stop, which empties every queue: a recorder behind
# the loop (below its priority, on a loaded machine) holds up to queue_depth messages per
# topic that the middleware has delivered, and one drain took DRAIN_MAX of them
STOP_DRAIN = 2.0
# s, pause of the spin loop after each batch: the messages of every topic queue up
# meanwhile and are taken in one go (see spin_batched).
BATCH_PAUSE = 0.005
_U32 = 0xFFFFFFFF  # MCAP's sequence field is a uint32

DEFAULT_FOLDER = "bags"  # a recording without ``path`` goes to bags/run-<time>.mcap
DEFAULT_STEM = "run"
STORAGES = ("file", "directory")
EXIT_WRITE_FAILED = 1  # exit status after a failed write (disk full, file too large)

SPECS = [
    ParamSpec("path", str, "", "", "output: the MCAP file (storage file, name ending .mcap) or "
              "the bag directory (storage directory); must not exist yet; its folder is "
              f"created if missing (default: {DEFAULT_FOLDER}/{DEFAULT_STEM}-<YYYYmmdd-HHMMSS>"
              "[.mcap] under the working directory, as rosbag2 names its default)", read_only=True),
    ParamSpec("storage", str, "file", "", "file: one .mcap file; directory: a rosbag2 bag "
              "directory (metadata.yaml v9 beside <name>_0.mcap, <name>_1.mcap, ...), split by "
              "max_bag_size / max_bag_duration", choices=STORAGES, read_only=True),
    ParamSpec("max_bag_size", int, 0, "bytes", "storage directory: start a new file when the "
              f"current one reaches this size (0: no limit; else >= {MIN_SPLIT_SIZE})",
              min=0, read_only=True),
    ParamSpec("max_bag_duration", float, 0.0, "s", "storage directory: start a new file when "
              "a message is this much log time after the current file's first (0: no limit)",
              min=0.0, max=1e9, read_only=True),
    ParamSpec("topics", list, list(DEFAULT_TOPICS), "", "topics to record; each is subscribed "
              f"when it has a publisher (graph polled every {GRAPH_PERIOD:g} s)", read_only=True),
    ParamSpec("settings", str, "{}", "", "JSON object of run settings, stored as MCAP metadata "
              "'hosm_ros' (values turned into strings)", read_only=True),
    ParamSpec("queue_depth", int, 1000, "messages", "history depth (keep last) of every "
              "subscription", min=1, max=100_000, read_only=True),
    *REALTIME_SPECS,  # off sim time
]


def default_path(storage: str = "file", now: datetime.datetime | None = None) -> Path:
    """``bags/run-<YYYYmmdd-HHMMSS>.mcap`` (storage file) or ``bags/run-<...>`` (directory),
    relative to the working directory; ``-2``, ``-3``, ... appended if that name is taken
    (two recorders started within one second)."""
    stamp = f"{DEFAULT_STEM}-{(now or datetime.datetime.now()):%Y%m%d-%H%M%S}"
    suffix = ".mcap" if storage == "file" else ""
    path = Path(DEFAULT_FOLDER) / f"{stamp}{suffix}"
    n = 1
    while path.exists():
        n += 1
        path = Path(DEFAULT_FOLDER) / f"{stamp}-{n}{suffix}"
    return path


def _check_path(text: str, storage: str = "file") -> Path:
    """The output path, checked before anything is created or subscribed: the name, and
    that its folder exists or can be created (the nearest existing ancestor is a
    writable folder). :func:`make_folder` creates it once every parameter is checked."""
    path = Path(text).expanduser() if text.strip() else default_path(storage)
    if storage == "file" and path.suffix != ".mcap":
        raise ParameterError("path", f"{text!r}: a file recording is named *.mcap "
                                     "(for a bag directory: -p storage:=directory)")
    if storage == "directory" and path.suffix == ".mcap":
        raise ParameterError("path", f"{text!r}: with storage directory the path is the bag "
                                     "directory, not an .mcap file")
    if path.exists() or path.is_symlink():
        raise ParameterError("path", f"{str(path)!r} exists; recordings are never overwritten, "
                                     "choose a new path")
    folder = path.absolute().parent
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ParameterError("path", f"folder {existing} is a file, not a folder (path = {str(path)!r})")
    if not os.access(existing, os.W_OK | os.X_OK):
        what = "is not writable" if existing == folder else f"cannot be created: {existing} is not writable"
        raise ParameterError("path", f"folder {folder} {what} (path = {str(path)!r})")
    return path


def make_folder(path: Path) -> None:
    """Create the folder of ``path`` (and its parents), as ``ros2 bag record`` does; a
    folder that cannot be created, or is not writable once created, is a
    :class:`ParameterError` naming ``path``."""
    folder = path.absolute().parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ParameterError("path", f"cannot create folder {folder}: {exc.strerror or exc} "
                                     f"(path = {str(path)!r})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ParameterError("path", f"folder {folder} is not writable (path = {str(path)!r})")


def _check_split(storage: str, max_bag_size: int, max_bag_duration: float) -> None:
    """Splitting needs a bag directory; a size limit below two chunks is refused."""
    if storage == "file":
        for name, value in (("max_bag_size", max_bag_size), ("max_bag_duration", max_bag_duration)):
            if value:
                raise ParameterError(name, f"{value:g} needs storage:=directory (a single .mcap "
                                           "file is never split)")
    if 0 < max_bag_size < MIN_SPLIT_SIZE:
        raise ParameterError("max_bag_size", f"must be 0 (no limit) or >= {MIN_SPLIT_SIZE} bytes "
                                             f"(two chunks), got {max_bag_size}")


def write_failure_text(exc: BagWriteError, writer) -> str:
    """The error line for a failed write, with what was kept and what to do."""
    cause = f"[Errno {exc.errno}] {exc.strerror}" if exc.errno else str(exc.cause)
    head = (f"disk full / write failed: {cause}: {exc.filename!r}; stopped recording: "
            f"{exc.messages_on_disk} messages recorded to {writer.path}")
    if isinstance(writer, BagDirectoryWriter):
        finished = [Path(f).name for f in writer.files if f != exc.filename]
        kept = (f"the finished files ({', '.join(finished)}) are complete and named in "
                "metadata.yaml; " if finished else "")
        return (f"{head} ({kept}{Path(exc.filename).name} has no summary: "
                f"hosm-bag recover {exc.filename} makes a complete file of its closed chunks)")
    return (f"{head} (in its closed chunks; the file has no summary: "
            f"hosm-bag recover {exc.filename} makes a complete file of them)")


def _check_settings(text: str) -> dict[str, str]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ParameterError("settings", f"must be a JSON object, got {text!r} ({exc})") from None
    if not isinstance(value, dict):
        raise ParameterError("settings", f"must be a JSON object, got {text!r}")
    return {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in value.items()}


def _check_topics(topics: list[str]) -> list[str]:
    if not topics:
        raise ParameterError("topics", "must name at least one topic")
    for name in topics:
        if not name.startswith("/") or name.endswith("/") or " " in name:
            raise ParameterError("topics", f"{name!r} is not an absolute topic name "
                                           "(like /actuator/state)")
    if len(set(topics)) != len(topics):
        raise ParameterError("topics", f"lists a topic twice: {topics}")
    return list(topics)


def _message_class(type_name: str):
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def _bag_qos(qos: QoSProfile) -> BagQos:
    """An rclpy QoS profile as the writer stores it (policy short names, ns)."""
    return BagQos(
        history=qos.history.short_key,
        depth=int(qos.depth),
        reliability=qos.reliability.short_key,
        durability=qos.durability.short_key,
        deadline_ns=qos.deadline.nanoseconds,
        lifespan_ns=qos.lifespan.nanoseconds,
        liveliness=qos.liveliness.short_key,
        liveliness_lease_duration_ns=qos.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )


class _TopicStats:
    """What one subscription received and missed (plain attributes: the hot path)."""

    __slots__ = ("topic", "type_name", "has_sample", "count", "gaps", "lost", "first_sample",
                 "last_sample", "lost_supported", "subscription")

    def __init__(self, topic: str, type_name: str, has_sample: bool):
        self.topic = topic
        self.type_name = type_name
        self.has_sample = has_sample
        self.count = 0
        self.gaps = 0
        self.lost = 0
        self.first_sample: int | None = None
        self.last_sample: int | None = None
        self.lost_supported = True
        self.subscription = None

    def on_message_lost(self, info) -> None:
        self.lost += int(info.total_count_change)

    def summary(self) -> str:
        missed = str(self.gaps) if self.has_sample else "n/a"
        lost = str(self.lost) if self.lost_supported else "n/a"
        return f"{self.topic}: {self.count} messages, {missed} missed (gaps), {lost} lost (QoS)"

    def as_metadata(self) -> str:
        return json.dumps({
            "type": self.type_name,
            "messages": self.count,
            "missed_gaps": self.gaps if self.has_sample else None,
            "lost_qos": self.lost if self.lost_supported else None,
            "first_sample": self.first_sample,
            "last_sample": self.last_sample,
        })


def _batch(subscription, msg_type, record):
    """``(on_message, drain)`` of a raw subscription: ``drain()`` records (``record(data,
    info)``) what the subscription (``subscription()``) holds, up to :data:`DRAIN_MAX`,
    without a wait, and returns how many; ``on_message`` records the message the executor
    hands over, then drains."""
    def drain() -> int:
        sub = subscription()
        if sub is None:  # not subscribed yet
            return 0
        handle = sub.handle
        with handle:
            for n in range(DRAIN_MAX):
                taken = handle.take_message(msg_type, True)
                if taken is None:
                    return n
                record(*taken)
        return DRAIN_MAX

    def on_message(data, info):
        record(data, info)
        drain()
    return on_message, drain


def _received_ns(info: dict) -> int:
    """ns, system clock: the middleware's reception stamp of a message (now if it gave none)."""
    return info["received_timestamp"] or time.time_ns()


class SimTimeAtReception:
    """The simulated time at an instant of the system clock, from the ``/clock`` messages.

    :meth:`add_clock` each raw ``/clock`` message (or :meth:`add` its reception stamp, ns
    of the system clock, and its time);
    :meth:`at` an instant gives the time of the last ``/clock`` received at or before it
    (0 before the first, as an rclpy clock on sim time reads before its first ``/clock``).

    A message is taken after it was received, in a batch, and a ``/clock`` received
    before it may still be queued: ``at`` first calls ``refresh`` (the ``/clock``
    subscription's drain, which adds what it holds) when the instant is newer than the
    newest ``/clock`` known. Messages taken in any order, topic by topic, so get the
    same time as in reception order.
    """

    KEEP = 10_000  # /clock messages kept: 10 s at 1 kHz, far more than a queue holds

    def __init__(self):
        self.received: list[int] = []  # ns, system clock, ascending
        self.sim: list[int] = []  # ns, sim time of each
        self.refresh = None  # callable: take the queued /clock messages (add each)
        self._trimmed = False

    def add_clock(self, data: bytes, info: dict) -> int:
        """Add a raw ``/clock`` message (CDR ``data``, its message ``info``); its sim time (ns)."""
        sim = time_from_cdr(data)
        self.add(_received_ns(info), sim)
        return sim

    def add(self, received_ns: int, sim_ns: int) -> None:
        self.received.append(received_ns)
        self.sim.append(sim_ns)
        if len(self.received) > 2 * self.KEEP:
            del self.received[:-self.KEEP], self.sim[:-self.KEEP]
            self._trimmed = True

    def at(self, received_ns: int) -> int:
        if self.refresh is not None and (not self.received or received_ns > self.received[-1]):
            self.refresh()
        i = bisect.bisect_right(self.received, received_ns)
        if i:
            return self.sim[i - 1]
        return self.sim[0] if self._trimmed else 0


class BagRecorder(Node):
    """Subscribes to the topics as they appear and appends their bytes to the MCAP file."""

    def __init__(self):
        super().__init__(NODE_NAME)
        self.values = v = declare(self, SPECS)
        self._storage = v["storage"]
        path = _check_path(v["path"], self._storage)
        _check_split(self._storage, v["max_bag_size"], v["max_bag_duration"])
        self._topics = _check_topics(v["topics"])
        settings = _check_settings(v["settings"])
        check_realtime(v)  # applied later (main), checked now
        make_folder(path)  # every parameter checked: nothing is created for a bad one
        self._depth = v["queue_depth"]
        # ros_params refuses run-time changes of undeclared parameters: fixed for the run.
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        # Batching delays the take, not the reception stamp the log time comes from.
        self.batch_pause = BATCH_PAUSE
        self._sim_clock = SimTimeAtReception() if self._sim_time else None
        try:
            if self._storage == "directory":
                self._writer = BagDirectoryWriter(path, settings=settings,
                                                  max_bag_size=v["max_bag_size"],
                                                  max_bag_duration=v["max_bag_duration"])
            else:
                self._writer = BagWriter(path, settings=settings)
        except OSError as exc:
            raise ParameterError("path", f"cannot create {str(path)!r}: {exc}") from None
        self._path = path
        self.write_error: BagWriteError | None = None
        self._summary_logged = False
        self._stats: dict[str, _TopicStats] = {}
        self._drains: list = []  # per topic: take what its subscription holds (see drain)
        self._waiting = [t for t in self._topics]
        self._t0 = time.monotonic()
        self._last_status = (self._t0, 0)
        self.stop_reason = "shutdown"

        log = self.get_logger()
        log.info(f"parameters: {format_values(v, SPECS)}")
        for name in unknown_overrides(self, SPECS):
            log.warning(f"parameter '{name}' is not a parameter of {NODE_NAME}; ignored")
        split = ""
        if self._storage == "directory":
            limits = [f"{v['max_bag_size']} bytes" if v["max_bag_size"] else "",
                      f"{v['max_bag_duration']:g} s" if v["max_bag_duration"] else ""]
            limits = " or ".join(x for x in limits if x)
            split = (f"; bag directory, a new file every {limits}" if limits
                     else "; bag directory, one file")
        log.info(f"recording to {path} (chunks of {CHUNK_SIZE // 1024} KiB, closed after "
                 f"{MAX_CHUNK_AGE_S:g} s at most{split})")
        try:
            steady = Clock(clock_type=ClockType.STEADY_TIME)  # not sim time: /clock may pause
            self._graph_timer = self.create_timer(GRAPH_PERIOD, self._on_graph_timer, clock=steady)
            # A chunk no message closes (the traffic stopped) is closed by this timer: its
            # messages reach the disk at most 1.5 chunk ages after they arrived.
            self._flush_timer = self.create_timer(MAX_CHUNK_AGE_S / 2, self._writer.flush_stale,
                                                  clock=steady)
            self._status_timer = self.create_timer(STATUS_PERIOD, self._on_status_timer,
                                                   clock=steady)
            self._window = Window()
            self.diagnostics = Diagnostics(self, "recording", self._report, hardware_id=str(path))
            if self._sim_clock is not None and CLOCK_TOPIC not in self._topics:
                self._tap_clock()
            self._on_graph_timer()
        except BaseException:
            self._writer.close()  # main() never gets this node: close the file here
            raise

    # -- subscriptions -----------------------------------------------------------------
    def _on_graph_timer(self) -> None:
        if not self._waiting:
            return
        types = dict(self.get_topic_names_and_types())
        for topic in list(self._waiting):
            names = types.get(topic)
            if not names:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # only subscribers so far: wait for an offer to adapt to
            self._waiting.remove(topic)
            if len(names) > 1:
                self.get_logger().warning(f"{topic} has several types {names}; recording {names[0]}")
            self._subscribe(topic, names[0], publishers)

    def _request_qos(self, publishers) -> QoSProfile:
        offers = [p.qos_profile for p in publishers]
        reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offers)
        latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offers)
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self._depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )

    def _subscribe(self, topic: str, type_name: str, publishers) -> None:
        log = self.get_logger()
        try:
            msg_type = _message_class(type_name)
        except (ImportError, AttributeError, ValueError) as exc:
            log.error(f"{topic}: type {type_name} is not importable here ({exc}); not recorded")
            return
        hashes = sorted({str(p.topic_type_hash) for p in publishers})
        if len(hashes) > 1:
            log.warning(f"{topic}: publishers disagree on the type hash {hashes}; storing {hashes[0]}")
        try:
            self._writer.add_topic(topic, type_name,
                                   qos_profiles=[_bag_qos(p.qos_profile) for p in publishers],
                                   type_hash=hashes[0])
        except SchemaNotFoundError as exc:
            log.error(f"{topic}: {exc}; not recorded")
            return
        stats = _TopicStats(topic, type_name, has_header_and_sample(type_name))
        qos = self._request_qos(publishers)
        callback = self._make_callback(stats, msg_type)
        # Two event handlers only (no default incompatible_type one): each is a waitable
        # the executor polls on every wait, i.e. per message.
        events = SubscriptionEventCallbacks(
            message_lost=stats.on_message_lost,
            incompatible_qos=lambda info, t=topic: self.get_logger().warning(
                f"{t}: a publisher's QoS is incompatible with the recorder's "
                f"({info.last_policy_kind}); its messages are not recorded"),
            use_default_callbacks=False)
        try:
            sub = self.create_subscription(msg_type, topic, callback, qos, raw=True,
                                           event_callbacks=events)
        except UnsupportedEventTypeError:
            stats.lost_supported = False
            log.warning(f"{topic}: the RMW has no message_lost event; QoS losses are not counted")
            sub = self.create_subscription(msg_type, topic, callback, qos, raw=True)
        stats.subscription = sub
        self._stats[topic] = stats
        log.info(f"{topic}: recording {type_name} ({qos.reliability.short_key}, "
                 f"{qos.durability.short_key}, keep last {qos.depth}; "
                 f"{len(publishers)} publisher(s))")

    def _make_callback(self, stats: _TopicStats, msg_type):
        """The subscription callback: one append and two counters per message.

        Besides the message the executor hands over, it takes (without waiting) up to
        :data:`DRAIN_MAX` more already queued: a batch costs one executor wait.
        """
        add = self._writer.add
        topic = stats.topic
        sim_clock = self._sim_clock
        if sim_clock is None:
            # The node clock is the system clock: the reception stamp is the log time.
            def log_time(data, info) -> int:
                return _received_ns(info)
        elif topic == CLOCK_TOPIC:
            log_time = sim_clock.add_clock  # a /clock message sets the sim time at its own reception
        else:
            def log_time(data, info) -> int:
                return sim_clock.at(_received_ns(info))

        if stats.has_sample:
            def record(data, info):
                add(topic, log_time(data, info), data, info["source_timestamp"],
                    (info["publication_sequence_number"] or 0) & _U32)
                stats.count += 1
                sample = sample_from_cdr(data)
                last = stats.last_sample
                if last is None:
                    stats.first_sample = sample
                elif sample > last + 1:
                    stats.gaps += sample - last - 1
                stats.last_sample = sample
        else:
            def record(data, info):
                add(topic, log_time(data, info), data, info["source_timestamp"],
                    (info["publication_sequence_number"] or 0) & _U32)
                stats.count += 1

        on_message, drain = _batch(lambda: stats.subscription, msg_type, record)
        self._drains.append(drain)
        if sim_clock is not None and topic == CLOCK_TOPIC:
            sim_clock.refresh = drain
        return on_message

    def _tap_clock(self) -> None:
        """Under sim time with ``/clock`` not recorded: a subscription that only keeps the
        sim time of each instant (best effort, which any publisher's offer matches)."""
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self._depth,
                         reliability=ReliabilityPolicy.BEST_EFFORT)
        on_message, drain = _batch(lambda: sub, ClockMessage, self._sim_clock.add_clock)
        sub = self.create_subscription(ClockMessage, CLOCK_TOPIC, on_message, qos, raw=True)
        self._drains.append(drain)
        self._sim_clock.refresh = drain

    def drain(self) -> int:
        """Record what every subscription holds (up to :data:`DRAIN_MAX` each), without a
        wait: about 3 us per topic when empty, against ~0.1 ms for an executor wait.
        Returns the messages recorded."""
        return sum(drain() for drain in self._drains)

    # -- status and end ----------------------------------------------------------------
    def _report(self) -> Report:
        """/diagnostics: ERROR once a write failed; WARN on samples missed or lost in the
        last second; OK otherwise (topics without a publisher yet are listed, not judged:
        ``/plant/truth`` never comes from a hardware driver)."""
        stats = self._stats.values()
        totals = {"messages": sum(s.count for s in stats), "missed_gaps": sum(s.gaps for s in stats),
                  "lost_qos": sum(s.lost for s in stats)}
        d = self._window.delta(totals)
        values = {"path": self._path, "messages_total": totals["messages"],
                  "rate_msg_per_s": self._window.rate(d["messages"]), "missed_gaps_total": totals["missed_gaps"],
                  "missed_gaps_last_s": d["missed_gaps"], "lost_qos_total": totals["lost_qos"],
                  "lost_qos_last_s": d["lost_qos"], "topics_recorded": len(self._stats),
                  "topics_waiting": " ".join(self._waiting)}
        if self.write_error is not None or self._writer.failed is not None:
            return Report(ERROR, f"write failed: {self.write_error or self._writer.failed}", values)
        if d["missed_gaps"] or d["lost_qos"]:
            return Report(WARN, f"{d['missed_gaps']} samples missed and {d['lost_qos']} lost in the last "
                                f"{PERIOD:g} s", values)
        return Report(OK, f"recording {len(self._stats)} topic(s)", values)

    def _on_status_timer(self) -> None:
        now = time.monotonic()
        total = sum(s.count for s in self._stats.values())
        then, before = self._last_status
        rate = (total - before) / max(now - then, 1e-9)
        self._last_status = (now, total)
        missed = sum(s.gaps for s in self._stats.values())
        lost = sum(s.lost for s in self._stats.values())
        waiting = f"; waiting for {', '.join(self._waiting)}" if self._waiting else ""
        self.get_logger().info(
            f"{total} messages on {len(self._stats)} topic(s), {rate:.0f} msg/s, "
            f"{missed} missed (gaps), {lost} lost (QoS){waiting}",
            throttle_duration_sec=STATUS_PERIOD)

    def summary_lines(self) -> list[str]:
        lines = [self._stats[t].summary() for t in self._topics if t in self._stats]
        lines += [f"{t}: 0 messages, not subscribed (no publisher seen)" for t in self._waiting]
        return lines

    def fail(self, exc: BagWriteError, logger=None) -> None:
        """A write failed: log what was kept and what to do; the writer is already closed."""
        if self.write_error is not None:
            return
        self.write_error = exc
        self.stop_reason = f"write failed: {exc.strerror or exc}"
        (logger or self.get_logger()).error(write_failure_text(exc, self._writer))

    def close(self, logger=None) -> None:
        """Log the summary, write the counts and close the file (idempotent).

        After a write failure (see :meth:`fail`) only the summary is logged: nothing more
        is written. A failure while closing is reported the same way (:attr:`write_error`).
        """
        log = logger or self.get_logger()
        if self._writer.failed is not None:
            if self.write_error is None:
                self.fail(self._writer.failed, log)
            if not self._summary_logged:
                self._summary_logged = True
                for line in self.summary_lines():
                    log.info(line)
            return
        if self._writer.closed:
            return
        try:
            lines = self.summary_lines()
            for line in lines:
                log.info(line)
            self._summary_logged = True
            record = {t: s.as_metadata() for t, s in self._stats.items()}
            record["summary"] = "\n".join(lines)
            record["stop"] = self.stop_reason
            record["duration_s"] = f"{time.monotonic() - self._t0:.3f}"
            self._writer.add_metadata(RECORDING_METADATA, record)
        except BagWriteError as exc:
            self.fail(exc, log)
            return
        finally:
            if self._writer.failed is None:
                try:
                    self._writer.close()
                except BagWriteError as exc:
                    self.fail(exc, log)
        if self._writer.failed is not None:
            return
        files = ""
        if isinstance(self._writer, BagDirectoryWriter):
            files = f" in {len(self._writer.files)} file(s)"
        log.info(f"closed {self._path} ({sum(self._writer.message_counts.values())} messages{files})")


def spin_batched(executor: SingleThreadedExecutor, node: "BagRecorder", stop: list) -> None:
    """``executor.spin()`` in batches, until ``stop`` is not empty (a signal noted) or
    the context is shut down: one executor wait (a callback, a timer, an event), then
    every subscription's queue taken (:meth:`BagRecorder.drain`), then a pause of
    ``node.batch_pause`` s.

    A wait of the rclpy executor costs ~0.1 ms of Python whatever it returns; woken
    per message, 5 kHz of messages take half a core. Pausing lets the messages queue
    in the middleware (the subscriptions keep ``queue_depth``; the publishers'
    history is released as soon as the middleware has the sample): one wait per
    batch of every topic. A signal is seen within one wait: the chunk timer's period
    at most. Then what is queued is recorded, until a pass finds every queue empty (at
    most :data:`STOP_DRAIN` s, then a warning).
    """
    context = executor.context
    pause = node.batch_pause
    while context.ok() and not stop:
        executor.spin_once(timeout_sec=GRAPH_PERIOD)
        if pause > 0.0:
            node.drain()
            time.sleep(pause)
    if context.ok():
        deadline = time.monotonic() + STOP_DRAIN
        while taken := node.drain():
            if time.monotonic() > deadline:
                node.get_logger().warning(f"stopping: messages still coming after {STOP_DRAIN:g} s of "
                                          f"draining ({taken} in the last pass); the rest is not recorded")
                break


def main(args=None):
    exit_on_help(NODE_NAME, __doc__, SPECS, args)
    # SIGINT and SIGTERM are only noted (rclpy installs no handler of its own): the loop
    # then stops, the file is closed while the node and the middleware still run, and
    # only then is the node destroyed. A middleware slow to let go of the node (after a
    # crashed peer, say) can no longer keep a recording from being completed.
    _received = note_signals()
    if init_rclpy(NODE_NAME, args, signal_handler_options=SignalHandlerOptions.NO):
        return 2
    logger = rclpy.logging.get_logger(NODE_NAME)
    if signalled_before_start(logger):
        return 0
    node = None
    status = 0
    try:
        node = BagRecorder()
        if not node._sim_time:
            apply_realtime(node, node.values)
        executor = SingleThreadedExecutor()  # EventsExecutor refuses (data, info) callbacks
        executor.add_node(node)
        spin_batched(executor, node, _received)
    except ParameterError as exc:
        logger.error(f"invalid parameter {exc}")
        status = 2
    except BagWriteError as exc:  # from a callback, a timer or the stop's drain: the disk is full
        if node is not None:
            node.fail(exc, logger)
        else:  # while subscribing to the first topics
            logger.error(f"disk full / write failed: {exc}")
            status = EXIT_WRITE_FAILED
    except ExternalShutdownException:
        pass  # a signal: the normal end of a recording
    except BaseException:
        # (No signal shuts this context down: rclpy's handlers are off, see above.)
        if node is not None:
            node.stop_reason = "exception"
        raise  # after the finally clause has closed the file
    finally:
        try:
            if node is not None:
                if _received and node.stop_reason == "shutdown":  # not a failed write, nor an exception
                    node.stop_reason = _received[0]
                node.close(logger)  # first: the recording complete, whatever comes next
                if node.write_error is not None:
                    status = EXIT_WRITE_FAILED
        finally:
            with bounded_teardown():  # ended at its bound: status 1 too, "Timeout (0:00:05)!" in the log
                if node is not None:
                    node.destroy_node()
                rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
