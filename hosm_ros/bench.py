"""``make bench``: the control law, the off-line loop, the recorder, the stack's floor and the graph.

1. **Core** (no ROS): the cost of one control step
   (:meth:`~hosm_ros.core.control.SlidingModeController.update` over the
   inputs of a recorded Figure 2 cycle, SISO and MIMO) against the 1 ms
   sampling period; one off-line run (:func:`~hosm_ros.core.closedloop.simulate`)
   as a multiple of real time; and the batch loop
   (:func:`~hosm_ros.core.batch.simulate_batch`) for a ladder of Table 1 draws,
   in seconds of plant simulated per second of wall time on one core, next to
   the scalar loop's. Then the **control law's figures**
   (:mod:`hosm_ros.control_bench`): the shipped law's chattering against the
   paper's at equal accuracy, the smallest epsilon held at 1 ms per law and
   acceleration source, and ``hosm-sweep`` over the extended Table 1 (``--draws``).
2. **Storage**: the recorder's writer at the graph's traffic, CPU per message and the
   data a ``kill -9`` can lose, with its chunking and with rosbag2's default chunk.
3. **Middleware**: in one process, a publish back to back and just after a 1 ms
   sleep (a VM's wake-up penalty), a zero-timeout ``rcl_wait`` and an empty take, a
   turn of the rclpy executor over a node's other entities and the peek that spares
   most turns: why the nodes spin before an instant, drain with takes and turn the
   executor only when it has work.
   **Floor**: a ping-pong at 1 kHz between two processes, with the graph's own
   message types, QoS and Fast DDS profile (``config/fastdds.xml``; ``ActuatorState``
   out, ``ValveCommand`` back): rate,
   losses and round-trip p50/p99/max, from the publish to the reply's reception by the
   middleware (``received_timestamp``, where the driver side's command latency ends); twice: bare rclpy (a timer and
   ``rclpy.spin``, what rclpy does out of the box) and tuned the way the loop's
   nodes run (absolute deadlines and a spin to each,
   :class:`~hosm_ros.nodes.spinning.HotSubscriptions`, frozen GC, ``SCHED_FIFO``).
   No control law and no plant run: this is what rclpy on this machine can do.
4. **Graph**: ``hosm-bringup`` for one Figure 2 cycle (the bench plant, the default),
   lock-step once, then in real time ``--realtime-runs`` times alone and as many
   times beside :data:`BUSY_PROCESSES` busy processes at normal priority (what a
   robot's computer runs beside its loop; started and stopped here), noise seeds
   0, 1, ...; each bag's loop health and tracking side by side, and each real-time
   run's figures against the tuned floor of this run (points of answered-in-period
   below it, p99 as a multiple of its p99), with the share of the CPU the host stole
   during it and the reference node's CPU share, the gauge of the host's speed in it
   (:func:`against_floor`). One run's max error is one sample's and the sensor noise decides it
   as much as the loop: the real-time runs' mean is compared with the lock-step
   mean over ``--seeds`` noise seeds, run off-line (``hosm-sim --seeds``, which the
   lock-step graph equals bit for bit).

Figures are printed, never asserted: these machines are shared and noisy, so
compare the graph with the floor measured in the same run.

Usage: ``python -m hosm_ros.bench [--duration S] [--realtime-runs N] [--seeds N] [--draws N] [--skip-control]
[--skip-graph | --core-only]``.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

__all__ = ["main", "ping_pong", "control_step_costs", "core", "storage_cost", "tracking_comparison", "BusyProcesses",
           "MachineLoad"]

PERIOD = 1e-3  # s, the loop's sampling period
BATCH_SIZES = (1, 32, 256, 1024)  # runs per batch of the core section's ladder
BATCH_DURATION = 2.0  # s of plant per run of the ladder: the initial rest and the first move


def control_step_costs(signals: dict, params, model, table, trajectory) -> np.ndarray:
    """s, the wall time of each :meth:`SlidingModeController.update` call, replaying a run.

    ``signals`` are a :class:`~hosm_ros.core.closedloop.ClosedLoopResult`'s: a
    fresh controller gets the same measurements and references at the same
    instants, so it takes the same branches as in the run.
    """
    from .core.control import SlidingModeController
    from .core.plant import Measurement

    recorded = zip(*(signals[name].tolist() for name in ("t", "position", "velocity", "pressure_p", "pressure_n")))
    inputs = [
        (t, Measurement(t, k, y, v, pp, pn), trajectory.sample(t)) for k, (t, y, v, pp, pn) in enumerate(recorded)
    ]
    ctrl = SlidingModeController(params, model, table)
    update, clock = ctrl.update, time.perf_counter
    costs = np.empty(len(inputs))
    for k, (t, meas, ref) in enumerate(inputs):
        start = clock()
        update(t, meas, ref)
        costs[k] = clock() - start
    return costs


def core() -> None:
    """Print the core section: control step cost, one off-line run, the batch ladder (about 30 s)."""
    from .cli.sim import gains_path
    from .cli.sweep import table1_draws
    from .core.batch import simulate_batch
    from .core.closedloop import simulate
    from .core.control import ControllerParams
    from .core.gains import load_gain_table, surface_holdable
    from .core.nominal import fit_nominal_model
    from .core.plant import PlantParams
    from .core.trajectory import Trajectory

    table = load_gain_table(gains_path("default"))
    model = fit_nominal_model()
    trajectory = Trajectory()
    recorded = {}  # mode: (controller params, the scalar loop's run)
    for mode in ("siso", "mimo"):
        params = ControllerParams(mode=mode)
        started = time.perf_counter()
        recorded[mode] = (params, simulate(PlantParams(), params, table, trajectory, model=model))
        wall = time.perf_counter() - started
        if mode == "siso":
            scalar_rate = trajectory.duration / wall  # s of plant per s of wall time
    print(f"core: control law, SlidingModeController.update over the inputs of one Figure 2 cycle "
          f"({recorded['siso'][1].metrics.samples} samples, 32 kg, noise on)")
    for mode, (params, result) in recorded.items():
        us = control_step_costs(result.signals, params, model, table, trajectory) * 1e6
        budget = PERIOD * 1e6 / 100.0  # us per % of the period
        p50, p99, mean = np.percentile(us, 50), np.percentile(us, 99), np.mean(us)
        print(f"  {mode}: p50 {p50:.1f} us ({p50 / budget:.2f} % of 1 ms), p99 {p99:.1f} us "
              f"({p99 / budget:.2f} %), mean {mean:.1f} us ({mean / budget:.2f} %)")
    started = time.process_time()
    surface_holdable(table.lambda_, PERIOD, ControllerParams().disturbance_ratio)
    print(f"core: sampling check of the default table's {len(table.tau)} rows (the controller's start-up "
          f"check, surface_holdable): {time.process_time() - started:.2f} s of CPU")
    print(f"core: off-line loop, closedloop.simulate, one Figure 2 cycle, SISO: "
          f"{trajectory.duration / scalar_rate:.2f} s for {trajectory.duration:.2f} s, {scalar_rate:.2f} x real time")
    print(f"core: batch loop, simulate_batch, Table 1 draws, {BATCH_DURATION:g} s each, SISO, one process")
    print(f"  {'runs':>6}{'wall (s)':>10}{'plant-s / wall-s':>18}{'x scalar loop':>15}")
    params = ControllerParams()
    for n in BATCH_SIZES:
        plants = [replace(PlantParams(seed=i), **f) for i, f in enumerate(table1_draws(n, seed=1))]
        started = time.perf_counter()
        simulate_batch(plants, params, table, trajectory, duration=BATCH_DURATION, model=model)
        wall = time.perf_counter() - started
        rate = n * BATCH_DURATION / wall
        print(f"  {n:>6}{wall:>10.2f}{rate:>18.1f}{rate / scalar_rate:>15.2f}")


STORAGE_SECONDS = 10.0  # s of the graph's recorded traffic written by the storage section
ROSBAG2_CHUNK_SIZE = 768 * 1024  # bytes, rosbag2 mcap storage's default chunk size


def storage_cost() -> None:
    """Print what the recorder's chunking costs: the writer's CPU per message and the data a
    ``kill -9`` can lose, ours (32 KiB chunks closed after 50 ms at most) against rosbag2's
    default chunk, for the graph's five per-sample topics at 1 kHz. No ROS graph: the
    messages are serialized by rclpy and written by :class:`~hosm_ros.bag.BagWriter`."""
    from hosm_ros_msgs.msg import ActuatorState, ControllerStatus, PlantTruth, Reference, ValveCommand
    from rclpy.serialization import serialize_message

    from .analysis import EXPECTED_TYPES
    from .bag import BagWriter
    from .bag.writer import CHUNK_SIZE, MAX_CHUNK_AGE_S

    data = {topic: serialize_message(cls()) for topic, cls in (
        ("/actuator/state", ActuatorState), ("/actuator/command", ValveCommand), ("/reference", Reference),
        ("/controller/status", ControllerStatus), ("/plant/truth", PlantTruth))}
    n = int(STORAGE_SECONDS / PERIOD)
    print(f"storage: the recorder's writer, {len(data)} topics x 1 kHz ({sum(map(len, data.values()))} bytes "
          f"of CDR a sample), {STORAGE_SECONDS:g} s of traffic")
    for label, chunk, age in ((f"ours, {CHUNK_SIZE // 1024} KiB / {MAX_CHUNK_AGE_S * 1e3:g} ms", CHUNK_SIZE,
                               MAX_CHUNK_AGE_S),
                              (f"rosbag2's default, {ROSBAG2_CHUNK_SIZE // 1024} KiB", ROSBAG2_CHUNK_SIZE, 1e9)):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "storage.mcap"
            writer = BagWriter(path, chunk_size=chunk, max_chunk_age_s=age)
            for topic in data:
                writer.add_topic(topic, EXPECTED_TYPES[topic])
            started = time.process_time()
            for k in range(n):
                ns = k * 1_000_000
                for topic, payload in data.items():
                    writer.add(topic, ns, payload, ns)
            writer.close()
            cpu = time.process_time() - started
            rate = path.stat().st_size / STORAGE_SECONDS  # bytes per second of traffic
        lost = min(chunk / rate, age)  # the open chunk: what a kill -9 loses at most, s
        print(f"  {label}: {cpu / (n * len(data)) * 1e6:.2f} us CPU a message, {100 * cpu / STORAGE_SECONDS:.1f} % "
              f"of a core at this rate; a kill -9 loses at most {lost * 1e3:.0f} ms")


def loop_priority() -> int:
    """The loop's SCHED_FIFO priority of ``config/realtime.yaml`` (the simulator's), for the tuned floor."""
    from .bringup import REALTIME_FILE, realtime_settings
    from .paths import config_file

    return realtime_settings(config_file(REALTIME_FILE))["plant_simulator"]["realtime_priority"]


def _pong(tuned: bool) -> int:
    """Echo every ActuatorState as a ValveCommand with the same sample and stamp.

    ``tuned``: the nodes' own way of waiting (:class:`~hosm_ros.nodes.spinning.HotSubscriptions`,
    frozen garbage collector, ``SCHED_FIFO`` at the loop's priority) instead of ``rclpy.spin``.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from hosm_ros_msgs.msg import ActuatorState, ValveCommand

    from . import qos
    from .nodes.spinning import HotSubscriptions, set_realtime, try_shutdown

    rclpy.init()
    node = rclpy.create_node("hosm_bench_pong")
    pub = node.create_publisher(ValveCommand, "bench/command", qos.COMMAND)
    out = ValveCommand()

    def echo(msg: ActuatorState) -> None:
        out.header = msg.header
        out.sample = msg.sample
        pub.publish(out)

    sub = node.create_subscription(ActuatorState, "bench/state", echo, qos.STATE_LATEST if tuned else qos.STATE)
    try:
        if tuned:
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            set_realtime(loop_priority())
            HotSubscriptions(node, [sub], executor).spin()
        else:
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        try_shutdown()  # stopped by SIGINT, with rclpy's own handler racing it
    return 0


