"""The nodes one by one: as a user starts them, and their callbacks in-process.

* Each node, started alone from its console script (``.venv/bin/<name> --ros-args
  -p ...``, with its node name made unique to the test run), shows up in the ROS
  graph with the documented topics and types, and
  exits with status 0 on SIGINT.
* A bad parameter makes it exit with status 2 and a message naming the parameter.
* In-process (no subprocess): the parameter tables and ``ros_params``, the
  controller's reference matching and safe command, the reference node's samples.
* ``config/hosm.yaml`` agrees with the nodes' parameter tables.

The test process joins the ROS graph on the domain ``conftest.py`` chose.
"""

from __future__ import annotations

import importlib
import itertools
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from hosm_ros.core.errors import ParameterError  # noqa: E402
from hosm_ros.core.trajectory import Trajectory, TrajectoryParams  # noqa: E402
from hosm_ros.paths import config_file  # noqa: E402
from messages import Capture  # noqa: E402

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parent.parent
GRAPH_TIMEOUT = 30.0  # s: a node's start (imports, nominal fit, table check) on a busy 2-core machine
EXIT_TIMEOUT = 20.0  # s
_COUNTER = itertools.count()

STATE = ("/actuator/state", "hosm_ros_msgs/msg/ActuatorState")
COMMAND = ("/actuator/command", "hosm_ros_msgs/msg/ValveCommand")
REFERENCE = ("/reference", "hosm_ros_msgs/msg/Reference")
STATUS = ("/controller/status", "hosm_ros_msgs/msg/ControllerStatus")
TRUTH = ("/plant/truth", "hosm_ros_msgs/msg/PlantTruth")
CLOCK = ("/clock", "rosgraph_msgs/msg/Clock")
DIAGNOSTICS = ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")


# -- fixtures and helpers ---------------------------------------------------------------
@pytest.fixture(scope="module")
def graph():
    """A node of the test process, to query the graph (and host in-process nodes)."""
    rclpy.init()
    node = rclpy.create_node("_hosm_test_nodes")
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


def _start(name: str, *params: str, env=None, tmp_path: Path, node_name: str | None = None,
           remaps: tuple[str, ...] = ()) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / f"{name}.out"
    argv = [str(BIN / name), "--ros-args"]
    if node_name:
        argv += ["-r", f"__node:={node_name}"]
    for r in remaps:
        argv += ["-r", r]
    for p in params:
        argv += ["-p", p]
    with open(out, "w") as f:
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, start_new_session=True)
    return proc, out


def _unique(name: str) -> str:
    """``name`` made unique to this test run: a domain shared by chance with another
    run (ROS_DOMAIN_ID is only 1-100) must not make its node pass for ours."""
    return f"{name}_t{os.getpid()}_{next(_COUNTER)}"


def _endpoints(graph, name: str, namespace: str = "/") -> tuple[set, set]:
    try:
        pubs = graph.get_publisher_names_and_types_by_node(name, namespace)
        subs = graph.get_subscriber_names_and_types_by_node(name, namespace)
    except Exception:  # not (yet, or no longer) in the graph
        return set(), set()
    return ({(t, ty) for t, types in pubs for ty in types}, {(t, ty) for t, types in subs for ty in types})


def _wait_for(graph, name: str, pubs: set, subs: set, proc: subprocess.Popen, out: Path,
              namespace: str = "/") -> None:
    deadline = time.monotonic() + GRAPH_TIMEOUT
    have = (set(), set())
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"{name} exited with {proc.returncode}:\n{out.read_text()}")
        if (name, namespace) in graph.get_node_names_and_namespaces():
            have = _endpoints(graph, name, namespace)
            if pubs <= have[0] and subs <= have[1]:
                return
        time.sleep(0.1)
    pytest.fail(f"{name} not in the graph with publishers {pubs} and subscriptions {subs} after "
                f"{GRAPH_TIMEOUT} s; it has {have}\n{out.read_text()}")


