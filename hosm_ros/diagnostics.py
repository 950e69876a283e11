# SPDX-License-Identifier: Apache-2.0
"""``/diagnostics`` once a second from every node: one ``DiagnosticStatus`` each.

The shape ``diagnostic_updater`` gives (its C++/Python package is not in the
Jazzy wheels): a ``diagnostic_msgs/DiagnosticArray`` on the absolute topic
``/diagnostics`` (namespaces do not move it, as with ``diagnostic_updater``),
one status named ``"<node name>: <task>"``, a level (OK / WARN / ERROR), a
one-line message and key-value pairs with their units in the key
(``latency_p99_ms``), and always ``cpu_percent``, the process's CPU use since
the previous report (% of one core), and ``report_period_s``, the time since it.
``rqt_robot_monitor``, Foxglove's diagnostics panel and ``bag_recorder`` read it as
they read any ROS 2 node's.

Each node passes a function returning a :class:`Report`; :class:`Diagnostics`
calls it from a 1 Hz timer on the steady clock (so that a lock-step node on
sim time reports once a second of wall time too, and a paused ``/clock`` does
not stop the reports) and publishes. The timer is an ordinary executor
entity: the nodes' :class:`~hosm_ros.nodes.spinning.HotSubscriptions` serve it
every ``SERVICE_PERIOD``. :class:`Window` turns the cumulative counters a node
keeps into the counts of the last report period, which is what a level is
judged on ("a watchdog trip in the last second": WARN); :func:`count_values` and
:func:`percentile_values` name the values alike in every node
(``late_last_s``, ``late_total``, ``command_latency_p99_ms``);
:class:`PublisherCheck` finds a second publisher where one is expected (two
controllers on one bench's ``/actuator/command``).

Examples
--------
::

    self._window = Window()
    self.diagnostics = Diagnostics(self, "loop", self._report)

    def _report(self) -> Report:
        d = self._window.delta(self.counts)          # since the last report
        if d["safe"]:
            return Report(ERROR, f"{d['safe']} safe commands", {**self.counts})
        return Report(OK, "tracking", self.counts)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping


__all__ = ["OK", "WARN", "ERROR", "STALE", "Report", "Diagnostics", "Window", "TOPIC", "PERIOD",
           "worst", "CPU_KEY", "SPAN_KEY", "percentile", "count_values", "percentile_values", "publishers_of", "PublisherCheck"]

# diagnostic_msgs/DiagnosticStatus levels (byte constants of the message; written out so
# that this module imports no ROS package until a Diagnostics is made: hosm-analyze reads
# CPU_KEY and the helpers without rclpy).
OK, WARN, ERROR, STALE = b"\x00", b"\x01", b"\x02", b"\x03"
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}
_RANK = {OK: 0, WARN: 1, ERROR: 2, STALE: 3}

TOPIC = "/diagnostics"
PERIOD = 1.0  # s, steady clock
# Added to every report: the process's CPU time (all its threads, the middleware's too)
# since the previous report over the wall time, % of one core.
CPU_KEY = "cpu_percent"
SPAN_KEY = "report_period_s"  # and the wall time since the previous report, s


def worst(*levels: bytes) -> bytes:
    """The most severe of ``levels`` (OK < WARN < ERROR < STALE)."""
    return max(levels, key=_RANK.__getitem__, default=OK)


@dataclass
class Report:
    """What a node says about itself in one period.

    Parameters
    ----------
    level : bytes
        :data:`OK`, :data:`WARN` or :data:`ERROR`.
    message : str
        One line: the state, or what is wrong.
    values : mapping
        Key-value pairs (numbers are formatted with ``repr``/``:g``); say the unit
        in the key (``command_timeout_s``, ``latency_p99_ms``).
    """

    level: bytes
    message: str
    values: Mapping[str, Any] = field(default_factory=dict)


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


class Diagnostics:
    """Publish ``report()`` on ``/diagnostics`` every :data:`PERIOD` s of steady time.

    Parameters
    ----------
    node : rclpy.node.Node
        The node reporting; its name and namespace name the status.
    task : str
        What is reported (``"loop"``, ``"watchdog"``), after the node name.
    report : callable
        Returns a :class:`Report`; an exception in it is reported as ERROR (with
        the exception's text), never raised into the executor.
    hardware_id : str
        ``DiagnosticStatus.hardware_id`` (the board, the simulated bench).
    period : float or None
        s between reports; None: no timer, the node calls :meth:`due` from its own
        loop (a node that never spins an executor, like ``bag_player``).
    """

    def __init__(self, node, task: str, report: Callable[[], Report], hardware_id: str = "",
                 period: float | None = PERIOD):
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        from rclpy.clock import Clock, ClockType

        from hosm_ros import qos

        self._node = node
        self._report = report
        self._array, self._key_value = DiagnosticArray, KeyValue
        self._status = DiagnosticStatus(name=f"{node.get_fully_qualified_name().lstrip('/')}: {task}",
                                        hardware_id=hardware_id)
        self.publisher = node.create_publisher(DiagnosticArray, TOPIC, qos.DIAGNOSTICS)
        self.timer = (None if period is None else
                      node.create_timer(period, self.publish, clock=Clock(clock_type=ClockType.STEADY_TIME)))
        self.published = 0
        self.last: Report | None = None
        self._next = time.monotonic() + PERIOD
        self._since = (time.monotonic(), time.process_time())  # wall and CPU at the last report

    def due(self) -> None:
        """Publish if :data:`PERIOD` s have passed since the previous call that did."""
        now = time.monotonic()
        if now >= self._next:
            self._next = now + PERIOD
            self.publish()

    def publish(self) -> None:
        """Build and publish one report now (the timer's callback)."""
        try:
            r = self._report()
        except Exception as exc:  # noqa: BLE001 - a report must never stop the node's loop
            r = Report(ERROR, f"diagnostics report failed: {type(exc).__name__}: {exc}")
        s = self._status
        s.level, s.message = r.level, r.message
        wall, cpu = time.monotonic(), time.process_time()
        span = max(wall - self._since[0], 1e-9)
        values = {**r.values, CPU_KEY: 100.0 * (cpu - self._since[1]) / span, SPAN_KEY: span}
        self._since = (wall, cpu)
        s.values = [self._key_value(key=str(k), value=_text(v)) for k, v in values.items()]
        msg = self._array(status=[s])
        msg.header.stamp = self._node.get_clock().now().to_msg()
        self.publisher.publish(msg)
        self.published += 1
        self.last = r

    def destroy(self) -> None:
        if self.timer is not None:
            self._node.destroy_timer(self.timer)
        self._node.destroy_publisher(self.publisher)


class Window:
    """Counts since the previous call, from cumulative counters, and the time they took."""

    def __init__(self):
        self._last: dict[str, int | float] = {}
        self._at = time.monotonic()
        self.elapsed = 0.0  # s (steady clock) between the last two calls of delta()

    def delta(self, counts: Mapping[str, int | float]) -> dict[str, int | float]:
        """``counts`` minus their values at the previous call (0 before the first);
        sets :attr:`elapsed`."""
        out = {k: v - self._last.get(k, 0) for k, v in counts.items()}
        self._last = dict(counts)
        now = time.monotonic()
        self.elapsed, self._at = now - self._at, now
        return out

    def rate(self, count: int | float) -> float:
        """``count`` (from the last :meth:`delta`) per second of :attr:`elapsed`."""
        return count / self.elapsed if self.elapsed > 0 else 0.0


def percentile(sorted_values, q: float) -> float:
    """The ``q`` quantile of ``sorted_values`` (non-empty, ascending): the value at
    index ``int(q n)``, as every summary and report of the nodes takes it."""
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


def count_values(totals: Mapping[str, int], delta: Mapping[str, int], names) -> dict:
    """``<name>_last_s`` and ``<name>_total`` for each of ``names``: the counts of the
    last report period (from :class:`Window`) and since the start."""
    out = {}
    for name in names:
        out[f"{name}_last_s"] = delta[name]
        out[f"{name}_total"] = totals[name]
    return out


def percentile_values(key: str, seconds: list[float]) -> dict:
    """``<key>_p50_ms`` and ``<key>_p99_ms`` of durations in s (NaN if there are none)."""
    if not seconds:
        return {f"{key}_p50_ms": math.nan, f"{key}_p99_ms": math.nan}
    v = sorted(seconds)
    return {f"{key}_p50_ms": percentile(v, 0.5) * 1e3, f"{key}_p99_ms": percentile(v, 0.99) * 1e3}


def publishers_of(node, topic: str) -> list[str]:
    """Fully qualified names of the nodes publishing on ``topic``, one per publisher
    (a node with two publishers is listed twice), sorted."""
    return sorted(f"{info.node_namespace.rstrip('/')}/{info.node_name}"
                  for info in node.get_publishers_info_by_topic(topic))


UNKNOWN_NODE = "_NODE_NAME_UNKNOWN_"  # rmw's node name of an endpoint whose participant gave none


class PublisherCheck:
    """Who publishes on ``topic``, where one publisher is expected, looked up when asked
    (the nodes ask from their 1 Hz report); a change into or out of a conflict is logged.

    Parameters
    ----------
    node : rclpy.node.Node
        The node asking (its graph queries and logger).
    topic : str
        The resolved topic name.
    exclude_self : bool
        The node is the expected publisher itself (the controller on
        ``/actuator/command``): :attr:`names` are the others, and any is a conflict.
        Otherwise (the receivers) more than one publisher is.

    A killed publisher's endpoint stays in the DDS graph until its lease expires
    (seconds): the check cannot tell it from a live one meanwhile.
    """

    def __init__(self, node, topic: str, exclude_self: bool = False):
        self._node = node
        self.topic = topic
        self._exclude = node.get_fully_qualified_name() if exclude_self else None
        self.names: list[str] = []
        self._logged: list[str] | None = None  # the conflict last logged

    @property
    def conflict(self) -> bool:
        """At the last :meth:`check`: another publisher than the one expected."""
        return len(self.names) > (0 if self._exclude else 1)

    def describe(self) -> str:
        """The conflict in words: ``other publishers on T: A, B`` (``exclude_self``) or
        ``2 publishers on T: A, B``."""
        head = "other publishers" if self._exclude else f"{len(self.names)} publishers"
        text = f"{head} on {self.topic}: {', '.join(self.names)}"
        if any(UNKNOWN_NODE in name for name in self.names):
            text += (f" ({UNKNOWN_NODE}: a writer without a ROS node, or a killed node's until its DDS "
                     "lease expires)")
        return text

    def check(self) -> list[str]:
        """Look the publishers up now (without this node if ``exclude_self``)."""
        names = publishers_of(self._node, self.topic)
        if self._exclude in names:
            names.remove(self._exclude)
        was = self.conflict
        self.names = names
        if self.conflict and names != self._logged:
            self._logged = names
            self._node.get_logger().error(self.describe() + " (one controller per bench expected)")
        elif was and not self.conflict:
            self._logged = None
            self._node.get_logger().info(f"{self.topic}: {'no other publisher' if self._exclude else 'one publisher'}"
                                         " again")
        return names
