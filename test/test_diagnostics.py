"""/diagnostics and run-time parameters: the shared pieces, and the nodes that use them.

* :class:`hosm_ros.diagnostics.Diagnostics` read back by a second node over DDS: name,
  level, message, values; a failing report function becomes an ERROR, not a crash.
* :func:`hosm_ros.ros_params.declare` at run time: a dynamic parameter is checked against
  its spec and the node's hook, refused with a reason naming it (old value kept), or
  applied; a non-dynamic one is refused as read-only.
* ``reference`` and ``bag_recorder`` started as a user starts them report once a second.
"""

import json
import os
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from hosm_ros.core.errors import ParameterError  # noqa: E402
from hosm_ros.diagnostics import CPU_KEY, ERROR, OK, SPAN_KEY, STALE, WARN, Diagnostics, Report, Window, worst  # noqa: E402
from hosm_ros.nodes.reference import PUBLISH_PERIOD  # noqa: E402
from hosm_ros.ros_params import READ_ONLY_REASON, ParamSpec, declare  # noqa: E402

BIN = os.path.dirname(sys.executable)
WAIT = 30.0  # s: a node's start on a busy 2-core machine


@pytest.fixture(scope="module")
def listener():
    """A node of this process collecting every DiagnosticStatus on /diagnostics, by name."""
    rclpy.init()
    node = rclpy.create_node("_hosm_test_diagnostics")
    node.statuses = {}

    def on_array(msg: DiagnosticArray):
        for s in msg.status:
            node.statuses.setdefault(s.name, []).append(s)

    node.create_subscription(DiagnosticArray, "/diagnostics", on_array, 50)
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