def _interrupt(proc: subprocess.Popen, out: Path) -> int:
    os.killpg(proc.pid, signal.SIGINT)
    try:
        return proc.wait(timeout=EXIT_TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        pytest.fail(f"did not exit within {EXIT_TIMEOUT} s of SIGINT:\n{out.read_text()}")


# -- each node alone, as a user starts it ---------------------------------------------------
CASES = {
    "plant_simulator": ([], {STATE, TRUTH, DIAGNOSTICS}, {COMMAND}),
    "plant_simulator lockstep": (["timing:=lockstep"], {STATE, TRUTH, CLOCK, DIAGNOSTICS}, {COMMAND}),
    "controller": ([], {COMMAND, STATUS, DIAGNOSTICS}, {STATE, REFERENCE}),
    "controller sim time": (["use_sim_time:=true", "mode:=mimo"], {COMMAND, STATUS, DIAGNOSTICS},
                            {STATE, REFERENCE, CLOCK}),
    "reference": ([], {REFERENCE, DIAGNOSTICS}, {STATE}),  # the first state sample starts the task
    "reference sim time": (["use_sim_time:=true"], {REFERENCE, DIAGNOSTICS}, {STATE, CLOCK}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_node_in_graph_and_clean_exit(case, graph, ros_env, tmp_path):
    name = case.split()[0]
    params, pubs, subs = CASES[case]
    unique = _unique(name)
    proc, out = _start(name, *params, env=ros_env, tmp_path=tmp_path, node_name=unique)
    try:
        _wait_for(graph, unique, pubs, subs, proc, out)
    finally:
        rc = _interrupt(proc, out) if proc.poll() is None else proc.returncode
    assert rc == 0, out.read_text()
    assert "Traceback" not in out.read_text()


def _in(namespace: str, *endpoints: tuple[str, str]) -> set:
    """The endpoints with their topics below ``namespace``."""
    return {(namespace + topic, typ) for topic, typ in endpoints}


# Namespaced and remapped: the per-sample topics follow the namespace and the remaps;
# /clock and /diagnostics stay absolute (time sources and diagnostic aggregators listen
# there); the controller's command remapped as a bag replay through a new tuning does.
NAMESPACED = {
    "plant_simulator": (["timing:=lockstep"], (), _in("/rig1", STATE, TRUTH) | {CLOCK, DIAGNOSTICS},
                        _in("/rig1", COMMAND)),
    "controller": (["use_sim_time:=true"], ("actuator/command:=replay/command",),
                   {("/rig1/replay/command", COMMAND[1])} | _in("/rig1", STATUS) | {DIAGNOSTICS},
                   _in("/rig1", STATE, REFERENCE) | {CLOCK}),
    "reference": ([], (), _in("/rig1", REFERENCE) | {DIAGNOSTICS}, _in("/rig1", STATE)),
}


@pytest.mark.parametrize("name", sorted(NAMESPACED))
def test_node_namespaced_and_remapped(name, graph, ros_env, tmp_path):
    params, remaps, pubs, subs = NAMESPACED[name]
    unique = _unique(name)
    proc, out = _start(name, *params, env=ros_env, tmp_path=tmp_path, node_name=unique,
                       remaps=("__ns:=/rig1", *remaps))
    try:
        _wait_for(graph, unique, pubs, subs, proc, out, namespace="/rig1")
    finally:
        rc = _interrupt(proc, out) if proc.poll() is None else proc.returncode
    assert rc == 0, out.read_text()


def test_recorder_in_graph_and_clean_exit(graph, ros_env, tmp_path):
    unique = _unique("bag_recorder")
    proc, out = _start("bag_recorder", f"path:={tmp_path / 'alone.mcap'}", env=ros_env, tmp_path=tmp_path,
                       node_name=unique)
    try:
        _wait_for(graph, unique, {DIAGNOSTICS}, set(), proc, out)
        # In the graph from its first line of __init__; ready once the file is open.
        deadline = time.monotonic() + GRAPH_TIMEOUT
        while "recording to" not in out.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "recording to" in out.read_text(), out.read_text()
    finally:
        rc = _interrupt(proc, out) if proc.poll() is None else proc.returncode
    assert rc == 0, out.read_text()
    assert (tmp_path / "alone.mcap").is_file()


BAD = [
    ("plant_simulator", "mass_factor:=-1.0", "mass_factor"),
    ("plant_simulator", "sampling_period:=0.0", "sampling_period"),
    ("plant_simulator", "timing:=bogus", "timing"),
    ("plant_simulator", "seed:=1.5", "seed"),
    ("plant_simulator", "p_p0:=8.0e5", "p_p0"),  # in the table's range, above p_supply: PlantParams says so
    ("plant_simulator", "wait_for_subscriptions:=controller", "wait_for_subscriptions"),  # no topic
    ("controller", "mode:=bogus", "mode"),
    ("controller", "sampling_period:=0.0", "sampling_period"),
    ("controller", "gains_file:=gains_paper.csv", "sampling_period"),  # not holdable at 1 ms
    ("controller", "gains_file:=no_such_table.csv", "gains_file"),
    ("reference", "p_center:=9e5", "p_center"),
    ("reference", "sampling_period:=0.0", "sampling_period"),
    ("reference", "lookahead:=1.0", "lookahead"),  # more than the /reference queue holds
    ("reference", "nice:=-21", "nice"),  # below Linux's -20
    # Each valid alone, refused together at start, whatever the timing (lock-step applies neither)
    ("controller", "use_sim_time:=true realtime_priority:=40 nice:=-5", "nice"),
    ("plant_simulator", "timing:=lockstep realtime_priority:=40 nice:=-5", "nice"),
]


@pytest.mark.parametrize("name,param,culprit", BAD, ids=[f"{n}-{p}" for n, p, _ in BAD])
def test_bad_parameter_exits_2_naming_it(name, param, culprit, ros_env, tmp_path):
    proc, out = _start(name, *param.split(), env=ros_env, tmp_path=tmp_path)
    try:
        rc = proc.wait(timeout=GRAPH_TIMEOUT)
    except subprocess.TimeoutExpired:
        rc = _interrupt(proc, out)
        pytest.fail(f"{name} -p {param} kept running:\n{out.read_text()}")
    text = out.read_text()
    assert rc == 2, text
    assert f"invalid parameter {culprit}" in text, text
    assert "Traceback" not in text


@pytest.mark.parametrize("name", ["controller", "bag_recorder", "bag_player"])
def test_a_command_line_rcl_cannot_parse_exits_2(name, ros_env, tmp_path):
    # "-p alpha:=" (no value), "--foo": rcl refuses them in rclpy.init, before any node exists.
    for extra, said in ((["-p", "alpha:="], "invalid arguments: "), (["--foo"], "unknown ROS arguments: ['--foo']")):
        proc = subprocess.run([str(BIN / name), "--ros-args", *extra], env=ros_env, capture_output=True, text=True,
                              timeout=GRAPH_TIMEOUT, stdin=subprocess.DEVNULL)
        assert proc.returncode == 2, proc.stderr
        assert f"[{name}]: {said}" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_paper_table_forced_starts(graph, ros_env, tmp_path):
    unique = _unique("controller")
    proc, out = _start("controller", "gains_file:=gains_paper.csv", "force_table:=true", env=ros_env,
                       tmp_path=tmp_path, node_name=unique)
    try:
        _wait_for(graph, unique, {COMMAND, STATUS}, {STATE, REFERENCE}, proc, out)
    finally:
        rc = _interrupt(proc, out) if proc.poll() is None else proc.returncode
    assert rc == 0
    assert "force_table" in out.read_text()


# -- parameter tables -------------------------------------------------------------------------
NODE_MODULES = ["plant_simulator", "controller", "reference", "hardware_driver", "bag_recorder"]


def _specs(name):
    return importlib.import_module(f"hosm_ros.nodes.{name}").SPECS


@pytest.mark.parametrize("name", NODE_MODULES + ["bag_player"])
def test_help_lists_every_parameter_without_starting_the_node(name, ros_env):
    # rclpy ignores --help and would start the node (a simulator would wait for its graph).
    proc = subprocess.run([str(BIN / name), "--help"], env=ros_env, capture_output=True, text=True,
                          timeout=GRAPH_TIMEOUT, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: {name} [--ros-args") and proc.stderr == "", proc.stderr
    listed = [line.split(" (", 1)[0].strip() for line in proc.stdout.splitlines() if line.startswith("  ") and
              not line.startswith("      ")]
    assert listed == [spec.name for spec in _specs(name)]
    for spec in _specs(name):
        if spec.unit:
            assert f"  {spec.name} ({'float' if spec.type is float else 'integer'}): default " in proc.stdout
            assert f"{spec.unit}" in proc.stdout.split(f"  {spec.name} (", 1)[1].split("\n", 1)[0], spec.name


@pytest.mark.parametrize("name", NODE_MODULES)
def test_params_file_matches_the_tables(name):
    data = yaml.safe_load((ROOT / "config" / "hosm.yaml").read_text())
    section = data[name]["ros__parameters"]
    specs = {s.name: s for s in _specs(name)}
    assert set(section) == set(specs), f"{name}: file {sorted(section)} vs table {sorted(specs)}"
    for key, value in section.items():
        spec = specs[key]
        assert type(value) is spec.type, f"{name}.{key}: {value!r} is not a {spec.type.__name__}"
        assert value == spec.default, f"{name}.{key}: file {value!r}, table default {spec.default!r}"


@pytest.mark.parametrize("name", NODE_MODULES)
def test_every_parameter_has_unit_or_text(name):
    for spec in _specs(name):
        assert spec.description, spec.name
        d = spec.descriptor()
        assert d.description.startswith(spec.description)
        if spec.type is float and spec.min is not None:
            assert d.floating_point_range[0].from_value == spec.min


def test_declare_converts_and_refuses(graph):
    from rclpy.node import Node

    from hosm_ros.ros_params import READ_ONLY_REASON, ParamSpec, declare

    specs = [ParamSpec("period", float, 1e-3, "s", "a period", min=1e-5, max=0.1),
             ParamSpec("gain", float, 1.0, "", "a gain", dynamic=True),
             ParamSpec("mode", str, "a", "", "a mode", choices=("a", "b"))]
    node = Node("_hosm_test_declare", parameter_overrides=[Parameter("period", value=0)])
    with pytest.raises(ParameterError, match=r"period: must be in \[1e-05, 0.1\] s, got 0.0"):
        declare(node, specs)
    node.destroy_node()
    node = Node("_hosm_test_declare2", parameter_overrides=[Parameter("period", value=2e-3),
                                                           Parameter("mode", value="b")])
    values = declare(node, specs)
    assert values == {"period": 2e-3, "gain": 1.0, "mode": "b"}
    result = node.set_parameters([Parameter("period", value=5e-3)])[0]
    assert not result.successful and READ_ONLY_REASON in result.reason
    assert node.set_parameters([Parameter("gain", value=2.0)])[0].successful
    node.destroy_node()
    node = Node("_hosm_test_declare3", parameter_overrides=[Parameter("mode", value="c")])
    with pytest.raises(ParameterError, match="mode: must be one of 'a', 'b', got 'c'"):
        declare(node, specs)
    node.destroy_node()
    with pytest.raises(ParameterError, match="x: must be >= 0, got -1.0"):
        ParamSpec("x", float, -1.0, "", "default out of its own range", min=0.0)


# -- the controller's callbacks, in-process ------------------------------------------------
def _state(sample, stamp_ns, position=-0.125, velocity=0.0, p_p=2.85e5, p_n=2.6e5):
    from hosm_ros_msgs.msg import ActuatorState

    m = ActuatorState(sample=sample, position=position, velocity=velocity, pressure_p=p_p, pressure_n=p_n)
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return m


def _reference(sample, stamp_ns, position=-0.125):
    from hosm_ros_msgs.msg import Reference

    m = Reference(sample=sample, position=position, pressure_p=2.85e5)
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return m


@pytest.fixture
def controller(graph):
    """A new controller per test: one test's last sample must not make the next one's
    states "not newer" (FAULT_SAMPLE_ORDER) before the check a test is about."""
    from hosm_ros.nodes.controller import Controller

    node = Controller()
    yield node
    node.destroy_node()


def _dds_threads() -> int:
    """Threads of this process that Fast DDS started (named ``dds.*``)."""
    tasks = Path("/proc/self/task")
    return sum((t / "comm").read_text().startswith("dds.") for t in tasks.iterdir())


def test_a_destroyed_controller_takes_its_participant_with_it():
    """On a context of its own, the controller's destroy_node ends the context's DDS
    participant (its threads) at once: left to the interpreter's exit, Fast DDS's static
    factory deleted it under rmw_fastrtps' graph listener, a SIGSEGV about once in 40
    lock-step runs (hosm_ros.nodes.managed.release_state_machine)."""
    from hosm_ros.nodes.controller import Controller

    context = rclpy.Context()
    rclpy.init(context=context)
    before = _dds_threads()
    node = Controller(context=context)
    try:
        assert _dds_threads() > before  # the participant's receive and event threads
        rclpy.try_shutdown(context=context)  # as a SIGINT does, before the node goes
    finally:
        node.destroy_node()
    assert _dds_threads() <= before


def _captured(node):
    node.command_pub, node.status_pub = Capture(), Capture()
    return node.command_pub.messages, node.status_pub.messages


def test_controller_answers_matching_reference(controller):
    from hosm_ros_msgs.msg import ControllerStatus

    commands, statuses = _captured(controller)
    t0 = 5_000_000_000
    for k in range(3):
        controller._on_reference(_reference(k, t0 + k * 1_000_000))
    controller._on_state(_state(0, t0))
    controller._on_state(_state(1, t0 + 1_000_000 + 400_000))  # 0.4 ms off: nearest within T/2
    controller._on_state(_state(2, t0 + 5_000_000))  # no reference near: safe command
    assert [c.sample for c in commands] == [0, 1, 2]
    assert all(s.phase != ControllerStatus.PHASE_FAULT for s in statuses[:2])
    assert statuses[2].phase == ControllerStatus.PHASE_FAULT
    assert (commands[2].u_p, commands[2].u_n) == (0.0, 0.0)
    assert all(0.0 <= s.compute_time < 1.0 for s in statuses)
    assert all(abs(c.u_p) <= 10.0 and abs(c.u_n) <= 10.0 for c in commands)


def test_controller_never_commands_nan(controller):
    from hosm_ros_msgs.msg import ControllerStatus

    commands, statuses = _captured(controller)
    t0 = 9_000_000_000
    controller._on_reference(_reference(0, t0))
    controller._on_reference(_reference(1, t0 + 1_000_000, position=math.nan))
    controller._on_state(_state(0, t0, velocity=math.nan))
    controller._on_state(_state(1, t0 + 1_000_000))
    assert [c.sample for c in commands] == [0, 1]
    assert [s.fault for s in statuses] == [ControllerStatus.FAULT_INVALID_STATE,
                                           ControllerStatus.FAULT_INVALID_REFERENCE]
    for c, s in zip(commands, statuses):
        assert (c.u_p, c.u_n) == (0.0, 0.0)
        assert s.phase == ControllerStatus.PHASE_FAULT
        assert all(math.isfinite(getattr(s, f)) for f in ("sigma", "surface", "u_p_unsaturated"))


def test_controller_in_lockstep_does_not_wait_for_a_reference_that_cannot_come(graph):
    # References every 2 ms, states every 1 ms (a reference with another sampling_period):
    # the odd states have none, and later ones have arrived, so none will; they get the
    # safe command at once instead of being deferred until the simulator gives up.
    from hosm_ros.nodes.controller import Controller
    from hosm_ros_msgs.msg import ControllerStatus

    node = Controller(parameter_overrides=[Parameter("use_sim_time", value=True)])
    try:
        commands, statuses = _captured(node)
        for k in range(3):
            node._on_reference(_reference(k, k * 2_000_000))
        for k in range(3):
            node._on_state(_state(k, k * 1_000_000))
        assert [c.sample for c in commands] == [0, 1, 2]
        assert [s.fault for s in statuses] == [ControllerStatus.FAULT_NONE, ControllerStatus.FAULT_NO_REFERENCE,
                                               ControllerStatus.FAULT_NONE]
        assert node.counts["deferred"] == 0
        # State 5 ms first (deferred: nothing later yet), then the 6 ms reference: answered then.
        node._on_state(_state(3, 5_000_000))
        assert node.counts["deferred"] == 1 and len(commands) == 3
        node._on_reference(_reference(3, 6_000_000))
        assert [c.sample for c in commands] == [0, 1, 2, 3]
        assert statuses[-1].fault == ControllerStatus.FAULT_NO_REFERENCE
    finally:
        node.destroy_node()


def test_controller_defers_in_lockstep(graph):
    from hosm_ros.nodes.controller import Controller

    node = Controller(parameter_overrides=[Parameter("use_sim_time", value=True)])
    try:
        commands, _ = _captured(node)
        node._on_state(_state(0, 0))
        assert commands == []  # waits for its reference
        node._on_reference(_reference(0, 0))
        assert [c.sample for c in commands] == [0]
    finally:
        node.destroy_node()


# -- the reference node, in-process ----------------------------------------------------------
def test_reference_lockstep_samples(graph):
    from hosm_ros.nodes.reference import ReferenceNode

    node = ReferenceNode(parameter_overrides=[Parameter("use_sim_time", value=True)])
    try:
        capture = node.reference_pub = Capture()
        node._next = 0
        node._publish_until(0)
        assert [m.sample for m in capture.messages] == list(range(51))  # 50 ms ahead at 1 ms
        node._on_lockstep_state(_state(2500, 2_500_000_000))  # the state at sim time 2.5 s
        msgs = capture.messages
        assert msgs[-1].sample == 2550
        traj = Trajectory(TrajectoryParams())
        for m in msgs[::97]:
            k = m.sample
            assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == k * 1_000_000
            r = traj.sample(k * 1e-3)  # the instant hosm-sim uses: k * T
            assert (m.position, m.velocity, m.acceleration, m.jerk, m.pressure_p) == (
                r.position, r.velocity, r.acceleration, r.jerk, r.pressure_p)
    finally:
        node.destroy_node()


class _CountingCapture(Capture):
    """A publisher stand-in whose subscription count the test sets."""

    subscriptions = 0

    def get_subscription_count(self):
        return self.subscriptions


def test_reference_waits_for_its_subscribers_in_real_time(graph):
    """Real time, wait_for_subscribers = 2: nothing goes out with one subscription (a
    late one would get only the last 200 and count the rest lost); with two, samples
    from now on; the first state starts the rest without them (the loop runs), and the
    task only once they are there (on the hardware path the driver publishes before the
    controller is up)."""
    from hosm_ros.diagnostics import WARN
    from hosm_ros.nodes.reference import ReferenceNode

    for trigger in ("subscribers", "state"):
        node = ReferenceNode(parameter_overrides=[Parameter("wait_for_subscribers", value=2)])
        try:
            capture = node.reference_pub = _CountingCapture()
            capture.subscriptions = 1
            node._publish_due()
            assert capture.messages == [] and node._start_ns is None
            before = time.time_ns()
            if trigger == "subscribers":
                capture.subscriptions = 2
                node._publish_due()
            else:
                node._on_first_state(_state(0, before))
                node._publish_due()
                # The loop runs, the controller not subscribed: the rest, and no task yet.
                assert node.delay is None
                rest = Trajectory(TrajectoryParams()).sample(-1e-3).position
                assert {m.position for m in capture.messages} == {rest}
                assert node._report().level == WARN  # waiting, with no end unless they come
                published = node._next
                capture.subscriptions = 2
                node._publish_due()
                assert node.delay == published  # the first sample not yet published (start_delay 0)
            first = capture.messages[0]
            assert first.sample == 0
            assert first.header.stamp.sec * 1_000_000_000 + first.header.stamp.nanosec >= before - 1_000_000
            assert len(capture.messages) >= 50  # the look-ahead, 50 ms at 1 ms
        finally:
            node.destroy_node()


def test_simulator_waits_for_the_named_subscriptions(graph):
    """wait_for_subscriptions: sample 0 waits until the graph shows a subscription of
    each named node on its topic; another node's subscription there does not count, and
    the timeout names what is missing (bring-up and the launch file start the graph at
    once on this wait)."""
    from rclpy.executors import SingleThreadedExecutor

    from hosm_ros.nodes.plant_simulator import GraphTimeout, PlantSimulator
    from hosm_ros_msgs.msg import Reference

    topic, probe = f"/{_unique('probe_topic')}", _unique("probe")
    sim = PlantSimulator(parameter_overrides=[
        Parameter("timing", value="lockstep"), Parameter("wait_for_subscribers", value=0),
        Parameter("wait_for_subscriptions", value=f"{probe} {topic}"), Parameter("graph_timeout", value=1.0),
        Parameter("settle_time", value=0.0)])
    executor = SingleThreadedExecutor()
    executor.add_node(sim)
    other = graph.create_subscription(Reference, topic, lambda msg: None, 10)  # the wrong node
    named = None
    try:
        with pytest.raises(GraphTimeout, match=f"no subscription yet of: {probe} {topic}"):
            sim.wait_for_graph(executor)
        named = rclpy.create_node(probe)
        named.create_subscription(Reference, topic, lambda msg: None, 10)
        sim.values["graph_timeout"] = GRAPH_TIMEOUT
        start = time.monotonic()
        sim.wait_for_graph(executor)
        assert time.monotonic() - start < GRAPH_TIMEOUT
    finally:
        graph.destroy_subscription(other)
        if named is not None:
            named.destroy_node()
        executor.remove_node(sim)
        sim.destroy_node()


def test_simulator_stamps_a_command_at_its_reception(graph):
    """In real time a command applies from its reception by the middleware
    (``received_timestamp``), not from the simulator's callback, which its loop may run
    later. rclpy hands the message info only to a callback whose signature binds two
    arguments and not one: with ``info=None`` it did not, and the plant got each command
    at the callback's time."""
    from types import SimpleNamespace

    from rclpy.executors import SingleThreadedExecutor

    from hosm_ros import qos
    from hosm_ros.nodes.plant_simulator import PlantSimulator
    from hosm_ros_msgs.msg import ValveCommand

    sim = PlantSimulator(namespace=_unique("sim"), parameter_overrides=[Parameter("timing", value="realtime")])
    received = []
    sim._timed = SimpleNamespace(receive=lambda stamp, *_: received.append(stamp))  # what TimedPlant is told
    sim._published = 5
    executor = SingleThreadedExecutor()
    executor.add_node(sim)
    pub = graph.create_publisher(ValveCommand, sim.command_sub.topic_name, qos.COMMAND)
    try:
        deadline = time.monotonic() + GRAPH_TIMEOUT
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        sent = time.time_ns()
        pub.publish(ValveCommand(sample=3, u_p=1.0, u_n=-1.0))
        time.sleep(0.3)  # the loop busy elsewhere
        deadline = time.monotonic() + GRAPH_TIMEOUT
        while not received and time.monotonic() < deadline:  # (a due timer may run first)
            executor.spin_once(timeout_sec=1.0)
        assert len(received) == 1
        assert sent <= received[0] < sent + 200_000_000  # the reception, not the callback 0.3 s later
    finally:
        graph.destroy_publisher(pub)
        executor.remove_node(sim)
        sim.destroy_node()


def test_config_files_resolve():
    assert config_file("hosm.yaml").is_file()
    assert config_file("gains_default.csv").is_file()