def middleware_costs(calls: int = 2000) -> None:
    """Print what a loop's middleware calls cost here, in one process (no peer), as ratios:
    a publish back to back and just after a 1 ms sleep (the wake-up penalty of a VM), a
    zero-timeout ``rcl_wait`` on one subscription against an empty take, and a turn of
    the executor over a loop node's other entities against the peek that spares it."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    from hosm_ros_msgs.msg import ActuatorState

    from . import qos

    def p50(f, pause: float) -> float:
        t = []
        for _ in range(calls):
            start = time.perf_counter_ns()
            f()
            t.append(time.perf_counter_ns() - start)
            if pause:
                time.sleep(pause)
        return float(np.median(t)) * 1e-3

    rclpy.init()
    try:
        node = rclpy.create_node("hosm_bench_middleware")
        pub = node.create_publisher(ActuatorState, "bench/alone", qos.STATE)
        sub = node.create_subscription(ActuatorState, "bench/nobody", lambda _m: None, qos.STATE_LATEST)
        msg = ActuatorState()
        ws = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, node.context.handle)

        def wait0() -> None:
            ws.clear_entities()
            ws.add_subscription(sub.handle)
            ws.wait(0)

        def take() -> None:
            with sub.handle:
                sub.handle.take_message(sub.msg_type, sub.raw)

        hot, cold = p50(lambda: pub.publish(msg), 0.0), p50(lambda: pub.publish(msg), PERIOD)
        waited, taken = p50(wait0, 0.0), p50(take, 0.0)
        print(f"middleware: publish (ActuatorState, no subscriber) p50 {hot:.1f} us back to back, {cold:.1f} us "
              f"just after a 1 ms sleep ({cold / hot:.1f} x); rcl_wait with a zero timeout p50 {waited:.1f} us, "
              f"an empty take {taken:.1f} us ({waited / taken:.0f} x)")
        node.destroy_node()
        # A turn of the executor over a loop node's other entities (parameter and lifecycle
        # services, timers), and HotSubscriptions.service_requested, which decides whether one is
        # needed (the due timers it runs itself).
        from .nodes.controller import NODE_NAME, Controller
        from .nodes.spinning import HotSubscriptions

        rclpy.logging.set_logger_level(NODE_NAME, rclpy.logging.LoggingSeverity.WARN)  # its start-up lines
        controller = Controller()
        executor = SingleThreadedExecutor()
        executor.add_node(controller)
        turn = p50(lambda: executor.spin_once(timeout_sec=0.0), 2 * PERIOD)
        hot = HotSubscriptions(controller, [], executor)
        peek = p50(hot.service_requested, 2 * PERIOD)
        hot.destroy()
        print(f"middleware: a turn of the rclpy executor over the controller node's entities p50 {turn:.0f} us "
              f"({turn / taken:.0f} x an empty take); HotSubscriptions.service_requested over them {peek:.0f} us")
        executor.remove_node(controller)
        controller.destroy_node()
    finally:
        rclpy.try_shutdown()


def ping_pong(duration: float, tuned: bool = False) -> dict:
    """Run the ping side here and the pong in a subprocess; return the figures.

    Plain (``tuned`` false): the ping is a ``create_timer(0.001)`` spun by
    ``rclpy.spin_once`` and the pong ``rclpy.spin``, as in the measurements of
    ``shared/notes/ros2-on-wheels.md``: what rclpy does out of the box.
    Tuned: both ends as the loop's nodes run (the ping on absolute 1 ms deadlines as
    the simulator, spinning the last ``SPIN_TIME`` before each, waiting with
    :class:`~hosm_ros.nodes.spinning.HotSubscriptions`,
    garbage collector frozen, ``SCHED_FIFO`` at the loop's priority where
    permitted; the pong with the controller's keep-last-1 state subscription):
    the best this stack does here, with no control law and no plant.
    Both use the graph's QoS profiles (``qos.STATE``, ``qos.COMMAND``). A round trip ends
    at the reply's ``received_timestamp``, as the simulator's command latency does.
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from hosm_ros_msgs.msg import ActuatorState, ValveCommand

    from . import qos
    from .nodes.spinning import SPIN_TIME, HotSubscriptions, freeze_startup_objects, set_realtime

    pong = subprocess.Popen([sys.executable, "-m", "hosm_ros.bench", "--pong"] + (["--tuned"] if tuned else []),
                            start_new_session=True)
    rclpy.init()
    node = rclpy.create_node("hosm_bench_ping")
    n = int(duration / PERIOD)
    sent: dict[int, int] = {}  # ns of the system clock, as the middleware's reception stamps
    rtt: list[float] = []
    ticks: list[float] = []
    msg = ActuatorState()

    def back(reply: ValveCommand, info) -> None:
        # Up to the reply's reception by the middleware, where the driver side's latency
        # figures end too (plant_simulator, hardware_driver), not this callback.
        t_sent = sent.pop(reply.sample, None)
        if t_sent is not None:
            rtt.append(((info["received_timestamp"] or time.time_ns()) - t_sent) * 1e-9)

    def tick() -> None:
        k = len(ticks)
        if k >= n:
            return
        msg.sample = k
        ticks.append(time.perf_counter())
        sent[k] = time.time_ns()
        pub.publish(msg)

    pub = node.create_publisher(ActuatorState, "bench/state", qos.STATE)
    sub = node.create_subscription(ValveCommand, "bench/command", back, qos.COMMAND)
    try:
        deadline = time.monotonic() + 20.0
        while pub.get_subscription_count() == 0 or node.count_publishers("bench/command") == 0:
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError("bench: the pong process never connected")
        if tuned:
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            hot = HotSubscriptions(node, [sub], executor)
            set_realtime(loop_priority())
            freeze_startup_objects()
            t0 = time.perf_counter() + 0.1
            for k in range(n + 200):  # 200 periods more for the last answers
                t_k = t0 + k * PERIOD
                while (left := t_k - SPIN_TIME - time.perf_counter()) > 0:
                    hot.spin_once(int(left * 1e9), serve=False)
                hot.take()
                while time.perf_counter() < t_k:  # as the simulator: spin to the instant
                    pass
                tick()
            hot.destroy()
        else:
            node.create_timer(PERIOD, tick)
            while len(ticks) < n:
                rclpy.spin_once(node, timeout_sec=0.1)
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.01)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        pong.send_signal(2)
        pong.wait(timeout=10)
        if tuned:  # back to normal scheduling: every process this one starts later would inherit SCHED_FIFO
            for tid in os.listdir("/proc/self/task"):
                os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
    r = np.array(rtt)
    return {
        "samples": n,
        "rate_hz": (n - 1) / (ticks[-1] - ticks[0]),
        "lost": n - r.size,
        "answered_within_period": float(np.sum(r <= PERIOD)) / n,
        "rtt_p50_ms": float(np.percentile(r, 50)) * 1e3,
        "rtt_p99_ms": float(np.percentile(r, 99)) * 1e3,
        "rtt_max_ms": float(np.max(r)) * 1e3,
    }


