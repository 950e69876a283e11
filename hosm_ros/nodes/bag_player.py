# SPDX-License-Identifier: Apache-2.0
"""``bag_player``: republish a recording's topics with their recorded timing, and ``/clock``.

::

    bag_player --ros-args -p bag:=bags/run.mcap
    bag_player --ros-args -p bag:=bags/run -p rate:=0.5 -p start_offset:=1.0 \\
        -p "topics:=[/actuator/state, /reference]" -p "remap:=['/reference:=/ref_old']" -p loop:=true
    ros2 run hosm_ros bag_player --ros-args -p bag:=bags/run.mcap

(``-p`` values are YAML: quote each ``from:=to`` inside the list, as above, or give
``remap: ['/reference:=/ref_old']`` in a parameter file.) The replay workflow, a
controller with a new tuning answering a recording's states: ``docs/replay.md``.

The bag is an ``.mcap`` file or a rosbag2 bag directory (``metadata.yaml`` beside the
``.mcap`` files; :mod:`hosm_ros.bag.directory`), as ``bag_recorder`` and
``ros2 bag record -s mcap`` write them. Every file must be complete (a file whose
recorder was killed: ``hosm-bag recover`` first).

Timing
    Messages go out in log-time order (MCAP ``log_time``, the recorder's receive
    time), message *i* at wall time ``t_start + (log_time_i - t_0) / rate``, with
    ``t_0`` = the bag's first log time + ``start_offset``. A message that is late
    (the process was descheduled) goes out at once; none is skipped. The bytes are
    the recorded CDR bytes, published as they are (``Publisher.publish(bytes)``: no
    deserialization).

``/diagnostics``
    Once a second of wall time (status ``bag_player: playback``, from the play
    loop): position in the bag, messages sent, late ones (WARN). A bag's own
    recorded ``/diagnostics`` is replayed beside it, like any topic.

``/clock``
    With ``publish_clock`` (default), ``rosgraph_msgs/Clock`` on ``/clock``: the log
    time of each message just before it goes out (when it advanced), and between
    messages at ``clock_frequency`` Hz, so that nodes on ``use_sim_time`` (a
    controller, ``bag_recorder``) run on the recording's time. A ``/clock`` topic
    recorded in the bag is then not republished (it would fight the player's).

QoS
    Each publisher offers the recorded QoS of its topic (the channel's
    ``offered_qos_profiles``, rosbag2 v9 YAML): reliability, durability and history of
    the first publisher recorded (:func:`qos_from_offers`; without QoS metadata:
    reliable, volatile, keep last). Its history is kept at least :data:`MIN_DEPTH`
    deep: the depth does not enter QoS matching, and a reliable writer with the usual
    depth 10 drops samples a briefly descheduled subscriber has not acknowledged yet
    (measured: 4-28 consecutive samples of a 500 Hz topic on the busy 2-core machine).
    Deadline, lifespan and liveliness are not copied: the defaults (none) match any
    subscriber that a recorded deadline or lease might refuse.

Lock-step replay
    With ``lockstep_topic`` (e.g. ``/replay/command``), after each message of
    ``lockstep_trigger`` (default ``/actuator/state``) the player waits until the
    message with the same ``sample`` counter appears on ``lockstep_topic`` (at most
    ``lockstep_timeout`` s, then a warning), and shifts the rest of the schedule by
    the wait: a controller subscribed with keep-last 1 then never has a state
    overwritten before it answered it, and the replay is deterministic. Both types
    must start with ``std_msgs/Header header, uint64 sample`` (all hosm_ros_msgs
    types). Without it, a controller that falls behind loses states (measured: 1.5 %
    at rate 0.5 on the busy 2-core machine).

Topics and names
    ``topics`` (default: all but the valve commands) picks topics of the bag: a
    ``hosm_ros_msgs/msg/ValveCommand`` topic is played only when named there, since
    a driver listening would apply a recorded run's voltages to the valves; ``remap``, a list of
    ``from:=to``, publishes bag topic ``from`` as ``to`` (on top of it, the usual
    ``--ros-args -r`` rules apply to the published names).

End
    At the end of the bag the player waits until every subscriber has acknowledged its
    reliable messages (at most :data:`ACK_TIMEOUT` s; Fast DDS's heartbeat makes this
    up to ~2.5 s), logs what it played, and exits 0. With ``loop`` it starts again
    from ``t_0`` at once (``/clock`` jumps back) until stopped. SIGINT/SIGTERM: exit 0.
    Invalid parameters (``rate`` <= 0, a bag that is missing or not readable, a topic
    not in the bag, a bad ``remap`` entry): exit 2, naming the parameter. No
    subscriber within ``wait_timeout`` when ``wait_for_subscribers`` asks for some:
    exit 1.
"""