def _wait_status(listener, name, count=1, timeout=WAIT, spin=()) -> list[DiagnosticStatus]:
    """The first ``count`` statuses named ``name``; fails after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while len(listener.statuses.get(name, [])) < count:
        if time.monotonic() > deadline:
            pytest.fail(f"fewer than {count} statuses {name!r} in {timeout:g} s; seen: {sorted(listener.statuses)}")
        rclpy.spin_once(listener, timeout_sec=0.05)
        for node in spin:
            rclpy.spin_once(node, timeout_sec=0.0)
    return listener.statuses[name][:count]


def _values(status: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


# -- the shared pieces ------------------------------------------------------------------------
def test_levels_are_the_message_constants():
    # Written out in hosm_ros.diagnostics so that it imports no ROS package at load time.
    assert (OK, WARN, ERROR, STALE) == (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                                        DiagnosticStatus.STALE)


def test_worst_and_window():
    assert worst() == OK and worst(OK, WARN) == WARN and worst(ERROR, WARN, OK) == ERROR
    w = Window()
    assert w.delta({"a": 3, "b": 0}) == {"a": 3, "b": 0}
    assert w.delta({"a": 5, "b": 0}) == {"a": 2, "b": 0}
    assert w.delta({"a": 5, "b": 7, "c": 1}) == {"a": 0, "b": 7, "c": 1}


def test_reports_reach_another_node(listener):
    reports = iter([Report(OK, "fine", {"rate_hz": 999.5, "safe": False, "count": 3}),
                    Report(WARN, "two late", {"late": 2})])

    def report():
        try:
            return next(reports)
        except StopIteration:
            raise RuntimeError("the report function broke") from None

    node = Node("_hosm_test_reporter")
    diag = Diagnostics(node, "loop", report, hardware_id="bench 1", period=0.2)
    try:
        first, second, third = _wait_status(listener, "_hosm_test_reporter: loop", 3, spin=[node])
    finally:
        diag.destroy()
        node.destroy_node()
    assert (first.level, first.message, first.hardware_id) == (OK, "fine", "bench 1")
    values = _values(first)
    # Every report carries the process's CPU use (% of one core; this process idles).
    assert 0.0 <= float(values.pop(CPU_KEY)) < 200.0
    assert float(values.pop(SPAN_KEY)) > 0.0
    assert values == {"rate_hz": "999.5", "safe": "false", "count": "3"}
    values = _values(second)
    del values[CPU_KEY], values[SPAN_KEY]
    assert (second.level, second.message, values) == (WARN, "two late", {"late": "2"})
    # A report that raises is itself reported, with the reason: the node's loop goes on.
    assert third.level == ERROR and "the report function broke" in third.message


def test_due_publishes_once_a_period(listener):
    node = Node("_hosm_test_due")
    calls = []
    diag = Diagnostics(node, "playback", lambda: calls.append(1) or Report(OK, "x"), period=None)
    try:
        assert diag.timer is None
        diag._next = time.monotonic() + 60.0  # a period that has not passed, whatever the load
        for _ in range(10):
            diag.due()
        assert calls == []
        diag._next = time.monotonic()  # the period has passed
        diag.due()
        diag.due()
        assert calls == [1]
        _wait_status(listener, "_hosm_test_due: playback")
    finally:
        diag.destroy()
        node.destroy_node()


# -- parameters at run time ---------------------------------------------------------------------
def test_dynamic_parameters_checked_then_applied(listener):
    specs = [ParamSpec("gain", float, 1.0, "m/s^3", "a gain", min=0.5, max=10.0, dynamic=True),
             ParamSpec("mode", str, "a", "", "a mode", choices=("a", "b"), dynamic=True),
             ParamSpec("period", float, 1e-3, "s", "a period", min=1e-5, max=0.1)]
    applied = []

    def on_change(changes):
        if changes.get("gain") == 7.0:
            raise ParameterError("gain", "7 m/s^3 is refused by the node itself")
        applied.append(changes)

    node = Node("_hosm_test_dynamic")
    try:
        values = declare(node, specs, on_change)
        # Out of range: rclpy's descriptor check or ours; either way named, and nothing changes.
        result = node.set_parameters([Parameter("gain", value=20.0)])[0]
        assert not result.successful and "gain" in result.reason
        assert node.get_parameter("gain").value == 1.0 and values["gain"] == 1.0
        # Not one of the choices: only our check knows them.
        result = node.set_parameters([Parameter("mode", value="c")])[0]
        assert not result.successful and result.reason == "mode: must be one of 'a', 'b', got 'c'"
        # Refused by the node's hook: its reason, the old value kept.
        result = node.set_parameters([Parameter("gain", value=7.0)])[0]
        assert not result.successful and "refused by the node itself" in result.reason
        assert node.get_parameter("gain").value == 1.0 and applied == []
        # Read-only while running.
        result = node.set_parameters([Parameter("period", value=2e-3)])[0]
        assert not result.successful and READ_ONLY_REASON in result.reason
        # All or nothing: one refused parameter refuses the call.
        result = node.set_parameters_atomically([Parameter("gain", value=2.0), Parameter("period", value=2e-3)])
        assert not result.successful and node.get_parameter("gain").value == 1.0
        # An integer for a float: rclpy refuses the type (ros2 param set gain 3.0 is the way).
        result = node.set_parameters([Parameter("gain", value=3)])[0]
        assert not result.successful and "type" in result.reason
        # Accepted: the hook saw it, the node's dict and the parameter agree.
        assert node.set_parameters([Parameter("gain", value=3.0)])[0].successful
        assert applied == [{"gain": 3.0}] and values["gain"] == 3.0 == node.get_parameter("gain").value
    finally:
        node.destroy_node()


# -- the nodes, as a user starts them -------------------------------------------------------------
def _start(name, *params, tmp_path):
    out = tmp_path / f"{name}.out"
    argv = [os.path.join(BIN, name), "--ros-args", "-r", f"__node:={name}_d{os.getpid()}"]
    for p in params:
        argv += ["-p", p]
    with open(out, "w") as f:
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    return proc, out, f"{name}_d{os.getpid()}"


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(2)
        try:
            return proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()
    return proc.returncode


def test_reference_reports_its_task(listener, tmp_path):
    proc, out, name = _start("reference", tmp_path=tmp_path)
    try:
        first, second = _wait_status(listener, f"{name}: trajectory", 2)
    finally:
        assert _stop(proc) == 0, out.read_text()
    # Real time, no state yet: it publishes the initial rest ahead and waits for the loop
    # (WARN instead if its timer ran late by more than 10 ms on a loaded machine).
    if first.level == WARN:
        assert first.message.startswith("publishing late"), first.message
    else:
        assert first.level == OK and "waiting for the first state sample" in first.message, first.message
    v = _values(second)
    assert float(v["lookahead_ms"]) == 50.0
    assert float(v["ahead_ms"]) <= 50.0 + 1.0, v  # never more than the look-ahead ahead
    # 1 kHz of samples in bursts: over a report period, within a burst of 1000 per s.
    burst = PUBLISH_PERIOD * 1000.0
    assert abs(float(v["rate_hz"]) - 1000.0) <= burst / float(v[SPAN_KEY]) + 1.0, v


def test_recorder_reports_its_recording(listener, tmp_path):
    path = tmp_path / "diag.mcap"
    proc, out, name = _start("bag_recorder", f"path:={path}", tmp_path=tmp_path)
    try:
        statuses = _wait_status(listener, f"{name}: recording", 3)
    finally:
        assert _stop(proc) == 0, out.read_text()
    assert all(s.level == OK for s in statuses), [s.message for s in statuses]
    v = _values(statuses[-1])
    assert v["path"] == str(path) and int(v["missed_gaps_total"]) == 0
    # It records /diagnostics (its own reports at least, one a second): the count grows
    # over the reports, and the topics of the loop are still waiting for publishers.
    counts = [int(_values(s)["messages_total"]) for s in statuses]
    assert counts == sorted(counts) and counts[-1] > counts[0], counts
    assert "/actuator/state" in v["topics_waiting"]


def test_monitor_prints_every_node_once(tmp_path):
    """``hosm-diagnostics --once --json`` with a reference running: its status, as published."""
    proc, out, name = _start("reference", tmp_path=tmp_path)
    try:
        deadline = time.monotonic() + WAIT
        while "task of" not in out.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, out.read_text()
            time.sleep(0.1)
        result = subprocess.run([sys.executable, "-m", "hosm_ros.cli.diagnostics", "--once", "--json",
                                 "--wait", "3"], capture_output=True, text=True, timeout=60)
    finally:
        assert _stop(proc) == 0, out.read_text()
    assert result.returncode == 0, result.stderr
    statuses = json.loads(result.stdout)
    mine = statuses[f"{name}: trajectory"]
    assert mine["level"] == "OK" and mine["values"]["lookahead_ms"] == "50" and mine["age_s"] < 1.5


def test_monitor_says_when_nothing_is_heard():
    # Domain 101: conftest.py gives test runs 1-100, and the default 0 is left to people.
    env = dict(os.environ, ROS_DOMAIN_ID="101")
    result = subprocess.run([sys.executable, "-m", "hosm_ros.cli.diagnostics", "--once", "--wait", "1"],
                            capture_output=True, text=True, timeout=60, env=env)
    assert result.returncode == 1
    assert result.stdout.strip() == "(no status heard)"
    assert f"no /diagnostics heard in 1 s (ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']})" in result.stderr


@pytest.mark.parametrize("argv", [["--json"], ["--wait", "1"], ["--wait=1", "--json"]])
def test_monitor_options_of_once_need_once(argv):
    # The live view would ignore them and run until Ctrl-C: a usage error instead.
    result = subprocess.run([sys.executable, "-m", "hosm_ros.cli.diagnostics", *argv],
                            capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert result.returncode == 2
    assert "only with --once" in result.stderr
