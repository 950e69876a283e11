# SPDX-License-Identifier: Apache-2.0
"""``reference``: the Figure 2 task, published ahead of time on ``/reference``.

Each ``hosm_ros_msgs/Reference`` is stamped with the instant it is for,
``stamp = start + k T`` (``sample`` = k), and published ``lookahead`` seconds
before that instant, so that the controller finds the sample for each state
waiting (it matches stamps). The values are those of
:class:`hosm_ros.core.trajectory.Trajectory` at trajectory time
``(k - d) T``, with d = ``start_delay`` / T samples: for the first d samples
the initial rest (the controller holds the start position), then the task,
then the final rest for as long as the node runs.

Timing
    lock-step (``use_sim_time``)
        start = sim time 0, the instant of the simulator's sample 0, so that
        sample k's stamp equals state k's stamp to the nanosecond and its time
        is ``k * T`` as in ``hosm-sim``. Samples 0 .. lookahead go out at once;
        the newest ``/actuator/state`` sample k then brings the samples up to k +
        lookahead, looked at after a pause of :data:`LOCKSTEP_PAUSE` of wall time
        (a wake-up per state took a quarter of a core at 1.2 kHz; 5 ms hold the
        look-ahead of 50 samples up to a loop of 10 kHz, and a faster loop is only
        held back: the controller waits for its reference, the simulator for the
        controller). (The states, not ``/clock``: the simulator waits for this
        node's state subscription before sample 0, and a reliable publisher
        delivers to every subscription it matched; a ``/clock`` subscription
        discovered late would miss ticks, and the loop would wait for a
        reference that never comes.)
    real time
        start = the node's start (with ``wait_for_subscribers``: the moment that many
        subscriptions are there, or the first state, whichever comes first), rounded
        down to the T grid of the system clock
        (the simulator uses the same grid, so stamps match exactly); the samples up
        to now + lookahead go out every ``PUBLISH_PERIOD``, half a period off the
        grid (when the controller is between two states): the initial
        rest until the first ``/actuator/state`` sample arrives (the loop runs; the
        subscription is then dropped), then the task from ``start_delay`` after
        the later of this node's start, the plant's sample 0 (the first
        sample's stamp less ``sample`` periods, so a node that saw the stream
        late, discovery being slow, still starts on time) and, with
        ``wait_for_subscribers``, the first sample not yet published once
        ``/reference`` has that many subscriptions (never before what was already
        published: what is published stays; while it waits, ``/diagnostics`` says so,
        WARN: a subscriber that never comes holds the rest for good). The
        controller so has a reference, holding the start position, from the
        simulator's first sample; and on the hardware path, where the driver
        publishes states as soon as the board sends, the task does not start before
        the controller has subscribed (as it begins to configure: the task's
        ``rest_initial`` covers the rest of its start): a controller
        slow to start, on a busy machine, found the carriage already on its way
        (31-207 mm of error in 5 of 16 launches of ``driver:=hardware daq:=fake``,
        2026-12-24, before this rule; 0 of 4 beside two busy processes after it).

In real time the node takes the real-time settings (``realtime_priority``,
``cpu_affinity``, ``lock_memory``, ``nice``, :data:`~hosm_ros.nodes.spinning.REALTIME_SPECS`):
``config/realtime.yaml`` puts it on ``SCHED_FIFO`` below the loop's nodes, so that
normal-priority work cannot hold back the samples the controller needs and the
loop's threads always preempt it.

``/diagnostics`` once a second (status ``reference: trajectory``): samples
published, how far ahead the newest went out (WARN below ``LATE_AHEAD``, 10 ms,
in real time), where the task is.

The ``/reference`` QoS keeps the last 200 samples for late subscribers
(transient local), so the look-ahead must stay below that.
"""

from __future__ import annotations

import sys
import time

from hosm_ros_msgs.msg import ActuatorState, Reference
from rclpy.node import Node

from hosm_ros import qos
from hosm_ros.core.errors import ParameterError
from hosm_ros.core.trajectory import STROKE_MAX, STROKE_MIN, Trajectory, TrajectoryParams
from hosm_ros.diagnostics import OK, WARN, Diagnostics, Report, Window
from hosm_ros.nodes.spinning import (REALTIME_SPECS, SERVICE_PERIOD, HotSubscriptions, apply_realtime,
                                     check_realtime, run_node)
from hosm_ros.ros_params import ParamSpec, declare, exit_on_help, format_values, unknown_overrides

