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
* every ``hosm_ros_msgs/ValveCommand`` on ``/actuator/command`` is judged by the
  rules both driver sides share (:mod:`hosm_ros.drivers.safety`) and, if it is
  to be applied, converted to DAC counts and written to the board at once (in the
  subscription callback). Rejected (counted, never written): a non-finite
  voltage or ``|u| > u_max``. Ignored (counted): a command answering a sample not
  newer than the one answered by the command in force, except a second answer to
  that same sample which is the safe command (written: ``retracted``, the
  controller taking its answer back); ``ahead``: a sample not published yet. A
  command arriving more than T after its state is applied all the same (it is
  the newest) and counted late; a sample published while active that no applied
  command answered is counted missing (when a newer one is applied, or when the
  driver stops applying commands: deactivated, shut down, at exit), except those
  before the first command applied since activation.

Lifecycle (a managed node, ``rclpy.lifecycle``; :mod:`hosm_ros.nodes.managed`)
    *unconfigured* (board closed) -> ``configure``: the calibration is loaded, the
    board opened, the safe command written, the sample thread started: states
    are published from here on -> *inactive*: every command is ignored and
    counted (``while inactive``), the safe command is held (written again with
    every board sample) -> ``activate``: commands are applied, the watchdog is
    armed (from the first command) -> *active* -> ``deactivate``: the safe
    command is written -> *inactive*. ``cleanup`` and ``shutdown`` stop the
    sample thread, write the safe command and close the board. With
    ``autostart`` (default) the node configures and activates itself; a bad
    calibration file then exits with status 2 naming the file and the field. With
    ``autostart:=false`` it waits, unconfigured, for ``~/change_state``; a failed
    configure is logged and leaves it unconfigured (a corrected file is read on
    the next ``configure``).

Watchdog
    If no command has been applied for more than ``command_timeout`` the driver
    writes the safe command, 0 V on both valves (valves centred, the air held), and
    counts the event. The sample thread waits on the board with a timeout that
    ends at that deadline, so the safe command goes out within ``command_timeout``
    plus the thread's wake-up latency, whether or not samples still come. A stall
    of the driver's own process does not count (:mod:`hosm_ros.drivers.safety`):
    while the watchdog is armed the sample thread waits at most one period, and a
    check point of either thread more than ``STALL_PERIODS`` periods past the
    sample thread's planned return is a stall, through which the board holds the
    last command; a retraction answering it is ``held``. A deadline
    passed with every published state answered (the board stopped sending:
    nothing for the controller to answer, as at the end of a run whose board
    stops first) writes the safe command too, counted as a board silence, not a
    trip; the first sample after it re-arms the watchdog from its
    publication (a controller that died meanwhile still trips it). While
    safe, the safe command is written again with every board sample (a lost
    datagram is repaired, a board-side watchdog is fed), until a valid command
    answering a newer sample arrives. The safe command is also written when the
    board is opened and when the driver exits.

Diagnostics
    ``/diagnostics`` once a second, status ``hardware_driver: loop``: lifecycle
    state, state rate, counts of the last second and in all, latencies, the
    watchdog, the publishers on ``/actuator/command``. ERROR while the watchdog
    holds the safe state, with no board sample in the last second (configured),
    or with more than one publisher on ``/actuator/command``; WARN after a trip,
    a board silence, a rejected, early, late or missing command, an overrun, a
    board gap or an out-of-range reading in the last second, or commands
    arriving while not active; OK otherwise.

Parameters changed at run time (``set_parameters``): ``command_timeout`` (must
stay above ``sampling_period``) and ``u_max``; the others are read-only.

