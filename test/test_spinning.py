"""``HotSubscriptions``: the loop nodes' wait, and what it still serves besides their topics.

* A node's due timer (the diagnostics timer, in the nodes) runs from ``serve`` itself,
  at its period, with no turn of the node's executor (a turn costs 0.45-0.7 ms here).
* A request to one of the node's services (``ros2 param`` asks its parameter services)
  is answered: ``serve`` sees it waiting and gives the executor a turn.
* ``init_rclpy`` gives the participant the package's Fast DDS profile (counted on the
  wire: its discovery announcements), unless the user named a profile.
* After a signal, its SIGINT guard condition is destroyed only once rclpy's signal
  thread has shut the context down (that thread still walks the guard conditions).
* ``tools/middleware_probe.py heartbeat`` compares that profile with one that has Fast
  DDS's heartbeat back: that one is acknowledged as plain Fast DDS is.
"""

from __future__ import annotations

import importlib.util
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
from rcl_interfaces.srv import ListParameters  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402

from hosm_ros.nodes.spinning import (  # noqa: E402
    FULL_TURN_PERIOD, SERVICE_PERIOD, SIGNAL_SHUTDOWN_TIMEOUT, SLOW_TURN, HotSubscriptions)
from hosm_ros.paths import FASTDDS_PROFILE_VARIABLE, use_fastdds_profile  # noqa: E402

WAIT_NS = 5_000_000  # ns, each spin_once's wait (nothing to wait on: the timeout ends it)


class CountingExecutor:
    """Stands for the node's executor: counts the turns it is given, serves nothing."""

    def __init__(self):
        self.turns = 0

    def spin_once(self, timeout_sec=None):
        self.turns += 1


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def test_a_due_timer_runs_without_an_executor_turn(context):
    node = rclpy.create_node("spinning_timer", context=context, start_parameter_services=False)
    ticks = []
    node.create_timer(SERVICE_PERIOD, lambda: ticks.append(time.monotonic()))
    executor = CountingExecutor()
    hot = HotSubscriptions(node, [], executor)
    try:
        start = time.monotonic()
        while len(ticks) < 5 and time.monotonic() - start < 10.0:
            hot.spin_once(WAIT_NS)
        elapsed = time.monotonic() - start
    finally:
        hot.destroy()
        node.destroy_node()
    assert len(ticks) == 5, f"{len(ticks)} timer callbacks in {elapsed:.1f} s"
    # a turn only for the periodic full one (none when the 5 periods took less than that)
    assert executor.turns <= int(elapsed / FULL_TURN_PERIOD)


def test_a_slow_timer_in_the_loop_is_named_in_the_log(context, capfd):
    """A due timer's callback that holds the loop's thread longer than SLOW_TURN is logged
    with its name and how long it took; a quick one is not."""
    node = rclpy.create_node("spinning_slow_timer", context=context, start_parameter_services=False)

    def slow_report():
        time.sleep(2 * SLOW_TURN)

    def quick_report():
        pass

    node.create_timer(SERVICE_PERIOD, slow_report)
    node.create_timer(SERVICE_PERIOD, quick_report)
    hot = HotSubscriptions(node, [], CountingExecutor())
    try:
        time.sleep(SERVICE_PERIOD)
        assert hot.run_due_timers() == 2
    finally:
        hot.destroy()
        node.destroy_node()
    err = capfd.readouterr().err
    took = re.search(r"timer [\w.<>]*slow_report took ([\d.]+) ms in the loop's thread", err)
    assert took and float(took.group(1)) >= 2 * SLOW_TURN * 1e3, err
    assert "quick_report" not in err


def test_a_service_request_gets_an_executor_turn(context):
    server = rclpy.create_node("spinning_server", context=context)
    client_node = rclpy.create_node("spinning_client", context=context, start_parameter_services=False)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(server)
    client_executor = SingleThreadedExecutor(context=context)
    client_executor.add_node(client_node)
    hot = HotSubscriptions(server, [], executor)
    client = client_node.create_client(ListParameters, "/spinning_server/list_parameters")
    try:
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(ListParameters.Request())
        deadline = time.monotonic() + 10.0
        while not future.done() and time.monotonic() < deadline:
            hot.spin_once(WAIT_NS)  # the server's side: served only through HotSubscriptions
            client_executor.spin_once(timeout_sec=0.0)
        assert future.done(), "the parameter service never answered"
        assert "use_sim_time" in future.result().result.names
    finally:
        hot.destroy()
        client_node.destroy_node()
        server.destroy_node()


# --- discovery: the package's Fast DDS profile ------------------------------------------

# Domain 101: conftest.py gives test runs 1-100 (test_diagnostics uses 101 too, not at the
# same time). The port where participant 3 of that domain would take its discovery
# datagrams (RTPS well-known ports: 7400 + 250 domain + 10 + 2 id); a ROS 2 participant
# on LOCALHOST announces itself to those of participants 0-3 (Fast DDS's initial peers).
PROBE_DOMAIN = 101
PROBE_PORT = 7400 + 250 * PROBE_DOMAIN + 10 + 2 * 3
WINDOW = 2.0  # s from the first announcement: Fast DDS alone sends 5-6 in its first 0.6 s