NODE_NAME = "reference"
# s, real time: the loop publishes the look-ahead this often, in bursts of 5 at 1 kHz. The
# controller takes a burst in one go (~15 us a sample); bursts of 20 (20 ms) held the
# answer to a state arriving meanwhile by ~0.3 ms, every 20 ms.
PUBLISH_PERIOD = 0.005
LOCKSTEP_PAUSE = PUBLISH_PERIOD  # s, wall: lock-step, the pause after each state handled
LOOKAHEAD_SHARE = 0.75  # the look-ahead may use this share of the /reference queue
# s: real time, the newest sample published less than this ahead of now is a WARN (the
# loop is late by that much; the controller needs the sample before its state)
LATE_AHEAD = 0.01

_D = TrajectoryParams()
SPECS = [
    ParamSpec("y_low", float, _D.y_low, "m", "lower rest position (0 = mid-stroke)", min=STROKE_MIN,
              max=STROKE_MAX),
    ParamSpec("y_high", float, _D.y_high, "m", "upper rest position", min=STROKE_MIN, max=STROKE_MAX),
    ParamSpec("v_max", float, _D.v_max, "m/s", "velocity limit of the moves", min=1e-6, max=100.0),
    ParamSpec("a_max", float, _D.a_max, "m/s^2", "acceleration limit of the moves", min=1e-6, max=1e4),
    ParamSpec("rest_initial", float, _D.rest_initial, "s", "rest at y_low before the first move",
              min=0.0, max=1e5),
    ParamSpec("rest_middle", float, _D.rest_middle, "s", "rest at y_high between up and down moves",
              min=0.0, max=1e5),
    ParamSpec("rest_final", float, _D.rest_final, "s", "rest at y_low after each down move",
              min=0.0, max=1e5),
    ParamSpec("cycles", int, _D.cycles, "", "number of up-rest-down-rest cycles", min=1, max=1_000_000),
    ParamSpec("p_center", float, _D.p_center, "Pa", "chamber-P pressure reference at rest, absolute "
              "(MIMO)", min=1e5, max=7e5),
    ParamSpec("kappa", float, _D.kappa, "", "share of the nominal force m a + b v given to chamber P "
              "(MIMO pressure reference)", min=-10.0, max=10.0),
    ParamSpec("sampling_period", float, 1e-3, "s", "period T of the reference samples (the "
              "simulator's)", min=1e-5, max=0.1),
    ParamSpec("lookahead", float, 0.05, "s", "how far ahead of its instant each sample is published",
              min=0.0, max=10.0),
    ParamSpec("start_delay", float, 0.0, "s", "initial rest before the task starts (rounded to "
              "whole periods)", min=0.0, max=1e5),
    ParamSpec("wait_for_subscribers", int, 0, "", "real time: publish nothing until /reference has this "
              "many subscriptions (the controller, the recorder), or the first state arrives (then the rest, "
              "and the task once they are there); 0 = at once", min=0, max=100),
    *REALTIME_SPECS,
]
_TRAJECTORY_FIELDS = ("y_low", "y_high", "v_max", "a_max", "rest_initial", "rest_middle", "rest_final",
                      "cycles", "p_center", "kappa")


