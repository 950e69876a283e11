"""The ROS user's path, with the real ROS 2 command line: ros2 run, node, param, lifecycle,
topic, interface and launch.

No PyPI wheel carries ros2cli, launch or launch_ros. The tests use the ``ros2`` found on
``PATH`` (a ROS user's install); else they install it into this venv from the folder
``HOSM_ROS2_TOOLS`` names (``.ci/run`` sets it to ``../shared/ros2-tools``, whose
``install.sh`` builds the Jazzy sources in about 40 s); else they skip, saying why.

* ``ros2 pkg executables`` lists every console script; ``ros2 run`` starts each node
  (the real-time graph, a hardware driver, a player, a recorder) and ``ros2 node list`` /
  ``ros2 node info`` show them with the contract's topics and types; the other
  executables answer ``--help``;
* on that real-time graph: ``ros2 topic hz /actuator/state`` is about 1 kHz;
  ``ros2 param set /controller alpha`` refuses a value out of range, naming the range,
  and the node runs on; ``ros2 lifecycle set /controller deactivate`` gives one safe
  command, then silence and the simulator's watchdog, and ``activate`` takes the loop
  back; the recorder started without ``path`` wrote ``bags/run-<time>.mcap``;
* on a lock-step graph started with ``ros2 run``: ``ros2 param set /controller alpha
  400.0`` mid-run takes effect at one sample, checked against the control law run
  off-line on the recorded states (to the last bit before and after that sample);
* ``ros2 launch hosm_ros hosm.launch.py timing:=lockstep`` from an empty working
  directory, in the make-venv install and in a colcon workspace: the bag is written and
  ``hosm-analyze`` on it prints what ``hosm-sim`` prints; in real time it runs and tracks;
* ``ros2 interface show`` gives the documented fields of ``ActuatorState``.

Every process runs with the environment conftest.py set (LOCALHOST discovery, this run's
domain), each in its own process group, stopped with SIGINT to the group. The CLI runs
with ``--no-daemon`` (a daemon would outlive the tests), and commands that depend on
discovery are repeated until the graph is seen (up to :data:`DISCOVERY_TIMEOUT`).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import fields
from pathlib import Path

import pytest
import yaml

pytest.importorskip("rclpy")

from hosm_ros.bag import BagWriter, read_bag, read_metadata, sample_from_cdr  # noqa: E402
from hosm_ros.bringup import loop_subscriptions  # noqa: E402
from hosm_ros.core.control import PAPER_LAW, ControllerParams, SlidingModeController  # noqa: E402
from hosm_ros.core.gains import load_gain_table  # noqa: E402
from hosm_ros.core.nominal import fit_nominal_model  # noqa: E402
from hosm_ros.core.plant import PlantParams  # noqa: E402
from hosm_ros.paths import config_file  # noqa: E402
from realtime_runs import REALTIME_MAX_ERROR, require_held_loop, same_metric  # noqa: E402
from test_hardware_driver import driver_summary  # noqa: E402
from test_packaging import colcon_build  # noqa: E402

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
PREFIX = Path(sys.prefix)
PARAMS = REPO / "config" / "hosm.yaml"
T = 1e-3  # s, the sampling period of config/hosm.yaml
DISCOVERY_TIMEOUT = 60.0  # s: a node seen by the CLI on a busy 2-core machine
INSTALL_TIMEOUT = 900  # s: install.sh builds ros2cli and composition_interfaces
LAUNCH_TIMEOUT = 900  # s: one lock-step Figure 2 cycle (6049 samples) through launch
STOP_TIMEOUT = 30  # s, SIGINT to exit
CLI_TIMEOUT = 120  # s, one ros2 command
SERVICE_CALL_TIMEOUT = 20  # s, one ros2 command that calls a node's service (ros2_call)
HZ_SECONDS = 12.0  # s of ros2 topic hz (its start included)
FAULT_INACTIVE = 7  # ControllerStatus.FAULT_INACTIVE
NODE_MODULES = "hosm_ros.nodes."  # console scripts that are ROS nodes live here


# --- the ROS 2 CLI -------------------------------------------------------------------------

def _sourced(env: dict, script: Path) -> dict:
    """``env`` after ``source script`` in bash (without ``set -u``: colcon's setup.bash
    breaks under it)."""
    out = subprocess.run(["bash", "-c", f'source "{script}" && env -0'], env=env, capture_output=True,
                         timeout=60, check=True).stdout
    return dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)


@pytest.fixture(scope="module")
def cli_env(ros_env_module):
    """The environment in which ``ros2`` runs, with the CLI found or installed; skips
    when there is none and nothing to install it from."""
    env = dict(ros_env_module)
    env["PATH"] = os.pathsep.join([str(PREFIX / "bin"), env.get("PATH", "")])
    tools_env = PREFIX / "opt" / "ros2-tools" / "env.sh"
    if shutil.which("ros2", path=env["PATH"]) is None:
        tools = os.environ.get("HOSM_ROS2_TOOLS")
        if not tools:
            pytest.skip("no ros2 on PATH and HOSM_ROS2_TOOLS is not set (it names a folder with "
                        "install.sh, as .ci/run sets it to ../shared/ros2-tools): ros2cli and launch "
                        "are not on PyPI")
        script = Path(tools) / "install.sh"
        if not script.is_file():
            pytest.skip(f"HOSM_ROS2_TOOLS={tools} has no install.sh")
        done = subprocess.run(["bash", str(script), str(PREFIX)], env=env, capture_output=True, text=True,
                              timeout=INSTALL_TIMEOUT, stdin=subprocess.DEVNULL)
        assert done.returncode == 0, f"{script} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    if tools_env.is_file():  # the CLI of install.sh: composition_interfaces for launch_ros
        env = _sourced(env, tools_env)
    assert shutil.which("ros2", path=env["PATH"]), "ros2 not found after the install"
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    return env


@pytest.fixture(scope="module")
def ros_env_module():
    env = dict(os.environ)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env.get("ROS_DOMAIN_ID")
    return env


def ros2(env: dict, *args: str, timeout: float = CLI_TIMEOUT, cwd=None) -> subprocess.CompletedProcess:
    """``ros2 ARGS`` to completion (stdout and stderr as text)."""
    return subprocess.run([shutil.which("ros2", path=env["PATH"]), *args], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def ros2_call(env: dict, *args: str) -> subprocess.CompletedProcess | None:
    """``ros2 ARGS`` for a command that calls a node's service (param, lifecycle); None when
    it has not returned within :data:`SERVICE_CALL_TIMEOUT`, for :func:`until` to try again.

    Such a command can wait forever, as a user sees it do: ros2param and ros2lifecycle wait
    for the reply with ``rclpy.spin_until_future_complete`` and no timeout, and rmw_fastrtps
    drops the reply to a request when the server has not matched the client's reply reader
    within the reply writer's ``max_blocking_time`` (100 ms): "failed to send response ...
    client will not receive response" (rmw_fastrtps_shared_cpp/src/rmw_response.cpp,
    ``__rmw_send_response``; ros2/rmw_fastrtps#842). One CI run waited 120 s in ``ros2 param
    dump`` so. A command retried after one is a get, a dump, a set of the same value, or a
    lifecycle set that checks its transition.
    """
    try:
        return ros2(env, *args, timeout=SERVICE_CALL_TIMEOUT)
    except subprocess.TimeoutExpired:
        return None


def until(what: str, attempt, timeout: float = DISCOVERY_TIMEOUT):
    """Call ``attempt()`` until it returns something true (discovery takes a while); fail
    with ``what`` (a text, or a function giving it) and the last result after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        result = attempt()
        if result:
            return result
        if time.monotonic() > deadline:
            what = what() if callable(what) else what
            pytest.fail(f"{what}: not seen within {timeout:g} s; last: {result!r}")
        time.sleep(0.5)


