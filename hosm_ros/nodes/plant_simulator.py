# SPDX-License-Identifier: Apache-2.0
"""``plant_simulator``: the simulated bench behind a hardware driver's topic contract.

Publishes ``hosm_ros_msgs/ActuatorState`` on ``/actuator/state`` once per sampling
period (stamp = the sample instant, ``sample`` +1 each period) and the ground truth
``hosm_ros_msgs/PlantTruth`` on ``/plant/truth``; applies the
``hosm_ros_msgs/ValveCommand`` it receives on ``/actuator/command``. The physics is
:class:`hosm_ros.core.plant.Plant`, model (1) of Laghrouche et al. (2006).

Timing (parameter ``timing``)
    ``lockstep``
        Simulated time, as fast as the CPU allows: publish ``/clock`` = t_k, state
        k and truth k (the clock first, so that a recorder on sim time logs state k
        at t_k; measured as fast as the state first, 2026-12), then wait
        (at most ``lockstep_timeout`` s of wall time) for the command answering
        sample k, step the plant with the answer of ``delay`` samples ago (with a
        delay of one or more, that step is taken before the wait: it does not need
        the answer to k), k += 1. The
        samples are t_k = k T from sim time 0, the instants of
        :func:`hosm_ros.core.closedloop.simulate`, so a lock-step graph reproduces
        ``hosm-sim`` exactly. A command that does not come in time is counted
        missing and the plant gets the safe command (0 V, valves centred) for that
        period, not the previous command: the driver side's rule when commands stop
        (the next answer applies again).
    ``realtime``
        Wall clock: sample k at t_k = t_0 + k T (t_0 on the T grid of the system
        clock), absolute deadlines so that late wake-ups do not accumulate. Each
        period is integrated in ``substeps`` RK4 steps, and a command applies from
        the first substep that starts at or after its arrival (the middleware's
        ``received_timestamp``): typically 0.25-0.45 ms after the state it answers,
        as on a bench. (Each period is integrated ahead, once the command answering
        the state before it has come, or :data:`INTEGRATE_AFTER` periods after that
        state without one, and again from where a later command lands, so that a
        state goes out at its instant and the loop's CPU is free when a command
        comes: :mod:`hosm_ros.drivers.timed_plant`.) The last command is held otherwise,
        for at most ``command_timeout`` from its arrival: from the first substep
        that starts later, the plant gets the safe command (0 V), counted with the
        silence before it (the watchdog of ``hardware_driver``), until a valid
        command answering a newer sample arrives. The time the simulator itself
        stalled (its loop back more than ``STALL_PERIODS`` periods after it
        planned: an overrun, a descheduled or stopped process; no state went out)
        does not count: the last command is held through it, and a retraction
        answering it is held too (:mod:`hosm_ros.drivers.safety`). Commands
        applied are counted answered in period (arrived before t_k + T) or late;
        a published sample no applied command answered is missing. A sample due more than
        ``MAX_LAG_PERIODS`` periods ago (the process was descheduled) is skipped
        rather than published late: the plant integrates on, the ``sample``
        counter shows the gap. The counts and latencies are logged at the end.
        The real-time settings (``realtime_priority``, ``cpu_affinity``,
        ``lock_memory``, ``nice``: :data:`~hosm_ros.nodes.spinning.REALTIME_SPECS`) apply
        in this timing only: on a busy machine a woken normal process may wait
        milliseconds for a core.

Commands (:mod:`hosm_ros.drivers.safety`, the rules of ``hardware_driver``
too): in both timings a non-finite voltage or ``|u| > u_max`` is rejected and
counted, never applied (``/plant/truth`` ``u_p_applied``/``u_n_applied`` show
what the plant got), and a command answering a sample not published yet is
``ahead``. In real time one not newer than the command in force is
``ignored``, except a second answer to the same sample that is the safe
command, which is applied (``retracted``: the controller taking its answer back
when it faults). In lock-step the first valid answer to the awaited sample is
the period's command and anything else is ``ignored`` (the answer is in the
plant's queue once it is in: there is nothing left to retract).

Diagnostics: ``/diagnostics`` once a second of wall time, status
``plant_simulator: loop``, from a steady-clock timer that the loop's waits serve
(:mod:`hosm_ros.nodes.spinning`), in both timings: rate, counts of the last
second and in all, latency, watchdog, the publishers on ``/actuator/command``.
ERROR while the watchdog holds the safe state or with more than one publisher
on ``/actuator/command``; WARN after a trip, a rejected, early, late or
missing command or a skipped sample in the last second.

The simulator is a plain node, not a managed one: it is the bench (plant, board
and driver in one), which has no lifecycle, and it starts at once so that
``hosm-bringup`` and the lock-step graph stay as they are; ``hardware_driver`` is
the managed driver.

Both wait, before sample 0, until ``/actuator/state`` has ``wait_for_subscribers``
matched subscriptions and ``/actuator/command`` a publisher (0: no wait), and until
each ``NODE TOPIC`` of ``wait_for_subscriptions`` shows a subscription of a node of
that name (in any namespace) on that topic in the graph (a relative topic is
resolved in the simulator's namespace; ``hosm-bringup`` and the launch file name the
controller's and the recorder's, so that a graph started all at once is connected
before sample 0: the recorder's command, status and reference subscriptions
included), then ``settle_time`` more. With ``duration`` > 0 the node publishes
``round(duration / T) + 1`` samples (those of ``hosm-sim --duration``), waits for
the last answer, logs a summary and exits with status 0.
"""

