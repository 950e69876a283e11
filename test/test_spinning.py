"""``HotSubscriptions``: the loop nodes' wait, and what it still serves besides their topics.

* A node's due timer (the diagnostics timer, in the nodes) runs from ``serve`` itself,
  at its period, with no turn of the node's executor (a turn costs 0.45-0.7 ms here).
* A request to one of the node's services (``ros2 param`` asks its parameter services)
  is answered: ``serve`` sees it waiting and gives the executor a turn.
"""

from __future__ import annotations

import time

import pytest

rclpy = pytest.importorskip("rclpy")
from rcl_interfaces.srv import ListParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from hosm_ros.nodes.spinning import FULL_TURN_PERIOD, SERVICE_PERIOD, HotSubscriptions  # noqa: E402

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
