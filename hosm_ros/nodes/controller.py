# SPDX-License-Identifier: Apache-2.0
"""``controller``: the higher-order sliding mode controller of Laghrouche et al. (2006).

For each ``hosm_ros_msgs/ActuatorState`` on ``/actuator/state`` it publishes the
``hosm_ros_msgs/ValveCommand`` answering it on ``/actuator/command`` (same
``sample``, same stamp) and a ``hosm_ros_msgs/ControllerStatus`` on
``/controller/status``. The control law is
:class:`hosm_ros.core.control.SlidingModeController`: SISO, eqs (31)-(32), or
MIMO, eqs (34)-(42), with the switching-surface gains of a table (eqs 14-22).

Lifecycle (managed node, the ros2_control model)
    Parameters are declared and checked at construction (a bad one: exit status 2,
    whatever ``autostart``). ``configure`` loads and checks the gain table and
    creates the command and status publishers (lifecycle publishers: nothing goes
    out unless ACTIVE); ``activate`` resets the algorithm (step (i), law clock
    origin at the next state answered, a new ``sample`` stream); ``deactivate``
    publishes one safe command answering the last state received (``FAULT_INACTIVE``)
    and stops answering; ``cleanup`` drops the publishers and the table. With
    ``autostart`` (default) the node configures and activates itself at
    construction, since no lifecycle manager is installed with the wheels.

Reference matching
    ``hosm_ros_msgs/Reference`` samples arrive ahead of time on ``/reference``; the
    controller keeps the recent ones keyed by stamp (ns) and answers state k with
    the sample whose stamp equals the state's, else the nearest within T/2. When a
    state and references are ready together the state is served first (its reference
    came a look-ahead earlier); if it finds none, the references already queued are
    taken and it is matched again, so that a backlog (a controller started into a
    running stream, a stall of its own longer than the look-ahead) costs one answer's
    delay, not a safe command. The loop also takes the backlog queued before it
    started (up to the ``qos.REFERENCE`` depth, 200) before its first state.
    With none: in lock-step (``use_sim_time``) the answer is deferred until that
    reference arrives, which keeps the run deterministic (the simulator waits), unless
    later references have come (then none will: a reference on another sampling
    period), when the safe command goes out at once, as it does in real time.

Safe command and faults
    u_P = u_N = 0 V (valves centred: the air is held and the load stays put), with
    status phase ``PHASE_FAULT`` and a ``FAULT_*`` code, instead of the law's output
    whenever the input is not usable: a state value not finite or outside its
    bounds (position within the stroke +- ``position_margin``, |velocity| <=
    ``velocity_max``, pressures in [``pressure_min``, ``pressure_max``]), a state
    ``sample`` not newer than the previous one (taken as the start of a new stream:
    the states counting up from it are valid again, so a restarted driver is
    followed after one fault; the same state again, same sample and stamp, is a
    duplicate: ignored and counted), no reference for the instant, a reference value not
    finite, a non-finite law output. The safe command answers that state's sample.
    No NaN and nothing beyond +-u_max ever becomes a command.

State watchdog (real time only)
    If the newest state arrived (wall clock) more than ``state_timeout`` ago, one
    safe command answering it goes out (same sample and stamp: the driver side
    applies a second, safe, command for the sample in force), status
    ``FAULT_NO_STATE``. The loop's wait ends at that deadline, so the trip comes
    within the wake-up latency of it. On sim time the wall time between states
    means nothing (the simulator waits for each command): the watchdog is off.

Recovery
    After any fault, the first valid state restarts the three-step algorithm in
    step (i) with the derivative and filter memory cleared (no acceleration is taken
    across the gap); the law clock keeps the reference timing (it comes from the
    stamps). The output is then the law's own, saturated at +-u_max.

Run-time parameters
    ``alpha``, ``alpha_1``, ``alpha_2`` (from the next sample), ``state_timeout``
    and the state bounds may be changed with ``set_parameters``; a value out of its
    range is refused with a reason naming the parameter and the range, and the old
    value is kept. All others are read-only while running.

Clock of the control law
    t = time since the first state answered, from the stamps, split as n T + r
    (n whole periods, r the remaining ns): on the sampling grid it is exactly
    ``n * T``, the instant ``hosm-sim`` gives the law, so a lock-step graph
    reproduces the off-line loop to the last bit.

``/diagnostics`` (once a second, ``"controller: loop"``)
    ERROR while faulted (the watchdog tripped and no valid state came since, or the
    last state or its reference was unusable) or while another node publishes on
    ``/actuator/command`` (named); WARN if the last second had safe commands,
    missed state samples or faults that recovered; OK otherwise, including
    *unconfigured* and *inactive*: a state a manager chose, not a fault (the driver
    side reports its own safe state), said in the message.
"""