from __future__ import annotations

import importlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import rclpy
import yaml
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock

from hosm_ros import qos as hosm_qos
from hosm_ros.analysis import COMMAND_TYPE as VALVE_COMMAND_TYPE  # played only when named in topics
from hosm_ros.bag.directory import is_bag_directory
from hosm_ros.bag.reader import (
    CLOCK_TOPIC,
    BagReadError,
    BagTopic,
    bag_topics,
    iter_raw_messages,
    sample_from_cdr,
)
from hosm_ros.bag.schema import has_header_and_sample
from hosm_ros.bag.recover import BagFileError, check_bag_file
from hosm_ros.core.errors import ParameterError
from hosm_ros.diagnostics import OK, PERIOD, WARN, Diagnostics, Report, Window
from hosm_ros.entry import note_signals
from hosm_ros.nodes.spinning import ended_by_signal, init_rclpy, signalled_before_start, teardown
from hosm_ros.ros_params import ParamSpec, declare, exit_on_help, format_values, unknown_overrides

NODE_NAME = "bag_player"
DEFAULT_DEPTH = 10  # keep last, for a topic recorded without QoS metadata
UNKNOWN_DEPTH = 100  # keep last, when the recorded depth is unknown (a remote publisher):
# a 1 kHz topic published in bursts (the /reference look-ahead, 50 samples) fits
# Publisher history kept at least this deep, messages. A reliable keep-last writer
# drops a sample it holds no room for even if a subscriber has not acknowledged it: a
# subscriber descheduled for ~50 ms on a busy machine lost 4-28 consecutive samples of
# a 500 Hz topic from the recorded depth 10. The depth does not enter QoS matching.
MIN_DEPTH = 1000
ACK_TIMEOUT = 5.0  # s, at the end: wait for the subscribers' acknowledgments
STATUS_PERIOD = 5.0  # s of wall time between two progress lines
SLEEP_SLICE = 0.05  # s, longest single sleep (signals and /clock stay responsive)
SPIN_AHEAD = 0.0002  # s: a message due within this is published without sleeping
LATE = 0.001  # s behind schedule that counts a message as late in the summary
_NS = 1_000_000_000

SPECS = [
    ParamSpec("bag", str, "", "", "the recording: an .mcap file or a rosbag2 bag directory "
              "(metadata.yaml beside the .mcap files); required", read_only=True),
    ParamSpec("rate", float, 1.0, "", "playback speed: bag time / wall time (0.5: half speed)",
              min=1e-3, max=1000.0, read_only=True),
    ParamSpec("start_offset", float, 0.0, "s", "start this long after the bag's first message",
              min=0.0, max=1e9, read_only=True),
    ParamSpec("topics", list, [], "", "topics of the bag to play (empty: all but the valve commands, "
              f"{VALVE_COMMAND_TYPE}, which a listening driver would apply)", read_only=True),
    ParamSpec("remap", list, [], "", "'from:=to' entries: publish bag topic 'from' as 'to'",
              read_only=True),
    ParamSpec("loop", bool, False, "", "play again from the start offset at the end, until stopped",
              read_only=True),
    ParamSpec("publish_clock", bool, True, "", "publish rosgraph_msgs/Clock on /clock from the "
              "recorded log times (for nodes on use_sim_time)", read_only=True),
    ParamSpec("clock_frequency", float, 100.0, "Hz", "/clock between messages, during waits "
              "(besides one per message time)", min=1.0, max=10000.0, read_only=True),
    ParamSpec("wait_for_subscribers", int, 0, "", "before the first message, wait until each "
              "played topic has this many subscribers", min=0, max=1000, read_only=True),
    ParamSpec("wait_timeout", float, 30.0, "s", "longest wait for those subscribers (then exit 1)",
              min=0.0, max=1e6, read_only=True),
    ParamSpec("delay", float, 0.0, "s", "wait this long before the first message (after the "
              "subscribers), e.g. for late subscriptions to match", min=0.0, max=1e6, read_only=True),
    ParamSpec("lockstep_topic", str, "", "", "lock-step replay: after each lockstep_trigger message, "
              "wait for the message with the same 'sample' on this topic (a controller's answer, "
              "e.g. /replay/command); '' = off", read_only=True),
    ParamSpec("lockstep_trigger", str, "/actuator/state", "", "the bag topic whose messages wait "
              "for their answer on lockstep_topic", read_only=True),
    ParamSpec("lockstep_timeout", float, 1.0, "s", "longest wait for one answer (then a warning, "
              "and the replay goes on)", min=1e-3, max=1e6, read_only=True),
]


