#!/usr/bin/env python3
# Copyright 2026 hosm_ros contributors
# Licensed under the Apache License, Version 2.0
"""Measurements of the middleware under the real-time graph, one command each.

The figures of docs/realtime.md, "The 1 Hz silences" and "Stalls when a process joins".

``heartbeat``: interleaved real-time runs with Fast DDS's 3 s writer heartbeat and with
the shipped profile's 100 ms. Each round runs ``hosm-bringup --timing realtime`` (no bag)
once per profile, in turn, so that both see the same host over the same minutes. The
two profiles differ only in the heartbeat: the 3 s one is ``config/fastdds.xml`` with
Fast DDS's default period put back (``FASTRTPS_DEFAULT_PROFILES_FILE`` names either).

``joiners``: interleaved real-time runs alone and with ``ros2 param get /controller
alpha`` called one after the other during the run: each call is a new process, a new
DDS participant joining the graph (it needs ``ros2`` in the venv: ``make test`` installs
it from ../shared/ros2-tools).

``rtlimit``: interleaved real-time runs alone, beside a process that spins at SCHED_FIFO
10 (below every node of the graph) pinned to the last CPU, and beside the same spinner at
normal priority. The kernel gives the SCHED_FIFO threads of a CPU at most
``sched_rt_runtime_us`` of each ``sched_rt_period_us`` (950 ms of 1 s by default); once
they have used it, none of them runs on that CPU until the period ends: the loop's
threads there stop for up to 50 ms, once a second, whichever real-time thread used the
budget (docs/realtime.md, "The kernel's real-time limit").

``recorder``: interleaved real-time runs with a bag, the recorder as
``config/realtime.yaml`` has it (SCHED_FIFO 20) and at niceness -10 (``realtime_priority``
0, ``nice`` -10: no real-time thread), optionally beside busy processes (``--busy``). Where the kernel's scheduler statistics are readable
(``/sys/kernel/debug/sched/debug``: debugfs mounted, root), a thread at SCHED_FIFO 60
reads every CPU's real-time time in the current period (``rt_rq .rt_time``) every 20 ms,
and each run prints the busiest CPU's most, against the budget (that thread's own reads,
about 0.8 ms each, count in it too, the same in both cases).

``pinning``: interleaved real-time runs with a bag, on the shipped overlay (every node on
any CPU) and on one that splits the loop over two CPUs with ``cpu_affinity`` (the
simulator and the reference on CPU 0, the controller and the recorder on CPU 1), the
CPUs' real-time time read as for ``recorder``.

``starts``: rounds of a simulator and a driver started together, by their executables
and by ``python -m`` their modules in turn, beside busy processes, each pair sent SIGINT
at one random instant of its start (0.3-2.5 s, the same for both ways in a round);
``--ignored``: the nodes start with SIGINT ignored, as a background job of a
non-interactive shell (``cmd &`` in a script) does. An executable notes the signal from
its first instant (``hosm_ros.entry``); a module run by ``python -m`` imports rclpy and
the rest first, and there Python's KeyboardInterrupt can be dropped ("Exception ignored
in: ... _get_module_lock ... cb"), or the ignored signal is simply ignored, and the node
runs on with its stop lost. A node whose stop was lost gets ``py-spy dump --native`` (if
``py-spy`` is on the PATH) and SIGABRT, whose faulthandler dump goes to its log; both are
printed. ``--window 2.5 2.5 --via executables --busy 0``: the running loop's exit alone.
(Seen 2026-12-24 in such exits: the driver hung in native code, in
``release_state_machine``, once in 217 rounds: Fast DDS's teardown spinning, bounded since
by ``bounded_teardown``; both nodes ran on with their SIGINT lost once in 45 rounds, the
probe started as a background job of a script: the nodes had SIGINT ignored until
``rclpy.init``, which ``hosm_ros.entry`` now notes from the start.) Printed: each way's
outcomes.

Printed per run and per case: answered in period, the command latency p99 and max (the
simulator's count), the states the controller missed, the driver-side watchdog trips,
the simulator's own stalls, and the host's stolen CPU meanwhile.

Run with the venv's interpreter, on a machine with nothing else running::

    .venv/bin/python tools/middleware_probe.py heartbeat [--rounds 3] [--duration 6.05]
    .venv/bin/python tools/middleware_probe.py joiners [--rounds 2] [--duration 20]
    .venv/bin/python tools/middleware_probe.py rtlimit [--rounds 2] [--duration 6.05]
    .venv/bin/python tools/middleware_probe.py recorder [--rounds 3] [--duration 6.05] [--busy 2]
    .venv/bin/python tools/middleware_probe.py pinning [--rounds 3] [--duration 6.05] [--busy 0]
    .venv/bin/python tools/middleware_probe.py starts [--rounds 100] [--busy 2] [--seed 1] [--ignored]
        [--window 0.3 2.5] [--via executables|modules|both]
"""