from __future__ import annotations

import math
import sys
import time
from bisect import bisect_left, insort
from dataclasses import replace

from hosm_ros_msgs.msg import ActuatorState, ControllerStatus, Reference, ValveCommand
from rclpy.lifecycle import LifecycleNode

from hosm_ros import qos
from hosm_ros.core.control import (ACCELERATION_SOURCES, LAWS, PHASE_FAULT, SWITCHING_GAINS, ControllerParams,
                                   SlidingModeController)
from hosm_ros.core.errors import HosmError, ParameterError
from hosm_ros.core.gains import load_gain_table
from hosm_ros.core.nominal import fit_nominal_model
from hosm_ros.core.plant import PlantParams
from hosm_ros.core.trajectory import STROKE_MAX, STROKE_MIN
from hosm_ros.diagnostics import ERROR, OK, WARN, Diagnostics, PublisherCheck, Report, Window, percentile_values, worst
from hosm_ros.drivers.safety import SAFE_COMMAND  # the contract's safe command
from hosm_ros.nodes.managed import AUTOSTART, Transitions, autostart, release_state_machine, state_label
from hosm_ros.nodes.spinning import (
    SERVICE_PERIOD,
    HotSubscriptions,
    REALTIME_SPECS,
    LoopLogger,
    apply_realtime,
    check_realtime,
    freeze_startup_objects,
    run_node,
)
from hosm_ros.paths import config_file
from hosm_ros.ros_params import ParamSpec, declare, exit_on_help, format_values, unknown_overrides

NODE_NAME = "controller"
MODES = {"siso": ControllerStatus.MODE_SISO, "mimo": ControllerStatus.MODE_MIMO}
LAW_CODES = {"explicit": ControllerStatus.LAW_EXPLICIT, "implicit": ControllerStatus.LAW_IMPLICIT}
REFERENCE_KEEP = 1000  # reference samples kept at most (the look-ahead is ~50)
LOG_PERIOD = 1.0  # s, throttle of the 1 kHz loop's warnings
COMMAND_TOPIC = "actuator/command"
MIN_TIMEOUT_PERIODS = 2  # state_timeout >= this many sampling periods
SERVICE_PERIOD_NS = round(SERVICE_PERIOD * 1e9)

# ControllerStatus.FAULT_* -> the counter (and diagnostics key) of each kind.
FAULT_NAMES = {
    ControllerStatus.FAULT_NO_STATE: "no_state",
    ControllerStatus.FAULT_INVALID_STATE: "invalid_state",
    ControllerStatus.FAULT_SAMPLE_ORDER: "sample_order",
    ControllerStatus.FAULT_NO_REFERENCE: "no_reference",
    ControllerStatus.FAULT_INVALID_REFERENCE: "invalid_reference",
    ControllerStatus.FAULT_INVALID_OUTPUT: "invalid_output",
    ControllerStatus.FAULT_INACTIVE: "inactive",
}