class SubscriberTimeout(Exception):
    """``wait_for_subscribers`` was not met within ``wait_timeout``."""


@dataclass
class _Topic:
    """One topic played: where it goes, with what, and what was sent."""

    name: str  # in the bag
    target: str  # published as
    type_name: str
    qos: QoSProfile
    publisher: object = None
    sent: int = 0


def message_class(type_name: str):
    """The rclpy message class of ``pkg/msg/Type`` (``ImportError`` if not installed)."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ImportError(f"{type_name!r} is not a 'pkg/msg/Type' name")
    package, kind, name = parts
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except AttributeError:
        raise ImportError(f"{package}.{kind} has no type {name}") from None


def qos_from_offers(text: str) -> QoSProfile:
    """The QoS to offer for a topic recorded with ``offered_qos_profiles`` ``text``.

    The first recorded profile's reliability, durability, history and depth; a depth
    recorded as unknown (history ``unknown``, depth 0: a publisher in another process)
    gives keep last :data:`UNKNOWN_DEPTH`; no usable metadata gives reliable, volatile,
    keep last :data:`DEFAULT_DEPTH`. (The node then keeps at least :data:`MIN_DEPTH`.)
    """
    try:
        offers = yaml.safe_load(text) if text and text.strip() else None
    except yaml.YAMLError:
        offers = None
    if not isinstance(offers, list) or not offers or not isinstance(offers[0], dict):
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEFAULT_DEPTH,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    first = offers[0]

    def policy(kind, value, default):
        if isinstance(value, int) and not isinstance(value, bool):
            try:
                return kind(value)
            except ValueError:
                return default
        for member in kind:
            if member.short_key == str(value).lower():
                return member
        return default

    reliability = policy(ReliabilityPolicy, first.get("reliability"), ReliabilityPolicy.RELIABLE)
    durability = policy(DurabilityPolicy, first.get("durability"), DurabilityPolicy.VOLATILE)
    history = policy(HistoryPolicy, first.get("history"), HistoryPolicy.UNKNOWN)
    if reliability not in (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT):
        reliability = ReliabilityPolicy.RELIABLE
    if durability not in (DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL):
        durability = DurabilityPolicy.VOLATILE
    try:
        depth = int(first.get("depth") or 0)
    except (TypeError, ValueError):
        depth = 0
    if history == HistoryPolicy.KEEP_ALL:
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=reliability,
                          durability=durability)
    if history != HistoryPolicy.KEEP_LAST or depth <= 0:
        depth = UNKNOWN_DEPTH
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=durability)


def parse_remap(entries: list[str], bag_topic_names) -> dict[str, str]:
    """``from:=to`` entries to ``{from: to}``; :class:`ParameterError` ("remap") if bad."""
    out: dict[str, str] = {}
    for entry in entries:
        if entry.count(":=") != 1:
            raise ParameterError("remap", f"{entry!r} is not 'from:=to' (e.g. /reference:=/old/reference)")
        source, target = (part.strip() for part in entry.split(":="))
        for name in (source, target):
            if not name or " " in name or name.endswith("/") or "//" in name:
                raise ParameterError("remap", f"{entry!r}: {name!r} is not a topic name")
        source = source if source.startswith("/") else "/" + source
        target = target if target.startswith("/") else "/" + target
        if source not in bag_topic_names:
            raise ParameterError("remap", f"{entry!r}: {source} is not a topic of the bag "
                                          f"(topics: {', '.join(sorted(bag_topic_names))})")
        if source in out:
            raise ParameterError("remap", f"{source} is remapped twice")
        out[source] = target
    targets = list(out.values())
    if len(set(targets)) != len(targets):
        raise ParameterError("remap", f"two topics remapped to the same name: {entries}")
    return out


def _check_bag(text: str) -> Path:
    if not text.strip():
        raise ParameterError("bag", "required: an .mcap file or a bag directory "
                                    "(e.g. -p bag:=bags/run.mcap)")
    path = Path(text).expanduser()
    if not path.exists():
        raise ParameterError("bag", f"{text!r}: no such file or directory")
    try:
        if not is_bag_directory(path):
            check_bag_file(path)  # the clear error for a directory without metadata.yaml, ...
    except BagFileError as exc:
        raise ParameterError("bag", str(exc)) from None
    return path


class BagPlayer(Node):
    """Publishes a bag's messages at their recorded times (no executor needed)."""

    def __init__(self):
        super().__init__(NODE_NAME)
        v = declare(self, SPECS)
        self.values = v
        self.path = _check_bag(v["bag"])
        try:
            topics, self.bag_start, self.bag_end = bag_topics(self.path)
        except (BagReadError, BagFileError) as exc:
            raise ParameterError("bag", str(exc)) from None
        except OSError as exc:
            raise ParameterError("bag", f"{self.path}: {exc.strerror or exc}") from None
        if self.bag_start is None:
            raise ParameterError("bag", f"{self.path}: holds no message")
        self.rate = v["rate"]
        self.loop = v["loop"]
        self.publish_clock = v["publish_clock"]
        self.clock_period = 1.0 / v["clock_frequency"]
        self.t0 = self.bag_start + int(round(v["start_offset"] * _NS))
        if self.t0 > self.bag_end:
            raise ParameterError("start_offset", f"{v['start_offset']:g} s is past the bag's end "
                                                 f"({(self.bag_end - self.bag_start) / _NS:.3f} s)")
        held_back = [] if v["topics"] else sorted(t for t, info in topics.items() if info.type == VALVE_COMMAND_TYPE)
        chosen = list(v["topics"]) or sorted(t for t in topics if t not in held_back)
        unknown = [t for t in chosen if t not in topics]
        if unknown:
            raise ParameterError("topics", f"not in the bag: {', '.join(unknown)} "
                                           f"(topics: {', '.join(sorted(topics))})")
        if len(set(chosen)) != len(chosen):
            raise ParameterError("topics", f"lists a topic twice: {chosen}")
        remap = parse_remap(v["remap"], set(topics))
        log = self.get_logger()
        log.info(f"parameters: {format_values(v, SPECS)}")
        if held_back:
            log.info(f"not played: {', '.join(held_back)} ({VALVE_COMMAND_TYPE}: a driver listening would apply "
                     "the recorded voltages; name it in topics to play it)")
        for name in unknown_overrides(self, SPECS):
            log.warning(f"parameter '{name}' is not a parameter of {NODE_NAME}; ignored")
        if self.publish_clock and CLOCK_TOPIC in chosen and remap.get(CLOCK_TOPIC, CLOCK_TOPIC) == CLOCK_TOPIC:
            chosen.remove(CLOCK_TOPIC)
            log.info(f"{CLOCK_TOPIC} of the bag is not republished: the player publishes its own "
                     "(publish_clock)")
        self.topics: dict[str, _Topic] = {}
        explicit = bool(v["topics"])
        for name in chosen:
            info: BagTopic = topics[name]
            if info.message_encoding != "cdr":
                if explicit:
                    raise ParameterError("topics", f"{name}: message encoding {info.message_encoding!r}, "
                                                   "not cdr; cannot be published")
                log.warning(f"{name}: message encoding {info.message_encoding!r}, not cdr; skipped")
                continue
            try:
                msg_type = message_class(info.type)
            except ImportError as exc:
                if explicit:
                    raise ParameterError("topics", f"{name}: type {info.type} is not installed "
                                                   f"here ({exc})") from None
                log.warning(f"{name}: type {info.type} is not installed here ({exc}); skipped")
                continue
            target = remap.get(name, name)
            profile = qos_from_offers(info.offered_qos_profiles)
            if profile.history == HistoryPolicy.KEEP_LAST and profile.depth < MIN_DEPTH:
                profile.depth = MIN_DEPTH
            topic = _Topic(name, target, info.type, profile)
            topic.publisher = self.create_publisher(msg_type, target, profile)
            self.topics[name] = topic
            depth = "all" if profile.history == HistoryPolicy.KEEP_ALL else f"last {profile.depth}"
            log.info(f"{name}{' -> ' + topic.publisher.topic_name if target != name else ''}: "
                     f"{info.type}, {info.message_count} messages ({profile.reliability.short_key}, "
                     f"{profile.durability.short_key}, keep {depth})")
        if not self.topics:
            raise ParameterError("topics", "no topic of the bag can be played")
        self.clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, hosm_qos.CLOCK) if self.publish_clock else None
        self.lockstep_topic = v["lockstep_topic"].strip()
        if self.lockstep_topic and not self.lockstep_topic.startswith("/"):
            self.lockstep_topic = "/" + self.lockstep_topic
        self.lockstep_trigger = v["lockstep_trigger"]
        if self.lockstep_topic:
            if self.lockstep_trigger not in self.topics:
                raise ParameterError("lockstep_trigger", f"{self.lockstep_trigger!r} is not a topic played "
                                                         f"(played: {', '.join(self.topics)})")
            trigger_type = self.topics[self.lockstep_trigger].type_name
            if not has_header_and_sample(trigger_type):
                raise ParameterError("lockstep_trigger", f"{self.lockstep_trigger} ({trigger_type}) has no "
                                                         "'header, sample' fields to match answers on")
        self._answers: set[int] = set()
        self._answer_sub = None
        self._answer_executor: SingleThreadedExecutor | None = None
        self.lockstep_timeouts = 0
        self.lockstep_wait = 0.0
        self._clock_message = Clock()
        self._clock_sent_ns: int | None = None
        self.passes = 0
        self.late = 0
        self.max_late = 0.0
        self._sent = 0  # messages sent, all passes
        self._position_ns = self.t0  # log time of the newest message sent
        self._window = Window()
        # No executor spins this node: the play loop calls due() (one report a second).
        self.diagnostics = Diagnostics(self, "playback", self._report, hardware_id=str(self.path), period=None)
        log.info(f"bag {self.path}: {(self.bag_end - self.bag_start) / _NS:.3f} s, playing from "
                 f"{v['start_offset']:g} s at rate {self.rate:g}{', looping' if self.loop else ''}")

    # -- playing ------------------------------------------------------------------------
    def _report(self) -> Report:
        """/diagnostics: WARN when messages went out late (real time) or answers timed out
        (lock-step) in the last second."""
        d = self._window.delta({"sent": self._sent, "late": self.late, "timeouts": self.lockstep_timeouts})
        values = {"bag": self.path, "position_s": (self._position_ns - self.bag_start) / _NS,
                  "bag_duration_s": (self.bag_end - self.bag_start) / _NS, "rate_factor": self.rate,
                  "messages_sent": self._sent, "rate_msg_per_s": self._window.rate(d["sent"]), "passes": self.passes,
                  "late_last_s": d["late"], "late_total": self.late, "max_late_ms": self.max_late * 1e3,
                  "lockstep_timeouts_last_s": d["timeouts"]}
        if d["late"] or d["timeouts"]:
            return Report(WARN, f"{d['late']} message(s) more than {LATE * 1e3:g} ms late, {d['timeouts']} "
                                f"lock-step timeout(s) in the last {PERIOD:g} s", values)
        return Report(OK, "playing", values)

    def _publish_clock_at(self, ns: int) -> None:
        if self.clock_pub is not None and (self._clock_sent_ns is None or ns != self._clock_sent_ns):
            self._clock_message.clock.sec, self._clock_message.clock.nanosec = divmod(ns, _NS)
            self.clock_pub.publish(self._clock_message)
            self._clock_sent_ns = ns

    def wait_for_subscribers(self) -> None:
        """Block until each played topic has ``wait_for_subscribers`` subscribers."""
        want = self.values["wait_for_subscribers"]
        if not want:
            return
        deadline = time.monotonic() + self.values["wait_timeout"]
        log = self.get_logger()
        log.info(f"waiting for {want} subscriber(s) on each of {', '.join(t.target for t in self.topics.values())}")
        while True:
            missing = [t.publisher.topic_name for t in self.topics.values()
                       if t.publisher.get_subscription_count() < want]
            if not missing:
                return
            if not self.context.ok():
                raise ExternalShutdownException()
            if time.monotonic() > deadline:
                raise SubscriberTimeout(f"no {want} subscriber(s) on {', '.join(missing)} after "
                                        f"{self.values['wait_timeout']:g} s (wait_for_subscribers)")
            time.sleep(0.05)

    def subscribe_answers(self) -> None:
        """Lock-step: subscribe to ``lockstep_topic`` once it has a publisher (its type
        from the graph; reliable unless a publisher offers best effort)."""
        if not self.lockstep_topic:
            return
        deadline = time.monotonic() + self.values["wait_timeout"]
        log = self.get_logger()
        log.info(f"lock-step: waiting for a publisher on {self.lockstep_topic}")
        while True:
            publishers = self.get_publishers_info_by_topic(self.lockstep_topic)
            if publishers:
                break
            if not self.context.ok():
                raise ExternalShutdownException()
            if time.monotonic() > deadline:
                raise SubscriberTimeout(f"no publisher on {self.lockstep_topic} after "
                                        f"{self.values['wait_timeout']:g} s (lockstep_topic)")
            time.sleep(0.05)
        type_name = publishers[0].topic_type
        if not has_header_and_sample(type_name):
            raise ParameterError("lockstep_topic", f"{self.lockstep_topic} ({type_name}) has no "
                                                   "'header, sample' fields to match answers on")
        reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
        profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=MIN_DEPTH,
                             reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
        answers = self._answers

        def on_answer(data):
            answers.add(sample_from_cdr(data))

        self._answer_sub = self.create_subscription(message_class(type_name), self.lockstep_topic,
                                                    on_answer, profile, raw=True)
        self._answer_executor = SingleThreadedExecutor(context=self.context)
        self._answer_executor.add_node(self)
        log.info(f"lock-step: each {self.lockstep_trigger} waits for its answer on "
                 f"{self.lockstep_topic} ({type_name}, at most {self.values['lockstep_timeout']:g} s)")

    def _wait_for_answer(self, sample: int) -> float:
        """Lock-step: spin until ``sample`` is answered (or the timeout); the s waited."""
        start = time.monotonic()
        deadline = start + self.values["lockstep_timeout"]
        while sample not in self._answers:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                self.lockstep_timeouts += 1
                self.get_logger().warning(
                    f"lock-step: no answer to sample {sample} on {self.lockstep_topic} within "
                    f"{self.values['lockstep_timeout']:g} s; going on", throttle_duration_sec=5.0)
                break
            if not self.context.ok():
                raise ExternalShutdownException()
            self._answer_executor.spin_once(timeout_sec=min(remaining, SLEEP_SLICE))
        self._answers.discard(sample)
        waited = time.monotonic() - start
        self.lockstep_wait += waited
        return waited

    def _sleep_until(self, wall: float, bag_ns: int, wall0: float) -> None:
        """Sleep until ``wall`` (monotonic s), publishing /clock on the way (never past
        ``bag_ns``, the next message's time)."""
        while True:
            now = time.monotonic()
            remaining = wall - now
            if remaining <= SPIN_AHEAD:
                return
            if not self.context.ok():
                raise ExternalShutdownException()
            if self.clock_pub is not None and remaining > self.clock_period:
                try:
                    self._publish_clock_at(min(self.t0 + int((now - wall0) * self.rate * _NS), bag_ns))
                except Exception:
                    if not self.context.ok():
                        raise ExternalShutdownException() from None
                    raise
                time.sleep(min(self.clock_period, remaining - self.clock_period, SLEEP_SLICE))
            else:
                time.sleep(min(remaining, SLEEP_SLICE))

    def play_once(self) -> int:
        """One pass from ``t0`` to the end of the bag; the number of messages sent."""
        publishers = {name: t.publisher.publish for name, t in self.topics.items()}
        counts = {name: 0 for name in self.topics}
        log = self.get_logger()
        scale = 1.0 / (self.rate * _NS)
        wall0 = time.monotonic()
        next_status = wall0 + STATUS_PERIOD
        sent = 0
        self._clock_sent_ns = None
        self._answers.clear()
        lockstep = self._answer_sub is not None
        for log_time, topic, _, data in iter_raw_messages(self.path, list(self.topics), self.t0):
            due = wall0 + (log_time - self.t0) * scale
            self._sleep_until(due, log_time, wall0)
            lag = time.monotonic() - due
            if lag > LATE and not lockstep:  # lock-step: the schedule is a lower bound
                self.late += 1
                self.max_late = max(self.max_late, lag)
            try:
                self._publish_clock_at(log_time)
                publishers[topic](data)
            except Exception:
                if not self.context.ok():  # a signal shut the context down meanwhile
                    raise ExternalShutdownException() from None
                raise
            counts[topic] += 1
            sent += 1
            self._sent += 1
            self._position_ns = log_time
            self.diagnostics.due()
            if lockstep and topic == self.lockstep_trigger:
                wall0 += self._wait_for_answer(sample_from_cdr(data))  # the schedule waits too
            if due > next_status:
                next_status = time.monotonic() + STATUS_PERIOD
                log.info(f"at {(log_time - self.bag_start) / _NS:.3f} s of "
                         f"{(self.bag_end - self.bag_start) / _NS:.3f} s: {sent} messages")
        for name, n in counts.items():
            self.topics[name].sent += n
        self.passes += 1
        return sent

    def wait_for_acks(self) -> None:
        """Until the subscribers acknowledged every reliable message (at most ACK_TIMEOUT)."""
        start = time.monotonic()
        deadline = start + ACK_TIMEOUT
        pubs = [t.publisher for t in self.topics.values()] + ([self.clock_pub] if self.clock_pub else [])
        unacked = []
        for pub in pubs:
            remaining = max(deadline - time.monotonic(), 0.0)
            try:
                if not pub.wait_for_all_acked(Duration(seconds=remaining)):
                    unacked.append(pub.topic_name)
            except Exception:  # best effort publishers, or the context going down
                pass
        if unacked:
            self.get_logger().warning(f"{', '.join(unacked)}: not every subscriber acknowledged the "
                                      f"last messages within {ACK_TIMEOUT:g} s")
        else:
            self.get_logger().info(f"all messages acknowledged ({time.monotonic() - start:.3f} s)")

    def summary(self) -> str:
        parts = [f"{t.name}{' -> ' + t.target if t.target != t.name else ''}: {t.sent}"
                 for t in self.topics.values()]
        late = (f"; {self.late} message(s) more than {LATE * 1e3:g} ms late, max "
                f"{self.max_late * 1e3:.1f} ms" if self.late else "; none late")
        lockstep = ""
        if self._answer_sub is not None:
            lockstep = (f"; lock-step: waited {self.lockstep_wait:.3f} s for answers on "
                        f"{self.lockstep_topic}, {self.lockstep_timeouts} timeout(s)")
        return f"played {self.passes} pass(es): " + ", ".join(parts) + late + lockstep