BUSY_PROCESSES = 2  # busy processes at normal priority beside the loaded runs (a core's worth each)
# The driver side's real-time summary line (plant_simulator's), in the bring-up log beside the bag.
_SUMMARY = re.compile(r"\[plant_simulator\]: summary: .*?command latency p50 ([\d.]+) / p99 ([\d.]+) / max "
                      r"([\d.]+) ms")
_STALLS = re.compile(r"own stalls (\d+)")
# Its lock-step summary: the loop's own speed (sample 0 to the last, bring-up left out).
_LOCKSTEP = re.compile(r"\[plant_simulator\]: summary: \d+ samples \(([\d.]+) s simulated\) in ([\d.]+) s wall")
# The wall-clock stamps (s since the epoch, rcutils' log format) of its "starting" line, just
# before sample 0, and of its summary, just after the last: the bring-up before the loop
# and the shutdown after it.
_STAMP = r"\[plant_simulator\] \[INFO\] \[([\d.]+)\] \[plant_simulator\]: "
_STARTING, _ENDED = re.compile(_STAMP + "starting "), re.compile(_STAMP + "summary: ")


def _graph(timing: str, duration: float | None, bag: Path, seed: int = 0) -> dict:
    """One ``hosm-bringup`` run: wall time, the bag's analysis, and from the simulator's
    summary, in real time its own state-to-command latency percentiles (ms) and stalls, in
    lock-step the loop's speed (simulated s per wall s, bring-up left out) and the wall time
    before its sample 0 and after its last (None where the log lacks the line)."""
    cmd = [sys.executable, "-m", "hosm_ros.bringup", "--mode", "siso", "--timing", timing, "--bag", str(bag),
           "--seed", str(seed)]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    started, started_epoch = time.perf_counter(), time.time()
    subprocess.run(cmd, check=True)
    wall, ended_epoch = time.perf_counter() - started, time.time()
    from .analysis import analyze_bag

    log = bag.with_suffix(".log").read_text(errors="replace")
    m, stalls, loop = _SUMMARY.search(log), _STALLS.search(log), _LOCKSTEP.search(log)
    first, last = _STARTING.search(log), _ENDED.search(log)
    return {"wall_s": wall, "analysis": analyze_bag(bag),
            "latency_ms": tuple(map(float, m.groups())) if m else None,
            "own_stalls": int(stalls.group(1)) if stalls else None,
            "loop_speed": float(loop.group(1)) / float(loop.group(2)) if loop else None,
            "before_s": float(first.group(1)) - started_epoch if first else None,
            "after_s": ended_epoch - float(last.group(1)) if last else None}