_D = ControllerParams()
SPECS = [
    ParamSpec("mode", str, _D.mode, "", "siso: 3rd-order sliding mode on position, u_N = -u_P "
              "(eqs 31-32); mimo: 3-1 sliding mode on position and chamber-P pressure (eqs 34-42)",
              choices=tuple(MODES)),
    ParamSpec("gains_file", str, "gains_default.csv", "", "switching-surface gain table (eqs 14-22): "
              "a path, or a file name in hosm_ros' config/ (gains_default.csv, gains_paper.csv)"),
    ParamSpec("alpha", float, _D.alpha, "m/s^3", "SISO switching gain, eq (32)", min=1e-6, max=1e9,
              dynamic=True),
    ParamSpec("alpha_1", float, _D.alpha_1, "m/s^3", "MIMO position switching gain, eq (41)",
              min=1e-6, max=1e9, dynamic=True),
    ParamSpec("alpha_2", float, _D.alpha_2, "Pa/s", "MIMO pressure switching gain, eq (41)",
              min=1e-6, max=1e12, dynamic=True),
    ParamSpec("sampling_period", float, _D.sampling_period, "s", "control period T the gain table "
              "is checked against", min=1e-5, max=0.1),
    ParamSpec("u_max", float, _D.u_max, "V", "input limit, +-u_max", min=0.1, max=100.0),
    ParamSpec("law", str, _D.law, "", "discretization of the switching term: explicit (the paper's "
              "sign(S) at each sample) or implicit (the set-valued sign solved implicit_horizon ahead: "
              "the equivalent control on the surface instead of a relay)", choices=LAWS),
    ParamSpec("implicit_horizon", float, _D.implicit_horizon, "s", "h of the implicit law on the position "
              "surface (at least sampling_period; longer than the valves' lag plus the loop's delay)",
              min=1e-5, max=1.0),
    ParamSpec("pressure_horizon", float, _D.pressure_horizon, "s", "h_2 of the implicit law on the MIMO "
              "pressure surface (at least sampling_period)", min=1e-5, max=1.0),
    ParamSpec("acceleration_source", str, _D.acceleration_source, "", "sigma_ddot's acceleration: "
              "derivative of the measured velocity, that derivative low-pass filtered, Levant's robust "
              "exact differentiator of the velocity, or the force balance of the measured pressures "
              "corrected by an observer of the velocity (model)",
              choices=tuple(s for s in ACCELERATION_SOURCES if s != "truth")),
    ParamSpec("acceleration_cutoff", float, _D.acceleration_cutoff, "Hz", "cut-off of the 'filtered' "
              "acceleration", min=1e-3, max=1e6),
    ParamSpec("levant_lipschitz", float, _D.levant_lipschitz, "m/s^3", "Lipschitz constant L of the "
              "'levant' differentiator: a bound on |d(acceleration)/dt|", min=1e-3, max=1e9),
    ParamSpec("model_cutoff", float, _D.model_cutoff, "Hz", "'model' acceleration: bandwidth of the "
              "velocity observer that corrects the force balance (below it, the velocity's derivative)",
              min=1e-3, max=1e6),
    ParamSpec("disturbance_ratio", float, _D.disturbance_ratio, "", "|disturbance| / alpha assumed "
              "when checking that the sampled relay holds the table", min=0.0, max=0.999),
    ParamSpec("valve_bandwidth", float, _D.valve_bandwidth, "Hz", "the valves' bandwidth the check of the "
              "table assumes (second-order lag; 0: ideal valves, the paper's model)", min=0.0, max=1e5),
    ParamSpec("loop_delay", int, _D.loop_delay, "", "sampling periods of transport delay the check of the "
              "table assumes", min=0, max=100),
    *REALTIME_SPECS,  # applied off sim time
    ParamSpec("force_table", bool, _D.force_table, "", "accept a gain table the sampled loop cannot "
              "hold at sampling_period (logs a warning instead of exiting)"),
    ParamSpec("state_timeout", float, 0.005, "s", "state watchdog (real time only): no state for this "
              "long -> safe command, fault no_state; at least 2 sampling periods", min=1e-4, max=1.0,
              dynamic=True),
    ParamSpec("position_margin", float, 0.01, "m", "a state's position may exceed the stroke "
              f"[{STROKE_MIN:g}, {STROKE_MAX:g}] m by this much; beyond: invalid state", min=0.0, max=0.1,
              dynamic=True),
    ParamSpec("velocity_max", float, 3.0, "m/s", "largest valid |velocity| of a state", min=0.01,
              max=100.0, dynamic=True),
    ParamSpec("pressure_min", float, 0.5e5, "Pa", "smallest valid absolute chamber pressure of a state",
              min=0.0, max=1e7, dynamic=True),
    ParamSpec("pressure_max", float, 8.0e5, "Pa", "largest valid absolute chamber pressure of a state "
              "(above pressure_min)", min=0.0, max=1e7, dynamic=True),
    AUTOSTART,
]
_CORE_FIELDS = ("mode", "alpha", "alpha_1", "alpha_2", "sampling_period", "u_max", "law", "implicit_horizon",
                "pressure_horizon", "acceleration_source", "acceleration_cutoff", "levant_lipschitz", "model_cutoff",
                "disturbance_ratio", "valve_bandwidth", "loop_delay", "force_table")