import argparse
import contextlib
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml

from hosm_ros.bench import BusyProcesses
from hosm_ros.scheduling import rt_limit_text

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.prefix) / "bin"
PROFILE = REPO / "config" / "fastdds.xml"
NS = "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"
FASTDDS_DEFAULT_HEARTBEAT = (3, 0)  # s, ns: Fast DDS 2.14's WriterTimes::heartbeatPeriod
JOIN_START = 3.0  # s after hosm-bringup starts: the loop is running (bring-up takes 2-3 s)
CALL_TIMEOUT = 20.0  # s, one ros2 param get (it can wait forever on a dropped reply: README)

SIM = re.compile(r"\[plant_simulator\].*summary: .*?answered in period \d+ \(([0-9.]+) %\).*?"
                 r"watchdog timeouts (\d+).*?own stalls (\d+) \(([0-9.]+) ms\).*?"
                 r"command latency p50 [0-9.]+ / p99 ([0-9.]+) / max ([0-9.]+)")
SPINNER_PRIORITY = 10  # SCHED_FIFO priority of rtlimit's spinner: below the recorder's 20 (config/realtime.yaml)
# pinning's split of the graph over two CPUs: each side of the loop with one of the two below it
PINNED = {"plant_simulator": "0", "reference": "0", "controller": "1", "bag_recorder": "1"}
RECORDED = re.compile(r"\[bag_recorder\].*/actuator/state: (\d+) messages")
CONTROLLER = re.compile(r"\[controller\].*summary: .*?missed state samples (\d+)")


def profile_with_heartbeat(sec: int, nanosec: int, path: Path) -> Path:
    """``config/fastdds.xml`` with every writer's heartbeat period set to ``sec`` s + ``nanosec`` ns."""
    ET.register_namespace("", NS)
    tree = ET.parse(PROFILE)
    periods = tree.getroot().findall(f".//{{{NS}}}heartbeatPeriod")
    if not periods:
        sys.exit(f"middleware_probe: {PROFILE} has no heartbeatPeriod")
    for period in periods:
        period.find(f"{{{NS}}}sec").text = str(sec)
        period.find(f"{{{NS}}}nanosec").text = str(nanosec)
    tree.write(path, xml_declaration=True, encoding="UTF-8")
    return path


def stolen_jiffies() -> int:
    """The host's stolen CPU time so far, all CPUs (/proc/stat, jiffies)."""
    with open("/proc/stat") as f:
        return int(f.readline().split()[8])


def environment(profile: Path) -> dict:
    env = dict(os.environ, FASTRTPS_DEFAULT_PROFILES_FILE=str(profile), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", "93")
    return env


def join_repeatedly(env: dict, until: float, calls: list) -> None:
    """``ros2 param get /controller alpha``, one after the other, from :data:`JOIN_START` s
    until ``until`` (monotonic); append each one's outcome (True: answered) to ``calls``."""
    time.sleep(JOIN_START)
    while time.monotonic() < until - CALL_TIMEOUT / 4:
        try:
            done = subprocess.run([str(BIN / "ros2"), "param", "get", "--no-daemon", "--spin-time", "2",
                                   "/controller", "alpha"], env=env, stdin=subprocess.DEVNULL,
                                  capture_output=True, text=True, timeout=CALL_TIMEOUT)
            calls.append(done.returncode == 0 and "Double value is" in done.stdout)
        except subprocess.TimeoutExpired:
            calls.append(False)


SCHED_DEBUG = Path("/sys/kernel/debug/sched/debug")
RT_TIME = re.compile(r"rt_rq\[(\d+)\]:/\n.*?\.rt_time\s+:\s+([\d.]+)", re.S)
RT_SAMPLE_PERIOD = 0.02  # s between two reads of SCHED_DEBUG


class RtTimeSampler:
    """Between ``with`` entry and exit, the most real-time time (ms) any CPU had spent in one
    period (:data:`SCHED_DEBUG`'s ``rt_time``), read every :data:`RT_SAMPLE_PERIOD` s by a
    thread at SCHED_FIFO 60 (``most`` None where the file is not readable)."""

    def __init__(self):
        self.most: float | None = None
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self) -> "RtTimeSampler":
        try:
            SCHED_DEBUG.read_text()
        except OSError:
            return self
        self.most = 0.0
        self._thread = threading.Thread(target=self._sample)
        self._thread.start()
        return self

    def _sample(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))  # this thread alone (Linux)
        except OSError:
            pass  # read at normal priority: a saturated CPU delays the reads, not the figure
        while not self._stop.wait(RT_SAMPLE_PERIOD):
            times = [float(t) for _, t in RT_TIME.findall(SCHED_DEBUG.read_text())]
            self.most = max([self.most, *times])

    def __exit__(self, *exc) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()


