# SPDX-License-Identifier: Apache-2.0
"""``controller``: the higher-order sliding mode controller of Laghrouche et al. (2006).

For each ``hosm_ros_msgs/ActuatorState`` on ``/actuator/state`` it publishes the
``hosm_ros_msgs/ValveCommand`` answering it on ``/actuator/command`` (same
``sample``, same stamp) and a ``hosm_ros_msgs/ControllerStatus`` on
``/controller/status``. The control law is
:class:`hosm_ros.core.control.SlidingModeController`: SISO, eqs (31)-(32), or
MIMO, eqs (34)-(42), with the switching-surface gains of a table (eqs 14-22).

Reference matching
    ``hosm_ros_msgs/Reference`` samples arrive ahead of time on ``/reference``; the
    controller keeps the recent ones keyed by stamp (ns) and answers state k with
    the sample whose stamp equals the state's, else the nearest within T/2.
    With none: in lock-step (``use_sim_time``) the answer is deferred until that
    reference arrives, which keeps the run deterministic (the simulator waits);
    in real time the safe command goes out at once.

Safe command
    u_P = u_N = 0 V (both valves closed: the air is held and the load stays put),
    with status phase ``PHASE_FAULT``, whenever there is no reference, a state or
    reference value is not finite, or the law returns a non-finite voltage. No
    NaN ever becomes a command.

Clock of the control law
    t = time since the first state answered, from the stamps, split as n T + r
    (n whole periods, r the remaining ns): on the sampling grid it is exactly
    ``n * T``, the instant ``hosm-sim`` gives the law, so a lock-step graph
    reproduces the off-line loop to the last bit.
"""

from __future__ import annotations

import math
import sys
import time
from bisect import bisect_left, insort

from hosm_ros_msgs.msg import ActuatorState, ControllerStatus, Reference, ValveCommand
from rclpy.node import Node

from hosm_ros import qos
from hosm_ros.core.control import PHASE_FAULT, ControllerParams, SlidingModeController
from hosm_ros.core.errors import HosmError, ParameterError
from hosm_ros.core.gains import load_gain_table
from hosm_ros.core.nominal import fit_nominal_model
from hosm_ros.core.plant import PlantParams
from hosm_ros.nodes.spinning import HotSubscriptions, LoopLogger, apply_realtime_priority, run_node
from hosm_ros.paths import config_file
from hosm_ros.ros_params import ParamSpec, declare, format_values, unknown_overrides

NODE_NAME = "controller"
MODES = {"siso": ControllerStatus.MODE_SISO, "mimo": ControllerStatus.MODE_MIMO}
REFERENCE_KEEP = 1000  # reference samples kept at most (the look-ahead is ~50)
LOG_PERIOD = 1.0  # s, throttle of the 1 kHz loop's warnings
SAFE_COMMAND = (0.0, 0.0)  # V: both valves closed

