#!/usr/bin/env python3
# Copyright 2026 hosm_ros contributors
# Licensed under the Apache License, Version 2.0
"""Interleaved real-time runs with Fast DDS's 3 s writer heartbeat and with the shipped
profile's 100 ms: the table of docs/realtime.md, "The 1 Hz silences", by one command.

Each round runs ``hosm-bringup --timing realtime`` (no bag) once per profile, in turn,
so that both see the same host over the same minutes. The two profiles differ only in
the heartbeat: the 3 s one is ``config/fastdds.xml`` with Fast DDS's default period put
back (``FASTRTPS_DEFAULT_PROFILES_FILE`` names either). Printed per run and per profile:
answered in period and the command latency p99 (the simulator's count), the states the
controller missed, the driver-side watchdog trips, and the host's stolen CPU meanwhile.

Run with the venv's interpreter, on a machine with nothing else running::

    .venv/bin/python tools/heartbeat_ab.py [--rounds 3] [--duration 6.05]
"""

import argparse
import os
import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PROFILE = REPO / "config" / "fastdds.xml"
NS = "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"
FASTDDS_DEFAULT_HEARTBEAT = (3, 0)  # s, ns: Fast DDS 2.14's WriterTimes::heartbeatPeriod

SIM = re.compile(r"\[plant_simulator\].*summary: .*?answered in period \d+ \(([0-9.]+) %\).*?"
                 r"watchdog timeouts (\d+).*?command latency p50 [0-9.]+ / p99 ([0-9.]+)")
CONTROLLER = re.compile(r"\[controller\].*summary: .*?missed state samples (\d+)")


def profile_with_heartbeat(sec: int, nanosec: int, path: Path) -> Path:
    """``config/fastdds.xml`` with every writer's heartbeat period set to ``sec`` s + ``nanosec`` ns."""
    ET.register_namespace("", NS)
    tree = ET.parse(PROFILE)
    periods = tree.getroot().findall(f".//{{{NS}}}heartbeatPeriod")
    if not periods:
        sys.exit(f"heartbeat_ab: {PROFILE} has no heartbeatPeriod")
    for period in periods:
        period.find(f"{{{NS}}}sec").text = str(sec)
        period.find(f"{{{NS}}}nanosec").text = str(nanosec)
    tree.write(path, xml_declaration=True, encoding="UTF-8")
    return path


def stolen_jiffies() -> int:
    """The host's stolen CPU time so far, all CPUs (/proc/stat, jiffies)."""
    with open("/proc/stat") as f:
        return int(f.readline().split()[8])


def run(profile: Path, duration: float, log: Path) -> dict:
    """One real-time run of the graph on ``profile``: its figures (a dict)."""
    env = dict(os.environ, FASTRTPS_DEFAULT_PROFILES_FILE=str(profile),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", "93")
    stolen = stolen_jiffies()
    proc = subprocess.run([str(Path(sys.prefix) / "bin" / "hosm-bringup"), "--timing", "realtime",
                           "--duration", f"{duration:g}", "--no-bag", "--log", str(log)],
                          env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    text = proc.stderr + (log.read_text() if log.exists() else "")
    sim, ctl = SIM.search(text), CONTROLLER.search(text)
    if proc.returncode != 0 or not sim or not ctl:
        sys.exit(f"heartbeat_ab: hosm-bringup failed (exit {proc.returncode}):\n{text[-3000:]}")
    return {"in_period": float(sim.group(1)), "trips": int(sim.group(2)), "p99": float(sim.group(3)),
            "missed": int(ctl.group(1)), "stolen": stolen_jiffies() - stolen}


def span(runs: list[dict], key: str, fmt: str) -> str:
    """``min-max`` of ``key`` over ``runs`` (one value when they are equal)."""
    low, high = (f"{f(r[key] for r in runs):{fmt}}" for f in (min, max))
    return low if low == high else f"{low}-{high}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3, help="runs per profile (default 3)")
    ap.add_argument("--duration", type=float, default=6.05, help="s of each run (default 6.05, one Figure 2 cycle)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="heartbeat_ab-") as tmp:
        tmp = Path(tmp)
        profiles = {"3 s (Fast DDS)": profile_with_heartbeat(*FASTDDS_DEFAULT_HEARTBEAT, tmp / "3s.xml"),
                    "100 ms (shipped)": PROFILE}
        results = {name: [] for name in profiles}
        for k in range(a.rounds):
            for name, profile in profiles.items():
                r = run(profile, a.duration, tmp / "run.log")
                results[name].append(r)
                print(f"round {k + 1}, heartbeat {name}: {r['in_period']:.2f} % in period, p99 {r['p99']:.3f} ms, "
                      f"controller missed {r['missed']} states, {r['trips']} watchdog trips, "
                      f"{r['stolen']} jiffies stolen", flush=True)
    print("\n| heartbeat | runs | answered in period | command latency p99 | controller missed states "
          "| watchdog trips |\n|---|---|---|---|---|---|")
    for name, rs in results.items():
        print(f"| {name} | {len(rs)} | {span(rs, 'in_period', '.2f')} % | {span(rs, 'p99', '.2f')} ms "
              f"| {span(rs, 'missed', 'd')} | {', '.join(str(r['trips']) for r in rs)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