SHUTDOWN_DELAY = 0.2  # s, the stand-in signal thread's delay before it shuts the context down


@pytest.mark.parametrize("seen", [True, False], ids=["seen by spin_once", "pending"])
def test_after_a_signal_the_guard_condition_outlives_the_signal_thread_s_walk(seen):
    """On SIGINT rclpy's signal thread triggers the guard conditions, then shuts the
    context down; ``destroy`` waits for the second, whether the node's wait saw the
    trigger or it came after (the node was closing). A thread stands in for the signal
    thread: trigger, then shutdown ``SHUTDOWN_DELAY`` s later (a destroy that did not
    wait returns at once)."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("spinning_signal", context=ctx, start_parameter_services=False)
    hot = HotSubscriptions(node, [], CountingExecutor())
    try:
        hot._sigint.trigger()
        if seen:
            with pytest.raises(ExternalShutdownException):
                hot.spin_once(WAIT_NS, serve=False)
        start = time.monotonic()
        threading.Timer(SHUTDOWN_DELAY, lambda: rclpy.shutdown(context=ctx)).start()
        hot.destroy()
        waited = time.monotonic() - start
        assert not ctx.ok(), "destroyed the guard condition while the context was up"
        assert SHUTDOWN_DELAY <= waited < SIGNAL_SHUTDOWN_TIMEOUT, waited
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_without_a_signal_the_guard_condition_goes_at_once(context):
    node = rclpy.create_node("spinning_no_signal", context=context, start_parameter_services=False)
    hot = HotSubscriptions(node, [], CountingExecutor())
    start = time.monotonic()
    hot.destroy()  # the end of a run (the simulator's duration): the context stays up
    assert time.monotonic() - start < 0.1 and context.ok()
    node.destroy_node()


RUN_NODE_STUB = """
import os, signal, sys
import rclpy
from rclpy.node import Node
from hosm_ros.nodes.spinning import run_node

class Stub(Node):
    def __init__(self):
        super().__init__("run_node_stub", start_parameter_services=False)

    def run(self, executor):
        if {how!r} == "signal":  # noted, and rclpy's signal thread shuts the context down
            os.kill(os.getpid(), signal.SIGINT)
        elif {how!r} == "shutdown":  # the context down, no signal
            rclpy.get_default_context().shutdown()
        raise RuntimeError("Unable to convert call argument '0' of type 'object' to Python object")

sys.exit(run_node("run_node_stub", Stub))
"""


@pytest.mark.parametrize("how, status", [("signal", 0), ("none", 1), ("shutdown", 1)])
def test_an_error_during_a_signal_s_shutdown_ends_the_run_and_any_other_fails_it(how, status):
    """``run_node`` (``spinning.ended_by_signal``): an error raised as a SIGINT shuts the
    context down (pybind11's "Unable to convert call argument" from a take, as once
    with a KeyboardInterrupt pending inside it) is the run's normal end (exit 0); the same
    error with no signal is a failure (exit 1, its traceback printed), even with the context
    down."""
    done = subprocess.run([sys.executable, "-c", RUN_NODE_STUB.format(how=how)], env=dict(os.environ),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == status, done.stderr
    assert ("Traceback" in done.stderr) == (status != 0), done.stderr


def _env_without_profile(**extra: str) -> dict:
    """This environment on this machine only, with no Fast DDS profile named (so that a
    child's ``init`` alone decides which it gets), and ``extra``."""
    env = {k: v for k, v in os.environ.items() if k != FASTDDS_PROFILE_VARIABLE}
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", **extra)
    return env


def _announcements(init: str) -> int:
    """Participant announcements (RTPS datagrams) one participant sends to PROBE_PORT in
    the WINDOW after its first: a child process that calls ``init`` and waits."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", PROBE_PORT))
        sock.settimeout(0.1)
        env = _env_without_profile(ROS_DOMAIN_ID=str(PROBE_DOMAIN))
        child = subprocess.Popen([sys.executable, "-c", f"{init}\nimport rclpy, time\n"
                                  "node = rclpy.create_node('announcer', start_parameter_services=False)\n"
                                  "time.sleep(30)"], env=env)
        counts: dict[bytes, list[float]] = {}  # RTPS GUID prefix -> arrival times
        try:
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                try:
                    data = sock.recv(65536)
                except socket.timeout:
                    continue
                if data[:4] == b"RTPS":
                    counts.setdefault(data[8:20], []).append(time.monotonic())
                if any(t[-1] - t[0] > WINDOW for t in counts.values()):
                    break
        finally:
            child.kill()
            child.wait()
    assert counts, "no announcement came"
    return max(sum(1 for t in times if t - times[0] <= WINDOW) for times in counts.values())


def test_the_nodes_participant_keeps_announcing_itself_through_the_start_up():
    """``init_rclpy`` names ``config/fastdds.xml``: 30 announcements 100 ms apart instead of
    Fast DDS's 5 (then one every 3 s), so that processes started together find each other
    (docs/realtime.md, "Discovery"); plain ``rclpy.init`` in the same conditions is the
    control."""
    ours = _announcements("from hosm_ros.nodes.spinning import init_rclpy\ninit_rclpy('announcer')")
    plain = _announcements("import rclpy\nrclpy.init()")
    assert plain <= 7, f"Fast DDS's defaults sent {plain} in {WINDOW} s: the probe counts something else"
    assert ours >= 15, f"{ours} announcements in {WINDOW} s with the package's profile (plain rclpy: {plain})"


def test_a_profile_the_user_named_is_kept(tmp_path):
    mine = tmp_path / "mine.xml"
    env = {FASTDDS_PROFILE_VARIABLE: str(mine)}
    assert use_fastdds_profile(env) == str(mine) and env == {FASTDDS_PROFILE_VARIABLE: str(mine)}
    env = {}
    named = use_fastdds_profile(env)
    assert named == env[FASTDDS_PROFILE_VARIABLE] and Path(named).name == "fastdds.xml" and Path(named).is_file()


ACK_BURSTS = 3  # bursts of 20 samples, each waited for until acknowledged
ACKER = """
import sys, time
{init}
import rclpy
from rclpy.duration import Duration
from std_msgs.msg import Int64
from hosm_ros import qos
node = rclpy.create_node("acker", start_parameter_services=False)
pub = node.create_publisher(Int64, "ack_probe", qos.STATE)
deadline = time.monotonic() + 30.0
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.01)
time.sleep(0.5)  # the reader's first acknowledgments
waits = []
for burst in range({bursts}):
    for i in range(20):
        pub.publish(Int64(data=i))
    start = time.monotonic()
    acked = pub.wait_for_all_acked(Duration(seconds=10))
    waits.append(time.monotonic() - start if acked else float("inf"))
