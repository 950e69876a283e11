"""The real-time graph beside other work: two busy processes at normal priority.

A robot's computer runs other processes beside its loop. With the real-time settings
of ``config/realtime.yaml`` (the loop at ``SCHED_FIFO`` 40, the reference and the
recorder below it) normal-priority load must not reach the loop: the test starts two
processes that spin on the CPU (a core's worth each, the machine's two cores), runs
``hosm-bringup --timing realtime`` for 3 s beside them, stops them, and checks that
the graph ran, kept answering and tracked. How well it does against the floor is
``make bench``'s business (it prints the figures); this checks that it works.

Skipped where SCHED_FIFO cannot be set (no root, no CAP_SYS_NICE or RLIMIT_RTPRIO):
at normal priority the busy processes share the cores with the loop, which is the
case the settings exist for.
"""

from __future__ import annotations

import os
import re
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hosm_ros.bag import reader as bag_reader  # noqa: E402
from hosm_ros.bench import BUSY_PROCESSES, BusyProcesses, MachineLoad  # noqa: E402

BIN = Path(sys.executable).parent
T = 1e-3  # s
DURATION = 3.0  # s of the graph's run
RUN_TIMEOUT = 120  # s, bring-up included
ANSWERED = 0.8  # share of the samples with a recorded answer (test_graph.py's bound alone)
MAX_ERROR = 5e-3  # m, loose: the loop runs on a general-purpose kernel (test_graph.py's, its plant too)
LOOP_PRIORITY = 40  # config/realtime.yaml's
# A tracking error past MAX_ERROR is excused (a skip, not a pass) only where the loop
# was held up by something the test did not start, and its own code says it was not the
# cause (no node logged a slow turn, "took N ms in the loop's thread": HotSubscriptions
# times its in-loop callbacks): commands in period (the simulator's count) below
# IN_PERIOD, as test_graph.py judges it, or the simulator's process stopped for more
# than OWN_STALLS s in all (its own stalls: normal-priority load cannot stop a
# SCHED_FIFO 40 thread; the host or the kernel's real-time limit can, and the plant runs
# on the held command meanwhile: a 52.5 ms stop once took the error past MAX_ERROR,
# 2026-12-24).
IN_PERIOD = 0.9
OWN_STALLS = 0.020

pytestmark = pytest.mark.slow


def _may_set_fifo() -> bool:
    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= LOOP_PRIORITY


def test_busy_processes_spin_until_stopped():
    """The load is real and goes away: each process spins (CPU time grows), and none is
    left after the block."""
    with BusyProcesses(BUSY_PROCESSES) as busy:
        procs = list(busy.procs)
        assert len(procs) == BUSY_PROCESSES
        ticks = []
        for _ in range(2):  # utime, field 14 of /proc/PID/stat (12th after the command's ')')
            ticks.append([int(Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()[11]) for p in procs])
            subprocess.run(["sleep", "0.5"], check=True)
        assert all(b > a for a, b in zip(*ticks)), ticks  # they spin
        assert all(p.poll() is None for p in procs)
    assert all(p.returncode is not None for p in procs)  # stopped and reaped


@pytest.mark.skipif(not _may_set_fifo(), reason="SCHED_FIFO is not permitted here (root or RLIMIT_RTPRIO "
                                                 "needed): normal-priority load shares the cores with the loop")
def test_graph_runs_and_tracks_beside_busy_processes(tmp_path, ros_env):
    bag = tmp_path / "loaded.mcap"
    with MachineLoad() as load, BusyProcesses(BUSY_PROCESSES):
        proc = subprocess.run([str(BIN / "hosm-bringup"), "--timing", "realtime", "--duration", str(DURATION),
                               "--bag", str(bag)], env=ros_env, stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=RUN_TIMEOUT)
    log = bag.with_suffix(".log")
    text = proc.stderr + (log.read_text() if log.exists() else "")
    assert proc.returncode == 0, text
    assert "real time: SCHED_FIFO priority 40" in text, text  # the overlay reached the loop's nodes
    assert "[bag_recorder]: real time: SCHED_FIFO priority 20" in text, text  # and the recorder, below them
    s = bag_reader.signals_from_bag(bag, hold_commands=True)
    total = round(DURATION / T) + 1
    assert np.all(np.isfinite(s["u_p"])) and np.all(np.abs(s["u_p"]) <= 10.0)
    answered = int(np.count_nonzero(s["answered"])) / total
    error = float(np.nanmax(np.abs(s["position"] - s["position_ref"])))
    summary = [line for line in text.splitlines() if "[plant_simulator]" in line and "summary:" in line]
    figures = (f"beside {BUSY_PROCESSES} busy processes: {100 * answered:.1f} % answered (recorded), max |error| "
               f"{error * 1e3:.3f} mm; {load.describe()}")
    print(f"\n{figures}\n{summary[-1] if summary else text}")
    assert answered >= ANSWERED, text
    in_period = re.search(r"answered in period \d+ \(([0-9.]+) %\)", summary[-1] if summary else "")
    stalled = re.search(r"own stalls \d+ \(([0-9.]+) ms\)", summary[-1] if summary else "")
    assert in_period and stalled, text
    if error >= MAX_ERROR and not re.search(r"took [0-9.]+ ms in the loop's thread", text):
        if float(in_period.group(1)) < 100 * IN_PERIOD:
            pytest.skip(f"the loop was held up by other real-time work here ({in_period.group(1)} % in period): "
                        + figures)
        if float(stalled.group(1)) > 1e3 * OWN_STALLS:
            pytest.skip(f"the simulator's process was stopped for {stalled.group(1)} ms in all (the host or the "
                        f"kernel's real-time limit, not the busy processes): " + figures)
    assert error < MAX_ERROR, text
