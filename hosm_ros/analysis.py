"""A recorded run, analysed: the metrics of ``hosm-sim``, loop health and the run's settings.

Used by ``hosm-analyze`` and ``make demo``; no ROS needed (the bag is decoded from the
schema text stored in it).

Metrics
    :func:`hosm_ros.core.metrics.compute_metrics` on the per-sample signals of
    :func:`hosm_ros.bag.reader.signals_from_bag`, with the choices of
    :func:`hosm_ros.core.closedloop.simulate`: the pressure error only in MIMO, the
    limits checked on the chamber-N pressure of the ground truth when it was recorded
    (else the measured one), the air drawn from the supply from ``/plant/truth``.
    Every state sample counts, answered or not: one without a recorded command is
    taken with the command in force, the one before (``hold_commands``), so that the
    periods a loop missed, often its worst, are in the tracking error (with a
    warning). A bag made from a ``simulate`` run gives its numbers exactly.
    Times are the state stamps relative to the first sample.

Loop health (:class:`LoopHealth`), from the raw records (MCAP ``log_time`` = receive
time at the recorder, the header stamp = the state's sampling instant):
    * period T: median step of the state stamps;
    * latency of sample k: receive time of the first command answering k minus the
      stamp of state k; "answered in period": fraction of the state samples answered
      within T (a missing command counts as not answered). In a lock-step run the
      stamps and receive times are simulated time, which stands still while the loop
      waits for the controller; when the recorder stored the DDS source times
      (``publish_time``, wall clock) the latency is then the command's source time
      minus the state's: how long the answer took in wall time, which says whether
      the loop would hold the period in real time;
    * gaps: state samples missing between the first and the last (sample counter),
      duplicates, commands missing (states not answered), commands without a state;
    * controller compute time (``ControllerStatus.compute_time``);
    * what the recorder counted itself (``hosm_ros_recording`` metadata: samples
      missed, messages lost by the middleware), when it closed the file;
    * the driver side's own count, from its last ``/diagnostics`` report in the bag
      (``plant_simulator`` sends one more at the end of its run): commands answered
      in period, late, watchdog trips, by the arrival the valves saw. The recorder is
      a third process at normal priority, so its receive times can be earlier or
      later than the driver's; the driver's count is the one that matters.

A file without summary (recorder killed) is analysed from its closed chunks with a
warning; ``hosm-bag recover`` rewrites it whole. A rosbag2 bag directory
(``metadata.yaml`` beside the ``.mcap`` files, as ``bag_recorder`` writes with
``storage:=directory``) is analysed as one recording, its files in order.

Replay comparison (:func:`compare_bags`, ``hosm-analyze --compare ORIGINAL REPLAYED``)
    A recorded run and a replay of its states and references through a controller with
    another tuning (``docs/replay.md``): the two command sequences aligned on the
    ``sample`` counter, the per-sample difference (mean and max |du|, correlation) of
    u_P and u_N, the chattering index (mean |u_k - u_(k-1)|, as ``chattering_v``) and the
    saturated fraction of both, and the replayed controller's phases and switching
    surface. The replay is open loop: the states are the recorded ones, so these
    figures compare the control laws on the same data, not two closed loops.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import struct
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .bag.directory import bag_files, is_bag_directory, unlisted_files
from .bag.reader import (
    COMMAND_TOPIC,
    DEFAULT_TOPICS,
    DIAGNOSTICS_TOPIC,
    REFERENCE_TOPIC,
    STATE_TOPIC,
    STATUS_TOPIC,
    TRUTH_TOPIC,
    BagReadError,
    _first_by_sample,
    bag_topics,
    decoder_factory,
    read_bag,
    read_metadata,
    sample_from_cdr,
    signals_from_bag,
    time_from_cdr,
)
from .bag.recover import BagFileError, McapScan, check_bag_file, read_summary
from .core.metrics import Metrics, compute_metrics, rest_mask
from .core.plant import PlantParams
from .diagnostics import CPU_KEY

__all__ = [
    "EXPECTED_TYPES",
    "SETTINGS_METADATA",
    "RECORDING_METADATA",
    "BagAnalysis",
    "BagFileError",
    "CommandComparison",
    "LoopHealth",
    "analyze_bag",
    "compare_bags",
    "export_csv",
    "flatten_message",
    "parse_settings",
]

SETTINGS_METADATA = "hosm_ros"  # run settings (hosm_ros.bag.writer.SETTINGS_METADATA)
RECORDING_METADATA = "hosm_ros_recording"  # the recorder's counts (nodes.bag_recorder)
EXPECTED_TYPES = {
    STATE_TOPIC: "hosm_ros_msgs/msg/ActuatorState",
    COMMAND_TOPIC: "hosm_ros_msgs/msg/ValveCommand",
    REFERENCE_TOPIC: "hosm_ros_msgs/msg/Reference",
    STATUS_TOPIC: "hosm_ros_msgs/msg/ControllerStatus",
    TRUTH_TOPIC: "hosm_ros_msgs/msg/PlantTruth",
    DIAGNOSTICS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
}
KEPT_TOPICS = (STATUS_TOPIC, DIAGNOSTICS_TOPIC)  # decoded whole (the others: the fields loop health needs)
MODES = {0: "siso", 1: "mimo"}  # ControllerStatus.MODE_SISO, MODE_MIMO
# Share of the progress bar for the raw pass; the decoding in signals_from_bag takes the
# rest (measured: the raw pass is ~5-15 us a message, the decoding 50-150 us).
SCAN_SHARE = 0.1
CALIBRATION_MESSAGES = 100  # per topic, decoded to estimate the reader's time
READER_OVERHEAD = 1.35  # signals_from_bag time / pure decoding time (measured 1.2-1.6)
ESTIMATE_CAP = 0.99  # the estimated bar stops here until the reader returns
_NS = 1_000_000_000
_EPOCH_NS = 10**17  # stamps beyond this (1973) are system time, below it simulated time
_PROGRESS_POLL = 0.1  # s, how often the estimated progress is reported

Progress = Callable[[float, str], None]  # (fraction done, phase)


@dataclass(frozen=True)
class LoopHealth:
    """How the 1 kHz loop kept time in a recorded run (SI units; None = not measurable)."""

    period_s: float | None
    states: int  # distinct state samples
    commands: int  # distinct command samples
    answered_in_period: float | None  # fraction of states answered within period_s
    latency_p50_s: float | None
    latency_p99_s: float | None
    latency_max_s: float | None
    sample_gaps: int  # state samples missing between the first and the last
    gap_events: int  # jumps of the sample counter
    duplicate_states: int
    commands_missing: int  # state samples without a command
    commands_late: int | None  # state samples whose command came after period_s (None: no period)
    commands_without_state: int  # commands answering a sample that is not in the bag
    compute_time_p50_s: float | None
    compute_time_p99_s: float | None
    compute_time_max_s: float | None
    recorder_missed: int | None  # samples the recorder saw skipped (all topics), if it said
    recorder_lost: int | None  # messages the middleware reported lost, if it said
    # Mean CPU use of each node (% of one core) over its /diagnostics reports recorded
    # while states flowed (the reports' cpu_percent; empty if none were recorded).
    cpu_percent: dict[str, float]
    # The driver side's own count (plant_simulator or hardware_driver), from its last
    # /diagnostics report in the bag: the arrival its valves saw, not the recorder's
    # (None without such a report). Answered in period = (applied - late) / published;
    # hardware_driver's: / (applied + missing), the samples from its first applied command
    # to its last (it publishes from configure on, before any controller answers, and
    # counts a sample missing when a later command is applied).
    driver_answered_in_period: float | None
    driver_late: int | None
    driver_watchdog_trips: int | None
    clock: str  # "system" or "simulated": the clock of the state stamps
    latency_basis: str  # what latency measures (see the module docstring)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class BagAnalysis:
    """One bag, analysed."""

    path: str
    complete: bool
    mode: str
    settings: dict[str, Any]
    metrics: Metrics
    loop: LoopHealth
    topics: dict[str, dict[str, Any]]  # topic -> {"type", "messages"}
    skipped_topics: list[dict[str, Any]]  # topics the analysis does not know
    recording: dict[str, Any]  # the recorder's own record, parsed
    warnings: list[str]
    signals: dict[str, np.ndarray] = field(repr=False)

    @property
    def name(self) -> str:
        return Path(self.path).stem

    def to_dict(self) -> dict:
        """The metrics at top level (keys of ``hosm-sim --json``), then the rest."""
        return {
            **self.metrics.to_dict(),
            "settings": self.settings,
            "loop_health": self.loop.to_dict(),
            "bag": {
                "path": self.path,
                "complete": self.complete,
                "mode": self.mode,
                "topics": self.topics,
                "skipped_topics": self.skipped_topics,
                "recording": self.recording,
                "warnings": self.warnings,
            },
        }


# --- settings -----------------------------------------------------------------------

def _json_or_text(text: str) -> Any:
    try:
        return json.loads(text)
    except (TypeError, ValueError):
        return text


def parse_settings(record: dict[str, str] | None) -> dict[str, Any]:
    """Metadata values (strings) back to what they were: JSON where they parse, else text."""
    return {key: _json_or_text(value) for key, value in (record or {}).items()}


# --- raw pass -----------------------------------------------------------------------

class _Raw:
    """Per topic, what the loop-health figures need: receive times, stamps, samples."""

    def __init__(self):
        self.log_ns: list[int] = []
        self.publish_ns: list[int] = []
        self.stamp_ns: list[int] = []
        self.sample: list[int] = []
        self.data: list[bytes] = []  # every message (KEPT_TOPICS only)
        self.data_log_ns: list[int] = []  # their receive times
        self.calibration: list[bytes] = []  # the first few, to time the decoding

    def add(self, log_time: int, publish_time: int, data: bytes, loop: bool, keep: bool) -> None:
        if len(self.calibration) < CALIBRATION_MESSAGES:
            self.calibration.append(data)
        if keep:
            self.data.append(data)
            self.data_log_ns.append(log_time)
        if loop:
            self.log_ns.append(log_time)
            self.publish_ns.append(publish_time)
            self.stamp_ns.append(time_from_cdr(data))
            self.sample.append(sample_from_cdr(data))


class _BagScan:
    """:class:`~hosm_ros.bag.recover.McapScan` over the files of a bag directory, as one.

    The same attributes (``channels``, ``schemas``, ``metadata``, ``complete``, ``stop``,
    ``problems``, ``messages_read``) and :meth:`messages`; channel and schema ids are
    made unique across files (file ``i``'s id ``n`` becomes ``(i + 1) * 65536 + n``).
    """

    _STRIDE = 1 << 16  # MCAP channel and schema ids are uint16

    def __init__(self, files: list[Path]):
        self.scans = [McapScan(f, salvage=False) for f in files]
        self.channels: dict[int, Any] = {}
        self.schemas: dict[int, Any] = {}
        self.metadata: list = []

    @property
    def complete(self) -> bool:
        return all(s.complete for s in self.scans)

    @property
    def stop(self) -> str:
        cut = [f"{s.path.name}: {s.stop}" for s in self.scans if not s.complete]
        return "; ".join(cut) if cut else "complete"

    @property
    def problems(self) -> list[str]:
        return [f"{s.path.name}: {problem}" for s in self.scans for problem in s.problems]

    @property
    def messages_read(self) -> int:
        return sum(s.messages_read for s in self.scans)

    def _map(self, base: int, scan: McapScan, channel_id: int) -> None:
        channel = scan.channels.get(channel_id)
        if channel is None:
            return
        schema_id = base + channel.schema_id if channel.schema_id else 0
        schema = scan.schemas.get(channel.schema_id)
        if schema is not None and schema_id not in self.schemas:
            self.schemas[schema_id] = replace(schema, id=schema_id)
        self.channels[base + channel_id] = replace(channel, id=base + channel_id, schema_id=schema_id)

    def messages(self, progress: Callable[[int, int], None] | None = None):
        total = sum(s.size for s in self.scans) or 1
        done = 0
        for i, scan in enumerate(self.scans):
            base = (i + 1) * self._STRIDE
            report = None if progress is None else (lambda n, _size, done=done: progress(done + n, total))
            for channel_id, sequence, log_time, publish_time, data in scan.messages(report):
                key = base + channel_id
                if key not in self.channels:
                    self._map(base, scan, channel_id)
                yield key, sequence, log_time, publish_time, data
            for channel_id in scan.channels:  # channels without messages too
                if base + channel_id not in self.channels:
                    self._map(base, scan, channel_id)
            self.metadata.extend(scan.metadata)
            done += scan.size


def _bag_paths(path: str | os.PathLike) -> list[Path]:
    """The MCAP files of ``path`` (a file, or a bag directory), each checked."""
    files = bag_files(path)
    if not files:
        raise BagFileError(f"{path}: its metadata.yaml names no file (the recorder stopped "
                           "before its first file was complete?)")
    return [check_bag_file(f) for f in files]


def _scan(path: Path | list[Path], progress: Progress | None):
    scan = McapScan(path, salvage=False) if isinstance(path, Path) else _BagScan(path)
    counts: dict[int, int] = {}
    raw: dict[str, _Raw] = {}
    wanted: dict[int, tuple[str, bool, bool] | None] = {}
    report = None if progress is None else (  # never above SCAN_SHARE
        lambda done, size: progress(SCAN_SHARE * (done / max(size, 1)), "scanning"))
    for channel_id, _, log_time, publish_time, data in scan.messages(report):
        counts[channel_id] = counts.get(channel_id, 0) + 1
        target = wanted.get(channel_id, False)
        if target is False:
            channel = scan.channels.get(channel_id)
            if channel is None:  # its channel record was not readable
                continue
            schema = scan.schemas.get(channel.schema_id)
            typ = schema.name if schema is not None else ""
            ok = typ == EXPECTED_TYPES.get(channel.topic) and channel.message_encoding == "cdr"
            loop = channel.topic in (STATE_TOPIC, COMMAND_TOPIC)
            target = (channel.topic, loop, channel.topic in KEPT_TOPICS) if ok else None
            wanted[channel_id] = target
        if target is not None:
            try:
                raw.setdefault(target[0], _Raw()).add(log_time, publish_time, data, target[1], target[2])
            except (struct.error, IndexError, KeyError):
                pass  # a message too short to hold a header: decoding will say more
    return scan, counts, raw


# --- the reader's progress ---------------------------------------------------------

class _DecodeEstimate:
    """Progress of :func:`~hosm_ros.bag.reader.signals_from_bag`, estimated from the clock.

    The reader takes a path and has no progress callback, and nearly all its time goes
    into decoding (mcap_ros2, ~50-150 us a message by load). So the cost is measured on
    the spot, by decoding up to :data:`CALIBRATION_MESSAGES` messages of each topic it
    will read, and the bar advances with the time spent against that estimate
    (times :data:`READER_OVERHEAD`, for reading, sorting and alignment), never past
    :data:`ESTIMATE_CAP` until the reader returns.
    """

    def __init__(self, seconds: float, callback: Callable[[float], None]):
        self._seconds = max(seconds, 1e-3)
        self._callback = callback
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bag-decode-progress", daemon=True)

    @staticmethod
    def seconds(scan: McapScan, counts: dict[int, int], raw: dict[str, "_Raw"]) -> float:
        factory = decoder_factory()
        total = 0.0
        for channel in scan.channels.values():
            r = raw.get(channel.topic)
            if channel.topic not in EXPECTED_TYPES or r is None or not r.calibration:
                continue
            try:
                decode = factory.decoder_for(channel.message_encoding, scan.schemas.get(channel.schema_id))
                start = time.perf_counter()
                for data in r.calibration:
                    decode(data)
                cost = (time.perf_counter() - start) / len(r.calibration)
            except Exception:  # the reader will report what does not decode
                continue
            # The status messages are decoded a second time, here, for compute_time.
            extra = 1.0 / READER_OVERHEAD if channel.topic == STATUS_TOPIC else 0.0
            total += cost * counts.get(channel.id, 0) * (1.0 + extra)
        return total * READER_OVERHEAD

    def _run(self) -> None:
        start = time.monotonic()
        while not self._stop.wait(_PROGRESS_POLL):
            self._callback(min((time.monotonic() - start) / self._seconds, ESTIMATE_CAP))

    def __enter__(self) -> "_DecodeEstimate":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


# --- loop health ---------------------------------------------------------------------

def _percentiles(values: np.ndarray) -> tuple[float | None, float | None, float | None]:
    if values.size == 0:
        return None, None, None
    p50, p99 = np.percentile(values, [50, 99])
    return float(p50), float(p99), float(np.max(values))


def _recorder_counts(recording: dict[str, Any]) -> tuple[int | None, int | None]:
    missed = lost = None
    for value in recording.values():
        if isinstance(value, dict) and "messages" in value:
            if value.get("missed_gaps") is not None:
                missed = (missed or 0) + int(value["missed_gaps"])
            if value.get("lost_qos") is not None:
                lost = (lost or 0) + int(value["lost_qos"])
    return missed, lost


def _first_per_sample(r: _Raw) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Unique samples sorted, with the stamp, receive and source time of the first to arrive."""
    samples = np.asarray(r.sample, dtype=np.int64)
    log_ns = np.asarray(r.log_ns, dtype=np.int64)
    publish_ns = np.asarray(r.publish_ns, dtype=np.int64)
    stamp_ns = np.asarray(r.stamp_ns, dtype=np.int64)
    order = np.lexsort((log_ns, samples))  # by sample, then receive time
    unique, first = np.unique(samples[order], return_index=True)
    pick = order[first]
    return unique, stamp_ns[pick], log_ns[pick], publish_ns[pick], int(samples.size - unique.size)


def _diagnostics(scan, raw: dict[str, _Raw]) -> list[tuple[int, Any]]:
    """The /diagnostics arrays of the bag, decoded once: (receive time ns, message)."""
    diag = raw.get(DIAGNOSTICS_TOPIC)
    return [] if diag is None else list(zip(diag.data_log_ns, _decode_all(scan, diag, DIAGNOSTICS_TOPIC)))


def _cpu_percent(reports: list[tuple[int, Any]], raw: dict[str, _Raw]) -> dict[str, float]:
    """Mean ``cpu_percent`` per node over the /diagnostics reports received between the
    first and the last state (the run itself, not the start-up waits)."""
    states = raw.get(STATE_TOPIC)
    if not reports or states is None or not states.log_ns:
        return {}
    first, last = min(states.log_ns), max(states.log_ns)
    shares: dict[str, list[float]] = {}
    for log_ns, msg in reports:
        if not first <= log_ns <= last:
            continue
        for status in msg.status:
            value = next((kv.value for kv in status.values if kv.key == CPU_KEY), None)
            try:
                shares.setdefault(status.name.split(":")[0], []).append(float(value))
            except (TypeError, ValueError):
                continue
    return {name: float(np.mean(v)) for name, v in sorted(shares.items())}


# Keys of the driver side's /diagnostics totals (hosm_ros.diagnostics.count_values): the
# simulator counts "published" samples (from sample 0, which waits for the controller);
# hardware_driver counts board "samples" from configure on, answered or not, and
# "missing" ones between applied commands, so that its answered share is of applied +
# missing (the samples after its last applied command are in neither).
_DRIVER_SENT = ("published_total", "samples_total")


def _driver_counts(reports: list[tuple[int, Any]]) -> tuple[float | None, int | None, int | None]:
    """(answered in period, late, watchdog trips) from the driver side's last report."""
    last = None
    for log_ns, msg in reports:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if any(k in values for k in _DRIVER_SENT) and "applied_total" in values \
                    and (last is None or log_ns >= last[0]):
                last = (log_ns, values)
    if last is None:
        return None, None, None
    try:
        v = last[1]
        applied, late = int(v["applied_total"]), int(v["late_total"])
        sent = int(v["published_total"]) if "published_total" in v else applied + int(v["missing_total"])
        trips = int(v["watchdog_trips_total"])
    except (KeyError, ValueError):
        return None, None, None
    return ((applied - late) / sent if sent else None), late, trips


def _loop_health(raw: dict[str, _Raw], statuses: list, recording: dict[str, Any], scan) -> LoopHealth:
    state = raw.get(STATE_TOPIC, _Raw())
    command = raw.get(COMMAND_TOPIC, _Raw())
    s_samples, s_stamp, _, s_pub, duplicates = _first_per_sample(state)
    c_samples, _, c_log, c_pub, _ = _first_per_sample(command)
    steps = np.diff(s_samples)
    gaps = int(np.sum(steps[steps > 1] - 1)) if steps.size else 0
    stamps = np.unique(s_stamp)
    period_ns = float(np.median(np.diff(stamps))) if stamps.size >= 2 else None
    idx = np.searchsorted(c_samples, s_samples)
    idx = np.minimum(idx, max(c_samples.size - 1, 0))
    answered = (c_samples[idx] == s_samples) if c_samples.size else np.zeros(s_samples.size, bool)
    system_stamps = bool(s_stamp.size) and int(s_stamp[0]) > _EPOCH_NS
    system_sources = bool(s_pub.size) and int(s_pub[0]) > _EPOCH_NS
    if system_stamps or not system_sources:
        basis = "command received - state stamp"
        sent, received = s_stamp[answered], c_log[idx[answered]] if c_samples.size else c_log[:0]
    else:  # stamps in simulated time, DDS source times on the wall clock (lock-step)
        basis = "command sent - state sent (wall clock)"
        sent, received = s_pub[answered], c_pub[idx[answered]] if c_samples.size else c_pub[:0]
    latency = (received - sent) / _NS
    in_period = late = None
    if period_ns is not None:
        late = int(np.count_nonzero(latency > period_ns / _NS))
        if s_samples.size:
            in_period = float(np.count_nonzero(latency <= period_ns / _NS) / s_samples.size)
    orphans = int(np.count_nonzero(~np.isin(c_samples, s_samples)))
    compute = np.asarray([float(m.compute_time) for m in statuses], dtype=float)
    compute = compute[np.isfinite(compute)]
    missed, lost = _recorder_counts(recording)
    p50, p99, pmax = _percentiles(latency)
    c50, c99, cmax = _percentiles(compute)
    clock = "system" if system_stamps else "simulated"
    reports = _diagnostics(scan, raw)
    d_in_period, d_late, d_trips = _driver_counts(reports)
    return LoopHealth(
        period_s=None if period_ns is None else period_ns / _NS,
        states=int(s_samples.size), commands=int(c_samples.size), answered_in_period=in_period,
        latency_p50_s=p50, latency_p99_s=p99, latency_max_s=pmax,
        sample_gaps=gaps, gap_events=int(np.count_nonzero(steps > 1)), duplicate_states=duplicates,
        commands_missing=int(s_samples.size - np.count_nonzero(answered)), commands_late=late,
        commands_without_state=orphans,
        compute_time_p50_s=c50, compute_time_p99_s=c99, compute_time_max_s=cmax,
        recorder_missed=missed, recorder_lost=lost, cpu_percent=_cpu_percent(reports, raw),
        driver_answered_in_period=d_in_period, driver_late=d_late, driver_watchdog_trips=d_trips,
        clock=clock, latency_basis=basis)


def _decode_all(scan: McapScan, r: _Raw | None, topic: str) -> list:
    """Decode the kept raw messages of ``topic`` (mcap_ros2, from the stored schema)."""
    if r is None or not r.data:
        return []
    channel = next(ch for ch in scan.channels.values() if ch.topic == topic)
    decode = decoder_factory().decoder_for(channel.message_encoding, scan.schemas.get(channel.schema_id))
    return [decode(d) for d in r.data]


# --- metrics -------------------------------------------------------------------------

def _metrics(signals: dict, mode: str, warnings: list[str]) -> Metrics:
    """compute_metrics with the choices of closedloop.simulate (see the module docstring)."""
    plant = PlantParams()
    t = np.asarray(signals["t"], float)
    t = t - t[0]
    keep = np.isfinite(signals["position_ref"]) & np.isfinite(signals["velocity_ref"])
    if not np.any(keep):
        raise BagFileError(f"no state sample has a {REFERENCE_TOPIC} sample at its stamp "
                           "(within half a period); the tracking error needs the reference")
    if not np.all(keep):
        warnings.append(f"{int(np.count_nonzero(~keep))} sample(s) without a reference "
                        "(/reference) left out of the metrics")

    def take(key):
        return np.asarray(signals[key])[keep] if key in signals else None

    t = t[keep]
    saturated = take("saturated")
    if saturated is None:
        saturated = np.zeros(t.size, bool)
    mimo = mode == "mimo"
    air = take("air_consumed")
    if air is not None:
        air = air[np.isfinite(air)]
    pressure_n = take("true_pressure_n")
    if pressure_n is None or not np.all(np.isfinite(pressure_n)):
        pressure_n = take("pressure_n")
    # The spool figures from the valves' openings where the simulator recorded them (a
    # hardware bag has none: then from the commands, as if the valves were ideal).
    openings = [take(key) for key in ("u_p_applied", "u_n_applied")]
    if any(o is None or not np.all(np.isfinite(o)) for o in openings):
        openings = [None, None]
    metrics = compute_metrics(
        t, take("position"), take("position_ref"), take("u_p"), take("u_n"), saturated,
        rest_mask(t, take("velocity_ref")),
        pressure_p=take("pressure_p") if mimo else None,
        pressure_ref=take("pressure_ref") if mimo else None,
        pressure_n=pressure_n,
        air_consumed=air if air is not None and air.size else None,
        u_p_applied=openings[0], u_n_applied=openings[1],
        stroke=plant.stroke, p_min=plant.p_exhaust, p_max=plant.p_supply)
    if "saturated" not in signals:
        metrics = replace(metrics, saturated_fraction=float("nan"))
    return metrics


def _mode(settings: dict[str, Any], statuses: list, warnings: list[str]) -> str:
    declared = str(settings.get("mode", "")).lower() or None
    seen = sorted({MODES.get(int(m.mode), f"mode {int(m.mode)}") for m in statuses})
    if declared in MODES.values():
        if seen and seen != [declared]:
            warnings.append(f"settings say mode {declared}, /controller/status says {', '.join(seen)}")
        return declared
    if len(seen) == 1 and seen[0] in MODES.values():
        return seen[0]
    warnings.append("controller mode unknown (no 'mode' setting, no /controller/status): "
                    "analysed as SISO (no pressure error)")
    return "siso"


# --- the analysis --------------------------------------------------------------------

def analyze_bag(path: str | os.PathLike, progress: Progress | None = None) -> BagAnalysis:
    """Metrics, loop health and settings of one recorded run.

    Parameters
    ----------
    path : str or os.PathLike
        An ``.mcap`` file written by ``bag_recorder`` (or ``BagWriter``), or a bag
        directory; a file without summary is read from its closed chunks, with a warning.
    progress : callable, optional
        ``progress(fraction, phase)``, fraction in [0, 1], from a helper thread too.

    Raises
    ------
    BagFileError
        The file is no MCAP file, holds no readable ``/actuator/state`` or
        ``/actuator/command`` messages, or a topic of the contract has another type.
    """
    files = _bag_paths(path)
    directory = is_bag_directory(path)
    p = Path(path) if directory else files[0]
    warnings: list[str] = []
    complete = all(read_summary(f) is not None for f in files)
    scan, counts, raw = _scan(files if directory else p, progress)
    if directory:
        for extra in unlisted_files(path):
            warnings.append(f"{extra.name} is in the bag directory but not in its metadata.yaml "
                            f"(a file being written when the recorder stopped?): left out; "
                            f"hosm-bag recover {extra} makes a complete file of it")
    if not complete:
        warnings.append(f"incomplete file ({scan.stop}): analysed the {scan.messages_read} "
                        "messages of its closed chunks; run hosm-bag recover")
    elif not scan.complete:
        warnings.append(f"the summary is valid but the data is damaged ({scan.stop}); "
                        "counts and loop health stop there")
    for problem in scan.problems:
        warnings.append(problem)

    topics: dict[str, dict[str, Any]] = {}
    for channel in scan.channels.values():
        schema = scan.schemas.get(channel.schema_id)
        typ = schema.name if schema is not None else ""
        if channel.topic in topics:  # the same topic in another file of a bag directory
            topics[channel.topic]["messages"] += counts.get(channel.id, 0)
            continue
        entry = {"type": typ, "messages": counts.get(channel.id, 0)}
        topics[channel.topic] = entry
        expected = EXPECTED_TYPES.get(channel.topic)
        if channel.topic in DEFAULT_TOPICS and expected is not None and typ != expected:
            raise BagFileError(f"{p}: topic {channel.topic} has type {typ or '(no schema)'}, "
                               f"expected {expected}")
    skipped = [{"topic": t, **entry} for t, entry in topics.items() if t not in DEFAULT_TOPICS]
    for topic, what in ((STATE_TOPIC, "states"), (COMMAND_TOPIC, "commands")):
        if not topics.get(topic, {}).get("messages"):
            found = ", ".join(sorted(topics)) or "none"
            reason = f" ({scan.stop})" if not scan.complete else ""
            replay = [t for t, e in topics.items() if t != topic and e["type"] == EXPECTED_TYPES[topic]]
            hint = (f"; {', '.join(replay)} is a replay's output? hosm-analyze --compare ORIGINAL {p}"
                    if replay and topic == COMMAND_TOPIC else "")
            raise BagFileError(f"{p}: no readable {topic} messages{reason}; nothing to analyse "
                               f"without the {what} (topics: {found}){hint}")

    settings = parse_settings(next((m.metadata for m in reversed(scan.metadata)
                                    if m.name == SETTINGS_METADATA), None))
    recording = parse_settings(next((m.metadata for m in reversed(scan.metadata)
                                     if m.name == RECORDING_METADATA), None))

    watcher = None
    if progress is not None:
        progress(SCAN_SHARE, "decoding")
        watcher = _DecodeEstimate(_DecodeEstimate.seconds(scan, counts, raw),
                                  lambda f: progress(SCAN_SHARE + (1 - SCAN_SHARE) * f, "decoding"))
    try:
        with watcher if watcher is not None else contextlib.nullcontext():
            signals = signals_from_bag(p, recover=not complete, hold_commands=True)
            statuses = _decode_all(scan, raw.get(STATUS_TOPIC), STATUS_TOPIC)
    except Exception as exc:  # the reader's errors vary (mcap, decoder, struct): name the file
        raise BagFileError(f"{p}: cannot be decoded ({type(exc).__name__}: {exc})") from exc
    if "t" not in signals or not np.any(signals.get("answered", [])):
        raise BagFileError(f"{p}: no state sample has a command answering it; nothing to analyse")
    if signals["missing_commands"]:
        warnings.append(f"{signals['missing_commands']} state sample(s) without a recorded command: "
                        "each taken with the command in force (the one before, which the valves held)")
    for key, label in (("missing_reference", "/reference"), ("missing_status", "/controller/status"),
                       ("missing_truth", "/plant/truth")):
        if signals.get(key):
            warnings.append(f"{signals[key]} sample(s) without {label}")
    for key in ("position_ref", "velocity_ref"):
        if key not in signals:
            raise BagFileError(f"{p}: no {REFERENCE_TOPIC} messages; the tracking error needs the reference")

    mode = _mode(settings, statuses, warnings)
    try:
        metrics = _metrics(signals, mode, warnings)
    except BagFileError as exc:
        raise BagFileError(f"{p}: {exc}") from None
    loop = _loop_health(raw, statuses, recording, scan)
    if progress is not None:
        progress(1.0, "done")
    return BagAnalysis(path=str(p), complete=complete, mode=mode, settings=settings,
                       metrics=metrics, loop=loop, topics=topics, skipped_topics=skipped,
                       recording=recording, warnings=warnings, signals=signals)


# --- CSV ---------------------------------------------------------------------------------

def flatten_message(message: Any, prefix: str = "") -> dict[str, Any]:
    """Field name (``header.stamp.sec``) to value for a decoded message.

    Nested messages are flattened with dots; arrays (of numbers or of messages) go into
    one cell as JSON, so every message of a type has the same columns.
    """
    out: dict[str, Any] = {}
    for name in getattr(message, "__slots__", ()):
        value = getattr(message, name)
        key = prefix + name
        if hasattr(value, "__slots__"):
            out.update(flatten_message(value, key + "."))
        elif isinstance(value, (list, tuple, bytes, bytearray, np.ndarray)):
            out[key] = json.dumps(_plain(value))
        else:
            out[key] = value
    return out


def _plain(value: Any) -> Any:
    if hasattr(value, "__slots__"):
        return {name: _plain(getattr(value, name)) for name in value.__slots__}
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def csv_name(topic: str) -> str:
    """``/actuator/state`` -> ``actuator_state.csv``."""
    name = topic.strip("/").replace("/", "_") or "root"
    return "".join(c if c.isalnum() or c in "_-." else "_" for c in name) + ".csv"


def export_csv(path: str | os.PathLike, directory: str | os.PathLike,
               topics: Iterable[str] | None = None,
               progress: Progress | None = None) -> tuple[list[Path], list[str]]:
    """One CSV per topic in ``directory``: ``log_time_ns, publish_time_ns`` then the fields.

    Rows in receive-time order. Reads the closed chunks of an incomplete file. Returns
    the files written and the topics left out (no ``ros2msg``/``cdr`` decoder), with why.
    """
    files = _bag_paths(path)
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    wanted = None if topics is None else set(topics)
    scan = _BagScan(files) if is_bag_directory(path) else McapScan(files[0], salvage=False)
    factory = decoder_factory()
    decoders: dict[int, Any] = {}
    rows: dict[str, list[tuple[int, int, dict]]] = {}
    left_out: dict[str, str] = {}
    report = None if progress is None else (lambda done, size: progress(done / max(size, 1), "csv"))
    for channel_id, _, log_time, publish_time, data in scan.messages(report):
        decode = decoders.get(channel_id)
        channel = scan.channels.get(channel_id)
        if channel is None:  # its channel record was not readable
            continue
        if decode is None:
            if channel.topic in left_out or (wanted is not None and channel.topic not in wanted):
                continue
            try:
                decode = factory.decoder_for(channel.message_encoding, scan.schemas.get(channel.schema_id))
            except Exception as exc:  # a schema mcap_ros2 cannot parse
                decode, why = None, f"schema does not parse ({exc})"
            else:
                why = f"no decoder for {channel.message_encoding!r} messages"
            if decode is None:
                left_out[channel.topic] = why
                continue
            decoders[channel_id] = decode
        try:
            fields = flatten_message(decode(data))
        except Exception as exc:  # one undecodable message: say so, keep the topic
            left_out.setdefault(channel.topic + " (some messages)", f"cannot decode ({exc})")
            continue
        rows.setdefault(channel.topic, []).append((log_time, publish_time, fields))
    written = []
    for topic, items in rows.items():
        items.sort(key=lambda item: item[0])
        file = out_dir / csv_name(topic)
        columns = ["log_time_ns", "publish_time_ns", *items[0][2].keys()]
        with open(file, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(columns)
            for log_time, publish_time, fields in items:
                w.writerow([log_time, publish_time, *fields.values()])
        written.append(file)
    return written, [f"{t}: {why}" for t, why in left_out.items()]


# --- replay comparison ---------------------------------------------------------------

COMMAND_TYPE = EXPECTED_TYPES[COMMAND_TOPIC]
STATUS_TYPE = EXPECTED_TYPES[STATUS_TOPIC]
U_LIMIT = 10.0  # V, +-: saturation without a status (ControllerParams.u_max default)
PHASE_NAMES = ("reaching", "converging", "holding", "fault")  # ControllerStatus.PHASE_*


@dataclass
class CommandComparison:
    """A recorded run's commands against a replay's (SI units; None = not measurable).

    Differences are replayed minus original, over the samples both have.
    """

    original: str
    replayed: str
    command_topics: tuple[str, str]  # (original, replayed)
    status_topics: tuple[str | None, str | None]
    samples_original: int
    samples_replayed: int
    matched: int  # samples with a command in both
    mean_abs_du_p_v: float | None
    max_abs_du_p_v: float | None
    corr_u_p: float | None
    mean_abs_du_n_v: float | None
    max_abs_du_n_v: float | None
    corr_u_n: float | None
    chattering_original_v: float | None  # mean |u_k - u_(k-1)| over both inputs (metrics')
    chattering_replayed_v: float | None
    saturated_original: float | None  # fraction of the matched samples
    saturated_replayed: float | None
    phases_replayed: dict[str, float]  # phase name -> fraction of the replayed statuses
    faults_replayed: int  # statuses with PHASE_FAULT (safe command)
    first_holding_s: float | None  # s after the first matched sample, when phase (iii) began
    surface_rms_replayed: float | None  # m/s^2, over the replayed statuses
    surface_max_abs_replayed: float | None
    surface_rms_original: float | None
    settings_original: dict[str, Any]
    settings_replayed: dict[str, Any]
    warnings: list[str]
    signals: dict[str, np.ndarray] = field(repr=False)  # aligned: t, sample, u_*_original/replayed

    def to_dict(self) -> dict:
        out = asdict(self)
        out.pop("signals")
        return out


def _topic_of(path, topics: dict, wanted: str | None, type_name: str, default: str,
              prefer_other: bool, what: str) -> str | None:
    """The topic of ``type_name`` to read: ``wanted``, else the only one (preferring one
    that is not ``default`` when ``prefer_other``), else ``default`` if present."""
    if wanted is not None:
        if wanted not in topics:
            raise BagFileError(f"{path}: no topic {wanted} (topics: {', '.join(sorted(topics)) or 'none'})")
        if topics[wanted].type != type_name:
            raise BagFileError(f"{path}: {wanted} has type {topics[wanted].type}, not {type_name}")
        return wanted
    candidates = sorted(t for t, info in topics.items() if info.type == type_name and info.message_count)
    others = [t for t in candidates if t != default]
    if prefer_other and len(others) == 1:
        return others[0]
    if prefer_other and len(others) > 1:
        raise BagFileError(f"{path}: several {type_name} topics ({', '.join(others)}); "
                           f"name the replayed {what} (--{what}-topic)")
    return default if default in candidates else (candidates[0] if len(candidates) == 1 else None)


def _corr(a: np.ndarray, b: np.ndarray) -> float | None:
    if a.size < 2 or np.std(a) == 0.0 or np.std(b) == 0.0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def _chattering(u_p: np.ndarray, u_n: np.ndarray) -> float | None:
    if u_p.size < 2:
        return None
    return float(np.mean((np.abs(np.diff(u_p)) + np.abs(np.diff(u_n))) / 2.0))


def _commands(path, topic: str, status_topic: str | None):
    """Samples (sorted, unique), stamps (ns), u_p, u_n, and the statuses by sample."""
    wanted = [topic] + ([status_topic] if status_topic else [])
    try:
        bag = read_bag(path, wanted)
    except BagReadError as exc:
        raise BagFileError(f"{exc}; run hosm-bag recover first") from None
    samples, commands = _first_by_sample(bag.get(topic, []))
    stamps = np.fromiter((m.header.stamp.sec * _NS + m.header.stamp.nanosec for m in commands),
                         dtype=np.int64, count=len(commands))
    u_p = np.fromiter((m.u_p for m in commands), float, len(commands))
    u_n = np.fromiter((m.u_n for m in commands), float, len(commands))
    status = _first_by_sample(bag.get(status_topic, [])) if status_topic else (np.zeros(0, np.uint64), [])
    return samples.astype(np.int64), stamps, u_p, u_n, status


def compare_bags(original: str | os.PathLike, replayed: str | os.PathLike, *,
                 command_topic: str | None = None, status_topic: str | None = None) -> CommandComparison:
    """The commands of ``replayed`` (a controller replayed on ``original``'s states and
    references) against those of ``original``, sample by sample.

    Parameters
    ----------
    original : str or os.PathLike
        The recorded run (``.mcap`` or bag directory): ``/actuator/command`` and, if
        recorded, ``/controller/status``.
    replayed : str or os.PathLike
        The replay's recording. Its commands are on ``command_topic``, by default the
        only ``hosm_ros_msgs/ValveCommand`` topic other than ``/actuator/command`` (e.g.
        ``/replay/command``), else ``/actuator/command``; its statuses likewise on
        ``status_topic`` (``ControllerStatus``; optional).

    Raises
    ------
    BagFileError
        A bag is unreadable or incomplete, a topic is missing or of another type, no
        sample is in both, or the replayed topic is ambiguous.
    """
    infos = []
    for path in (original, replayed):
        _bag_paths(path)  # the clear error for a missing file, a directory, not MCAP
        try:
            infos.append(bag_topics(path)[0])
        except BagReadError as exc:
            raise BagFileError(str(exc)) from None
    warnings: list[str] = []
    orig_cmd = _topic_of(original, infos[0], None, COMMAND_TYPE, COMMAND_TOPIC, False, "command")
    if orig_cmd is None:
        raise BagFileError(f"{original}: no {COMMAND_TYPE} messages (topics: {', '.join(sorted(infos[0])) or 'none'})")
    rep_cmd = _topic_of(replayed, infos[1], command_topic, COMMAND_TYPE, COMMAND_TOPIC, True, "command")
    if rep_cmd is None:
        raise BagFileError(f"{replayed}: no {COMMAND_TYPE} messages (topics: {', '.join(sorted(infos[1])) or 'none'})")
    orig_st = _topic_of(original, infos[0], None, STATUS_TYPE, STATUS_TOPIC, False, "status")
    rep_st = _topic_of(replayed, infos[1], status_topic, STATUS_TYPE, STATUS_TOPIC, True, "status")
    if rep_st is None:
        warnings.append(f"{replayed}: no {STATUS_TYPE} topic: no phase or surface summary")
    if Path(original).resolve() == Path(replayed).resolve() and orig_cmd == rep_cmd:
        warnings.append("the two bags and topics are the same: the differences are 0 by construction")

    o_samples, o_stamps, o_up, o_un, (o_st_samples, o_statuses) = _commands(original, orig_cmd, orig_st)
    r_samples, _, r_up, r_un, (r_st_samples, r_statuses) = _commands(replayed, rep_cmd, rep_st)
    common, o_idx, r_idx = np.intersect1d(o_samples, r_samples, assume_unique=True, return_indices=True)
    if common.size == 0:
        raise BagFileError(f"no sample is in both {original} ({orig_cmd}: {o_samples.size} commands) and "
                           f"{replayed} ({rep_cmd}: {r_samples.size} commands): was {replayed} "
                           f"replayed from {original}?")
    only_o, only_r = o_samples.size - common.size, r_samples.size - common.size
    if only_o:
        warnings.append(f"{only_o} original command(s) have no replayed command (samples the "
                        "replay lost or did not reach)")
    if only_r:
        warnings.append(f"{only_r} replayed command(s) answer samples the original has no command for")
    up0, un0, up1, un1 = o_up[o_idx], o_un[o_idx], r_up[r_idx], r_un[r_idx]
    du_p, du_n = up1 - up0, un1 - un0

    def saturated(st_samples, statuses, u_p, u_n) -> np.ndarray:
        if len(statuses):
            idx = np.searchsorted(st_samples.astype(np.int64), common)
            idx = np.minimum(idx, len(statuses) - 1)
            have = st_samples.astype(np.int64)[idx] == common
            flags = np.array([bool(statuses[i].saturated) for i in idx], bool)
            by_u = (np.abs(u_p) >= U_LIMIT) | (np.abs(u_n) >= U_LIMIT)
            return np.where(have, flags, by_u)
        return (np.abs(u_p) >= U_LIMIT) | (np.abs(u_n) >= U_LIMIT)

    sat0 = saturated(o_st_samples, o_statuses, up0, un0)
    sat1 = saturated(r_st_samples, r_statuses, up1, un1)
    t_ns = o_stamps[o_idx]
    t = (t_ns - t_ns[0]) / _NS

    phases: dict[str, float] = {}
    faults = 0
    first_holding = None
    surface_rms = surface_max = None
    surface_replayed = np.full(common.size, np.nan)
    if len(r_statuses):
        phase = np.array([int(m.phase) for m in r_statuses], np.int64)
        for value, name in enumerate(PHASE_NAMES):
            phases[name] = float(np.count_nonzero(phase == value) / phase.size)
        faults = int(np.count_nonzero(phase == len(PHASE_NAMES) - 1))
        surface = np.array([float(m.surface) for m in r_statuses], float)
        valid = phase != len(PHASE_NAMES) - 1
        if np.any(valid):
            surface_rms = float(np.sqrt(np.mean(surface[valid] ** 2)))
            surface_max = float(np.max(np.abs(surface[valid])))
        holding = np.nonzero(phase == 2)[0]
        if holding.size:
            stamp = r_statuses[int(holding[0])].header.stamp
            first_holding = (stamp.sec * _NS + stamp.nanosec - int(t_ns[0])) / _NS
        idx = np.searchsorted(r_st_samples.astype(np.int64), common)
        idx = np.minimum(idx, len(r_statuses) - 1)
        have = r_st_samples.astype(np.int64)[idx] == common
        surface_replayed = np.where(have, surface[idx], np.nan)
    surface_original = np.full(common.size, np.nan)
    surface_rms_original = None
    if len(o_statuses):
        o_phase = np.array([int(m.phase) for m in o_statuses], np.int64)
        o_surface = np.array([float(m.surface) for m in o_statuses], float)
        valid = o_phase != len(PHASE_NAMES) - 1
        if np.any(valid):
            surface_rms_original = float(np.sqrt(np.mean(o_surface[valid] ** 2)))
        idx = np.minimum(np.searchsorted(o_st_samples.astype(np.int64), common), len(o_statuses) - 1)
        have = o_st_samples.astype(np.int64)[idx] == common
        surface_original = np.where(have, o_surface[idx], np.nan)

    settings = [parse_settings(read_metadata(path).get(SETTINGS_METADATA)) for path in (original, replayed)]
    return CommandComparison(
        original=str(original), replayed=str(replayed),
        command_topics=(orig_cmd, rep_cmd), status_topics=(orig_st, rep_st),
        samples_original=int(o_samples.size), samples_replayed=int(r_samples.size),
        matched=int(common.size),
        mean_abs_du_p_v=float(np.mean(np.abs(du_p))), max_abs_du_p_v=float(np.max(np.abs(du_p))),
        corr_u_p=_corr(up0, up1),
        mean_abs_du_n_v=float(np.mean(np.abs(du_n))), max_abs_du_n_v=float(np.max(np.abs(du_n))),
        corr_u_n=_corr(un0, un1),
        chattering_original_v=_chattering(up0, un0), chattering_replayed_v=_chattering(up1, un1),
        saturated_original=float(np.mean(sat0)), saturated_replayed=float(np.mean(sat1)),
        phases_replayed=phases, faults_replayed=faults, first_holding_s=first_holding,
        surface_rms_replayed=surface_rms, surface_max_abs_replayed=surface_max,
        surface_rms_original=surface_rms_original,
        settings_original=settings[0], settings_replayed=settings[1], warnings=warnings,
        signals={"t": t, "sample": common, "u_p_original": up0, "u_n_original": un0,
                 "u_p_replayed": up1, "u_n_replayed": un1, "du_p": du_p, "du_n": du_n,
                 "surface_original": surface_original, "surface_replayed": surface_replayed})