Threads
    The sample loop runs in its own thread (blocking reads of the board, then
    publish); the main thread waits on the command subscription alone
    (:class:`hosm_ros.nodes.spinning.HotSubscriptions`, the executor serving the
    parameter and lifecycle services and the diagnostics timer, looked at every 0.1 s) and
    runs the command callback and the transitions. Writes to the board and the
    watchdog's state share one lock. Warnings from either loop go
    through :class:`~hosm_ros.nodes.spinning.LoopLogger` (once a second per kind).
    The real-time settings (``realtime_priority``, ``cpu_affinity``, ``lock_memory``,
    ``nice``) apply to both threads and the middleware's.

Clock
    The node runs on the system clock (``use_sim_time`` is refused): the board's
    sample instants are on it (same machine, or a board synchronized to it).
    A board stamp more than :data:`CLOCK_SKEW_LIMIT` from the reception time is
    logged.

Stopping: SIGINT or SIGTERM; the safe command is written, the summary (samples,
gaps, overruns, commands applied, late, missing, retracted, ignored, ahead,
rejected, while inactive, watchdog events with the shortest, longest and last
silence before one, own stalls, board silences, latencies) is logged; exit
status 0. Invalid parameters or calibration: exit status 2.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque

import rclpy
from hosm_ros_msgs.msg import ActuatorState, ValveCommand
from rclpy.lifecycle import LifecycleNode

from hosm_ros import qos
from hosm_ros.core.errors import ParameterError
from hosm_ros.diagnostics import (ERROR, OK, WARN, Diagnostics, PublisherCheck, Report, Window, count_values,
                                  percentile_values)
from hosm_ros.drivers.backend import BACKENDS, DaqBackend, create_backend
from hosm_ros.drivers.calibration import SENSORS, Calibration, load_calibration
from hosm_ros.drivers.safety import APPLIED, REJECTED, RETRACTED, STALL_PERIODS, CommandWatchdog, command_verdict
from hosm_ros.drivers.udp import FLAG_SAFE, RawCommand, RawSample
from hosm_ros.nodes.managed import AUTOSTART, Transitions, autostart, release_state_machine, state_label
from hosm_ros.nodes.spinning import (REALTIME_SPECS, HotSubscriptions, LoopLogger, apply_realtime,
                                     check_realtime, format_percentiles, freeze_startup_objects, run_node, set_stamp)
from hosm_ros.paths import config_file
from hosm_ros.ros_params import ParamSpec, declare, exit_on_help, format_values, unknown_overrides

NODE_NAME = "hardware_driver"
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
INACTIVE = "inactive"  # the count of commands received while not active

SPECS = [
    ParamSpec("backend", str, "udp", "", "I/O backend of the board (hosm_ros.drivers.backend)",
              choices=tuple(BACKENDS), read_only=True),
    ParamSpec("daq_address", str, "127.0.0.1", "", "IPv4 address of the board", read_only=True),
    ParamSpec("daq_port", int, 61100, "", "UDP port the board receives commands on and sends from",
              min=1, max=65535, read_only=True),
    ParamSpec("local_port", int, 61101, "", "UDP port the driver receives samples on", min=1, max=65535,
              read_only=True),
    ParamSpec("calibration_file", str, "calibration_default.yaml", "", "bench calibration (sensor volts "
              "to SI, command volts to DAC counts): a path, or a file name in hosm_ros' config/; read at "
              "configure", read_only=True),
    ParamSpec("command_timeout", float, 0.005, "s", "watchdog: with no command applied for longer than "
              "this the valves get the safe command (0 V); must exceed sampling_period", min=1e-4, max=10.0,
              dynamic=True),
    ParamSpec("sampling_period", float, 0.001, "s", "the board's sampling period T", min=1e-5, max=0.1),
    ParamSpec("u_max", float, 10.0, "V", "commands with |u_p| or |u_n| above this (or not finite) are "
              "rejected, never written", min=0.1, max=100.0, dynamic=True),
    *REALTIME_SPECS,
    AUTOSTART,
]