class Proc:
    """A process in its own group, its output in a file; :meth:`stop` sends SIGINT to
    the group and returns the exit status."""

    def __init__(self, argv, env, log: Path, cwd=None):
        self.argv = argv
        self.log_path = log
        self._log = open(log, "wb")
        self.proc = subprocess.Popen(argv, env=env, cwd=cwd, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is not None:
                self._log.close()

    def stop(self, timeout: float = STOP_TIMEOUT) -> int:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            return -signal.SIGKILL
        finally:
            self._log.close()


def run_node(env, tmp: Path, exe: str, *ros_args: str, cwd=None) -> Proc:
    """``ros2 run hosm_ros EXE --ros-args ROS_ARGS``."""
    return Proc([shutil.which("ros2", path=env["PATH"]), "run", "hosm_ros", exe, "--ros-args", *ros_args],
                env, tmp / f"{exe}.log", cwd=cwd)


def console_scripts() -> dict[str, str]:
    """setup.py's console scripts: name -> the module whose main() it runs (through
    hosm_ros.entry for the graph's processes)."""
    from hosm_ros.entry import MODULES
    from test_packaging import _console_scripts

    return {name: MODULES[name] if target.startswith("hosm_ros.entry:") else target.split(":")[0]
            for name, target in _console_scripts().items()}


def node_info(env, name: str) -> dict[str, dict[str, str]]:
    """``ros2 node info NAME`` as {"Subscribers": {topic: type}, "Publishers": ..., ...}
    (and "output": what it printed)."""
    done = ros2(env, "node", "info", "--no-daemon", "--spin-time", "2", name)
    sections: dict[str, dict[str, str]] = {"output": done.stdout + done.stderr}
    current = None
    for line in done.stdout.splitlines():
        head = re.match(r"^\s{2}(\w[\w ]*):\s*$", line)
        if head:
            current = sections.setdefault(head.group(1), {})
        elif current is not None and ": " in line:
            topic, _, kind = line.strip().partition(": ")
            current[topic] = kind
    return sections


# --- interfaces and executables ------------------------------------------------------------

def test_interface_show_gives_the_documented_fields(cli_env):
    done = ros2(cli_env, "interface", "show", "hosm_ros_msgs/msg/ActuatorState")
    assert done.returncode == 0, done.stderr
    fields = [tuple(line.split("#")[0].split()) for line in done.stdout.splitlines()
              if line.strip() and not line.startswith((" ", "\t", "#"))]
    # The topic contract (README, docs/hardware-contract.md): stamp, sample, SI values.
    assert fields == [("std_msgs/Header", "header"), ("uint64", "sample"), ("float64", "position"),
                      ("float64", "velocity"), ("float64", "pressure_p"), ("float64", "pressure_n")], done.stdout
    units = {line.split()[1]: line.split("#", 1)[1].split(",")[0].strip() for line in done.stdout.splitlines()
             if line.startswith("float64") and "#" in line}
    assert units == {"position": "m", "velocity": "m/s", "pressure_p": "Pa", "pressure_n": "Pa"}, done.stdout


def test_pkg_executables_are_the_console_scripts(cli_env):
    done = ros2(cli_env, "pkg", "executables", "hosm_ros")
    assert done.returncode == 0, done.stderr
    listed = {line.split()[1] for line in done.stdout.splitlines() if line.startswith("hosm_ros ")}
    assert listed == set(console_scripts()), done.stdout


def test_the_executables_that_are_not_nodes_answer_help(cli_env, tmp_path):
    others = sorted(name for name, module in console_scripts().items() if not module.startswith(NODE_MODULES))
    assert {"hosm-sim", "hosm-analyze", "fake_daq"} <= set(others)
    for name in others:
        done = subprocess.run([shutil.which("ros2", path=cli_env["PATH"]), "run", "hosm_ros", name, "--help"],
                              env=cli_env, cwd=tmp_path, capture_output=True, text=True, timeout=CLI_TIMEOUT)
        assert done.returncode == 0, f"ros2 run hosm_ros {name} --help: {done.stderr}"
        assert "usage" in done.stdout.lower(), f"{name}: {done.stdout[:500]}"


# --- the real-time graph, every node started with ros2 run ----------------------------------

class Listener:
    """A node of the test process keeping what arrives on /actuator/command and
    /controller/status, with the wall time of arrival, spun in a thread."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from hosm_ros_msgs.msg import ActuatorState, ControllerStatus, ValveCommand

        from hosm_ros import qos

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("test_ros2_cli_listener", context=self.context)
        self.lock = threading.Lock()
        self.commands: list[tuple[float, int, float, float]] = []
        self.statuses: list[tuple[float, int, int]] = []
        self.states: list[tuple[float, int]] = []
        self.node.create_subscription(ValveCommand, "/actuator/command", self._on_command, qos.COMMAND)
        self.node.create_subscription(ActuatorState, "/actuator/state", self._on_state, qos.STATE, raw=True)
        self.node.create_subscription(ControllerStatus, "/controller/status", self._on_status, qos.STATUS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception:  # the context shut down meanwhile
                return

    def _on_command(self, msg):
        with self.lock:
            self.commands.append((time.monotonic(), msg.sample, msg.u_p, msg.u_n))

    def _on_state(self, data):  # raw CDR: only the sample counter is read
        with self.lock:
            self.states.append((time.monotonic(), sample_from_cdr(data)))

    def _on_status(self, msg):
        with self.lock:
            self.statuses.append((time.monotonic(), msg.sample, msg.fault))

    def since(self, t0: float):
        with self.lock:
            return ([c for c in self.commands if c[0] >= t0], [s for s in self.statuses if s[0] >= t0])

    def close(self):
        import rclpy

        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        self.thread.join(timeout=5)


def _tiny_bag(path: Path) -> Path:
    """A bag with a few states on /replay/state, for a player that waits for subscribers."""
    from builtin_interfaces.msg import Time
    from hosm_ros_msgs.msg import ActuatorState
    from rclpy.serialization import serialize_message

    with BagWriter(path) as bag:
        bag.add_topic("/replay/state", "hosm_ros_msgs/msg/ActuatorState")
        for k in range(10):
            msg = ActuatorState(sample=k, position=0.0, velocity=0.0, pressure_p=3e5, pressure_n=3e5)
            msg.header.stamp = Time(sec=1, nanosec=k * 1_000_000)
            ns = 1_000_000_000 + k * 1_000_000
            bag.add("/replay/state", ns, serialize_message(msg), ns)
    return path


def _free_udp_ports(n: int) -> list[int]:
    import socket

    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@pytest.fixture(scope="class")
def realtime_graph(cli_env, tmp_path_factory):
    """plant_simulator, controller, reference in real time (no end), a recorder without
    ``path`` (in an empty working directory), a hardware driver in namespace /hw (no
    board behind it) and a player waiting for subscribers: all with ``ros2 run``."""
    tmp = tmp_path_factory.mktemp("rt_graph")
    cwd = tmp / "cwd"
    cwd.mkdir()
    daq_port, local_port = _free_udp_ports(2)
    listener = Listener()
    params = ["--params-file", str(PARAMS)]
    procs = {
        "bag_recorder": run_node(cli_env, tmp, "bag_recorder", *params, cwd=cwd),
        "controller": run_node(cli_env, tmp, "controller", *params),
        "reference": run_node(cli_env, tmp, "reference", *params, "-p", "cycles:=1000"),
        "plant_simulator": run_node(cli_env, tmp, "plant_simulator", *params, "-p", "timing:=realtime",
                                    "-p", "duration:=0.0", "-p", "wait_for_subscribers:=2"),
        "hardware_driver": run_node(cli_env, tmp, "hardware_driver", "-r", "__ns:=/hw",
                                    "-p", f"daq_port:={daq_port}", "-p", f"local_port:={local_port}"),
        "bag_player": run_node(cli_env, tmp, "bag_player", "-p", f"bag:={_tiny_bag(tmp / 'tiny.mcap')}",
                               "-p", "wait_for_subscribers:=1", "-p", "wait_timeout:=3600.0",
                               "-p", "publish_clock:=false"),
    }
    def running():
        dead = {name: p for name, p in procs.items() if not p.alive()}
        assert not dead, "\n".join(f"{name} exited {p.proc.returncode}:\n{p.log[-3000:]}" for name, p in dead.items())
        return len(listener.commands) > 500

    try:
        until("commands on /actuator/command", running, timeout=120)  # the loop runs
        yield dict(env=cli_env, procs=procs, listener=listener, cwd=cwd)
    finally:
        for name in ("plant_simulator", "hardware_driver", "bag_player", "reference", "controller", "bag_recorder"):
            procs[name].stop()
        listener.close()


@pytest.mark.usefixtures("realtime_graph")
class TestRealTimeGraph:
    def test_every_node_is_in_node_list(self, realtime_graph):
        env, procs = realtime_graph["env"], realtime_graph["procs"]
        expected = {"/plant_simulator", "/controller", "/reference", "/bag_recorder", "/hw/hardware_driver",
                    "/bag_player"}
        # Every console script that is a node is started here.
        assert {n.rsplit("/", 1)[1] for n in expected} == {
            name for name, module in console_scripts().items() if module.startswith(NODE_MODULES)}

        def listed():
            done = ros2(env, "node", "list", "--no-daemon", "--spin-time", "2")
            names = set(done.stdout.split())
            return names if expected <= names else None
        until("every node in ros2 node list", listed)
        for name, p in procs.items():
            assert p.alive(), f"{name} exited:\n{p.log[-3000:]}"

    def test_node_info_lists_the_contract_topics(self, realtime_graph):
        env = realtime_graph["env"]
        state, command = "hosm_ros_msgs/msg/ActuatorState", "hosm_ros_msgs/msg/ValveCommand"
        diagnostics = "diagnostic_msgs/msg/DiagnosticArray"
        expected = {  # the README's graph table
            "/plant_simulator": {"Publishers": {"/actuator/state": state, "/plant/truth": "hosm_ros_msgs/msg/PlantTruth",
                                                "/diagnostics": diagnostics},
                                 "Subscribers": {"/actuator/command": command}},
            "/controller": {"Publishers": {"/actuator/command": command,
                                           "/controller/status": "hosm_ros_msgs/msg/ControllerStatus",
                                           "/diagnostics": diagnostics},
                            "Subscribers": {"/actuator/state": state, "/reference": "hosm_ros_msgs/msg/Reference"}},
            # (its /actuator/state subscription is gone once the first state set its clock)
            "/reference": {"Publishers": {"/reference": "hosm_ros_msgs/msg/Reference"}},
            "/hw/hardware_driver": {"Publishers": {"/hw/actuator/state": state},
                                    "Subscribers": {"/hw/actuator/command": command}},
            "/bag_player": {"Publishers": {"/replay/state": state}},
            "/bag_recorder": {"Subscribers": {"/actuator/state": state, "/actuator/command": command,
                                              "/diagnostics": diagnostics}},
        }
        for name, sections in expected.items():
            last = {}

            def shown(name=name, sections=sections):
                last["info"] = info = node_info(env, name)
                return all(kinds.items() <= info.get(section, {}).items() for section, kinds in sections.items())
            until(lambda: f"ros2 node info {name} (expected {sections}, last seen {last})", shown)

    def test_topic_hz_of_the_state_is_about_1khz(self, realtime_graph):
        env, listener = realtime_graph["env"], realtime_graph["listener"]
        proc = Proc([shutil.which("ros2", path=env["PATH"]), "topic", "hz", "/actuator/state", "--window", "2000"],
                    {**env, "PYTHONUNBUFFERED": "1"}, realtime_graph["cwd"].parent / "hz.log")
        t0 = time.monotonic()
        time.sleep(HZ_SECONDS)  # a measurement window, not a timed assertion
        proc.stop()
        rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+)", proc.log)]
        assert rates, proc.log
        # What the simulator published meanwhile, from the sample counters this process
        # received: a period it overran is skipped (a gap in sample), not sent late.
        with listener.lock:
            samples = [k for t, k in listener.states if t >= t0 + HZ_SECONDS / 2]
        span = samples[-1] - samples[0] + 1
        figures = (f"ros2 topic hz: {rates[-1]:.1f} Hz; the simulator skipped {span - len(set(samples))} "
                   f"of {span} periods meanwhile")
        print(figures)
        assert rates[-1] < 1100.0, figures  # one state per 1 ms period, never more
        if span - len(set(samples)) > 0.05 * span:
            pytest.skip("the simulator cannot hold 1 kHz on this machine now: " + figures)
        assert rates[-1] > 900.0, figures

    def test_param_get_and_a_bad_value_refused_with_its_range(self, realtime_graph):
        env, listener = realtime_graph["env"], realtime_graph["listener"]
        get = ("param", "get", "--no-daemon", "--spin-time", "2", "/controller", "alpha")
        got = until("ros2 param get /controller alpha", lambda: (d := ros2_call(env, *get)) and d.stdout)
        assert f"Double value is: {ControllerParams().alpha}" in got, got
        refused = until("ros2 param set /controller alpha -1.0", lambda: (lambda d: d.stdout + d.stderr
                        if d and "Node not found" not in d.stdout + d.stderr else None)(
            ros2_call(env, "param", "set", "--no-daemon", "--spin-time", "2", "/controller", "alpha", "-1.0")))
        assert "Setting parameter failed" in refused and "alpha" in refused, refused
        assert "1e-06" in refused and "1e+09" in refused or "range" in refused, refused  # the range named
        after = until("ros2 param get /controller alpha, after", lambda: (d := ros2_call(env, *get)) and d.stdout)
        assert f"Double value is: {ControllerParams().alpha}" in after, after
        t0 = time.monotonic()
        until("commands after the refused change", lambda: len(listener.since(t0)[0]) > 100)
        assert realtime_graph["procs"]["controller"].alive()

    def test_lifecycle_deactivate_then_activate(self, realtime_graph):
        env, listener, procs = realtime_graph["env"], realtime_graph["listener"], realtime_graph["procs"]

        def lifecycle(*args):
            unanswered = False

            def attempt():
                nonlocal unanswered
                d = ros2_call(env, "lifecycle", *args[:1], "--no-daemon", "--spin-time", "2", *args[1:])
                if d is None:
                    unanswered = True
                    return None
                text = d.stdout + d.stderr
                if unanswered and args[0] == "set" and "Unknown transition requested" in text:
                    # A set whose reply was lost (ros2_call) made its transition: the node no
                    # longer offers it. The state is checked with a get after each set below.
                    return "Transitioning successful (found on a second try: the first reply was lost)"
                return text if d.returncode == 0 and "not found" not in text.lower() else None
            return until(f"ros2 lifecycle {' '.join(args)}", attempt)

        assert "active [3]" in lifecycle("get", "/controller")
        t0 = time.monotonic()
        assert "Transitioning successful" in lifecycle("set", "/controller", "deactivate")
        t1 = time.monotonic()
        time.sleep(1.0)  # a window in which no command may come
        commands, statuses = listener.since(t0)
        after = [c for c in commands if c[0] > t1 + 0.2]  # those in flight at the transition have arrived
        inactive = [s for s in statuses if s[2] == FAULT_INACTIVE]
        assert len(inactive) == 1, statuses[-20:]
        # The last command is the safe one answering that status's sample (a loaded machine
        # may have had the controller's state watchdog send one for it just before).
        assert commands and commands[-1][1:] == (inactive[0][1], 0.0, 0.0), commands[-20:]
        assert after == [], after[:10]
        assert "inactive [2]" in lifecycle("get", "/controller")

        # The simulator's watchdog put the valves in the safe state: its /diagnostics say so.
        # (Its report, filtered: six nodes of this graph publish theirs there, and --once
        # alone printed others' in every try of one full run's 60 s, the simulator's log
        # showing its trip 6 ms after the deactivation.)
        def tripped():
            d = ros2(env, "topic", "echo", "--once", "--no-daemon", "/diagnostics",
                     "diagnostic_msgs/msg/DiagnosticArray", "--filter",
                     "any(s.name == 'plant_simulator: loop' for s in m.status)", "--timeout", "20", timeout=30)
            return d.stdout if "watchdog" in d.stdout and "safe state" in d.stdout else None
        until("the simulator's watchdog on /diagnostics", tripped)

        t2 = time.monotonic()
        assert "Transitioning successful" in lifecycle("set", "/controller", "activate")
        assert "active [3]" in lifecycle("get", "/controller")
        until("commands after activate", lambda: len([c for c in listener.since(t2)[0] if c[2:] != (0.0, 0.0)]) > 100)
        assert procs["plant_simulator"].alive() and procs["controller"].alive()

    def test_the_recorder_without_path_wrote_bags_run_time(self, realtime_graph):
        recorder = realtime_graph["procs"]["bag_recorder"]
        assert recorder.stop() == 0, recorder.log[-3000:]
        bags = sorted((realtime_graph["cwd"] / "bags").glob("run-*.mcap"))
        assert len(bags) == 1 and re.fullmatch(r"run-\d{8}-\d{6}\.mcap", bags[0].name), bags
        counts = json.loads(read_metadata(bags[0])["hosm_ros_recording"]["/actuator/state"])
        assert counts["messages"] > 1000, counts


# --- a lock-step graph with ros2 run: alpha changed mid-run ---------------------------------

def offline_commands(states, references, node_parameters: dict, switch_at: int | None,
                     alpha: float) -> list[tuple[float, float]]:
    """The control law off-line on the recorded states, built as a controller node builds
    it from its parameter values (``ros2 param dump``, or the settings ``hosm-bringup``
    records), alpha changed to ``alpha`` from sample ``switch_at`` on (None: never); also
    used by test_replay.py."""
    v = node_parameters
    params = ControllerParams(**{f.name: v[f.name] for f in fields(ControllerParams) if f.name in v})
    ctrl = SlidingModeController(params, fit_nominal_model(PlantParams()), load_gain_table(config_file(v["gains_file"])))
    out = []
    for k, state in enumerate(states):
        if k == switch_at:
            ctrl.set_switching_gains(alpha=alpha)
        o = ctrl.update(state.sample * T, state, references[k])
        out.append((o.u_p, o.u_n))
    return out


PAPER_LAW_ARGS = [a for name, value in PAPER_LAW.items() for a in ("-p", f"{name}:={value}")]


def test_param_set_alpha_takes_effect_at_the_next_sample(cli_env, tmp_path):
    bag = tmp_path / "lockstep.mcap"
    params = ["--params-file", str(PARAMS)]
    sim = ["-p", "use_sim_time:=true"]
    procs = {
        "bag_recorder": run_node(cli_env, tmp_path, "bag_recorder", *params, *sim, "-p", f"path:={bag}"),
        # The paper's law on the paper's plant: alpha scales its relay at every sample (inside its
        # band the shipped implicit law's input does not depend on alpha).
        "controller": run_node(cli_env, tmp_path, "controller", *params, *sim, *PAPER_LAW_ARGS),
        "reference": run_node(cli_env, tmp_path, "reference", *params, *sim, "-p", "wait_for_subscribers:=2",
                              "-p", "cycles:=1000"),
    }
    listener = Listener()
    try:
        # No end: the lock-step loop runs at about real time or faster, and each ros2 CLI call
        # takes seconds (start-up, discovery), so a run of one task (6 s) could end before the
        # set lands. The graph is stopped once the change has had its samples.
        procs["plant_simulator"] = run_node(cli_env, tmp_path, "plant_simulator", *params, "-p", "timing:=lockstep",
                                            "-p", "plant:=paper", "-p", "duration:=0.0",
                                            "-p", "wait_for_subscribers:=3", "-p", "settle_time:=0.5",
                                            "-p", "graph_timeout:=120.0")
        until("the lock-step loop running", lambda: len(listener.commands) > 50, timeout=180)
        dumped = until("ros2 param dump /controller", lambda: (d := ros2_call(
            cli_env, "param", "dump", "--no-daemon", "--spin-time", "2", "/controller")) and d.stdout)
        node_parameters = yaml.safe_load(dumped)["/controller"]["ros__parameters"]
        assert node_parameters["alpha"] == PAPER_LAW["alpha"]  # the law it was started with
        changed = until("ros2 param set /controller alpha 400.0", lambda: (lambda d: d.stdout
                        if d and "Set parameter successful" in d.stdout else None)(
            ros2_call(cli_env, "param", "set", "--no-daemon", "--spin-time", "2", "/controller", "alpha", "400.0")))
        assert changed
        t_set = time.monotonic()
        until("commands after the set", lambda: len(listener.since(t_set)[0]) > 500, timeout=120)
        assert procs["plant_simulator"].alive(), procs["plant_simulator"].log[-3000:]
    finally:
        codes = {name: procs[name].stop() for name in ("plant_simulator", "reference", "controller", "bag_recorder")
                 if name in procs}
        listener.close()
    assert set(codes.values()) == {0}, codes  # SIGINT: each node stops cleanly, the bag is closed
    messages = read_bag(bag, ["/actuator/state", "/reference", "/actuator/command"])
    states = messages["/actuator/state"]
    refs = {(r.header.stamp.sec, r.header.stamp.nanosec): r for r in messages["/reference"]}
    references = [refs[(s.header.stamp.sec, s.header.stamp.nanosec)] for s in states]
    recorded = {c.sample: (c.u_p, c.u_n) for c in messages["/actuator/command"]}
    assert [s.sample for s in states] == list(range(len(states))), "the recorder missed states"
    # The controller answered every state; the recorder may have matched its commands a
    # little after the first ones went out: the samples it has are compared.
    assert len(recorded) > 0.9 * len(states), (len(recorded), len(states))

    def differences(offline):
        return [k for k, u in recorded.items() if offline[k] != u]
    changed = differences(offline_commands(states, references, node_parameters, None, 400.0))
    assert changed, "the commands never changed: alpha 400 took no effect"
    switch = min(changed)
    assert switch > 0, "alpha 400 from the first sample: the change came before the run"
    assert differences(offline_commands(states, references, node_parameters, switch, 400.0)) == [], (
        f"from sample {switch}, the first changed, the commands are not those of alpha = 400")


# --- ros2 launch ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim_metrics(ros_env_module):
    """``hosm-sim --json``: what the lock-step launch's bag must give."""
    done = subprocess.run([str(PREFIX / "bin" / "hosm-sim"), "--json"], env=ros_env_module, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def _launch(env, cwd: Path, *args: str) -> tuple[subprocess.CompletedProcess, list[Path]]:
    done = ros2(env, "launch", "hosm_ros", "hosm.launch.py", *args, timeout=LAUNCH_TIMEOUT, cwd=cwd)
    return done, sorted(cwd.glob("bags/*.mcap"))


def _analyze(env, bag: Path) -> dict:
    done = subprocess.run([str(PREFIX / "bin" / "hosm-analyze"), "--json", str(bag)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def _check_lockstep(env, tmp_path: Path, sim_metrics: dict) -> None:
    cwd = tmp_path / "empty"
    cwd.mkdir()
    done, bags = _launch(env, cwd, "timing:=lockstep")
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    assert len(bags) == 1, done.stdout[-4000:]
    # The launch file gave the simulator the subscriptions to wait for that hosm-bringup
    # gives it (its parameters line).
    assert f"wait_for_subscriptions='{loop_subscriptions(True)}'" in done.stdout + done.stderr, done.stdout[-4000:]
    analyzed = _analyze(env, bags[0])
    keys = [k for k in sim_metrics if k != "settings"]
    different = {k: (analyzed.get(k), sim_metrics[k]) for k in keys if not same_metric(analyzed.get(k), sim_metrics[k])}
    assert not different, different


def test_launch_lockstep_in_the_make_venv_install(cli_env, tmp_path, sim_metrics):
    where = ros2(cli_env, "pkg", "prefix", "hosm_ros").stdout.strip()
    assert Path(where).resolve() == PREFIX.resolve(), where
    _check_lockstep(cli_env, tmp_path, sim_metrics)


def test_launch_lockstep_in_a_colcon_workspace(cli_env, tmp_path, sim_metrics):
    _, _, _, seconds = colcon_build(tmp_path, cli_env)
    env = _sourced(cli_env, tmp_path / "install" / "setup.bash")
    where = ros2(env, "pkg", "prefix", "hosm_ros").stdout.strip()
    assert Path(where) == tmp_path / "install" / "hosm_ros", where  # the workspace's, not the venv's
    print(f"colcon build: {seconds:.1f} s")
    _check_lockstep(env, tmp_path, sim_metrics)


def test_launch_realtime_runs_and_tracks(cli_env, tmp_path):
    cwd = tmp_path / "empty"
    cwd.mkdir()
    done, bags = _launch(cli_env, cwd, "timing:=realtime", "duration:=3.0")
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    assert len(bags) == 1, done.stdout[-4000:]
    # The overlay reached every node, the recorder included (applied, or said why not).
    out = done.stdout + done.stderr
    for node, priority in (("controller", 40), ("reference", 30), ("bag_recorder", 20)):
        assert re.search(rf"\[{node}\]: (real time: SCHED_FIFO priority {priority}|cannot set SCHED_FIFO)", out), \
            (node, out[-4000:])
    a = _analyze(cli_env, bags[0])
    loop = a["loop_health"]
    in_period, trips = loop["driver_answered_in_period"], loop["driver_watchdog_trips"]
    span = loop["states"] + loop["sample_gaps"]  # samples from the first state to the last
    skipped = loop["sample_gaps"] / span  # the simulator's overruns
    figures = (f"real time through launch: {loop['states']} states of {span}, driver in period "
               f"{100 * in_period:.1f} %, {trips} watchdog trips, max |error| {a['max_error_m'] * 1e3:.3f} mm")
    print(figures)
    assert span >= 0.9 * 3.0 / T, figures  # the run lasted its duration
    require_held_loop(figures, skipped=skipped, in_period=in_period, watchdog_trips=trips)
    assert not a["diverged"] and a["max_error_m"] < REALTIME_MAX_ERROR, figures


def test_launch_hardware_path_with_a_board_watchdog(cli_env, tmp_path):
    """``driver:=hardware daq:=fake board_watchdog:=0.05``: hardware_driver and fake_daq
    instead of the simulator, the board with its own watchdog; the run tracks, and a
    live driver, whose writes are at most command_timeout plus a period apart, never
    trips that watchdog."""
    cwd = tmp_path / "empty"
    cwd.mkdir()
    done, bags = _launch(cli_env, cwd, "driver:=hardware", "daq:=fake", "board_watchdog:=0.05", "duration:=3.0")
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-4000:]
    assert len(bags) == 1, out[-4000:]
    assert "board watchdog 0.05 s" in out and "[plant_simulator" not in out, out[-4000:]
    board = re.search(r"fake_daq summary: (\d+) samples sent, (\d+) skipped.*board watchdog trips (\d+)", out)
    assert board, out[-4000:]
    a = _analyze(cli_env, bags[0])
    loop = a["loop_health"]
    in_period, trips = loop["driver_answered_in_period"], loop["driver_watchdog_trips"]
    sent, skipped = int(board.group(1)), int(board.group(2))
    figures = (f"hardware path through launch: {sent} samples sent, {skipped} skipped, driver in period "
               f"{100 * in_period:.1f} %, {trips} watchdog trips, board watchdog trips {board.group(3)}, "
               f"max |error| {a['max_error_m'] * 1e3:.3f} mm")
    print(figures)
    require_held_loop(figures, skipped=skipped / max(sent + skipped, 1), in_period=in_period, watchdog_trips=trips)
    # A live driver's writes to the board are at most command_timeout plus a period apart:
    # the board's own watchdog trips only in a stop of the driver's own (none on a quiet
    # machine; the host's, on a loaded one).
    assert int(board.group(3)) <= driver_summary(out)["own_stalls"], figures
    assert not a["diverged"] and a["max_error_m"] < REALTIME_MAX_ERROR, figures


def test_launch_refuses_a_board_watchdog_without_fake_daq(cli_env, tmp_path):
    done, _ = _launch(cli_env, tmp_path, "board_watchdog:=0.05", "record:=false")
    out = done.stdout + done.stderr
    assert done.returncode != 0 and "board_watchdog:=0.05 is fake_daq's" in out, out[-4000:]
    assert "process started" not in out, out[-4000:]  # refused before any node started