print(max(waits))
"""


def _longest_wait_for_acks(init: str, env: dict) -> float:
    """s: the longest ``wait_for_all_acked`` of a publisher (a child process that calls
    ``init``) after bursts of 20 samples on the loop's QoS, to a subscriber in another
    process."""
    reader = subprocess.Popen([sys.executable, "-c", (
        "import rclpy, time\nfrom std_msgs.msg import Int64\nfrom hosm_ros import qos\n"
        "rclpy.init()\nnode = rclpy.create_node('ack_reader', start_parameter_services=False)\n"
        "node.create_subscription(Int64, 'ack_probe', lambda m: None, qos.STATE)\n"
        "rclpy.spin(node)")], env=env)
    try:
        done = subprocess.run([sys.executable, "-c", ACKER.format(init=init, bursts=ACK_BURSTS)], env=env,
                              capture_output=True, text=True, timeout=120)
    finally:
        reader.kill()
        reader.wait()
    assert done.returncode == 0, done.stderr[-2000:]
    return float(done.stdout.split()[-1])


def test_the_nodes_writers_are_acknowledged_within_their_heartbeat_period():
    """A reliable writer's samples are released once acknowledged, and readers acknowledge
    on a heartbeat: Fast DDS's 3 s period let the loop's topics go unacknowledged for a
    thousand samples, then released them in one 3-4.6 ms batch (config/fastdds.xml). The
    package's profile (100 ms) against plain ``rclpy.init`` (Fast DDS's 3 s)."""
    env = _env_without_profile()
    ours = _longest_wait_for_acks("from hosm_ros.nodes.spinning import init_rclpy\ninit_rclpy('acker')", env)
    plain = _longest_wait_for_acks("import rclpy\nrclpy.init()", env)
    assert plain >= 1.0, f"plain rclpy's samples acknowledged within {plain:.3f} s: the probe measures something else"
    assert ours < 0.5, f"with the package's profile the acknowledgment took {ours:.3f} s (plain: {plain:.3f} s)"


def test_the_probe_s_slow_profile_has_fast_dds_s_heartbeat(tmp_path):
    """``tools/middleware_probe.py`` puts Fast DDS's 3 s heartbeat back into a copy of
    ``config/fastdds.xml``: a writer on that copy waits for its acknowledgments as one on
    plain Fast DDS does (test above), though the copy is the package's profile otherwise."""
    path = Path(__file__).resolve().parent.parent / "tools" / "middleware_probe.py"
    spec = importlib.util.spec_from_file_location("middleware_probe", path)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    slow = probe.profile_with_heartbeat(*probe.FASTDDS_DEFAULT_HEARTBEAT, tmp_path / "slow.xml")
    env = _env_without_profile(**{FASTDDS_PROFILE_VARIABLE: str(slow)})
    waited = _longest_wait_for_acks("import rclpy\nrclpy.init()", env)
    assert waited >= 1.0, f"acknowledged within {waited:.3f} s on {slow}: the 3 s heartbeat did not take"