from __future__ import annotations

import sys
import time
from bisect import bisect_left, bisect_right
from collections import deque

from hosm_ros_msgs.msg import ActuatorState, PlantTruth, ValveCommand
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.validate_node_name import validate_node_name
from rosgraph_msgs.msg import Clock

from hosm_ros import qos
from hosm_ros.core.errors import HosmError, ParameterError
from hosm_ros.core.plant import PLANT_PRESETS, SEED_MAX, Plant, PlantParams, plant_preset
from hosm_ros.diagnostics import (ERROR, OK, WARN, Diagnostics, PublisherCheck, Report, Window, count_values,
                                  percentile_values)
from hosm_ros.drivers.safety import APPLIED, SAFE_COMMAND, STALL_PERIODS, CommandWatchdog, command_valid
from hosm_ros.drivers.timed_plant import TimedPlant
from hosm_ros.nodes.spinning import (REALTIME_SPECS, SPIN_TIME, HotSubscriptions, LoopLogger, apply_realtime,
                                     check_realtime, format_percentiles, freeze_startup_objects, run_node, set_stamp)
from hosm_ros.ros_params import ParamSpec, declare, exit_on_help, format_values, unknown_overrides

NODE_NAME = "plant_simulator"
TIMINGS = ("lockstep", "realtime")
GRAPH_POLL = 0.05  # s, how often the start-up wait looks at the graph
ACK_TIMEOUT = 2.0  # s, at the end: wait this long for subscribers to acknowledge
LOG_PERIOD = 1.0  # s, throttle of the 1 kHz loop's warnings
MAX_LAG_PERIODS = 3  # realtime: a sample due longer ago than this many periods is skipped
# realtime: the period after a state is integrated once the command answering it has come (its
# receive integrates it, or, with a transport delay such as the bench preset's one period, it
# applies in the next period), or this many periods after the state's instant without one.
# Integrated at once instead, the loop held its CPU (about 0.2 ms) while the command came, and
# the command's reception waited for a CPU: 46-73 us at p50 and 131-167 at p99 after the
# controller's publish returned, against 3-6 and 40-67 deferred (hand-run bring-ups with time
# stamps added, 2026-12-24 at 52852c4 with the reception stamp below). Latency p50 and p99 of
# alternating pairs, at once against deferred: docs/realtime.md, "The command's arrival".
INTEGRATE_AFTER = 0.5
PRESET = -1  # value of a preset-dependent plant parameter: the plant preset's (PLANT_PRESETS)