class ReferenceNode(Node):
    """Publishes the reference samples ahead of the instants they are for."""

    def __init__(self, **node_options):
        """``node_options``: passed to ``Node`` (``context``, ``parameter_overrides``, ...), for tests."""
        super().__init__(NODE_NAME, **node_options)
        self.values = v = declare(self, SPECS)
        check_realtime(v)  # applied later (run), checked now, whatever the timing
        self.trajectory = Trajectory(TrajectoryParams(**{n: v[n] for n in _TRAJECTORY_FIELDS}))
        self.period = v["sampling_period"]
        self.period_ns = round(self.period * 1e9)
        self.lookahead_ns = round(v["lookahead"] * 1e9)
        self.lockstep = bool(self.get_parameter("use_sim_time").value)
        ahead = self.lookahead_ns // self.period_ns
        limit = int(qos.REFERENCE.depth * LOOKAHEAD_SHARE)
        if ahead > limit:
            raise ParameterError("lookahead", f"{v['lookahead']:g} s is {ahead} samples at sampling_period = "
                                              f"{self.period:g} s; at most {limit} fit the /reference queue")
        least = LATE_AHEAD + 2 * PUBLISH_PERIOD  # between bursts on time, never a "publishing late"
        if not self.lockstep and v["lookahead"] < least:
            raise ParameterError("lookahead", f"must be >= {least:g} s in real time (the samples go out every "
                                              f"{PUBLISH_PERIOD:g} s, and one less than {LATE_AHEAD:g} s ahead "
                                              f"is a warning), got {v['lookahead']:g} s")
        self._delay_samples = round(v["start_delay"] / self.period)
        self.delay: int | None = self._delay_samples  # sample at which the task starts

        log = self.get_logger()
        log.info(f"parameters: {format_values(v, SPECS)}")
        log.info(f"task of {self.trajectory.duration:.3f} s after {self._delay_samples} sample(s) of rest; "
                 f"{'lock-step: start at sim time 0' if self.lockstep else 'real time: start once connected'}")
        for name in unknown_overrides(self, SPECS):
            log.warn(f"parameter '{name}' is not a parameter of {NODE_NAME}; ignored")

        # Endpoints last: once they are in the graph, the node is ready.
        self._window = Window()
        self.diagnostics = Diagnostics(self, "trajectory", self._report)
        self.reference_pub = self.create_publisher(Reference, "reference", qos.REFERENCE)
        self._msg = Reference()
        self._start_ns: int | None = None
        self._next = 0  # next sample index to publish
        self._k_zero: int | None = None  # real time: the plant's sample 0, while the task waits for subscribers
        self._hot: HotSubscriptions | None = None
        if self.lockstep:
            self._start(0)
            self._publish_until(0)
            self._state_sub = self.create_subscription(ActuatorState, "actuator/state", self._on_lockstep_state,
                                                       qos.STATE_LATEST)
        else:
            self.delay = None  # the task waits for the first state sample
            self._wait_for = v["wait_for_subscribers"]
            if not self._wait_for:
                self._start_now()
            # Only until the first sample (then destroyed): when the loop really runs.
            self._state_sub = self.create_subscription(ActuatorState, "actuator/state", self._on_first_state,
                                                       qos.STATE_LATEST)

    def _start(self, start_ns: int) -> None:
        self._start_ns = start_ns
        self._next = 0

    def _publish_until(self, now_ns: int) -> None:
        """Publish every sample whose instant is at most ``now_ns`` + lookahead."""
        last = (now_ns + self.lookahead_ns - self._start_ns) // self.period_ns
        m = self._msg
        T = self.period
        while self._next <= last:
            k = self._next
            r = self.trajectory.sample((k - self.delay) * T if self.delay is not None else -T)
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(self._start_ns + k * self.period_ns,
                                                                1_000_000_000)
            m.sample = k
            m.position, m.velocity, m.acceleration, m.jerk = r.position, r.velocity, r.acceleration, r.jerk
            m.pressure_p, m.pressure_p_rate = r.pressure_p, r.pressure_p_rate
            self.reference_pub.publish(m)
            self._next = k + 1

    # -- lock-step -------------------------------------------------------------------
    def _on_lockstep_state(self, msg: ActuatorState) -> None:
        self._publish_until(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)

    # -- real time -------------------------------------------------------------------
    def _start_now(self, why: str = "") -> None:
        """Real time: the samples start now (on the T grid of the system clock); ``why``, if
        given, is logged."""
        self._start(time.time_ns() // self.period_ns * self.period_ns)
        if why:
            self.get_logger().info(f"publishing from now: {why}")

    def _on_first_state(self, msg: ActuatorState) -> None:
        if self.delay is not None:
            return
        if self._start_ns is None:  # still waiting for subscribers: the loop runs without them
            self._start_now(f"state sample {msg.sample} arrived with {self.reference_pub.get_subscription_count()} "
                            f"of {self._wait_for} subscription(s) on /reference")
        # The loop runs: the task starts start_delay after the later of this node's start
        # and the plant's sample 0 (this sample's stamp less `sample` periods: the same
        # instant however late this node saw the stream), and after the initial-rest
        # samples already published.
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        k_zero = max((stamp - msg.sample * self.period_ns - self._start_ns) // self.period_ns, 0)
        self.destroy_subscription(self._state_sub)
        self._state_sub = None
        count = self.reference_pub.get_subscription_count()
        if count < self._wait_for:  # the rest goes on until they are there (_publish_due)
            self._k_zero = k_zero
            self.get_logger().info(f"first state sample {msg.sample}: the task waits for {self._wait_for} "
                                   f"subscription(s) on /reference ({count} so far)")
            return
        self._begin_task(k_zero, f"first state sample {msg.sample}: ",
                         "the later of this node's start and the plant's sample 0")

    def _begin_task(self, k_from: int, head: str, what: str) -> None:
        """The task from ``start_delay`` after reference sample ``k_from`` (``what`` it is),
        or after what was already published; logged after ``head``."""
        self.delay = max(k_from + self._delay_samples, self._next)
        late = "" if self.delay == k_from + self._delay_samples else " (late: after what was already published)"
        self.get_logger().info(f"{head}the task starts at reference sample {self.delay}, "
                               f"{(self.delay - k_from) * self.period:.3f} s after {what}{late}")

    @property
    def _task_waits(self) -> bool:
        """Real time: the loop runs (a state came), and the task waits for the subscribers."""
        return self._k_zero is not None and self.delay is None

    def _publish_due(self) -> None:
        if self._start_ns is None:
            # Until every subscription is there, publish nothing: a subscription matched
            # later would get only the last qos.REFERENCE.depth samples and count the
            # earlier ones lost (the recorder's "lost (QoS)").
            count = self.reference_pub.get_subscription_count()
            if count < self._wait_for:
                return
            self._start_now(f"{count} subscription(s) on /reference")
        if self._task_waits:
            count = self.reference_pub.get_subscription_count()
            if count >= self._wait_for:  # from the first sample they can still get in time
                self._begin_task(max(self._k_zero, self._next), f"{count} subscription(s) on /reference: ",
                                 "the later of the plant's sample 0 and the first sample not yet published")
        self._publish_until(time.time_ns())

    # -- diagnostics -----------------------------------------------------------------
    def _report(self) -> Report:
        """/diagnostics: how far ahead the newest sample went out (WARN below
        LATE_AHEAD in real time: the controller may soon find no reference in time),
        the samples published, where the task is."""
        d = self._window.delta({"published": self._next})
        ahead_ms = float("nan")
        if self._next > 0 and not self.lockstep and self._start_ns is not None:
            ahead_ms = ((self._start_ns + (self._next - 1) * self.period_ns) - time.time_ns()) * 1e-6
        task = ("waiting for subscribers on /reference" if self._start_ns is None
                else "the loop runs; the task waits for subscribers on /reference" if self._task_waits
                else "waiting for the first state sample" if self.delay is None
                else f"task from reference sample {self.delay}")
        values = {"samples_published": self._next, "rate_hz": self._window.rate(d["published"]),
                  "lookahead_ms": self.lookahead_ns * 1e-6, "ahead_ms": ahead_ms,
                  "task_duration_s": self.trajectory.duration, "task": task}
        if self._task_waits:  # no end unless they come: say so
            return Report(WARN, f"the loop runs, and the task waits for {self._wait_for} subscription(s) on "
                                f"/reference ({self.reference_pub.get_subscription_count()} so far)", values)
        if not self.lockstep and self._start_ns is not None and ahead_ms < LATE_AHEAD * 1e3:
            return Report(WARN, f"publishing late: the newest sample is {ahead_ms:.1f} ms ahead "
                                f"(look-ahead {self.lookahead_ns * 1e-6:g} ms)", values)
        return Report(OK, task, values)

    # -- spinning --------------------------------------------------------------------
    def run(self, executor) -> None:
        """Until shutdown. Lock-step: the state subscription waited on alone (see
        :mod:`hosm_ros.nodes.spinning`; the TimeSource's ``/clock``, with the rest, at
        the executor's turns), then a pause of :data:`LOCKSTEP_PAUSE`. Real time:
        :meth:`_run_realtime`."""
        if not self.lockstep:
            self._run_realtime(executor)
            return
        self._hot = HotSubscriptions(self, [self._state_sub], executor)
        while True:
            self._hot.spin_once(round(SERVICE_PERIOD * 1e9))
            time.sleep(LOCKSTEP_PAUSE)

    def _run_realtime(self, executor) -> None:
        """Publish every ``PUBLISH_PERIOD``, half a sampling period off the T grid (the
        controller has answered its state by then and waits for the next), waiting
        meanwhile on the state subscription alone until the first state (then on
        nothing but SIGINT); the executor serves the rest (diagnostics, parameters).
        An executor timer costs ~0.45 ms of Python a turn: 9 % of a core at 200 Hz."""
        T, P = self.period_ns, round(PUBLISH_PERIOD * 1e9)
        phase = T // 2
        apply_realtime(self, self.values)
        self._hot = HotSubscriptions(self, [self._state_sub], executor)
        while True:
            due = (time.time_ns() - phase) // P * P + P + phase
            while (left := due - time.time_ns()) > 0:
                self._hot.spin_once(left)
                if self._state_sub is None and self._hot.subscriptions:  # the first state came
                    self._hot.destroy()
                    self._hot = HotSubscriptions(self, [], executor)
            self._publish_due()

    def destroy_node(self):
        if self._hot is not None:
            self._hot.destroy()
        return super().destroy_node()


def main(args=None):
    exit_on_help(NODE_NAME, __doc__, SPECS, args)
    sys.exit(run_node(NODE_NAME, ReferenceNode, args=args))


if __name__ == "__main__":
    main()