def main(args=None):
    exit_on_help(NODE_NAME, __doc__, SPECS, args)
    _received = note_signals()  # before rclpy.init, so its handlers chain to these
    if init_rclpy(NODE_NAME, args, signal_handler_options=SignalHandlerOptions.ALL):
        return 2
    logger = rclpy.logging.get_logger(NODE_NAME)
    if signalled_before_start(logger):
        return 0
    node = None
    status = 0
    try:
        node = BagPlayer()
        node.subscribe_answers()
        node.wait_for_subscribers()
        if node.values["delay"] > 0:
            node._sleep_until(time.monotonic() + node.values["delay"], node.t0, time.monotonic())
        node.play_once()
        while node.loop:
            node.play_once()
        node.wait_for_acks()
    except ParameterError as exc:
        logger.error(f"invalid parameter {exc}")
        status = 2
    except SubscriberTimeout as exc:
        logger.error(str(exc))
        status = 1
    except ExternalShutdownException:
        pass  # SIGINT / SIGTERM: stopped by the user
    except Exception:
        if not ended_by_signal():  # an RCLError while the player is being built or publishing
            raise
    finally:
        teardown(node, logger, None if node is None else
                 node.summary() + (f" (stopped by {_received[0]})" if _received else ""))
    return status


if __name__ == "__main__":
    sys.exit(main())