_BOUNDS = ("state_timeout", "position_margin", "velocity_max", "pressure_min", "pressure_max")


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class StateBounds:
    """What a valid state is, and the watchdog's timeout, from the parameter values.

    Raises
    ------
    ParameterError
        ``state_timeout`` below :data:`MIN_TIMEOUT_PERIODS` sampling periods, or
        ``pressure_max`` not above ``pressure_min`` (the checks one range cannot say).
    """

    def __init__(self, values: dict, sampling_period: float):
        self.state_timeout = values["state_timeout"]
        shortest = MIN_TIMEOUT_PERIODS * sampling_period
        if self.state_timeout < shortest:
            raise ParameterError("state_timeout", f"must be in [{shortest:g}, 1] s ({MIN_TIMEOUT_PERIODS} "
                                 f"sampling periods or more), got {self.state_timeout!r}")
        margin = values["position_margin"]
        self.position = (STROKE_MIN - margin, STROKE_MAX + margin)
        self.velocity_max = values["velocity_max"]
        self.pressure = (values["pressure_min"], values["pressure_max"])
        if not self.pressure[0] < self.pressure[1]:
            raise ParameterError("pressure_max", f"must be above pressure_min = {self.pressure[0]:g} Pa, "
                                 f"got {self.pressure[1]!r}")

    def problem(self, s: ActuatorState) -> str | None:
        """Why ``s`` is not a valid state (NaN fails every comparison), or None."""
        lo, hi = self.position
        if not lo <= s.position <= hi:
            return f"position {s.position!r} m outside [{lo:g}, {hi:g}] m"
        if not abs(s.velocity) <= self.velocity_max:
            return f"velocity {s.velocity!r} m/s beyond +-{self.velocity_max:g} m/s"
        p_lo, p_hi = self.pressure
        for name, p in (("pressure_p", s.pressure_p), ("pressure_n", s.pressure_n)):
            if not p_lo <= p <= p_hi:
                return f"{name} {p!r} Pa outside [{p_lo:g}, {p_hi:g}] Pa"
        return None