class Spinner:
    """Between ``with`` entry and exit, a process that spins on the last CPU, at SCHED_FIFO
    :data:`SPINNER_PRIORITY` if ``fifo``. If it is gone before the exit (SCHED_FIFO refused:
    it exits at once), the probe stops with an error: its case would have measured the
    graph alone."""

    def __init__(self, fifo: bool):
        self.fifo = fifo
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "Spinner":
        cpu = max(os.sched_getaffinity(0))
        policy = f"os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param({SPINNER_PRIORITY}))\n" if self.fifo else ""
        self.proc = subprocess.Popen([sys.executable, "-c", f"import os\nos.sched_setaffinity(0, {{{cpu}}})\n"
                                                            f"{policy}while True:\n    pass"], stdin=subprocess.DEVNULL)
        return self

    def __exit__(self, kind, *exc) -> None:
        alive = self.proc.poll() is None
        self.proc.kill()
        self.proc.wait()
        if not alive and kind is None:
            sys.exit(f"middleware_probe: the spinner exited during the run (status {self.proc.returncode}; "
                     f"SCHED_FIFO {SPINNER_PRIORITY} refused?)")


def run(profile: Path, duration: float, log: Path, join: bool = False, spinner: str | None = None,
        overlay: Path | None = None, busy: int = 0) -> dict:
    """One real-time run of the graph on ``profile`` (with ``join``: beside ros2 CLI calls; with
    ``spinner`` "fifo" or "normal": beside a :class:`Spinner`; with ``overlay``: with a bag, on
    that real-time overlay, the CPUs' real-time time read (:class:`RtTimeSampler`); beside ``busy`` busy processes at normal priority, as ``make
    bench``'s loaded runs): its figures."""
    env = environment(profile)
    stolen = stolen_jiffies()
    calls: list[bool] = []
    joiner = None
    if join:
        joiner = threading.Thread(target=join_repeatedly, args=(env, time.monotonic() + duration, calls))
        joiner.start()
    bag = log.with_suffix(".mcap")
    recording = ["--bag", str(bag), "--realtime", str(overlay)] if overlay else ["--no-bag"]
    bag.unlink(missing_ok=True)
    with contextlib.ExitStack() as stack:
        if spinner:
            stack.enter_context(Spinner(spinner == "fifo"))
        rt = stack.enter_context(RtTimeSampler()) if overlay else None  # the recorder case's measurement
        stack.enter_context(BusyProcesses(busy))
        proc = subprocess.run([str(BIN / "hosm-bringup"), "--timing", "realtime", "--duration", f"{duration:g}",
                               *recording, "--log", str(log)], env=env, stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=300 + duration)
    if joiner is not None:
        joiner.join()
    text = proc.stderr + (log.read_text() if log.exists() else "")
    sim, ctl = SIM.search(text), CONTROLLER.search(text)
    if proc.returncode != 0 or not sim or not ctl:
        sys.exit(f"middleware_probe: hosm-bringup failed (exit {proc.returncode}):\n{text[-3000:]}")
    kept = RECORDED.search(text)
    return {"rt_most": rt.most if rt else None, "kept": f"{kept.group(1)} states recorded" if kept else "-",
            "in_period": float(sim.group(1)), "trips": int(sim.group(2)), "stalls": int(sim.group(3)),
            "stalled_ms": float(sim.group(4)), "p99": float(sim.group(5)), "max": float(sim.group(6)),
            "missed": int(ctl.group(1)), "stolen": stolen_jiffies() - stolen,
            "calls": f"{sum(calls)} of {len(calls)} answered" if join else "-"}