_D = PlantParams()
SPECS = [
    ParamSpec("timing", str, "realtime", "", "lockstep: simulated time, waits for each command; "
              "realtime: wall clock 1/T Hz", choices=TIMINGS, read_only=True),
    ParamSpec("sampling_period", float, _D.sampling_period, "s", "sampling period T", min=1e-5, max=0.1),
    ParamSpec("substeps", int, _D.substeps, "", "RK4 steps per sampling period", min=1, max=1000),
    ParamSpec("duration", float, 0.0, "s", "simulated time after which the node exits with status 0 "
              "(0: run until stopped)", min=0.0, max=1e6),
    ParamSpec("lockstep_timeout", float, 2.0, "s", "lockstep: wall time to wait for the command "
              "answering a sample before applying the safe command (0 V) for that period (counted missing)",
              min=1e-3, max=3600.0),
    ParamSpec("command_timeout", float, 0.005, "s", "realtime: with no new command for longer than this "
              "the plant gets the safe command (0 V); must exceed sampling_period", min=1e-4, max=10.0,
              dynamic=True),
    ParamSpec("u_max", float, 10.0, "V", "commands with |u_p| or |u_n| above this (or not finite) are "
              "rejected, never applied", min=0.1, max=100.0),
    ParamSpec("wait_for_subscribers", int, 1, "", "subscriptions /actuator/state needs before sample 0 "
              "(plus a /actuator/command publisher); 0 starts at once", min=0, max=100),
    ParamSpec("wait_for_subscriptions", str, "", "", "'NODE TOPIC, NODE TOPIC, ...': before sample 0, also "
              "wait until the graph shows a subscription of each node (by name) on its topic (relative: in "
              "this node's namespace; \"\": none)", read_only=True),
    ParamSpec("graph_timeout", float, 0.0, "s", "give up (exit 1) if the graph is not connected "
              "after this long (0: wait forever)", min=0.0, max=3600.0),
    ParamSpec("settle_time", float, 0.2, "s", "wall time to wait once the graph is connected, "
              "before sample 0", min=0.0, max=60.0),
    ParamSpec("spin_time", float, SPIN_TIME, "s", "realtime: how long before each sample instant the loop "
              "stops sleeping and spins on the CPU, so that the state goes out at its instant (0: sleep "
              "until the instant)", min=0.0, max=0.1, read_only=True),
    *REALTIME_SPECS,
    ParamSpec("progress_period", float, 1.0, "s", "wall time between progress log lines "
              "(0: none)", min=0.0, max=3600.0),
    # Table 1 multipliers (1 = nominal).
    ParamSpec("mass_factor", float, _D.mass_factor, "", "moving mass / 32 kg (Table 1: 17-47 kg)",
              min=0.01, max=100.0),
    ParamSpec("viscous_factor", float, _D.viscous_factor, "", "viscous friction / 140 N/(m/s) "
              "(Table 1: 0.8-1.2)", min=0.01, max=100.0),
    ParamSpec("dry_friction_factor", float, _D.dry_friction_factor, "", "dry friction / nominal "
              "(Table 1: 0.1-1.9)", min=0.01, max=100.0),
    ParamSpec("phi_factor", float, _D.phi_factor, "", "multiplier of the valves' flow at u = 0, "
              "phi(p) (Table 1: 0.8-1.2)", min=0.01, max=100.0),
    ParamSpec("psi_factor", float, _D.psi_factor, "", "multiplier of the valves' flow gain, "
              "psi(p, u) (Table 1: 0.85-1.15)", min=0.01, max=100.0),
    # Sensors.
    ParamSpec("noise", bool, _D.noise, "", "sensor noise and quantization on"),
    ParamSpec("seed", int, _D.seed, "", "seed of the sensor noise", min=0, max=SEED_MAX),
    # The plant preset, and the fields the presets set (PRESET, -1: the preset's value).
    ParamSpec("plant", str, "bench", "", "plant preset (hosm_ros.core.plant.PLANT_PRESETS): bench (valve lag "
              "with a rate limit, one period of delay; hosm-sim's default) or paper (the paper's model (1))",
              choices=tuple(sorted(PLANT_PRESETS)), read_only=True),
    ParamSpec("valve_bandwidth", float, float(PRESET), "Hz", "second-order valve lag, 0: none (-1: the "
              "preset's, bench 100, paper 0)", min=float(PRESET), max=1e5),
    ParamSpec("valve_rate_limit", float, float(PRESET), "V/s", "largest spool speed of the valve lag, 0: none "
              "(-1: the preset's, bench 4000, paper 0)", min=float(PRESET), max=1e9),
    ParamSpec("delay", int, PRESET, "", "whole sampling periods of transport delay: a command applies that "
              "many periods after it would (-1: the preset's, bench 1, paper 0)", min=PRESET, max=100),
    # Valves and supply.
    ParamSpec("conductance", float, _D.conductance, "m^3/(s Pa)", "valve sonic conductance at "
              "|u| = u_max (ISO 6358)", min=1e-12, max=1e-4),
    ParamSpec("p_supply", float, _D.p_supply, "Pa", "supply pressure, absolute", min=1.5e5, max=2e6),
    # Initial condition.
    ParamSpec("y0", float, _D.y0, "m", "initial position (0 = mid-stroke)",
              min=-_D.stroke / 2, max=_D.stroke / 2),
    ParamSpec("p_p0", float, _D.p_p0, "Pa", "initial chamber-P pressure, absolute", min=1e5, max=2e6),
]
_PLANT_FIELDS = ("sampling_period", "substeps", "mass_factor", "viscous_factor", "dry_friction_factor",
                 "phi_factor", "psi_factor", "noise", "seed", "conductance", "p_supply", "y0", "p_p0")
_PRESET_FIELDS = ("valve_bandwidth", "valve_rate_limit", "delay")  # PRESET: the preset's value