class HardwareDriver(LifecycleNode):
    """The driver node, a managed one: ``configure`` opens the board and starts the
    sample thread, ``activate`` lets commands through (see the module docstring)."""

    def __init__(self, **node_options):
        """``node_options``: passed to ``LifecycleNode`` (``context``, ``parameter_overrides``, ...), for tests."""
        super().__init__(NODE_NAME, **node_options)
        self.values = v = declare(self, SPECS, on_change=self._on_change)
        check_realtime(v)  # applied in run(), checked now
        if self.get_parameter("use_sim_time").value:
            raise ParameterError("use_sim_time", "must be false: the board's sample instants are on the "
                                                 "system clock")
        self.period_ns = round(v["sampling_period"] * 1e9)
        self.max_lag_ns = MAX_LAG_PERIODS * self.period_ns
        self._check_command_timeout(v["command_timeout"])
        self.backend: DaqBackend = create_backend(v["backend"], daq_address=v["daq_address"],
                                                  daq_port=v["daq_port"], local_port=v["local_port"])
        self.calibration: Calibration | None = None  # loaded at configure
        self.safe_counts = (0, 0)
        self._transitions = Transitions()

        self._lock = threading.Lock()  # board writes and the watchdog state
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._opened = False
        # Written by the sample thread, read by the callback (ints: atomic under the GIL).
        self._published = -1  # last sample published
        self._due: int | None = None  # monotonic ns: the sample thread is back from its wait by then
        self._seq_of: dict[int, int] = {}  # sample -> board seq, the last RECENT
        self._stamp_of: dict[int, int] = {}  # sample -> stamp ns
        self._ordinal_of: dict[int, int] = {}  # sample -> samples published before it
        self._last_seq = 0  # board seq of the last sample published
        # Under the lock.
        self._active = False  # commands are applied
        self._applied = -1  # sample answered by the command in force
        self._applied_ordinal: int | None = None  # samples published before that one (None: unknown)
        self._fresh = True  # no command applied since activation: no missing ones to count
        self._output_safe = True  # the valves have the safe command (written by the driver or commanded)
        # monotonic ns
        self.watchdog = CommandWatchdog(round(v["command_timeout"] * 1e9), STALL_PERIODS * self.period_ns)
        self.counts = {
            "samples": 0, "daq_gaps": 0, "overruns": 0, "out_of_range": 0, "daq_restarts": 0,
            "applied": 0, "late": 0, "missing": 0, "retracted": 0, "held": 0, "ignored": 0, "ahead": 0,
            "rejected": 0,
            INACTIVE: 0, "safe_writes": 0, "write_errors": 0,
        }
        self._rx_latency: deque[float] = deque(maxlen=STATS_KEEP)  # s, board sample instant -> reception
        self._cmd_latency: deque[float] = deque(maxlen=STATS_KEEP)  # s, state stamp -> command reception
        self._window_rx: list[float] = []  # the same two, since the last diagnostics report
        self._window_cmd: list[float] = []
        self._state = ActuatorState()
        self._loop_log = LoopLogger(self.get_logger(), LOG_PERIOD)
        self._hot: HotSubscriptions | None = None  # waits on the command subscription alone

        log = self.get_logger()
        log.info(f"parameters: {format_values(v, SPECS)}")
        for name in unknown_overrides(self, SPECS):
            log.warn(f"parameter '{name}' is not a parameter of {NODE_NAME}; ignored")

        # Endpoints last: once they are in the graph, the node is ready. The state
        # publisher is an ordinary one: states go out while inactive too.
        self.state_pub = self.create_publisher(ActuatorState, "actuator/state", qos.STATE)
        self.command_sub = self.create_subscription(
            ValveCommand, "actuator/command", self._on_command, qos.COMMAND)
        self.command_pubs = PublisherCheck(self, self.command_sub.topic_name)
        self._window = Window()
        self.diagnostics = Diagnostics(self, "loop", self._report, hardware_id=self.backend.describe())

    def _warn(self, key: str, text) -> None:
        """A warning from the 1 kHz loop: at most one per LOG_PERIOD s and key, cheaply
        (``text`` may be a callable: a suppressed message is not even formatted)."""
        self._loop_log.warn(key, text)

    # -- parameters ------------------------------------------------------------------
    def _check_command_timeout(self, value: float) -> None:
        period = self.values["sampling_period"]
        if not value > period:
            raise ParameterError("command_timeout", f"must exceed sampling_period = {period:g} s "
                                                    f"(one command comes per period), got {value:g} s")

    def _on_change(self, changes: dict) -> None:
        """Run-time changes (``set_parameters``): ``command_timeout``, ``u_max``."""
        if "command_timeout" in changes:
            self._check_command_timeout(changes["command_timeout"])
            with self._lock:
                self.watchdog.timeout_ns = round(changes["command_timeout"] * 1e9)
        self.get_logger().info(f"set at run time: {format_values(changes, SPECS)}")

    # -- life cycle ------------------------------------------------------------------
    def _transition(self, step):
        """Run ``step`` as a transition callback; a failure is logged unless autostart
        raises it (main() logs it then, and exits 2)."""
        result = self._transitions.run(step)
        if self._transitions.error is not None and not self.values[AUTOSTART.name]:
            self.get_logger().error(f"transition failed: {self._transitions.error}")
        return result

    def on_configure(self, state):
        return self._transition(self._configure)

    def on_activate(self, state):
        return self._transition(self._activate)

    def on_deactivate(self, state):
        return self._transition(self._deactivate)

    def on_cleanup(self, state):
        return self._transition(self._close_board)

    def on_shutdown(self, state):
        return self._transition(self._close_board)

    def on_error(self, state):
        return self._transition(self._close_board)

    def _configure(self) -> None:
        """Load the calibration, open the board, write the safe command, start the sample thread."""
        v = self.values
        path = config_file(v["calibration_file"])
        try:
            cal = load_calibration(path)
        except ParameterError as exc:
            raise ParameterError("calibration_file", f"{path}: {exc}") from None
        log = self.get_logger()
        ranges = ", ".join(f"{ch.name} [{ch.si_range[0]:.6g}, {ch.si_range[1]:.6g}] {ch.unit}"
                           for ch in cal.sensors)
        log.info(f"calibration {path} ({cal.description or 'no description'}): {ranges}; valves "
                 f"{cal.u_p.bits}-bit +-{cal.u_p.full_scale:g} V; safe command counts {cal.safe_counts}")
        if v["u_max"] > min(cal.u_p.full_scale, cal.u_n.full_scale):
            log.warn(f"u_max = {v['u_max']:g} V exceeds the DAC full scale; larger commands are clamped")
        self.calibration, self.safe_counts = cal, cal.safe_counts
        self.backend.open()
        self._opened = True
        with self._lock:
            self._write_safe(self._last_seq)
            self.watchdog.hold()
        log.info(f"board open ({self.backend.describe()}); waiting for samples; inactive: commands ignored")
        self._stop.clear()
        self._due = None
        self._thread = threading.Thread(target=self._sample_loop, name="hardware_driver_samples", daemon=True)
        self._thread.start()

    def _activate(self) -> None:
        with self._lock:
            self._active, self._fresh = True, True
        self.get_logger().info(f"active: commands applied; watchdog: safe command (0 V) after "
                               f"{self.watchdog.timeout_ns * 1e-6:g} ms without a command")

    def _deactivate(self) -> None:
        with self._lock:
            self._stop_applying()
            self._write_safe(self._last_seq)
            self.watchdog.hold()
        self.get_logger().info("inactive: safe command written; commands ignored")

    def _close_board(self) -> None:
        """Stop the sample thread, write the safe command, close the board (if open)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(JOIN_TIMEOUT)
            self._thread = None
        with self._lock:
            self._stop_applying()
            if self._opened:
                self._write_safe(self._last_seq)
                self.watchdog.hold()
                self.backend.close()
                self._opened = False

    def run(self, executor) -> None:
        """Configure and activate (``autostart``), then serve the command subscription
        until shutdown: waited on alone (see :mod:`hosm_ros.nodes.spinning`), the rest
        (parameter and lifecycle services, diagnostics) by ``executor``."""
        autostart(self, self._transitions)
        freeze_startup_objects()
        self._hot = HotSubscriptions(self, [self.command_sub], executor)
        apply_realtime(self, self.values)
        self._hot.spin()

    def destroy_node(self):
        if self._hot is not None:
            self._hot.destroy()
        super().destroy_node()
        release_state_machine(self)

    def close(self) -> None:
        """At exit: stop the sample thread, write the safe command, close the board."""
        self._close_board()

    # -- board writes (under the lock) -------------------------------------------------
    def _write(self, command: RawCommand) -> None:
        if not self.backend.write(command):
            self.counts["write_errors"] += 1

    def _write_safe(self, seq: int) -> None:
        self._write(RawCommand(seq, self.safe_counts, FLAG_SAFE))
        self._output_safe = True
        self.counts["safe_writes"] += 1

    # -- commands (executor thread) ------------------------------------------------------
    def _published_since_applied(self, b: int) -> int:
        """Samples published after the one the command in force answered, up to sample
        ``b`` (excluded; the board's gaps and overruns are not samples published). By the
        ordinals, that of the command in force kept when it was applied (its sample may be
        older than the RECENT ones); by the sample numbers if one is unknown."""
        lo, hi = self._applied_ordinal, self._ordinal_of.get(b)
        return max(hi - lo - 1 if lo is not None and hi is not None else b - self._applied - 1, 0)

    def _unanswered_tail(self) -> int:
        """Under the lock: the samples published since the one the command in force
        answered, if active and a command was applied since activation (else 0): missing
        unless a newer command comes."""
        if not self._active or self._fresh or self._published <= self._applied:
            return 0
        return self._published_since_applied(self._published) + 1

    def _stop_applying(self) -> None:
        """Under the lock: inactive from now on; the unanswered tail counted missing."""
        self.counts["missing"] += self._unanswered_tail()
        self._active = False

    def _on_command(self, msg: ValveCommand, info) -> None:
        c = self.counts
        u_max = self.values["u_max"]
        published = self._published
        with self._lock:
            if not self._active:
                c[INACTIVE] += 1
                return
            now = time.monotonic_ns()  # the watchdog's clock
            if self._due is not None:  # a stall of the driver, known before a retraction is judged
                self.watchdog.alive(now, self._due)
            verdict = command_verdict(msg.sample, msg.u_p, msg.u_n, in_force=self._applied, published=published,
                                      u_max=u_max, safe_now=self._output_safe, held=self.watchdog.holds(now))
            if verdict == APPLIED or verdict == RETRACTED:
                seq = self._seq_of.get(msg.sample, self._last_seq - (published - msg.sample))
                counts = self.calibration.command_to_counts(msg.u_p, msg.u_n)
                # A retraction is the safe command: flagged so, the board does not take it
                # for a second ordinary answer to the sample.
                self._write(RawCommand(seq, counts, FLAG_SAFE) if verdict == RETRACTED else RawCommand(seq, counts))
                silence = self.watchdog.command(now)
                self._output_safe = msg.u_p == 0.0 and msg.u_n == 0.0
                if verdict == APPLIED:
                    if not self._fresh:
                        c["missing"] += self._published_since_applied(msg.sample)
                    self._applied, self._fresh = msg.sample, False
                    self._applied_ordinal = self._ordinal_of.get(msg.sample)
        c[verdict] += 1
        if verdict == REJECTED:
            self._warn("rejected", lambda: f"command for sample {msg.sample} rejected: u_p = {msg.u_p!r} V, "
                                           f"u_n = {msg.u_n!r} V (finite, within +-{u_max:g} V expected)")
        if verdict != APPLIED:
            return
        stamp = self._stamp_of.get(msg.sample)
        received = info["received_timestamp"] or time.time_ns()
        if stamp is not None:
            latency = (received - stamp) * 1e-9
            self._cmd_latency.append(latency)
            self._window_cmd.append(latency)
            if received > stamp + self.period_ns:
                c["late"] += 1
        if silence is not None:
            self._loop_log.info("resumed", lambda: f"commands resumed (sample {msg.sample}) after "
                                                   f"{silence * 1e3:.1f} ms")

    # -- samples (sample thread) ---------------------------------------------------------
    def _watchdog(self) -> float:
        """The sample thread's check point: a stall of its own noted, the safe command
        written if the command in force is past its deadline; returns the s to wait on
        the board next (the return planned, told to the watchdog)."""
        with self._lock:  # the watchdog's state, as the callback's
            wd = self.watchdog
            now = time.monotonic_ns()
            if self._due is not None:
                wd.alive(now, self._due)
            # The controller owes an answer only if a state newer than the one it answered went out.
            applied = self._applied
            owed = self._published > applied
            rearmed = wd.rearmed
            silence = wd.expired(now, owed)
            if silence is not None:
                self._write_safe(self._last_seq)
            wait = self._next_wait(now)
            self._due = now + round(wait * 1e9)  # back by then: the board's sample or the timeout
        if silence is not None:
            if owed and rearmed:
                self._warn("timeout_after_silence", lambda: f"no command for {silence * 1e3:.2f} ms since the "
                                                            f"board's first state after its silence (last applied "
                                                            f"answered sample {applied}): safe command written")
            elif owed:
                self._warn("timeout", lambda: f"no command for {silence * 1e3:.2f} ms (last applied answered "
                                              f"sample {applied}): safe command written")
            else:
                self._warn("board_silence", lambda: f"no new sample from the board {silence * 1e3:.2f} ms after "
                                                    f"the command answering sample {applied}, the newest: safe "
                                                    f"command written (board silence, not a watchdog trip)")
        return wait

    def _next_wait(self, now_ns: int) -> float:
        """s to wait on the board: until just past the watchdog's deadline, at most one
        period (the planned return then tells a stall of this process from a silent
        board); when not armed at most POLL_MAX (while active and safe, at most
        command_timeout: a command arming the watchdog during the wait must still be
        timed out at its deadline if the board has gone silent)."""
        deadline = self.watchdog.deadline()
        if deadline is None:
            return min(POLL_MAX, self.watchdog.timeout_ns * 1e-9) if self._active else POLL_MAX
        return min(max(deadline - now_ns, 0) * 1e-9 + 1e-5, self.period_ns * 1e-9)

    def _sample_loop(self) -> None:
        log = self.get_logger()
        last_rx = None  # monotonic ns of the last sample received
        try:
            while not self._stop.is_set():
                raw = self.backend.read(self._watchdog())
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
                        if self.watchdog.safe:
                            with self._lock:
                                if self.watchdog.safe:
                                    self._write_safe(raw.seq)
                                    # after a board silence: this state is owed an answer
                                    self.watchdog.resume(time.monotonic_ns())
                    raw = newer
        except Exception as exc:  # noqa: BLE001 - a dead sample thread must not go unnoticed
            if not self._stop.is_set() and rclpy.ok(context=self.context):
                log.fatal(f"sample thread failed: {exc!r}; writing the safe command")
                with self._lock:
                    self._stop_applying()
                    self._write_safe(self._last_seq)
                    self.watchdog.hold()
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
        self._window_rx.append(skew * 1e-9)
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
        self._ordinal_of[sample] = c["samples"]
        for recent in (self._seq_of, self._stamp_of, self._ordinal_of):
            recent.pop(sample - RECENT, None)
        self._last_seq = raw.seq
        self._published = sample
        self.state_pub.publish(s)
        c["samples"] += 1

    # -- diagnostics and summary -----------------------------------------------------------
    def _report(self) -> Report:
        """/diagnostics: ERROR while the watchdog holds the safe state, with no board
        sample in the last second (configured) or with more than one publisher on
        /actuator/command; WARN on a trip, a board silence, rejected, early, late or
        missing commands, overruns, board gaps or out-of-range readings in the last
        second, or commands arriving while not active; OK otherwise."""
        c, wd = self.counts, self.watchdog
        totals = {**c, "watchdog_trips": wd.trips, "own_stalls": wd.stalls, "board_silences": wd.board_silences}
        d = self._window.delta(totals)
        rx, self._window_rx = self._window_rx, []
        cmd, self._window_cmd = self._window_cmd, []
        publishers = self.command_pubs.check()
        lifecycle = state_label(self)
        values = {"lifecycle_state": lifecycle, "rate_hz": self._window.rate(d["samples"]),
                  **count_values(totals, d, ("samples", "applied", "late", "missing", "rejected", "ahead",
                                             "ignored", "retracted", "held", INACTIVE, "watchdog_trips",
                                             "own_stalls", "board_silences", "overruns", "daq_gaps", "out_of_range")),
                  **percentile_values("command_latency", cmd), **percentile_values("board_latency", rx),
                  "safe_now": self._output_safe, "watchdog_tripped": wd.tripped,
                  "command_timeout_ms": wd.timeout_ns * 1e-6, "last_trip_silence_ms": wd.silence_last * 1e3,
                  "last_trip_stalled_ms": wd.stalled_last * 1e3,
                  "in_force_sample": self._applied, "command_publishers": ", ".join(publishers) or "none"}
        errors = [f"safe state: no command since sample {self._applied} (watchdog, "
                  f"{wd.timeout_ns * 1e-6:g} ms)"] if wd.tripped else []
        if self._opened and not d["samples"]:
            errors.append(f"{lifecycle}: no sample from the board in the last {self._window.elapsed:.1f} s")
        if self.command_pubs.conflict:
            errors.append(self.command_pubs.describe())
        if errors:
            return Report(ERROR, "; ".join(errors), values)
        warn = [f"{d[name]} {text}" for name, text in (
            ("watchdog_trips", "watchdog trips"), ("rejected", "rejected"), ("ahead", "ahead"), ("late", "late"),
            ("missing", "missing"), ("overruns", "overruns"), ("daq_gaps", "board gaps"),
            ("out_of_range", "out-of-range readings"), (INACTIVE, "commands while not active"),
            ("own_stalls", "stalls of its own"), ("held", "retractions held"),
            ("board_silences", "board silences")) if d[name]]
        if warn:
            return Report(WARN, f"{lifecycle}; last second: {', '.join(warn)}", values)
        return Report(OK, lifecycle, values)

    def summary(self) -> str:
        c = self.counts
        with self._lock:
            missing = c["missing"] + self._unanswered_tail()  # still active: the tail as well
        transport = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in self.backend.counters().items())
        return (f"summary: {c['samples']} samples published (board gaps {c['daq_gaps']}, overruns "
                f"{c['overruns']}, out of range {c['out_of_range']}, board restarts {c['daq_restarts']}); "
                f"commands applied {c['applied']} (late {c['late']}), missing {missing}, retracted "
                f"{c['retracted']}, held {c['held']}, ignored {c['ignored']}, ahead {c['ahead']}, rejected "
                f"{c['rejected']}, while "
                f"inactive {c[INACTIVE]}; {self.watchdog.describe()}, safe writes {c['safe_writes']}; "
                f"board-to-driver latency {format_percentiles(self._rx_latency)}; state-to-command latency "
                f"{format_percentiles(self._cmd_latency)}; {transport}, write errors {c['write_errors']}")


def main(args=None):
    exit_on_help(NODE_NAME, __doc__, SPECS, args)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    sys.exit(run_node(NODE_NAME, HardwareDriver, args=args))


if __name__ == "__main__":
    main()