EXIT_TIMEOUT = 20.0  # s for a node to exit after SIGINT (the tests' STOP_TIMEOUT)
STARTS_WINDOW = (0.3, 2.5)  # s after the start: from Python's first handler to the running loop
VIAS = ("executable", "python -m")


def _start_argv(name: str, via: str, k: int) -> list[str]:
    """The node ``name`` (``plant_simulator`` or ``hardware_driver``, no graph to wait for)
    started by its executable (through ``hosm_ros.entry``) or by ``python -m`` its module
    (whose imports run before anything notes a signal)."""
    start = [str(BIN / name)] if via == "executable" else [sys.executable, "-m", f"hosm_ros.nodes.{name}"]
    param = "wait_for_subscribers:=0" if name == "plant_simulator" else "autostart:=false"
    return [*start, "--ros-args", "-r", f"__node:={name}_start{k}", "-p", param]


def _stacks(proc: subprocess.Popen) -> str:
    """The stacks of a node that did not stop: ``py-spy dump --native`` (if on the PATH),
    then SIGABRT, whose faulthandler dump of the Python stacks goes to its log; killed."""
    py_spy = shutil.which("py-spy")
    stack = (subprocess.run([py_spy, "dump", "--native", "--pid", str(proc.pid)], capture_output=True,
                            text=True).stdout if py_spy else "(no py-spy on the PATH)")
    proc.send_signal(signal.SIGABRT)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=2.0)
    proc.kill()
    proc.wait()
    return stack


def starts(rounds: int, busy: int, seed: int, ignored: bool, window: tuple[float, float] = STARTS_WINDOW,
           vias: tuple[str, ...] = VIAS) -> int:
    """``rounds`` rounds, beside ``busy`` busy processes: a simulator and a driver started
    together, by each way of ``vias`` in turn, each pair sent SIGINT at one random instant
    of ``window`` s after the start (the same for every way in a round; ``seed``). With
    ``ignored`` they start with SIGINT ignored, as the background jobs of a
    non-interactive shell do (POSIX: an asynchronous list without job control), else with
    its default action. Each process's outcome is counted: exit 0; killed by the signal
    (status -2: before any handler, or Python's exit after an uncaught KeyboardInterrupt,
    whose traceback is in the log); another status (a traceback, e.g. an import failed by
    the KeyboardInterrupt); or its stop lost (still running :data:`EXIT_TIMEOUT` s on:
    its stacks printed, :func:`_stacks`). Logs with
    "Exception ignored" (a KeyboardInterrupt Python dropped) are counted too, and those of
    a teardown ended at :data:`~hosm_ros.nodes.spinning.TEARDOWN_TIMEOUT` (status 1, a
    middleware that spun in its teardown: ``bounded_teardown``). 1 if a process started
    by its executable exited otherwise than with 0 (or -2 with a window that begins before
    :data:`STARTS_WINDOW`'s 0.3 s: Python's own start, before any handler of ours), else 0;
    the modules' outcomes are figures, not judged."""
    from hosm_ros.nodes.spinning import TEARDOWN_TIMEOUT  # rclpy, for this subcommand alone

    # The children inherit an ignored SIGINT across exec, a handler as the default action:
    # set for the Popen calls alone, so that the probe itself stays stoppable.
    start_as = signal.SIG_IGN if ignored else signal.SIG_DFL
    rng = random.Random(seed)
    outcomes = {via: {"exit 0": 0, "killed by the signal (-2)": 0, "another status": 0, "stop lost": 0,
                      "'Exception ignored' logged": 0, "teardown ended at its bound": 0} for via in vias}
    env = environment(PROFILE)
    with tempfile.TemporaryDirectory(prefix="middleware_probe-") as tmp, BusyProcesses(busy):
        for k in range(rounds):
            delay = rng.uniform(*window)
            for via in vias:
                logs = {name: Path(tmp) / f"{name}.log" for name in ("plant_simulator", "hardware_driver")}
                previous = signal.signal(signal.SIGINT, start_as)
                try:
                    procs = {name: subprocess.Popen(_start_argv(name, via, k), env=env, stdin=subprocess.DEVNULL,
                                                    stdout=log.open("w"), stderr=subprocess.STDOUT,
                                                    start_new_session=True)
                             for name, log in logs.items()}
                finally:
                    signal.signal(signal.SIGINT, previous)
                time.sleep(delay)
                for proc in procs.values():
                    proc.send_signal(signal.SIGINT)
                codes = {}
                for name, proc in procs.items():
                    stacks = ""
                    try:
                        codes[name] = proc.wait(timeout=EXIT_TIMEOUT)
                    except subprocess.TimeoutExpired:
                        stacks = f"--- py-spy dump --native\n{_stacks(proc)}\n"
                        codes[name] = "stop lost"
                    count = outcomes[via]
                    code = codes[name]
                    count["exit 0" if code == 0 else "killed by the signal (-2)" if code == -signal.SIGINT
                          else "stop lost" if code == "stop lost" else "another status"] += 1
                    text = logs[name].read_text(errors="replace")
                    count["'Exception ignored' logged"] += "Exception ignored" in text
                    count["teardown ended at its bound"] += f"Timeout (0:00:{TEARDOWN_TIMEOUT:02.0f})!" in text
                    if code not in (0, -signal.SIGINT) or (code != 0 and via == "executable"):
                        print(f"--- round {k + 1}, {via}, {name}: {code}; {stacks}its log's end:\n{text[-4000:]}")
                print(f"round {k + 1}, {via}: SIGINT {delay:.3f} s after the start: {codes}", flush=True)
    print(f"{rounds} rounds beside {busy} busy processes, SIGINT {window[0]}-{window[1]} s after "
          f"the start (seed {seed}), started with SIGINT {'ignored' if ignored else 'at its default'}; processes:")
    for via in vias:
        print(f"  by {via}: " + ", ".join(f"{what} {n}" for what, n in outcomes[via].items()))
    bad = outcomes.get("executable", {})
    killed = bad.get("killed by the signal (-2)") if window[0] >= STARTS_WINDOW[0] else 0
    return 1 if bad.get("another status") or bad.get("stop lost") or killed else 0