def plant_of(values: dict) -> PlantParams:
    """The plant of the node's parameter ``values``: its ``plant`` preset, with the fields set
    on top (those of :data:`_PRESET_FIELDS` only where not :data:`PRESET`); validated, the
    culprit named (hosm-sim builds its plant the same way, so the lock-step graph is its run)."""
    fields = {name: values[name] for name in _PLANT_FIELDS}
    fields.update((name, values[name]) for name in _PRESET_FIELDS if values[name] != PRESET)
    return plant_preset(values["plant"], **fields)


class GraphTimeout(HosmError):
    """The graph did not connect within ``graph_timeout``."""


def subscription_pairs(text: str, resolve) -> list[tuple[str, str]]:
    """``[(node, topic)]`` of ``wait_for_subscriptions``, comma-separated ``NODE TOPIC``
    entries, each topic resolved by ``resolve`` (``Node.resolve_topic_name``: relative
    names in the node's namespace).

    Raises
    ------
    ParameterError
        ``wait_for_subscriptions``, naming the entry that is not a node name and a valid
        topic name."""
    pairs = []
    for entry in (e.strip() for e in text.split(",")) if text.strip() else ():
        words = entry.split()
        try:
            if len(words) != 2:
                raise ValueError("not two words")
            validate_node_name(words[0])
            topic = resolve(words[1])
        except Exception as exc:  # rclpy's InvalidNodeNameException, InvalidTopicNameException
            raise ParameterError("wait_for_subscriptions", f"entry {entry!r}: expected 'NODE TOPIC', a node name and "
                                                           f"a topic name, e.g. 'bag_recorder actuator/command' "
                                                           f"({exc})") from None
        pairs.append((words[0], topic))
    return pairs