class BusyProcesses:
    """``n`` processes that spin on the CPU at normal priority (``python -c 'while True:
    pass'``, like ``yes > /dev/null``) between ``with`` entry and exit, each in a process
    group of its own; stopped by their pids."""

    def __init__(self, n: int):
        self.n = n
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> "BusyProcesses":
        for _ in range(self.n):
            proc = subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL,
                                    start_new_session=True)
            self.procs.append(proc)
            os.sched_setscheduler(proc.pid, os.SCHED_OTHER, os.sched_param(0))  # whatever this process runs at
        return self

    def __exit__(self, *exc) -> None:
        for proc in self.procs:
            proc.send_signal(signal.SIGKILL)
        for proc in self.procs:
            proc.wait()
        self.procs = []


class MachineLoad:
    """The machine's CPU time between ``with`` entry and exit, from ``/proc/stat``: the share
    the hypervisor stole and the share left idle (the run's context: a figure measured
    while the host took the vCPUs away says more about the host than about the code)."""

    FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")

    def __enter__(self) -> "MachineLoad":
        self._start = self._read()
        return self

    def __exit__(self, *exc) -> None:
        end = self._read()
        d = [b - a for a, b in zip(self._start, end)] if self._start and end else []
        total = sum(d)
        self.share = {name: v / total for name, v in zip(self.FIELDS, d)} if total > 0 else None

    @staticmethod
    def _read() -> list[int] | None:
        try:
            return [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
        except (OSError, ValueError):
            return None

    def describe(self) -> str:
        if self.share is None:
            return "machine load not measurable here"
        return (f"machine meanwhile: {100 * self.share['steal']:.0f} % stolen by the host, "
                f"{100 * self.share['idle']:.0f} % idle")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hosm_ros.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="s, length of the ping-pong")
    ap.add_argument("--realtime-runs", type=int, default=3, help="real-time graph runs, noise seeds 0 to N-1")
    ap.add_argument("--seeds", type=int, default=16,
                    help="noise seeds of the lock-step tracking spread the real-time runs are compared with")
    ap.add_argument("--skip-graph", action="store_true",
                    help="the core, storage, middleware and ping-pong floor sections only")
    ap.add_argument("--core-only", action="store_true", help="the core section only (no ROS)")
    ap.add_argument("--draws", type=int, default=200,
                    help="Monte Carlo draws of the control-law section's sweep (0: no sweep)")
    ap.add_argument("--skip-control", action="store_true",
                    help="leave out the control-law section (hosm_ros.control_bench: chattering, smallest "
                    "epsilon, the sweep)")
    ap.add_argument("--pong", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--tuned", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.realtime_runs < 0:
        ap.error(f"--realtime-runs: must be >= 0, got {args.realtime_runs}")
    if args.seeds < 1:
        ap.error(f"--seeds: must be at least 1, got {args.seeds}")
    if args.draws < 0:
        ap.error(f"--draws: must be >= 0, got {args.draws}")
    # Every process of the bench (floors, pong, graph) on the nodes' Fast DDS profile: the
    # floor is the stack as the graph runs it (the profile is read once per process).
    from .paths import use_fastdds_profile

    use_fastdds_profile()
    if args.pong:
        return _pong(args.tuned)
    core()
    if not args.skip_control:
        from .control_bench import main as control_law_figures

        control_law_figures(["--seeds", str(args.seeds), "--draws", str(args.draws)])
    if args.core_only:
        return 0
    storage_cost()
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # never off this machine
    middleware_costs()
    floors = {}
    for tuned, name in ((False, "bare rclpy (timer, rclpy.spin)"), (True, "tuned as the loop's nodes")):
        with MachineLoad() as load:
            floors["tuned" if tuned else "bare"] = floor = ping_pong(args.duration, tuned)
        print(f"floor, {name}: ping-pong, {floor['samples']} samples at {floor['rate_hz']:.1f} Hz; {load.describe()}")
        print(
            f"  lost {floor['lost']}, answered within 1 ms {100 * floor['answered_within_period']:.2f} %, "
            f"round trip p50 {floor['rtt_p50_ms']:.3f} ms, p99 {floor['rtt_p99_ms']:.3f} ms, "
            f"max {floor['rtt_max_ms']:.3f} ms"
        )
    if args.skip_graph:
        return 0
    runs = ([("lockstep", "lockstep", 0, 0)] + [(f"realtime-{i}", "realtime", i, 0) for i in range(args.realtime_runs)]
            + [(f"loaded-{i}", "realtime", i, BUSY_PROCESSES) for i in range(args.realtime_runs)])
    with tempfile.TemporaryDirectory() as tmp:
        rows, loads = {}, {}
        for name, timing, seed, busy in runs:
            with MachineLoad() as loads[name], BusyProcesses(busy):
                rows[name] = _graph(timing, None, Path(tmp) / f"{name}.mcap", seed)
    from .cli.analyze import format_report

    print(f"graph: one Figure 2 cycle, SISO, 32 kg, bench plant, noise seed N of realtime-N and loaded-N "
          f"(lock-step: 0); loaded-N beside {BUSY_PROCESSES} busy processes at normal priority; "
          + "; ".join(f"{name}: {load.describe()}" for name, load in loads.items()))
    print(format_report([(name, row["analysis"]) for name, row in rows.items()]))
    row = rows["lockstep"]
    lock, speed = row["analysis"].metrics, row["loop_speed"]
    seconds = "; ".join(f"{row[key]:.2f} s {what}" for key, what in (("before_s", "before sample 0"),
                                                                     ("after_s", "after the last"))
                        if row[key] is not None)
    print(f"lock-step run: the loop at {'n/a' if speed is None else f'{speed:.2f}'} x real time (the simulator's "
          f"sample 0 to its last); {lock.duration_s / row['wall_s']:.2f} x with bring-up and shutdown "
          f"({row['wall_s']:.1f} s for {lock.duration_s:.2f} s simulated" + (f": {seconds})" if seconds else ")"))
    if args.realtime_runs:
        print(against_floor(rows, loads, floors["tuned"]))
        spread = lockstep_spread(args.seeds)
        for prefix, label in (("realtime", "alone"), ("loaded", f"beside {BUSY_PROCESSES} busy processes")):
            print(tracking_comparison([rows[name]["analysis"].metrics.max_error_m for name, *_ in runs
                                       if name.startswith(prefix + "-")], spread, label))
    return 0


def against_floor(rows: dict, loads: dict, floor: dict) -> str:
    """The real-time runs' figures against the tuned floor of the same ``make bench``: a table.

    Its ``ref CPU`` column is the reference node's mean CPU share in the run: a fixed work per
    period, so a coarse gauge of the host's speed meanwhile. This VM's vCPUs run at about half
    their speed at times without any of it showing as stolen time (a fixed Python loop at
    9-10 or 17-20 M iterations/s from one half-second sample to the next, 2026-12-24), and a
    run in a slow spell has its compute times doubled and its p99 up to about 2.8 x a fast
    run's: the reference at 12-13 % in a fast bench's good runs, 15-23 % in slow benches'
    (docs/realtime.md, "The host's slow spells").
    """
    head = (f"real time against the tuned floor of this run (answered within 1 ms "
            f"{100 * floor['answered_within_period']:.2f} %, round trip p99 {floor['rtt_p99_ms']:.3f} ms):\n"
            f"  {'run':<12}{'stolen':>8}{'ref CPU':>9}{'in period':>11}{'- floor':>9}{'p99 ms':>9}{'/ floor':>9}"
            f"{'trips':>7}{'stalls':>8}{'max err mm':>12}")
    lines = [head]
    for name, row in rows.items():
        if name == "lockstep":
            continue
        health, share = row["analysis"].loop, loads[name].share
        in_period = health.driver_answered_in_period
        p99 = row["latency_ms"][1] if row["latency_ms"] else float("nan")
        stolen = f"{100 * share['steal']:.0f} %" if share else "n/a"
        ref = health.cpu_percent.get("reference")
        ref_cpu = "n/a" if ref is None else f"{ref:.1f} %"
        answered = "n/a" if in_period is None else f"{100 * in_period:.2f} %"
        points = "n/a" if in_period is None else f"{100 * (in_period - floor['answered_within_period']):+.2f}"
        lines.append(f"  {name:<12}{stolen:>8}{ref_cpu:>9}{answered:>11}"
                     f"{points:>9}{p99:>9.3f}{p99 / floor['rtt_p99_ms']:>9.2f}{health.driver_watchdog_trips!s:>7}"
                     f"{row['own_stalls']!s:>8}{row['analysis'].metrics.max_error_m * 1e3:>12.3f}")
    return "\n".join(lines)


def lockstep_spread(seeds: int) -> list[float]:
    """m: the max errors of the lock-step loop (off-line, the lock-step graph bit for bit, the
    bench plant) over ``seeds`` noise seeds."""
    from .cli.sim import gains_path, simulate_seeds
    from .core.control import ControllerParams
    from .core.gains import load_gain_table
    from .core.plant import plant_preset
    from .core.trajectory import Trajectory

    return [r["max_error_m"] for r in simulate_seeds(plant_preset("bench"), ControllerParams(), load_gain_table(
        gains_path("default")), Trajectory(), range(seeds))]


def tracking_comparison(realtime_errors: list[float], spread: list[float], label: str) -> str:
    """The real-time runs' max errors (m) against the lock-step ``spread`` (:func:`lockstep_spread`): one line."""
    lock, real = float(np.mean(spread)), float(np.mean(realtime_errors))
    return (f"tracking, max |position error|: lock-step over {len(spread)} noise seeds (hosm-sim --seeds "
            f"{len(spread)}) mean {lock * 1e3:.3f} mm ({min(spread) * 1e3:.3f}-{max(spread) * 1e3:.3f}); real time "
            f"{label} {', '.join(f'{e * 1e3:.3f}' for e in realtime_errors)} mm, mean {real * 1e3:.3f}: "
            f"{real / lock:.2f} x the lock-step mean")


if __name__ == "__main__":
    sys.exit(main())