def span(runs: list[dict], key: str, fmt: str) -> str:
    """``min-max`` of ``key`` over ``runs`` (one value when they are equal)."""
    low, high = (f"{f(r[key] for r in runs):{fmt}}" for f in (min, max))
    return low if low == high else f"{low}-{high}"


def compare(cases: dict, rounds: int) -> None:
    """Run each case of ``cases`` (name: keyword arguments of :func:`run`) ``rounds`` times,
    interleaved; print each run, then a table by case."""
    results = {name: [] for name in cases}
    with tempfile.TemporaryDirectory(prefix="middleware_probe-") as tmp:
        for k in range(rounds):
            for name, kwargs in cases.items():
                r = run(log=Path(tmp) / "run.log", **kwargs)
                results[name].append(r)
                print(f"round {k + 1}, {name}: {r['in_period']:.2f} % in period, command latency p99 "
                      f"{r['p99']:.3f} / max {r['max']:.1f} ms, controller missed {r['missed']} states, "
                      f"{r['trips']} watchdog trips, simulator stalls {r['stalls']} ({r['stalled_ms']:.0f} ms), "
                      f"ros2 calls: {r['calls']}, {r['kept']}, busiest CPU's real-time time "
                      f"{'n/a' if r['rt_most'] is None else format(r['rt_most'], '.0f') + ' ms'} of a period, "
                      f"{r['stolen']} jiffies stolen", flush=True)
    print("\n| case | runs | answered in period | command latency p99 | max | controller missed states "
          "| watchdog trips |\n|---|---|---|---|---|---|---|")
    for name, rs in results.items():
        print(f"| {name} | {len(rs)} | {span(rs, 'in_period', '.2f')} % | {span(rs, 'p99', '.2f')} ms "
              f"| {span(rs, 'max', '.1f')} ms | {span(rs, 'missed', 'd')} | {', '.join(str(r['trips']) for r in rs)} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    def comparison(name: str, text: str, rounds: int, duration: float = 6.05, busy: bool = False) -> None:
        """A subcommand of interleaved runs: --rounds, --duration (and --busy)."""
        p = sub.add_parser(name, help=text)
        p.add_argument("--rounds", type=int, default=rounds, help=f"runs per case (default {rounds})")
        p.add_argument("--duration", type=float, default=duration, help=f"s of each run (default {duration:g}"
                       + (", one Figure 2 cycle)" if duration == 6.05 else ")"))
        if busy:
            p.add_argument("--busy", type=int, default=0, help="busy processes at normal priority beside each run "
                                                               "(default 0; make bench's loaded runs: 2)")

    comparison("heartbeat", "Fast DDS's 3 s writer heartbeat against the shipped 100 ms", 3)
    comparison("joiners", "the graph alone against the graph beside ros2 param get calls", 2, 20.0)
    comparison("rtlimit", f"the graph alone against the graph beside a spinner at SCHED_FIFO {SPINNER_PRIORITY} "
                          "and at normal priority, pinned to the last CPU", 2)
    comparison("recorder", "the recorder at SCHED_FIFO 20 (shipped) against niceness -10, with a bag", 3, busy=True)
    comparison("pinning", "the shipped overlay (any CPU) against the loop split over two CPUs by cpu_affinity, "
                          "with a bag", 3, busy=True)
    st = sub.add_parser("starts", help="a simulator and a driver sent SIGINT during their start, started by "
                                       "their executables and by python -m")
    st.add_argument("--rounds", type=int, default=100, help="rounds (default 100)")
    st.add_argument("--busy", type=int, default=2, help="busy processes at normal priority beside (default 2)")
    st.add_argument("--seed", type=int, default=1, help="seed of the signals' instants (default 1)")
    st.add_argument("--ignored", action="store_true", help="start the nodes with SIGINT ignored, as a background "
                                                           "job of a non-interactive shell")
    st.add_argument("--window", type=float, nargs=2, default=STARTS_WINDOW, metavar=("FROM", "TO"),
                    help="s after the start between which the SIGINT comes (default %(default)s; 2.5 2.5: the "
                    "running loop's exit)")
    st.add_argument("--via", choices=("executables", "modules", "both"), default="both",
                    help="how the nodes are started: their executables, python -m their modules, or both in turn "
                    "(default)")
    a = ap.parse_args(argv)
    if a.what == "starts":
        if not 0 <= a.window[0] <= a.window[1]:
            ap.error(f"--window: FROM must be at least 0 and at most TO, got {a.window[0]} {a.window[1]}")
        return starts(a.rounds, a.busy, a.seed, a.ignored, tuple(a.window), {"executables": VIAS[:1], "modules": VIAS[1:], "both": VIAS}[a.via])
    if a.what in ("recorder", "pinning"):
        print(rt_limit_text(), flush=True)
        shipped = REPO / "config" / "realtime.yaml"
        shipped_case, case, changes = {
            "recorder": ("recorder at SCHED_FIFO 20 (shipped)", "recorder at niceness -10",
                         {"bag_recorder": {"realtime_priority": 0, "nice": -10}}),
            "pinning": ("any CPU (shipped)", "the simulator and the reference on CPU 0, the controller and the "
                        "recorder on CPU 1", {node: {"cpu_affinity": cpu} for node, cpu in PINNED.items()}),
        }[a.what]
        with tempfile.TemporaryDirectory(prefix="middleware_probe-") as tmp:
            variant = Path(tmp) / f"{a.what}.yaml"
            overlay = yaml.safe_load(shipped.read_text())
            for node, values in changes.items():
                overlay[node]["ros__parameters"].update(values)
            variant.write_text(yaml.safe_dump(overlay))
            common = {"profile": PROFILE, "duration": a.duration, "busy": a.busy}
            compare({shipped_case: {**common, "overlay": shipped}, case: {**common, "overlay": variant}}, a.rounds)
    elif a.what == "rtlimit":
        print(rt_limit_text(), flush=True)
        compare({"alone": {"profile": PROFILE, "duration": a.duration},
                 f"beside a spinner at SCHED_FIFO {SPINNER_PRIORITY}": {"profile": PROFILE, "duration": a.duration,
                                                                        "spinner": "fifo"},
                 "beside a spinner at normal priority": {"profile": PROFILE, "duration": a.duration,
                                                         "spinner": "normal"}}, a.rounds)
    elif a.what == "heartbeat":
        with tempfile.TemporaryDirectory(prefix="middleware_probe-") as tmp:
            slow = profile_with_heartbeat(*FASTDDS_DEFAULT_HEARTBEAT, Path(tmp) / "3s.xml")
            compare({"heartbeat 3 s (Fast DDS)": {"profile": slow, "duration": a.duration},
                     "heartbeat 100 ms (shipped)": {"profile": PROFILE, "duration": a.duration}}, a.rounds)
    else:
        if not (BIN / "ros2").exists():
            sys.exit(f"middleware_probe: no {BIN / 'ros2'}; make test installs it (HOSM_ROS2_TOOLS)")
        compare({"alone": {"profile": PROFILE, "duration": a.duration},
                 "beside ros2 param get": {"profile": PROFILE, "duration": a.duration, "join": True}}, a.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
