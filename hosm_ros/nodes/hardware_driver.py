# SPDX-License-Identifier: Apache-2.0
"""``hardware_driver``: the bench's I/O board behind the driver side of the topic contract.

The same contract as ``plant_simulator`` (its reference implementation), with a
data-acquisition board instead of a model (``docs/hardware-contract.md``):

* every raw sample the board sends (:class:`~hosm_ros.drivers.backend.DaqBackend`,
  ``backend`` parameter; the board paces the loop, 1 kHz) becomes one
  ``hosm_ros_msgs/ActuatorState`` on ``/actuator/state``: the volts converted with
  the calibration (``calibration_file``), stamp = the board's sample instant
  (system clock), ``sample`` +1 per board sample (a gap where the board skipped
  samples, or where the driver fell behind: of the samples waiting, one received
  more than :data:`MAX_LAG_PERIODS` periods ago is dropped if a newer one is
  there, the rule of ``plant_simulator`` for its own samples). A reading outside
  its sensor's valid range is published as NaN.
* every ``hosm_ros_msgs/ValveCommand`` on ``/actuator/command`` is checked and, if
  valid, converted to DAC counts and written to the board at once (in the
  subscription callback). Rejected (counted): a non-finite voltage or
  ``|u| > u_max``. Ignored (counted): a command answering a sample not newer than
  the one answered by the command in force, or a sample not published yet. A
  command arriving more than T after its state is applied all the same (it is the
  newest) and counted late.

Watchdog
    If no command has been applied for more than ``command_timeout`` the driver
    writes the safe command, 0 V on both valves (valves centred, the air held), and
    counts the event. The sample thread waits on the board with a timeout that
    ends at that deadline, so the safe command goes out within ``command_timeout``
    plus the thread's wake-up latency, whether or not samples still come. While
    safe, the safe command is written again with every board sample (a lost
    datagram is repaired, a board-side watchdog is fed), until a valid command
    answering a newer sample arrives. The safe command is also written when the
    driver starts and when it exits.

Threads
    The sample loop runs in its own thread (blocking reads of the board, then
    publish); the main thread waits on the command subscription alone
    (:class:`hosm_ros.nodes.spinning.HotSubscriptions`, the executor serving the
    parameter services now and then) and runs the command callback. Writes to the
    board and the watchdog's state share one lock. Warnings from either loop go
    through :class:`~hosm_ros.nodes.spinning.LoopLogger` (once a second per kind).
    ``realtime_priority`` > 0 puts both threads on ``SCHED_FIFO``.

Clock
    The node runs on the system clock (``use_sim_time`` is refused): the board's
    sample instants are on it (same machine, or a board synchronized to it).
    A board stamp more than :data:`CLOCK_SKEW_LIMIT` from the reception time is
    logged.

Stopping: SIGINT or SIGTERM; the safe command is written, the summary (samples,
gaps, overruns, commands applied, late, ignored, ahead, rejected, watchdog events
with the shortest, longest and last silence before one, latencies) is logged;
exit status 0. Invalid parameters or calibration: exit status 2.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque

import rclpy
from hosm_ros_msgs.msg import ActuatorState, ValveCommand
from rclpy.node import Node

from hosm_ros import qos
from hosm_ros.core.errors import ParameterError
from hosm_ros.drivers.backend import BACKENDS, DaqBackend, create_backend
from hosm_ros.drivers.calibration import SENSORS, Calibration, load_calibration
from hosm_ros.drivers.udp import FLAG_SAFE, RawCommand, RawSample
from hosm_ros.nodes.spinning import (HotSubscriptions, LoopLogger, format_percentiles, freeze_startup_objects,
                                     apply_realtime_priority, run_node, set_stamp)
from hosm_ros.paths import config_file
from hosm_ros.ros_params import ParamSpec, declare, format_values, unknown_overrides

NODE_NAME = "hardware_driver"
SAFE_COMMAND = (0.0, 0.0)  # V: valves centred (closed), the air is held
POLL_MAX = 0.05  # s, longest wait of the sample loop on the board (how soon it sees a stop)
SAMPLE_SILENCE = 0.1  # s, no board sample for this long (after the first) is logged
CLOCK_SKEW_LIMIT = 0.1  # s, |reception - board stamp| beyond this is logged
LOG_PERIOD = 1.0  # s, throttle of the 1 kHz loop's warnings
MAX_LAG_PERIODS = 3  # a waiting sample received longer ago than this, with a newer one behind, is dropped
RECENT = 256  # samples whose board seq is remembered (commands carry the sample number)
STATS_KEEP = 60_000  # latencies kept for the percentiles (the last minute at 1 kHz)
JOIN_TIMEOUT = 2.0  # s, wait for the sample thread at exit
# s, GIL switch interval: a thread woken by the board (or by a command) waits at most this
# long for the other to yield the interpreter (Python's default is 5 ms, the watchdog's
# whole budget).
GIL_SWITCH_INTERVAL = 2e-4

SPECS = [
    ParamSpec("backend", str, "udp", "", "I/O backend of the board (hosm_ros.drivers.backend)",
              choices=tuple(BACKENDS), read_only=True),
    ParamSpec("daq_address", str, "127.0.0.1", "", "IPv4 address of the board", read_only=True),
    ParamSpec("daq_port", int, 61100, "", "UDP port the board receives commands on and sends from",
              min=1, max=65535, read_only=True),
    ParamSpec("local_port", int, 61101, "", "UDP port the driver receives samples on", min=1, max=65535,
              read_only=True),
    ParamSpec("calibration_file", str, "calibration_default.yaml", "", "bench calibration (sensor volts "
              "to SI, command volts to DAC counts): a path, or a file name in hosm_ros' config/",
              read_only=True),
    ParamSpec("command_timeout", float, 0.005, "s", "watchdog: with no command applied for longer than "
              "this the valves get the safe command (0 V)", min=1e-4, max=10.0),
    ParamSpec("sampling_period", float, 0.001, "s", "the board's sampling period T", min=1e-5, max=0.1),
    ParamSpec("u_max", float, 10.0, "V", "commands with |u_p| or |u_n| above this are rejected",
              min=0.1, max=100.0),
    ParamSpec("realtime_priority", int, 0, "", "SCHED_FIFO priority of the node's threads (0: normal "
              "scheduling; needs root or CAP_SYS_NICE)", min=0, max=98, read_only=True),
]





class HardwareDriver(Node):
    """The driver node; :meth:`start` opens the board and starts the sample thread."""

    def __init__(self, **node_options):
        """``node_options``: passed to ``Node`` (``context``, ``parameter_overrides``, ...), for tests."""
        super().__init__(NODE_NAME, **node_options)
        self.values = v = declare(self, SPECS)
        if self.get_parameter("use_sim_time").value:
            raise ParameterError("use_sim_time", "must be false: the board's sample instants are on the "
                                                 "system clock")
        self.period_ns = round(v["sampling_period"] * 1e9)
        self.max_lag_ns = MAX_LAG_PERIODS * self.period_ns
        self.timeout_ns = round(v["command_timeout"] * 1e9)
        if not v["command_timeout"] > v["sampling_period"]:
            raise ParameterError("command_timeout", f"must exceed sampling_period = {v['sampling_period']:g} s "
                                                    f"(one command comes per period), got {v['command_timeout']:g} s")
        path = config_file(v["calibration_file"])
        try:
            self.calibration: Calibration = load_calibration(path)
        except ParameterError as exc:
            raise ParameterError("calibration_file", f"{path}: {exc}") from None
        self.safe_counts = self.calibration.safe_counts
        self.backend: DaqBackend = create_backend(v["backend"], daq_address=v["daq_address"],
                                                  daq_port=v["daq_port"], local_port=v["local_port"])

        self._lock = threading.Lock()  # board writes and the watchdog state
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._opened = False
        # Written by the sample thread, read by the callback (ints: atomic under the GIL).
        self._published = -1  # last sample published
        self._seq_of: dict[int, int] = {}  # sample -> board seq, the last RECENT
        self._stamp_of: dict[int, int] = {}  # sample -> stamp ns
        self._last_seq = 0  # board seq of the last sample published
        # Under the lock.
        self._applied = -1  # sample answered by the command in force
        self._applied_mono = 0  # monotonic ns when it was applied
        self._safe = True  # the safe command is in force (from the start)
        self.counts = {
            "samples": 0, "daq_gaps": 0, "overruns": 0, "out_of_range": 0, "daq_restarts": 0,
            "applied": 0, "late": 0, "ignored": 0, "ahead": 0, "rejected": 0,
            "timeouts": 0, "safe_writes": 0, "write_errors": 0,
        }
        # s, time without a command when the watchdog fired: shortest, longest, last
        self.silence_min = self.silence_max = self.silence_last = math.nan
        self._rx_latency: deque[float] = deque(maxlen=STATS_KEEP)  # s, board sample instant -> reception
        self._cmd_latency: deque[float] = deque(maxlen=STATS_KEEP)  # s, state stamp -> command reception
        self._state = ActuatorState()
        self._loop_log = LoopLogger(self.get_logger(), LOG_PERIOD)
        self._hot: HotSubscriptions | None = None  # waits on the command subscription alone

        log = self.get_logger()
        log.info(f"parameters: {format_values(v, SPECS)}")
        cal = self.calibration
        ranges = ", ".join(f"{ch.name} [{ch.si_range[0]:.6g}, {ch.si_range[1]:.6g}] {ch.unit}"
                           for ch in cal.sensors)
        log.info(f"calibration {path} ({cal.description or 'no description'}): {ranges}; valves "
                 f"{cal.u_p.bits}-bit +-{cal.u_p.full_scale:g} V; safe command counts {self.safe_counts}")
        log.info(f"watchdog: safe command (0 V) after {v['command_timeout'] * 1e3:g} ms without a command")
        if v["u_max"] > min(cal.u_p.full_scale, cal.u_n.full_scale):
            log.warn(f"u_max = {v['u_max']:g} V exceeds the DAC full scale; larger commands are clamped")
        for name in unknown_overrides(self, SPECS):
            log.warn(f"parameter '{name}' is not a parameter of {NODE_NAME}; ignored")

        # Endpoints last: once they are in the graph, the node is ready.
        self.state_pub = self.create_publisher(ActuatorState, "actuator/state", qos.STATE)
        self.command_sub = self.create_subscription(
            ValveCommand, "actuator/command", self._on_command, qos.COMMAND)

    def _warn(self, key: str, text) -> None:
        """A warning from the 1 kHz loop: at most one per LOG_PERIOD s and key, cheaply
        (``text`` may be a callable: a suppressed message is not even formatted)."""
        self._loop_log.warn(key, text)

    # -- life cycle ------------------------------------------------------------------
    def start(self) -> None:
        """Open the board, write the safe command, start the sample thread."""
        self.backend.open()
        self._opened = True
        with self._lock:
            self._write_safe(0)
        self.get_logger().info(f"board open ({self.backend.describe()}); waiting for samples")
        self._thread = threading.Thread(target=self._sample_loop, name="hardware_driver_samples", daemon=True)
        self._thread.start()

    def run(self, executor) -> None:
        """Start, then serve the command subscription until shutdown: waited on alone
        (see :mod:`hosm_ros.nodes.spinning`), the rest (parameter services) by ``executor``."""
        self.start()
        freeze_startup_objects()
        self._hot = HotSubscriptions(self, [self.command_sub], executor)
        priority = self.values["realtime_priority"]
        if priority:
            apply_realtime_priority(self, priority)
        self._hot.spin()

    def destroy_node(self):
        if self._hot is not None:
            self._hot.destroy()
        return super().destroy_node()

    def close(self) -> None:
        """Stop the sample thread, write the safe command, close the board."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(JOIN_TIMEOUT)
        if self._opened:
            with self._lock:
                self._write_safe(self._last_seq)
                self._safe = True
            self.backend.close()
            self._opened = False

    # -- board writes (under the lock) -------------------------------------------------
    def _write(self, command: RawCommand) -> None:
        if not self.backend.write(command):
            self.counts["write_errors"] += 1

    def _write_safe(self, seq: int) -> None:
        self._write(RawCommand(seq, self.safe_counts, FLAG_SAFE))
        self.counts["safe_writes"] += 1

    # -- commands (executor thread) ------------------------------------------------------
    def _on_command(self, msg: ValveCommand, info) -> None:
        c = self.counts
        u_max = self.values["u_max"]
        if not (math.isfinite(msg.u_p) and math.isfinite(msg.u_n)) or abs(msg.u_p) > u_max \
                or abs(msg.u_n) > u_max:
            c["rejected"] += 1
            self._warn("rejected", lambda: f"command for sample {msg.sample} rejected: u_p = {msg.u_p!r} V, "
                                           f"u_n = {msg.u_n!r} V (finite, within +-{u_max:g} V expected)")
            return
        published = self._published
        if msg.sample > published:
            c["ahead"] += 1  # answers a sample not published yet
            return
        seq = self._seq_of.get(msg.sample, self._last_seq - (published - msg.sample))
        counts = self.calibration.command_to_counts(msg.u_p, msg.u_n)
        with self._lock:
            if msg.sample <= self._applied:
                c["ignored"] += 1  # not newer than the command in force
                return
            self._write(RawCommand(seq, counts))
            now = time.monotonic_ns()  # taken under the lock: the watchdog compares with it
            was_safe = self._safe
            silence = now - self._applied_mono
            self._applied, self._applied_mono, self._safe = msg.sample, now, False
        c["applied"] += 1
        stamp = self._stamp_of.get(msg.sample)
        received = info["received_timestamp"] or time.time_ns()
        if stamp is not None:
            self._cmd_latency.append((received - stamp) * 1e-9)
            if received > stamp + self.period_ns:
                c["late"] += 1
        if was_safe and c["timeouts"]:
            self._loop_log.info("resumed", lambda: f"commands resumed (sample {msg.sample}) after "
                                                   f"{silence * 1e-6:.1f} ms")

    # -- samples (sample thread) ---------------------------------------------------------
    def _watchdog(self) -> None:
        """Write the safe command if the command in force is older than ``command_timeout``."""
        with self._lock:
            now = time.monotonic_ns()  # under the lock, as the command callback's
            silence = now - self._applied_mono
            if self._safe or silence <= self.timeout_ns:
                return
            self._write_safe(self._last_seq)
            self._safe = True
            self.counts["timeouts"] += 1
            seconds = silence * 1e-9
            self.silence_last = seconds
            self.silence_min = seconds if not self.silence_min <= seconds else self.silence_min
            self.silence_max = seconds if not self.silence_max >= seconds else self.silence_max
        applied = self._applied
        self._warn("timeout", lambda: f"no command for {silence * 1e-6:.2f} ms (last applied answered sample "
                                      f"{applied}): safe command written")

    def _next_wait(self) -> float:
        """s to wait on the board: until the watchdog's deadline, at most POLL_MAX."""
        if self._safe:
            return POLL_MAX
        left = (self._applied_mono + self.timeout_ns - time.monotonic_ns()) * 1e-9
        return min(max(left, 0.0), POLL_MAX) + 1e-5  # just past the deadline

    def _sample_loop(self) -> None:
        log = self.get_logger()
        last_rx = None  # monotonic ns of the last sample received
        try:
            while not self._stop.is_set():
                raw = self.backend.read(self._next_wait())
                self._watchdog()
                now = time.monotonic_ns()
                if raw is None:
                    if last_rx is not None and now - last_rx > SAMPLE_SILENCE * 1e9:
                        silent = now - last_rx
                        self._warn("silence", lambda: f"no sample from the board for {silent * 1e-9:.2f} s")
                    continue
                last_rx = now
                # Every sample waiting is published in order, but one received more than
                # MAX_LAG_PERIODS periods ago with a newer one behind it is dropped (the
                # driver was descheduled): plant_simulator's rule for its own samples.
                dropped = 0
                while raw is not None:
                    newer = self.backend.read(0.0)
                    if newer is not None and time.time_ns() - raw.received_ns > self.max_lag_ns:
                        dropped += 1
                    else:
                        self._publish(raw, dropped)
                        dropped = 0
                        if self._safe:
                            with self._lock:
                                if self._safe:
                                    self._write_safe(raw.seq)
                    raw = newer
        except Exception as exc:  # noqa: BLE001 - a dead sample thread must not go unnoticed
            if not self._stop.is_set() and rclpy.ok(context=self.context):
                log.fatal(f"sample thread failed: {exc!r}; writing the safe command")
                with self._lock:
                    self._write_safe(self._last_seq)
                    self._safe = True
                raise

    def _publish(self, raw: RawSample, dropped: int = 0) -> None:
        """Publish ``raw`` (``dropped`` older samples were skipped just before it)."""
        self.counts["overruns"] += dropped
        c = self.counts
        k = self._published
        if k < 0:
            sample = 0
            self._loop_log.info("first", lambda: f"first board sample: seq {raw.seq}, published as sample 0")
        elif raw.seq > self._last_seq:
            jump = raw.seq - self._last_seq
            sample = k + jump
            if jump - 1 > dropped:
                c["daq_gaps"] += jump - 1 - dropped
        else:  # the board restarted its counter: keep ``sample`` increasing
            sample = k + 1
            c["daq_restarts"] += 1
            last_seq = self._last_seq
            self._warn("restart", lambda: f"board seq went from {last_seq} to {raw.seq} (restarted?)")
        if k >= 0 and raw.seq > self._last_seq:
            dt = raw.t_ns - self._stamp_of.get(k, raw.t_ns)
            expected = (raw.seq - self._last_seq) * self.period_ns
            if abs(dt - expected) * 2 > self.period_ns:
                self._warn("period", lambda: f"board samples {dt * 1e-6:.3f} ms apart, expected "
                                             f"{expected * 1e-6:.3f} ms (sampling_period)")
        skew = raw.received_ns - raw.t_ns
        self._rx_latency.append(skew * 1e-9)
        if abs(skew) > CLOCK_SKEW_LIMIT * 1e9:
            self._warn("skew", lambda: f"board stamp {skew * 1e-9:+.3f} s from reception: is the board's clock "
                                       "synchronized to this one?")
        position, velocity, pressure_p, pressure_n = self.calibration.to_si(raw.volts)
        s = self._state
        set_stamp(s, raw.t_ns)
        s.sample = sample
        s.position, s.velocity, s.pressure_p, s.pressure_n = position, velocity, pressure_p, pressure_n
        bad = [name for name, x in zip(SENSORS, (position, velocity, pressure_p, pressure_n)) if x != x]
        if bad:
            c["out_of_range"] += 1
            self._warn("range", lambda: f"sample {sample}: {', '.join(bad)} reading out of its valid range "
                                        f"(volts {raw.volts}); published as NaN")
        self._seq_of[sample] = raw.seq
        self._stamp_of[sample] = raw.t_ns
        self._seq_of.pop(sample - RECENT, None)
        self._stamp_of.pop(sample - RECENT, None)
        self._last_seq = raw.seq
        self._published = sample
        self.state_pub.publish(s)
        c["samples"] += 1

    # -- summary ---------------------------------------------------------------------------
    def summary(self) -> str:
        c = self.counts
        if c["timeouts"]:
            silences = (f"min {self.silence_min * 1e3:.2f} / max {self.silence_max * 1e3:.2f} / last "
                        f"{self.silence_last * 1e3:.2f} ms")
        else:
            silences = "-"
        transport = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in self.backend.counters().items())
        return (f"summary: {c['samples']} samples published (board gaps {c['daq_gaps']}, overruns "
                f"{c['overruns']}, out of range {c['out_of_range']}, board restarts {c['daq_restarts']}); "
                f"commands applied {c['applied']} (late {c['late']}), ignored {c['ignored']}, ahead {c['ahead']}, "
                f"rejected {c['rejected']}; watchdog timeouts "
                f"{c['timeouts']} (silence before each: {silences}), safe writes {c['safe_writes']}; "
                f"board-to-driver latency {format_percentiles(self._rx_latency)}; state-to-command latency "
                f"{format_percentiles(self._cmd_latency)}; {transport}, write errors {c['write_errors']}")


def main(args=None):
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    sys.exit(run_node(NODE_NAME, HardwareDriver, args=args))


if __name__ == "__main__":
    main()
