"""The whole graph through ``hosm-bringup``: lock-step equals ``hosm-sim``; real time tracks.

* Lock-step, SISO and MIMO, the full Figure 2 task, the bench plant (the default of
  both): the bag's signals (``signals_from_bag``) equal those of
  :func:`hosm_ros.core.closedloop.simulate` with the same seed, bit for bit: the ROS
  graph runs the very same sequence of floating-point operations. ``hosm-analyze --json`` on the bag prints the metrics
  ``hosm-sim --json`` prints, and the bag's settings hold every node parameter and
  the gain table's horizon.
* Real time, 3 s: it runs, every sample's command is finite and within +-10 V, most
  samples are answered, and, when the machine let most commands arrive within their
  period, it tracks (max error below a loose bound). A machine that cannot hold the
  1 kHz schedule, or deliver most commands in period, skips with its figures.
* Failure and Ctrl-C: a node stopping on a bad parameter stops the bring-up with its
  exit status and message; SIGINT mid-run stops every node and leaves a complete bag.

Each run prints the simulator's summary (speed, command counts, latencies).
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")

from hosm_ros.bag import reader as bag_reader  # noqa: E402
from hosm_ros.bench import MachineLoad  # noqa: E402
from hosm_ros.core.closedloop import simulate  # noqa: E402
from hosm_ros.core.control import ControllerParams  # noqa: E402
from hosm_ros.core.gains import load_gain_table  # noqa: E402
from hosm_ros.core.plant import plant_preset  # noqa: E402
from hosm_ros.core.trajectory import Trajectory, TrajectoryParams  # noqa: E402
from hosm_ros.paths import config_file  # noqa: E402
from realtime_runs import REALTIME_MAX_ERROR, require_held_loop, same_metric  # noqa: E402
from test_hardware_driver import driver_summary  # noqa: E402

BIN = Path(sys.executable).parent
T = 1e-3  # s, the sampling period of config/hosm.yaml
SEED = 3
LOCKSTEP_TIMEOUT = 900  # s: 6049 samples; about 1000 samples/s on an idle 2-core machine
REALTIME_DURATION = 3.0  # s
REALTIME_ANSWERED = 0.8  # share of the samples with a recorded answer (in period or late)


pytestmark = pytest.mark.slow


def _bringup(tmp_path: Path, env: dict, *args: str, timeout: float) -> tuple[Path, str]:
    bag = tmp_path / "run.mcap"
    proc = subprocess.run([str(BIN / "hosm-bringup"), "--bag", str(bag), *args], env=env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout)
    log = bag.with_suffix(".log")
    text = proc.stderr + (log.read_text() if log.exists() else "")
    assert proc.returncode == 0, text
    assert bag.is_file(), text
    summary = [line for line in text.splitlines() if "[plant_simulator]" in line and "summary:" in line]
    print(summary[-1] if summary else "no simulator summary")
    return bag, text


def _run(name: str, *args: str, env: dict) -> str:
    proc = subprocess.run([str(BIN / name), *args], env=env, stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def assert_same_run(recorded: dict, offline: dict) -> None:
    """The bag's signals (``signals_from_bag``) are ``offline``'s (``simulate``'s), bit for
    bit: every sample on its instant, every state, reference, command and surface."""
    n = len(offline["t"])
    assert np.array_equal(recorded["sample"], np.arange(n))
    assert np.array_equal(np.round(recorded["t"] * 1e9).astype(np.int64), recorded["sample"] * round(T * 1e9))
    for key in ("position", "velocity", "pressure_p", "pressure_n", "position_ref", "velocity_ref",
                "pressure_ref", "u_p", "u_n", "surface", "sigma_2", "air_consumed", "true_pressure_n"):
        assert np.array_equal(recorded[key], offline[key]), key
    assert np.array_equal(recorded["saturated"], offline["saturated"].astype(bool))
    assert np.array_equal(recorded["phase"], offline["phase"])


@pytest.mark.parametrize("mode", ["siso", "mimo"])
def test_lockstep_equals_offline(mode, tmp_path, ros_env):
    bag, text = _bringup(tmp_path, ros_env, "--mode", mode, "--timing", "lockstep", "--seed", str(SEED),
                         timeout=LOCKSTEP_TIMEOUT)
    # hosm-sim's plant and the simulator's default: the bench preset (valve lag, one period of delay)
    result = simulate(plant_preset("bench", seed=SEED), ControllerParams(mode=mode),
                      load_gain_table(config_file("gains_default.csv")), Trajectory(TrajectoryParams()))
    s = bag_reader.signals_from_bag(bag)
    n = len(result.signals["t"])
    assert len(s["sample"]) == n, text
    assert (s["missing_commands"], s["missing_reference"], s["missing_status"], s["missing_truth"]) == (0, 0, 0, 0)
    assert_same_run(s, result.signals)
    # The recorder's log time on sim time is the sim time at reception (the last /clock
    # received before): the simulator publishes /clock = t_k, then state and truth k, and
    # waits for command k before t_{k+1}, so these three are logged at their own stamps.
    late = {}
    for log_time, topic, _, data in bag_reader.iter_raw_messages(
            bag, [bag_reader.STATE_TOPIC, bag_reader.TRUTH_TOPIC, bag_reader.COMMAND_TOPIC]):
        if log_time != bag_reader.time_from_cdr(data):
            late[topic] = late.get(topic, 0) + 1
    assert not late, late

    # What a user types: hosm-analyze on the bag prints what hosm-sim printed.
    analyzed = json.loads(_run("hosm-analyze", "--json", str(bag), env=ros_env))
    printed = json.loads(_run("hosm-sim", "--mode", mode, "--seed", str(SEED), "--json", env=ros_env))
    keys = [k for k in printed if k != "settings"]
    assert len(keys) >= 10, keys
    different = {k: (analyzed.get(k), printed[k]) for k in keys if not same_metric(analyzed.get(k), printed[k])}
    assert not different, different
    # The run's settings, from the bag's MCAP metadata: every node parameter and the table.
    settings = analyzed["settings"]
    assert (settings["mode"], settings["seed"]) == (mode, SEED)
    assert settings["parameters"]["controller"]["mode"] == mode
    assert settings["parameters"]["plant_simulator"]["seed"] == SEED
    assert settings["parameters"]["controller"]["alpha"] == ControllerParams().alpha
    table = load_gain_table(config_file(settings["gains_file"]))
    assert (settings["gain_table"]["t_F_s"], settings["gain_table"]["epsilon_s"]) == (table.t_F, table.epsilon)


@pytest.mark.parametrize("delay", [0, 2])
def test_lockstep_equals_offline_with_another_delay(delay, tmp_path, ros_env):
    # With a delay of at least one period (the bench preset's 1, above) the simulator
    # integrates the next period while the controller computes its answer; with 0 it waits
    # for the answer first; with 2 two answers are queued. Either way the same steps and
    # noise draws in the same order: hosm-sim's run, bit for bit (its first 2 s: the rest
    # and the first move).
    params = yaml.safe_load(config_file("hosm.yaml").read_text())
    params["plant_simulator"]["ros__parameters"]["delay"] = delay
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(params))
    bag, text = _bringup(tmp_path, ros_env, "--timing", "lockstep", "--seed", str(SEED), "--duration", "2.0",
                         "--params", str(params_file), timeout=LOCKSTEP_TIMEOUT)
    result = simulate(plant_preset("bench", seed=SEED, delay=delay), ControllerParams(),
                      load_gain_table(config_file("gains_default.csv")), Trajectory(TrajectoryParams()))
    s = bag_reader.signals_from_bag(bag)
    n = len(s["sample"])
    assert n == round(2.0 / T) + 1, text
    assert np.any(np.abs(s["velocity_ref"]) > 0.1)  # the carriage moved
    assert_same_run(s, {key: value[:n] for key, value in result.signals.items()})


def test_realtime_runs_and_tracks(tmp_path, ros_env):
    with MachineLoad() as load:
        bag, text = _bringup(tmp_path, ros_env, "--mode", "siso", "--timing", "realtime", "--duration",
                             str(REALTIME_DURATION), timeout=120)
    busy = "; " + load.describe()
    m = re.search(r"summary: (\d+) samples in [0-9.]+ s wall, (\d+) skipped.*?answered in period \d+ "
                  r"\(([0-9.]+) %\).*?watchdog timeouts (\d+).*?own stalls \d+ \(([0-9.]+) ms\).*?"
                  r"command latency (p50 [^;]*)", text)
    assert m, text
    total, skipped, in_period, trips, stalled, latency = (int(m.group(1)), int(m.group(2)), float(m.group(3)),
                                                          int(m.group(4)), float(m.group(5)) * 1e-3, m.group(6))
    assert total == round(REALTIME_DURATION / T) + 1
    s = bag_reader.signals_from_bag(bag, hold_commands=True)  # as hosm-analyze: every state counts
    assert np.all(np.isfinite(s["u_p"])) and np.all(np.abs(s["u_p"]) <= 10.0)
    assert np.all(np.isfinite(s["u_n"])) and np.all(np.abs(s["u_n"]) <= 10.0)
    answered = int(np.count_nonzero(s["answered"])) / total
    error = float(np.nanmax(np.abs(s["position"] - s["position_ref"])))
    figures = (f"real time: {skipped} of {total} samples skipped (overruns), {100 * answered:.1f} % answered "
               f"(recorded), {in_period:.1f} % in period, {trips} watchdog trips, latency {latency}, "
               f"max |error| {error * 1e3:.3f} mm"
               f"{busy}")
    print(figures)
    # The answered share needs a machine that let the controller run: one run beside the
    # load, with 99 overruns and 85 % in period, had 76 % answered.
    require_held_loop(figures, skipped=skipped / total, in_period=in_period / 100, watchdog_trips=trips,
                      own_stalled=stalled)
    assert answered >= REALTIME_ANSWERED, figures + "\n" + text
    assert error < REALTIME_MAX_ERROR, figures + "\n" + text


def test_hardware_path_runs_and_tracks(tmp_path, ros_env):
    """``--driver hardware --daq fake``: hardware_driver and fake_daq instead of the
    simulator, with the same real-time settings, bag and exit status; it runs, the
    driver's states are answered and it tracks (loosely, as the simulator's run)."""
    bag, text = _bringup(tmp_path, ros_env, "--driver", "hardware", "--daq", "fake", "--board-watchdog", "0.05",
                         "--duration", str(REALTIME_DURATION), timeout=120)
    assert "[bringup] started fake_daq" in text and "[bringup] started hardware_driver" in text, text
    assert "[bringup] started plant_simulator" not in text, text
    assert "[hardware_driver]" in text and "real time: SCHED_FIFO priority 40" in text, text
    analyzed = json.loads(_run("hosm-analyze", "--json", str(bag), env=ros_env))
    settings = analyzed["settings"]
    assert (settings["driver"], settings["daq"], settings["board_watchdog_s"]) == ("hardware", "fake", 0.05)
    assert "board watchdog 0.05 s" in text, text
    assert "hardware_driver" in settings["parameters"] and "plant_simulator" not in settings["parameters"]
    # What holds whatever the machine: every sample the board sent was published, or dropped
    # by the driver as an overrun (test_hardware_driver's rule, 5 sent before it listened),
    # and every command recorded is finite and within the valves' range.
    board = re.search(r"fake_daq summary: (\d+) samples sent.*board watchdog trips (\d+)", text)
    assert board, text
    driver = driver_summary(text)
    sent, accounted = int(board.group(1)), driver["samples"] + driver["overruns"]
    assert sent - 5 <= accounted <= sent, text
    s = bag_reader.signals_from_bag(bag, hold_commands=True)
    total = len(s["sample"])
    assert total > 0, text
    assert np.all(np.isfinite(s["u_p"])) and np.all(np.abs(s["u_p"]) <= 10.0)
    assert np.all(np.isfinite(s["u_n"])) and np.all(np.abs(s["u_n"]) <= 10.0)
    answered = int(np.count_nonzero(s["answered"])) / total
    error = float(np.nanmax(np.abs(s["position"] - s["position_ref"])))
    loop = analyzed["loop_health"]
    in_period, trips = loop["driver_answered_in_period"], loop["driver_watchdog_trips"]
    skipped = loop["sample_gaps"] / (loop["states"] + loop["sample_gaps"])  # the board's overruns
    figures = (f"hardware path: {total} states recorded of {driver['samples']} published, "
               f"{100 * skipped:.1f} % of the samples skipped, {100 * answered:.1f} % answered (recorded), "
               f"driver: {100 * in_period:.1f} % in period, {trips} watchdog trips, max |error| {error * 1e3:.3f} mm")
    print(figures)
    # The rest needs a machine that let the loop (and the recorder below it) run: one CI
    # run on a starved host answered 28 % in period, and its recorder, at SCHED_FIFO 20
    # under the loop's 40, kept 1040 of 2896 states.
    require_held_loop(figures, skipped=skipped, in_period=in_period, watchdog_trips=trips)
    # A live driver's writes to the board are at most command_timeout plus a period apart:
    # the board's own watchdog trips only in a stop of the driver's own (none on a quiet
    # machine; the host's, on a loaded one).
    assert int(board.group(2)) <= driver["own_stalls"], text
    assert total > 0.5 * REALTIME_DURATION / T, text  # the recorder kept most of the states
    assert answered >= REALTIME_ANSWERED, text
    assert error < REALTIME_MAX_ERROR, text


@pytest.mark.parametrize("args, option", [
    (("--driver", "hardware", "--timing", "lockstep"), "--driver"),
    (("--daq", "fake"), "--daq"),
    (("--driver", "hardware", "--board-watchdog", "0.05"), "--board-watchdog"),  # a real board's is its own
    (("--driver", "hardware", "--daq", "fake", "--board-watchdog", "-1"), "--board-watchdog"),
    (("--driver", "hardware", "--daq", "fake", "--board-watchdog", "inf"), "--board-watchdog"),
    (("--rt-priority", "25"), "--rt-priority"),  # not above the reference's 30 (config/realtime.yaml)
    (("--graph-timeout", "0"), "--graph-timeout"),  # the simulator's 0 would wait for ever
])
def test_bringup_refuses_a_driver_or_priority_it_cannot_run(args, option, tmp_path, ros_env):
    proc = subprocess.run([str(BIN / "hosm-bringup"), "--no-bag", *args], env=ros_env, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"error: {option}: " in proc.stderr, proc.stderr
    assert "[controller]" not in proc.stderr  # no node was started


@pytest.mark.parametrize("record", [True, False])
def test_bringup_starts_the_simulator_on_the_graphs_subscriptions(record, tmp_path):
    """The graph starts at once: the simulator's wait before sample 0 names the
    controller's, the reference's and (recording) the recorder's subscriptions, those
    bring-up's hardware-path check looks for plus the simulator's own topics."""
    from hosm_ros.bringup import ENDPOINTS, Bringup, build_parser

    args = ["--timing", "lockstep"] + (["--bag", str(tmp_path / "x.mcap")] if record else ["--no-bag"])
    argv = Bringup(build_parser().parse_args(args)).children["plant_simulator"].argv
    given = next(a.split(":=", 1)[1] for a in argv if a.startswith("wait_for_subscriptions:="))
    pairs = {tuple(entry.split()) for entry in yaml.safe_load(given).split(", ")}
    nodes = ("controller", "bag_recorder") if record else ("controller",)
    expected = {(node, topic.lstrip("/")) for node in nodes for kind, topic in ENDPOINTS[node] if kind == "sub"}
    expected |= {("reference", "actuator/state")} | ({("bag_recorder", "plant/truth")} if record else set())
    assert pairs == expected


@pytest.mark.parametrize("overlay, message", [
    ({"fake_daq": {"ros__parameters": {"realtime_priority": 40}}}, r"'fake_daq' is not a section"),
    ({"bag_recorder": {"ros__parameters": {"realtime_priority": 45}}},
     r"the loop's SCHED_FIFO priority 40 must exceed bag_recorder's 45"),
])
def test_bringup_refuses_an_overlay_that_is_not_one(overlay, message, tmp_path, ros_env):
    """``--realtime FILE``: a section of no node of the graph, or a recorder (now a node with
    the real-time parameters like the others) that could preempt the loop."""
    base = yaml.safe_load(config_file("realtime.yaml").read_text())
    path = tmp_path / "overlay.yaml"
    path.write_text(yaml.safe_dump({**base, **overlay}))
    proc = subprocess.run([str(BIN / "hosm-bringup"), "--no-bag", "--realtime", str(path)], env=ros_env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "error: --realtime: " in proc.stderr and re.search(message, proc.stderr), proc.stderr


# -- bring-up on failure and on Ctrl-C ----------------------------------------------------
def test_bringup_exits_with_the_failing_nodes_status(tmp_path, ros_env):
    """A node that stops at start (a bad parameter) stops the bring-up with its status,
    its message on stderr, and the others stopped; the bag is still a complete file."""
    params = yaml.safe_load(config_file("hosm.yaml").read_text())
    params["controller"]["ros__parameters"]["alpha"] = -1.0
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(params))
    bag = tmp_path / "bad.mcap"
    proc = subprocess.run([str(BIN / "hosm-bringup"), "--timing", "lockstep", "--duration", "1", "--params", str(bad),
                           "--bag", str(bag)], env=ros_env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "controller exited with status 2" in proc.stderr
    assert "invalid parameter alpha" in proc.stderr
    info = json.loads(_run("hosm-bag", "info", "--json", str(bag), env=ros_env))
    assert info["complete"], info["status"]


def test_bringup_refuses_two_sampling_periods(tmp_path, ros_env):
    """One node's sampling_period changed in a copy of the parameter file: refused before
    any node starts (the lock-step loop would wait 2 s for every other reference)."""
    params = yaml.safe_load(config_file("hosm.yaml").read_text())
    params["reference"]["ros__parameters"]["sampling_period"] = 0.002
    bad = tmp_path / "two_periods.yaml"
    bad.write_text(yaml.safe_dump(params))
    proc = subprocess.run([str(BIN / "hosm-bringup"), "--timing", "lockstep", "--duration", "1", "--params", str(bad),
                           "--no-bag"], env=ros_env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "sampling_period: differs between the nodes" in proc.stderr and "reference 0.002 s" in proc.stderr, proc.stderr
    assert "[controller]" not in proc.stderr  # no node was started


def test_bringup_stops_cleanly_on_ctrl_c(tmp_path, ros_env):
    """SIGINT (Ctrl-C in the terminal) mid-run: the nodes stop, the bag is complete and
    says it was interrupted, and the exit status is 130, the shell's for SIGINT."""
    bag = tmp_path / "interrupted.mcap"
    proc = subprocess.Popen([str(BIN / "hosm-bringup"), "--timing", "realtime", "--duration", "60",
                             "--bag", str(bag)], env=ros_env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (bag.exists() and bag.stat().st_size > 300_000):  # the loop runs: chunks reach the disk
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no data recorded"
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted; stopping the nodes" in err
    info = json.loads(_run("hosm-bag", "info", "--json", str(bag), env=ros_env))
    assert info["complete"], info["status"]
    assert info["metadata"]["hosm_ros_recording"]["stop"] == "SIGINT"
    assert info["messages"] > 1000