class Controller(LifecycleNode):
    """Answers each state sample with a valve command and a status, while ACTIVE."""

    def __init__(self, **node_options):
        """``node_options``: passed to ``LifecycleNode`` (``context``, ``parameter_overrides``, ...), for tests.

        Raises
        ------
        ParameterError
            A parameter out of its range (whatever ``autostart``), or, with
            ``autostart``, a gain table that is missing or that the sampled loop
            cannot hold.
        """
        super().__init__(NODE_NAME, **node_options)
        self.values = v = declare(self, SPECS, self._on_change)
        check_realtime(v)  # applied later (run), checked now, whatever the timing
        self.params = ControllerParams(**{name: v[name] for name in _CORE_FIELDS})
        self.bounds = StateBounds(v, self.params.sampling_period)
        self.period_ns = round(self.params.sampling_period * 1e9)
        self.lockstep = bool(self.get_parameter("use_sim_time").value)
        self.watchdog_on = not self.lockstep
        self.core: SlidingModeController | None = None
        self.command_pub = self.status_pub = None
        self._transitions = Transitions()
        self._active = False

        self._refs: dict[int, Reference] = {}
        self._ref_stamps: list[int] = []  # sorted keys of _refs
        self._pending: ActuatorState | None = None  # lock-step: a state waiting for its reference
        self._origin_ns: int | None = None
        self._last_sample: int | None = None
        self._last_state: ActuatorState | None = None  # the newest state received while active
        self._arrival = 0.0  # s, time.monotonic() when _last_state arrived
        self._tripped = False  # the watchdog answered _last_state already
        self._trip_silence = math.nan  # s, since the last state at the watchdog's last trip
        self._fault = ControllerStatus.FAULT_NONE  # of the last command published
        self.counts = {"states": 0, "answered": 0, "safe": 0, "deferred": 0, "missed_states": 0,
                       "duplicates": 0, **{name: 0 for name in FAULT_NAMES.values()}}
        self._compute_times: list[float] = []  # s, since the last diagnostics report
        self._loop_log = LoopLogger(self.get_logger(), LOG_PERIOD)
        self._hot: HotSubscriptions | None = None
        self._command = ValveCommand()
        self._status = ControllerStatus()
        self._status.mode = MODES[self.params.mode]
        self._status.law = LAW_CODES[self.params.law]

        log = self.get_logger()
        log.info(f"parameters: {format_values(v, SPECS)}")
        log.info("lock-step (deferring until the reference arrives; state watchdog off: on sim time the "
                 "wall time between states means nothing)" if self.lockstep else
                 f"real time, state watchdog {self.bounds.state_timeout * 1e3:g} ms")
        for name in unknown_overrides(self, SPECS):
            log.warn(f"parameter '{name}' is not a parameter of {NODE_NAME}; ignored")

        self._window = Window()
        # Other publishers on the command topic than this node: a second controller, a foreign node.
        self._command_pubs = PublisherCheck(self, self.resolve_topic_name(COMMAND_TOPIC), exclude_self=True)
        self.diagnostics = Diagnostics(self, "loop", self._report)
        # Endpoints last: once they are in the graph, the node is ready. Before autostart: the
        # reference's transient-local history arrives while it configures (0.3 s or more) and
        # is taken before the first state (run). Made after autostart (91a57b8), they let a
        # controller started into a running stream get its first state before that history:
        # "no reference for this instant" (test_controller_faults, once in a full run).
        self.state_sub = self.create_subscription(ActuatorState, "actuator/state", self._on_state,
                                                  qos.STATE_LATEST)
        self.reference_sub = self.create_subscription(Reference, "reference", self._on_reference,
                                                      qos.REFERENCE)
        autostart(self, self._transitions)

    def _warn(self, key: str, text) -> None:
        """A warning from the 1 kHz loop: at most one per LOG_PERIOD s and key, cheaply
        (``text`` may be a callable: a suppressed message is not even formatted)."""
        self._loop_log.warn(key, text)

    # -- parameters at run time -----------------------------------------------------------
    def _on_change(self, changes: dict) -> None:
        """Apply accepted ``set_parameters`` values (each already within its range)."""
        bounds = {k: changes[k] for k in _BOUNDS if k in changes}
        if bounds:
            self.bounds = StateBounds({**self.values, **bounds}, self.params.sampling_period)
        gains = {k: changes[k] for k in SWITCHING_GAINS if k in changes}
        if gains:
            self.params = replace(self.params, **gains)
            if self.core is not None:
                self.core.set_switching_gains(**gains)
        self.get_logger().info(f"set: {format_values(changes, SPECS)}")

    # -- lifecycle ------------------------------------------------------------------------
    def on_configure(self, state):
        return self._transitions.run(self._configure)

    def _configure(self) -> None:
        path = config_file(self.values["gains_file"])
        if not path.is_file():
            raise ParameterError("gains_file", f"no such gain table: {str(path)!r}")
        table = load_gain_table(path)
        self.core = SlidingModeController(self.params, fit_nominal_model(PlantParams()), table)
        log = self.get_logger()
        log.info(f"gain table {path}: t_F = {table.t_F:g} s, epsilon = {table.epsilon:g} s")
        if self.core.warning:
            log.warn(f"force_table: {self.core.warning}")
        self.command_pub = self.create_lifecycle_publisher(ValveCommand, COMMAND_TOPIC, qos.COMMAND)
        self.status_pub = self.create_lifecycle_publisher(ControllerStatus, "controller/status", qos.STATUS)

    def on_activate(self, state):
        self.core.reset()
        self._origin_ns = self._last_sample = self._last_state = self._pending = None
        self._tripped = False
        self._fault = ControllerStatus.FAULT_NONE
        self._active = True
        self.get_logger().info("active: answering states")
        return super().on_activate(state)

    def on_deactivate(self, state):
        self._stop_answering()
        return super().on_deactivate(state)

    def on_shutdown(self, state):
        if self._active:
            self._stop_answering()
        return super().on_shutdown(state)

    def _stop_answering(self) -> None:
        """One safe command answering the last state received, then no more answers."""
        if self._last_state is not None:
            self._publish(self._last_state, None, ControllerStatus.FAULT_INACTIVE, time.perf_counter())
        self._active = False
        self._pending = None
        self.get_logger().info("inactive: safe command published, no more answers")

    def on_cleanup(self, state):
        self.destroy_lifecycle_publisher(self.command_pub)
        self.destroy_lifecycle_publisher(self.status_pub)
        self.command_pub = self.status_pub = self.core = None
        return super().on_cleanup(state)

    # -- references ------------------------------------------------------------------
    def _on_reference(self, msg: Reference) -> None:
        key = _ns(msg.header.stamp)
        if key not in self._refs:
            if not self._ref_stamps or key > self._ref_stamps[-1]:
                self._ref_stamps.append(key)
            else:
                insort(self._ref_stamps, key)
        self._refs[key] = msg
        if len(self._ref_stamps) > REFERENCE_KEEP:
            self._drop_before(self._ref_stamps[-REFERENCE_KEEP])
        pending = self._pending
        if pending is not None:
            stamp_ns = _ns(pending.header.stamp)
            if self._match(stamp_ns) is not None or self._reference_passed(pending, stamp_ns):
                self._pending = None
                self._answer(pending, time.perf_counter())

    def _reference_passed(self, state: ActuatorState, stamp_ns: int) -> bool:
        """Lock-step, no reference for ``state``: whether later ones came, so none will (the
        reference publishes in order); then it is answered at once (no reference: the safe
        command), not after the simulator's lock-step timeout."""
        if not (self._ref_stamps and self._ref_stamps[-1] > stamp_ns + self.period_ns // 2):
            return False
        period, sample = self.params.sampling_period, state.sample
        self._warn("reference_grid", lambda: f"no reference sample for state {sample}, later ones arrived: is "
                   f"the reference's sampling_period this controller's, {period:g} s?")
        return True

    def _match(self, stamp_ns: int) -> Reference | None:
        """The reference for ``stamp_ns``: same stamp, else the nearest within T/2."""
        ref = self._refs.get(stamp_ns)
        if ref is not None:
            return ref
        stamps = self._ref_stamps
        i = bisect_left(stamps, stamp_ns)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(stamps) and 2 * abs(stamps[j] - stamp_ns) <= self.period_ns:
                if best is None or abs(stamps[j] - stamp_ns) < abs(best - stamp_ns):
                    best = stamps[j]
        return None if best is None else self._refs[best]

    def _drop_before(self, stamp_ns: int) -> None:
        stamps = self._ref_stamps
        i = bisect_left(stamps, stamp_ns)
        for key in stamps[:i]:
            del self._refs[key]
        del stamps[:i]

    # -- states ----------------------------------------------------------------------
    def _on_state(self, msg: ActuatorState) -> None:
        if not self._active:
            return
        prev = self._last_state
        if prev is not None and msg.sample == prev.sample and msg.header.stamp == prev.header.stamp:
            # The same state again (a middleware duplicate): answered already. Taking it as a
            # new stream would retract the command in force for nothing.
            self.counts["duplicates"] += 1
            return
        start = time.perf_counter()
        self._arrival = time.monotonic()
        self._tripped = False
        self.counts["states"] += 1
        last, self._last_sample, self._last_state = self._last_sample, msg.sample, msg
        if last is not None and msg.sample <= last:
            # Backwards or repeated: a new stream starts here (a restarted driver's counter).
            self._pending = None
            self._publish(msg, None, ControllerStatus.FAULT_SAMPLE_ORDER, start)
            self._warn("order", lambda: f"state sample {msg.sample} after {last}: taken as a new stream")
            return
        if last is not None and msg.sample > last + 1:
            self.counts["missed_states"] += msg.sample - last - 1
            if not self.lockstep:
                gap, sample = msg.sample - last - 1, msg.sample
                self._warn("missed", lambda: f"missed {gap} state sample(s) before {sample}")
        stamp_ns = _ns(msg.header.stamp)
        if self.lockstep and self._match(stamp_ns) is None and not self._reference_passed(msg, stamp_ns):
            self._pending = msg  # answered when its reference arrives (or a later one does)
            self.counts["deferred"] += 1
            return
        self._answer(msg, start)

    def _law_time(self, stamp_ns: int) -> float:
        """s, the control law's time: n T + r for stamp = origin + n T + r ns."""
        if self._origin_ns is None:
            self._origin_ns = stamp_ns
        n, r = divmod(stamp_ns - self._origin_ns, self.period_ns)
        return n * self.params.sampling_period + r * 1e-9

    def _answer(self, state: ActuatorState, start: float) -> None:
        """The law's command for ``state``, or the safe one with the fault that prevents it."""
        stamp_ns = _ns(state.header.stamp)
        ref = self._match(stamp_ns)
        if ref is None and not self.lockstep and self._hot is not None and self._hot.take([self.reference_sub]):
            # A backlog the state was served before. (Real time only: there _answer runs in
            # the state's callback alone; in lock-step also in the reference's, which
            # defers states until their reference is in.)
            ref = self._match(stamp_ns)
        out = None
        fault = ControllerStatus.FAULT_NONE
        problem = self.bounds.problem(state)
        if problem is not None:
            fault = ControllerStatus.FAULT_INVALID_STATE
        elif ref is None:
            fault, problem = ControllerStatus.FAULT_NO_REFERENCE, "no reference for this instant"
        elif not _finite(ref.position, ref.velocity, ref.acceleration, ref.jerk, ref.pressure_p,
                         ref.pressure_p_rate):
            fault, problem = ControllerStatus.FAULT_INVALID_REFERENCE, "non-finite reference"
        else:
            if self._fault != ControllerStatus.FAULT_NONE:
                # Recovery: step (i) again, no derivative across the gap; the clock goes on.
                self.core.reset()
                previous = FAULT_NAMES[self._fault]
                self._loop_log.info("recovered", lambda: f"valid state {state.sample} after fault {previous}: "
                                    "reaching phase")
            out = self.core.update(self._law_time(stamp_ns), state, ref)
            if not _finite(out.u_p, out.u_n):
                out, fault, problem = None, ControllerStatus.FAULT_INVALID_OUTPUT, "non-finite control"
        self._publish(state, out, fault, start)
        self._drop_before(stamp_ns - self.period_ns)  # after the command: 7.5 us of its latency at p50
        if problem is not None:
            self._warn("safe", lambda: f"safe command for sample {state.sample}: {problem}")

    def _publish(self, state: ActuatorState, out, fault: int, start: float) -> None:
        """The command and status answering ``state``: the law's ``out``, or the safe
        command with ``fault`` (``out`` None). The command goes out first, the status
        is filled after it: the driver side waits for the one, only the recorder for the
        other (its fields took a third of the 40 us before the command's publish)."""
        c = self._command
        c.header.stamp = state.header.stamp
        c.sample = state.sample
        c.u_p, c.u_n = (out.u_p, out.u_n) if out is not None else SAFE_COMMAND
        self.command_pub.publish(c)
        compute_time = time.perf_counter() - start
        s = self._status
        s.header.stamp = state.header.stamp
        s.sample = state.sample
        s.fault = fault
        if out is not None:
            s.phase = out.phase
            s.tau, s.sigma, s.sigma_dot, s.sigma_ddot = out.tau, out.sigma, out.sigma_dot, out.sigma_ddot
            s.lambda_1, s.lambda_2, s.surface, s.sigma_2 = out.lambda_1, out.lambda_2, out.surface, out.sigma_2
            s.u_p_unsaturated, s.u_n_unsaturated, s.saturated = (
                out.u_p_unsaturated, out.u_n_unsaturated, out.saturated)
            self.counts["answered"] += 1
        else:
            s.phase = PHASE_FAULT
            s.tau = s.sigma = s.sigma_dot = s.sigma_ddot = 0.0
            s.lambda_1 = s.lambda_2 = s.surface = s.sigma_2 = 0.0
            s.u_p_unsaturated, s.u_n_unsaturated = SAFE_COMMAND
            s.saturated = False
            self.counts["safe"] += 1
            self.counts[FAULT_NAMES[fault]] += 1
        self._fault = fault
        s.compute_time = compute_time
        self._compute_times.append(compute_time)
        self.status_pub.publish(s)

    # -- the state watchdog ---------------------------------------------------------------
    def _armed(self) -> bool:
        return self.watchdog_on and self._active and self._last_state is not None and not self._tripped

    def _wait_ns(self) -> int:
        """How long the loop may wait for messages: until the watchdog's deadline, at
        most :data:`SERVICE_PERIOD` (the look at the executor's work)."""
        if not self._armed():
            return SERVICE_PERIOD_NS
        left = self._arrival + self.bounds.state_timeout - time.monotonic()
        return min(SERVICE_PERIOD_NS, max(0, math.ceil(left * 1e9)))

    def _watchdog(self) -> None:
        """No state for more than ``state_timeout``: one safe command answering the last one."""
        if not self._armed():
            return
        silence = time.monotonic() - self._arrival
        if silence > self.bounds.state_timeout:
            self._tripped = True
            self._trip_silence = silence
            self._publish(self._last_state, None, ControllerStatus.FAULT_NO_STATE, time.perf_counter())
            sample = self._last_state.sample
            self._warn("watchdog", lambda: f"no state for {silence * 1e3:.1f} ms after sample {sample}: "
                       "safe command")

    def run(self, executor) -> None:
        """Serve the subscriptions until shutdown: references and states waited on alone
        (see :mod:`hosm_ros.nodes.spinning`), each wait ending at the state watchdog's
        deadline; the rest (diagnostics, parameter and lifecycle services, and on sim
        time the TimeSource's ``/clock``, which the law does not read: its clock is the
        states' stamps) by ``executor``."""
        # In the loop the state first: a state and a burst of references ready together, the
        # state is answered first (its reference came a look-ahead earlier; if not, _answer
        # takes the queued ones; lock-step defers until it arrives).
        hot = [self.state_sub, self.reference_sub]
        self._hot = HotSubscriptions(self, hot, executor)
        if not self.lockstep:
            apply_realtime(self, self.values)
        freeze_startup_objects()
        # The references queued since the subscription was made (configure, the gain table,
        # apply_realtime's mlockall: up to the reference's transient-local history of
        # qos.REFERENCE depth), before any state. When the first state was served first, it
        # was answered without a reference, and taking them then held the loop 5-8 ms while
        # states flowed: on the hardware path, where the driver publishes before the
        # controller is up, the driver's watchdog tripped in 12 of 20 launches (2026-12-24,
        # e225a79). Taken now, they cost nothing the driver sees: its watchdog runs from
        # the first command.
        self._hot.take([self.reference_sub])
        while True:
            self._hot.spin_once(self._wait_ns())
            self._watchdog()

    # -- diagnostics -----------------------------------------------------------------------
    def _report(self) -> Report:
        now = time.monotonic()
        d = self._window.delta(self.counts)
        times, self._compute_times = self._compute_times, []
        lifecycle = state_label(self)
        foreign = self._command_pubs.check()
        c = self.counts
        values = {
            "lifecycle_state": lifecycle,
            "mode": self.params.mode,
            "fault": "none" if self._fault == ControllerStatus.FAULT_NONE else FAULT_NAMES[self._fault],
            "state_rate_hz": self._window.rate(d["states"]),
            "answered": c["answered"], "answered_last_second": d["answered"],
            "safe_commands": c["safe"], "safe_commands_last_second": d["safe"],
            "missed_states": c["missed_states"], "missed_states_last_second": d["missed_states"],
            **{f"faults_{name}": c[name] for name in FAULT_NAMES.values()},
            **percentile_values("compute_time", times),
            "since_last_state_ms": (now - self._arrival) * 1e3 if self._last_state is not None else -1.0,
            "watchdog": "on" if self.watchdog_on else "off (sim time)",
            "state_timeout_ms": self.bounds.state_timeout * 1e3,
            "last_trip_silence_ms": self._trip_silence * 1e3,
            "foreign_command_publishers": ", ".join(foreign),
        }
        problems: list[tuple[bytes, str]] = []
        if foreign:
            problems.append((ERROR, self._command_pubs.describe()))
        if lifecycle != "active":
            problems.append((OK, f"{lifecycle}: no commands"))
        elif self._fault != ControllerStatus.FAULT_NONE:
            problems.append((ERROR, f"faulted ({values['fault']}): safe command"))
        elif d["safe"] or d["missed_states"]:
            problems.append((WARN, f"last second: {d['safe']} safe commands, {d['missed_states']} missed "
                                   "state samples"))
        elif self._last_state is None:
            problems.append((OK, "active, waiting for the first state"))
        if not problems:
            problems.append((OK, "tracking"))
        level = worst(*(lvl for lvl, _ in problems))
        return Report(level, "; ".join(text for lvl, text in problems if lvl == level), values)

    def destroy_node(self):
        if self._hot is not None:
            self._hot.destroy()
        super().destroy_node()
        release_state_machine(self)

    def summary(self) -> str:
        c = self.counts
        faults = ", ".join(f"{name} {c[name]}" for name in FAULT_NAMES.values())
        return (f"summary: answered {c['answered']}, safe commands {c['safe']}, deferred {c['deferred']}, "
                f"missed state samples {c['missed_states']}; faults: {faults}")


def main(args=None):
    exit_on_help(NODE_NAME, __doc__, SPECS, args)
    sys.exit(run_node(NODE_NAME, Controller, {HosmError: 2}, args))  # HosmError: a bad gain table


if __name__ == "__main__":
    main()