class PlantSimulator(Node):
    """The bench simulator node; :meth:`run` is its loop (lock-step or real time)."""

    def __init__(self, **node_options):
        """``node_options``: passed to ``Node`` (``context``, ``parameter_overrides``, ...), for tests."""
        super().__init__(NODE_NAME, **node_options)
        self.values = declare(self, SPECS, on_change=self._on_change)
        v = self.values
        check_realtime(v)  # applied later (run), checked now, whatever the timing
        self.params = plant_of(v)
        self.timing = v["timing"]
        self.period_ns = round(self.params.sampling_period * 1e9)
        if abs(self.period_ns - self.params.sampling_period * 1e9) > 1e-3:
            raise ParameterError("sampling_period",
                                 f"must be a whole number of ns, got {self.params.sampling_period!r} s")
        self.samples = round(v["duration"] / self.params.sampling_period) + 1 if v["duration"] > 0 else None
        if self.timing == "realtime":
            self._check_command_timeout(v["command_timeout"])
        self._wait_for = subscription_pairs(v["wait_for_subscriptions"], self.resolve_topic_name)

        self.get_logger().info(f"parameters: {format_values(v, SPECS)}")
        for name in unknown_overrides(self, SPECS):
            self.get_logger().warn(f"parameter '{name}' is not a parameter of {NODE_NAME}; ignored")

        # Endpoints last: once they are in the graph, the node is ready.
        self.state_pub = self.create_publisher(ActuatorState, "actuator/state", qos.STATE)
        self.truth_pub = self.create_publisher(PlantTruth, "plant/truth", qos.TRUTH)
        self.clock_pub = (self.create_publisher(Clock, "/clock", qos.CLOCK)  # absolute, as time sources listen
                          if self.timing == "lockstep" else None)
        self.command_sub = self.create_subscription(
            ValveCommand, "actuator/command", self._on_command, qos.COMMAND)
        self._hot: HotSubscriptions | None = None  # waits on the command subscription alone
        self.command_pubs = PublisherCheck(self, self.command_sub.topic_name)

        self._state = ActuatorState()
        self._truth = PlantTruth()
        self._clock_msg = Clock()
        # Lock-step: the sample whose answer is awaited, and the answer.
        self._expected = -1
        self._answer: tuple[float, float] | None = None
        # Real time: the plant, integrated ahead of the commands (built when the loop starts).
        self._timed: TimedPlant | None = None
        self._published = -1  # last sample published
        self._answered = -1  # real time: newest sample answered by a command taken (valid, not ahead)
        self._due = 0  # ns, real time: when the loop is due at its next check point (its schedule)
        self._skipped: list[int] = []  # samples skipped (not published), ascending
        self._u = SAFE_COMMAND  # V, what the plant gets (lock-step; real time: self._timed.u)
        # ns on the system clock (reception stamps, substep instants); real time only
        self.watchdog = CommandWatchdog(round(v["command_timeout"] * 1e9), STALL_PERIODS * self.period_ns)
        # "missing": published samples that no applied command answered (counted when a newer
        # sample's command is applied; those after the last one, in the summary)
        self.counts = {"answered": 0, "late": 0, "missing": 0, "ignored": 0, "ahead": 0, "rejected": 0,
                       "retracted": 0, "held": 0, "skipped": 0}
        self._latency: list[float] = []  # s, command arrival - sample instant (real time)
        self._window_latency: list[float] = []  # the same, since the last diagnostics report
        self._lateness: list[float] = []  # s, state publication - sample instant (real time)
        self._loop_log = LoopLogger(self.get_logger(), LOG_PERIOD)
        self._progress_log = LoopLogger(self.get_logger(), 0.0)  # paced by progress_period
        self._steps = 0  # samples published so far
        self._wall_start = time.monotonic()
        self._wall_end: float | None = None
        self._window = Window()
        self.diagnostics = Diagnostics(self, "loop", self._report, hardware_id="simulated bench")

    def _check_command_timeout(self, value: float) -> None:
        if not value > self.params.sampling_period:
            raise ParameterError("command_timeout", f"must exceed sampling_period = {self.params.sampling_period:g} "
                                                    f"s (one command comes per period), got {value:g} s")

    def _on_change(self, changes: dict) -> None:
        """Run-time parameter changes (``set_parameters``): ``command_timeout`` only."""
        value = changes["command_timeout"]
        if self.timing == "realtime":
            self._check_command_timeout(value)
        self.watchdog.timeout_ns = round(value * 1e9)
        self.get_logger().info(f"command_timeout set to {value:g} s")

    def _warn(self, key: str, text) -> None:
        """A warning from the 1 kHz loop: at most one per LOG_PERIOD s and key, cheaply
        (``text`` may be a callable: a suppressed message is not even formatted)."""
        self._loop_log.warn(key, text)

    # -- callbacks -------------------------------------------------------------------
    def _on_command(self, msg: ValveCommand, info) -> None:
        u_max = self.values["u_max"]
        if not command_valid(msg.u_p, msg.u_n, u_max):
            self.counts["rejected"] += 1
            self._warn("rejected", lambda: f"command for sample {msg.sample} rejected: u_p = {msg.u_p!r} V, "
                                           f"u_n = {msg.u_n!r} V (finite, within +-{u_max:g} V expected)")
            return
        if msg.sample > self._published:
            self.counts["ahead"] += 1  # answers a sample not published yet
            return
        if self.timing == "lockstep":
            if msg.sample == self._expected and self._answer is None:
                self._answer = (msg.u_p, msg.u_n)
            else:
                self.counts["ignored"] += 1
            return
        now = time.time_ns()
        # The middleware's reception stamp, not this callback's time (the loop may have been busy).
        # rclpy passes the message info only to a callback that one argument does not bind: the
        # setter of Subscription.callback tries bind(msg) first (rclpy/subscription.py), so an
        # `info=None` default made this a message-only callback (before 2026-12-24).
        received = info["received_timestamp"] or now
        self.watchdog.alive(now, self._due)  # a stall of the loop, known before the boundaries in it are committed
        self._answered = max(self._answered, msg.sample)  # ends the loop's wait for the answer
        self._timed.receive(received, msg.sample, msg.u_p, msg.u_n, self._published)

    def _wait(self, timeout_ns: float, serve: bool = True) -> None:
        """Handle the commands that arrive within ``timeout_ns`` (see :mod:`.spinning`); with
        ``serve``, the executor's turn (diagnostics, parameter services) if it is due."""
        self._hot.spin_once(max(int(timeout_ns), 0), serve)

    def destroy_node(self):
        if self._hot is not None:
            self._hot.destroy()
        return super().destroy_node()

    # -- publishing ------------------------------------------------------------------
    def _publish(self, plant: Plant, k: int, stamp_ns: int, spin_until_ns: int = 0) -> int:
        """(/clock = t_k in lock-step, then) state k, then truth k, of ``plant``; the state at
        ``spin_until_ns`` of the system clock, spinning until then (0: at once). Returns when
        the state was out (ns)."""
        m = plant.measure()
        s = self._state
        set_stamp(s, stamp_ns)
        s.sample = k
        s.position, s.velocity, s.pressure_p, s.pressure_n = m.position, m.velocity, m.pressure_p, m.pressure_n
        while time.time_ns() < spin_until_ns:
            pass
        if self.clock_pub is not None:  # lock-step: the time is t_k before anything of sample k
            c = self._clock_msg
            c.clock.sec, c.clock.nanosec = s.header.stamp.sec, s.header.stamp.nanosec
            self.clock_pub.publish(c)
        self.state_pub.publish(s)  # then what the loop waits on
        out_ns = time.time_ns()
        tr = plant.truth()
        g = self._truth
        set_stamp(g, stamp_ns)
        g.sample = k
        g.position, g.velocity, g.acceleration = tr.position, tr.velocity, tr.acceleration
        g.pressure_p, g.pressure_n, g.friction_force = tr.pressure_p, tr.pressure_n, tr.friction_force
        g.supply_mass_flow, g.air_consumed = tr.supply_mass_flow, tr.air_consumed
        g.u_p_applied, g.u_n_applied = tr.u_p_applied, tr.u_n_applied
        self.truth_pub.publish(g)
        self._published = k
        return out_ns

    def _progress(self, k: int, wall_start: float, last: list[float]) -> None:
        period = self.values["progress_period"]
        now = time.monotonic()
        if period > 0 and now - last[0] >= period:
            last[0] = now
            rate = k / (now - wall_start) if now > wall_start else 0.0
            total = f"/{self.samples}" if self.samples else ""
            self._progress_log.info("progress", f"progress sample={k}{total} t={k * self.params.sampling_period:.3f}"
                                                f" s rate={rate:.0f} samples/s")

    # -- start-up --------------------------------------------------------------------
    def wait_for_graph(self, executor) -> None:
        """Spin until the state has enough subscriptions, the command a publisher, and each
        node of ``wait_for_subscriptions`` its subscription."""
        need = self.values["wait_for_subscribers"]
        if need == 0 and not self._wait_for:
            return
        timeout = self.values["graph_timeout"]
        start = time.monotonic()
        logged = False
        while True:
            subs = self.state_pub.get_subscription_count()
            pubs = self.command_sub.get_publisher_count()
            # By node, among each topic's endpoints (rcl asked by node answers for the first
            # node of that name, a stale one included: see hosm_ros.bringup).
            missing = [f"{node} {topic}" for node, topic in self._wait_for
                       if not any(e.node_name == node for e in self.get_subscriptions_info_by_topic(topic))]
            if subs >= need and (pubs >= 1 or need == 0) and not missing:
                break
            if not logged:
                self.get_logger().info(
                    f"waiting for {need} subscription(s) on {self.state_pub.topic_name}"
                    + (f" and a publisher on {self.command_sub.topic_name}" if need else "")
                    + (f"; subscriptions of: {', '.join(missing)}" if missing else ""))
                logged = True
            if timeout > 0 and time.monotonic() - start > timeout:
                raise GraphTimeout(
                    f"graph not connected after {timeout:g} s: {self.state_pub.topic_name} has {subs} of "
                    f"{need} subscription(s), {self.command_sub.topic_name} {pubs} publisher(s)"
                    + (f"; no subscription yet of: {', '.join(missing)}" if missing else ""))
            executor.spin_once(timeout_sec=GRAPH_POLL)
        end = time.monotonic() + self.values["settle_time"]
        while (left := end - time.monotonic()) > 0:
            executor.spin_once(timeout_sec=left)

    # -- loops -----------------------------------------------------------------------
    def run(self, executor) -> None:
        """Wait for the graph, then simulate until ``duration`` (or forever)."""
        self._hot = HotSubscriptions(self, [self.command_sub], executor)
        if self.timing == "realtime":
            apply_realtime(self, self.values)
        self.wait_for_graph(executor)
        self.get_logger().info(
            f"starting ({self.timing}, {1.0 / self.params.sampling_period:g} Hz"
            + (f", {self.samples} samples)" if self.samples else ")"))
        freeze_startup_objects()
        if self.timing == "lockstep":
            self._run_lockstep(executor)
        else:
            self._run_realtime(executor)
        self._wall_end = time.monotonic()
        self.diagnostics.publish()  # the run's totals, for a recorder still listening
        for pub in (self.state_pub, self.truth_pub):
            pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT))

    def _run_lockstep(self, executor) -> None:
        plant = Plant(self.params)
        pending = deque([SAFE_COMMAND] * self.params.delay)  # answers not applied yet (the delay)
        timeout = self.values["lockstep_timeout"]
        self._wall_start = start = time.monotonic()
        last = [start]
        # With a delay the period after sample k applies the answer of sample k - delay: it is
        # integrated while the controller computes the answer to k, off the loop's critical
        # path (the same steps and noise draws in the same order: hosm-sim's run, bit for bit).
        ahead = self.params.delay > 0
        k = 0
        while self.samples is None or k < self.samples:
            stamp_ns = k * self.period_ns
            self._expected, self._answer = k, None
            self._publish(plant, k, stamp_ns)
            more = self.samples is None or k + 1 < self.samples
            if ahead and more:
                self._u = pending.popleft()
                plant.step(*self._u)
            deadline = time.monotonic() + timeout
            while self._answer is None:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    self.counts["missing"] += 1
                    self._warn("timeout", lambda: f"no command for sample {k} within {timeout:g} s; "
                                                  "safe command (0 V) for this period")
                    break
                self._wait(left * 1e9)
            if self._answer is not None:
                self.counts["answered"] += 1
            pending.append(self._answer or SAFE_COMMAND)
            k += 1
            self._steps = k
            self._progress(k, start, last)
            if more and not ahead:
                self._u = pending.popleft()  # the answer of delay periods ago (closedloop.simulate's rule)
                plant.step(*self._u)

    def _published_between(self, a: int, b: int) -> int:
        """Samples published strictly between samples ``a`` and ``b`` (the skipped ones are not)."""
        if b - a <= 1:
            return 0
        sk = self._skipped
        return b - a - 1 - (bisect_left(sk, b) - bisect_right(sk, a))

    def _on_taken(self, verdict: str, received: int, sample: int, previous: int, resumed: float | None) -> None:
        """Real time: the counts of a command the plant took (TimedPlant's ``on_command``)."""
        c = self.counts
        if verdict == APPLIED:
            T = self.period_ns
            latency = (received - (self._timed.t0_ns + sample * T)) * 1e-9
            self._latency.append(latency)
            self._window_latency.append(latency)
            c["answered" if received <= self._timed.t0_ns + (sample + 1) * T else "late"] += 1
            c["missing"] += self._published_between(previous, sample)
            if resumed is not None:
                self._loop_log.info("resumed", lambda: f"commands resumed (sample {sample}) after "
                                                       f"{resumed * 1e3:.1f} ms")
        else:
            c[verdict] += 1  # retracted, held, ignored

    def _on_trip(self, silence: float) -> None:
        in_force = self._timed.in_force
        self._warn("timeout", lambda: f"no command for {silence * 1e3:.2f} ms (last applied "
                                      f"answered sample {in_force}): safe command (0 V)")

    def _run_realtime(self, executor) -> None:
        T = self.period_ns
        t0 = (time.time_ns() // T + 1) * T  # on the T grid of the system clock, as the reference
        # Integrated ahead: each period once the command answering its first state is in (or
        # INTEGRATE_AFTER), again from where a later command lands (hosm_ros.drivers.timed_plant),
        # so that state k is ready at t_k.
        timed = self._timed = TimedPlant(self.params, t0, self.watchdog, self.values["u_max"],
                                         on_trip=self._on_trip, on_command=self._on_taken)
        self._wall_start = start = time.monotonic()
        last = [start]
        # Sleep until spin_time before t_k, then stay on the CPU: the last substep's commands
        # taken (those up to t_k - h), the period ended and the state measured, spin to t_k
        # and publish (see spinning.SPIN_TIME).
        spin = round(self.values["spin_time"] * 1e9)
        integrate_after = round(INTEGRATE_AFTER * T)
        k = 0
        while True:
            t_k = t0 + k * T
            self._due = t_k - spin  # the loop's schedule: back here by then, else a stall of its own
            while (left := self._due - time.time_ns()) > 0:
                self._wait(left, serve=False)  # commands are integrated as they come
            self.watchdog.alive(time.time_ns(), self._due)
            if k > 0:  # spin_time longer than a substep: commands for the last one still to come
                last_boundary = timed.boundary_ns(timed.substeps - 1)
                while time.time_ns() <= last_boundary:
                    self._hot.take()
            self._hot.take()  # what arrived since the wait (which may have timed out late)
            plant = timed.end_period() if k > 0 else timed.plant
            if self.samples is not None and k >= self.samples:
                while (left := t_k - time.time_ns()) > 0:
                    self._wait(left, serve=False)  # the last answers, as they come up to t_k
                self._hot.take()
                break
            if time.time_ns() - t_k > MAX_LAG_PERIODS * T and k + 1 != self.samples:
                # Overrun: drop this sample rather than publish a burst of stale ones
                # (the controller would answer only the newest); the plant goes on.
                self.counts["skipped"] += 1
                self._skipped.append(k)
                self._warn("overrun", lambda: f"overrun: {(time.time_ns() - t_k) * 1e-6:.1f} ms late at "
                                              f"sample {k}; skipping samples to catch up")
            else:
                self._lateness.append((self._publish(plant, k, t_k, spin_until_ns=t_k) - t_k) * 1e-9)
            k += 1
            self._steps = k
            # Wait for the answer with the CPU free (its receive integrates the period), then
            # integrate ahead what is not yet: no answer, or one that applies later (delay).
            self._due = t_k + integrate_after
            while self._answered < k - 1 and (left := self._due - time.time_ns()) > 0:
                self._wait(left, serve=False)
            self.watchdog.alive(time.time_ns(), self._due)
            timed.integrate()
            self._hot.serve()  # the executor's turn, the answer in: the next state 0.4 ms away or more
            self._progress(k, start, last)

    # -- diagnostics -------------------------------------------------------------------
    def _report(self) -> Report:
        """/diagnostics: ERROR while the watchdog holds the safe state (commands stopped)
        or with more than one publisher on /actuator/command; WARN on a trip, a rejected,
        early, late or missing command or a skipped sample in the last second."""
        c, wd = self.counts, self.watchdog
        u, in_force = (self._timed.u, self._timed.in_force) if self._timed is not None else (self._u, -1)
        totals = {**c, "published": self._steps - c["skipped"], "applied": c["answered"] + c["late"],
                  "watchdog_trips": wd.trips, "own_stalls": wd.stalls}
        d = self._window.delta(totals)
        latency, self._window_latency = self._window_latency, []
        publishers = self.command_pubs.check()
        values = {"timing": self.timing, "rate_hz": self._window.rate(d["published"]),
                  **count_values(totals, d, ("published", "applied", "late", "missing", "rejected", "ahead",
                                             "ignored", "retracted", "held", "watchdog_trips", "own_stalls",
                                             "skipped")),
                  **percentile_values("command_latency", latency),
                  "safe_now": u == SAFE_COMMAND, "watchdog_tripped": wd.tripped,
                  "command_timeout_ms": wd.timeout_ns * 1e-6,
                  "last_trip_silence_ms": wd.silence_last * 1e3, "last_trip_stalled_ms": wd.stalled_last * 1e3,
                  "in_force_sample": in_force,
                  "command_publishers": ", ".join(publishers) or "none"}
        errors = [f"safe state: no command since sample {in_force} (watchdog, "
                  f"{wd.timeout_ns * 1e-6:g} ms)"] if wd.tripped else []
        if self.command_pubs.conflict:
            errors.append(self.command_pubs.describe())
        if errors:
            return Report(ERROR, "; ".join(errors), values)
        warn = [f"{d[name]} {text}" for name, text in (
            ("watchdog_trips", "watchdog trips"), ("rejected", "rejected"), ("ahead", "ahead"),
            ("late", "late"), ("missing", "missing"), ("skipped", "skipped samples"),
            ("own_stalls", "stalls of its own"), ("held", "retractions held")) if d[name]]
        if warn:
            return Report(WARN, f"last second: {', '.join(warn)}", values)
        state = f"running ({self.timing})" if self._steps else "waiting for the graph"
        return Report(OK, state, values)

    def summary(self) -> str | None:
        """The counts of the run, one line (None before sample 0)."""
        n = self._steps
        if n == 0:
            return None
        wall = (self._wall_end or time.monotonic()) - self._wall_start
        c = self.counts
        if self.timing == "lockstep":
            return (
                f"summary: {n} samples ({n * self.params.sampling_period:.3f} s simulated) in {wall:.2f} s "
                f"wall, {n / wall:.0f} samples/s; commands answered {c['answered']}, missing {c['missing']}, "
                f"ignored {c['ignored']}, ahead {c['ahead']}, rejected {c['rejected']}")
        published = n - c["skipped"]
        missing = published - c["answered"] - c["late"]  # the counted ones and those after the last command
        return (
            f"summary: {n} samples in {wall:.2f} s wall, {c['skipped']} skipped (overruns); of the {published} "
            f"published, commands answered in period {c['answered']} "
            f"({100.0 * c['answered'] / max(published, 1):.2f} %), late {c['late']}, missing {missing}, "
            f"retracted {c['retracted']}, held {c['held']}, ignored {c['ignored']}, ahead {c['ahead']}, "
            f"rejected {c['rejected']}; "
            f"{self.watchdog.describe()}; command latency {format_percentiles(self._latency)}; "
            f"state publication lateness {format_percentiles(self._lateness)}")


def main(args=None):
    exit_on_help(NODE_NAME, __doc__, SPECS, args)
    sys.exit(run_node(NODE_NAME, PlantSimulator, {GraphTimeout: 1}, args))


if __name__ == "__main__":
    main()