_D = ControllerParams()
SPECS = [
    ParamSpec("mode", str, _D.mode, "", "siso: 3rd-order sliding mode on position, u_N = -u_P "
              "(eqs 31-32); mimo: 3-1 sliding mode on position and chamber-P pressure (eqs 34-42)",
              choices=tuple(MODES)),
    ParamSpec("gains_file", str, "gains_default.csv", "", "switching-surface gain table (eqs 14-22): "
              "a path, or a file name in hosm_ros' config/ (gains_default.csv, gains_paper.csv)"),
    ParamSpec("alpha", float, _D.alpha, "m/s^3", "SISO switching gain, eq (32)", min=1e-6, max=1e9),
    ParamSpec("alpha_1", float, _D.alpha_1, "m/s^3", "MIMO position switching gain, eq (41)",
              min=1e-6, max=1e9),
    ParamSpec("alpha_2", float, _D.alpha_2, "Pa/s", "MIMO pressure switching gain, eq (41)",
              min=1e-6, max=1e12),
    ParamSpec("sampling_period", float, _D.sampling_period, "s", "control period T the gain table "
              "is checked against", min=1e-5, max=0.1),
    ParamSpec("u_max", float, _D.u_max, "V", "input limit, +-u_max", min=0.1, max=100.0),
    ParamSpec("acceleration_source", str, _D.acceleration_source, "", "sigma_ddot's acceleration: "
              "derivative of the measured velocity, or that derivative low-pass filtered",
              choices=("derivative", "filtered")),
    ParamSpec("acceleration_cutoff", float, _D.acceleration_cutoff, "Hz", "cut-off of the 'filtered' "
              "acceleration", min=1e-3, max=1e6),
    ParamSpec("disturbance_ratio", float, _D.disturbance_ratio, "", "|disturbance| / alpha assumed "
              "when checking that the sampled relay holds the table", min=0.0, max=0.999),
    ParamSpec("realtime_priority", int, 0, "", "SCHED_FIFO priority of the node's threads when not on "
              "sim time (0: normal scheduling; needs root or CAP_SYS_NICE)", min=0, max=98, read_only=True),
    ParamSpec("force_table", bool, _D.force_table, "", "accept a gain table the sampled loop cannot "
              "hold at sampling_period (logs a warning instead of exiting)"),
]
_CORE_FIELDS = ("mode", "alpha", "alpha_1", "alpha_2", "sampling_period", "u_max", "acceleration_source",
                "acceleration_cutoff", "disturbance_ratio", "force_table")


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class Controller(Node):
    """Answers each state sample with a valve command and a status."""

    def __init__(self, **node_options):
        """``node_options``: passed to ``Node`` (``context``, ``parameter_overrides``, ...), for tests."""
        super().__init__(NODE_NAME, **node_options)
        self.values = v = declare(self, SPECS)
        path = config_file(v["gains_file"])
        if not path.is_file():
            raise ParameterError("gains_file", f"no such gain table: {str(path)!r}")
        table = load_gain_table(path)
        self.params = ControllerParams(**{name: v[name] for name in _CORE_FIELDS})
        self.core = SlidingModeController(self.params, fit_nominal_model(PlantParams()), table)
        self.period_ns = round(self.params.sampling_period * 1e9)
        self.lockstep = bool(self.get_parameter("use_sim_time").value)

        self._refs: dict[int, Reference] = {}
        self._ref_stamps: list[int] = []  # sorted keys of _refs
        self._pending: ActuatorState | None = None  # lock-step: a state waiting for its reference
        self._origin_ns: int | None = None
        self._last_sample: int | None = None
        self.counts = {"answered": 0, "safe": 0, "deferred": 0, "missed_states": 0}
        self._loop_log = LoopLogger(self.get_logger(), LOG_PERIOD)
        self._hot: HotSubscriptions | None = None
        self._command = ValveCommand()
        self._status = ControllerStatus()
        self._status.mode = MODES[self.params.mode]

        log = self.get_logger()
        log.info(f"parameters: {format_values(v, SPECS)}")
        log.info(f"gain table {path}: t_F = {table.t_F:g} s, epsilon = {table.epsilon:g} s; "
                 f"{'lock-step (deferring until the reference arrives)' if self.lockstep else 'real time'}")
        if self.core.warning:
            log.warn(f"force_table: {self.core.warning}")
        for name in unknown_overrides(self, SPECS):
            log.warn(f"parameter '{name}' is not a parameter of {NODE_NAME}; ignored")

        # Endpoints last: once they are in the graph, the node is ready.
        self.command_pub = self.create_publisher(ValveCommand, "actuator/command", qos.COMMAND)
        self.status_pub = self.create_publisher(ControllerStatus, "controller/status", qos.STATUS)
        self.state_sub = self.create_subscription(ActuatorState, "actuator/state", self._on_state,
                                                  qos.STATE_LATEST)
        self.reference_sub = self.create_subscription(Reference, "reference", self._on_reference,
                                                      qos.REFERENCE)

    def _warn(self, key: str, text) -> None:
        """A warning from the 1 kHz loop: at most one per LOG_PERIOD s and key, cheaply
        (``text`` may be a callable: a suppressed message is not even formatted)."""
        self._loop_log.warn(key, text)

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
        if pending is not None and self._match(_ns(pending.header.stamp)) is not None:
            self._pending = None
            self._answer(pending, time.perf_counter())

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
        start = time.perf_counter()
        if self._last_sample is not None and msg.sample > self._last_sample + 1:
            self.counts["missed_states"] += msg.sample - self._last_sample - 1
            if not self.lockstep:
                gap, sample = msg.sample - self._last_sample - 1, msg.sample
                self._warn("missed", lambda: f"missed {gap} state sample(s) before {sample}")
        self._last_sample = msg.sample
        if self.lockstep and self._match(_ns(msg.header.stamp)) is None:
            self._pending = msg  # answered when its reference arrives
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
        stamp_ns = _ns(state.header.stamp)
        ref = self._match(stamp_ns)
        out = None
        if ref is None:
            reason = "no reference for this instant"
        elif not _finite(state.position, state.velocity, state.pressure_p, state.pressure_n):
            reason = "non-finite state"
        elif not _finite(ref.position, ref.velocity, ref.acceleration, ref.jerk, ref.pressure_p,
                         ref.pressure_p_rate):
            reason = "non-finite reference"
        else:
            out = self.core.update(self._law_time(stamp_ns), state, ref)
            reason = None if _finite(out.u_p, out.u_n) else "non-finite control"
        self._drop_before(stamp_ns - self.period_ns)

        c = self._command
        c.header.stamp = state.header.stamp
        c.sample = state.sample
        s = self._status
        s.header.stamp = state.header.stamp
        s.sample = state.sample
        if reason is None:
            c.u_p, c.u_n = out.u_p, out.u_n
            s.phase = out.phase
            s.tau, s.sigma, s.sigma_dot, s.sigma_ddot = out.tau, out.sigma, out.sigma_dot, out.sigma_ddot
            s.lambda_1, s.lambda_2, s.surface, s.sigma_2 = out.lambda_1, out.lambda_2, out.surface, out.sigma_2
            s.u_p_unsaturated, s.u_n_unsaturated, s.saturated = (
                out.u_p_unsaturated, out.u_n_unsaturated, out.saturated)
            self.counts["answered"] += 1
        else:
            c.u_p, c.u_n = SAFE_COMMAND
            s.phase = PHASE_FAULT
            s.tau = s.sigma = s.sigma_dot = s.sigma_ddot = 0.0
            s.lambda_1 = s.lambda_2 = s.surface = s.sigma_2 = 0.0
            s.u_p_unsaturated, s.u_n_unsaturated = SAFE_COMMAND
            s.saturated = False
            self.counts["safe"] += 1
            self._warn("safe", lambda: f"safe command for sample {state.sample}: {reason}")
        self.command_pub.publish(c)
        s.compute_time = time.perf_counter() - start
        self.status_pub.publish(s)

    def run(self, executor) -> None:
        """Serve the subscriptions until shutdown: references, states and ``/clock``
        waited on alone (see :mod:`hosm_ros.nodes.spinning`), the rest by ``executor``."""
        hot = [self.reference_sub, self.state_sub] + [s for s in self.subscriptions if s.topic_name == "/clock"]
        self._hot = HotSubscriptions(self, hot, executor)
        priority = self.values["realtime_priority"]
        if priority and not self.lockstep:
            apply_realtime_priority(self, priority)
        self._hot.spin()

    def destroy_node(self):
        if self._hot is not None:
            self._hot.destroy()
        return super().destroy_node()

    def summary(self) -> str:
        c = self.counts
        return (f"summary: answered {c['answered']}, safe commands {c['safe']}, deferred {c['deferred']}, "
                f"missed state samples {c['missed_states']}")


def main(args=None):
    sys.exit(run_node(NODE_NAME, Controller, {HosmError: 2}, args))  # HosmError: a bad gain table


if __name__ == "__main__":
    main()
