# SPDX-License-Identifier: Apache-2.0
"""``/diagnostics`` once a second from every node: one ``DiagnosticStatus`` each.

The shape ``diagnostic_updater`` gives (its C++/Python package is not in the
Jazzy wheels): a ``diagnostic_msgs/DiagnosticArray`` on the absolute topic
``/diagnostics`` (namespaces do not move it, as with ``diagnostic_updater``),
one status named ``"<node name>: <task>"``, a level (OK / WARN / ERROR), a
one-line message and key-value pairs with their units in the key
(``latency_p99_ms``). ``rqt_robot_monitor``, Foxglove's diagnostics panel and
``bag_recorder`` read it as they read any ROS 2 node's.

Each node passes a function returning a :class:`Report`; :class:`Diagnostics`
calls it from a 1 Hz timer on the steady clock (so that a lock-step node on
sim time reports once a second of wall time too, and a paused ``/clock`` does
not stop the reports) and publishes. The timer is an ordinary executor
entity: the nodes' :class:`~hosm_ros.nodes.spinning.HotSubscriptions` serve it
every ``SERVICE_PERIOD``. :class:`Window` turns the cumulative counters a node
keeps into the counts of the last report period, which is what a level is
judged on ("a watchdog trip in the last second": WARN).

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

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType

from hosm_ros import qos

__all__ = ["OK", "WARN", "ERROR", "STALE", "Report", "Diagnostics", "Window", "TOPIC", "PERIOD",
           "worst"]

OK = DiagnosticStatus.OK  # b'\x00'
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}
_RANK = {OK: 0, WARN: 1, ERROR: 2, STALE: 3}

TOPIC = "/diagnostics"
PERIOD = 1.0  # s, steady clock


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
        self._node = node
        self._report = report
        self._status = DiagnosticStatus(name=f"{node.get_fully_qualified_name().lstrip('/')}: {task}",
                                        hardware_id=hardware_id)
        self.publisher = node.create_publisher(DiagnosticArray, TOPIC, qos.DIAGNOSTICS)
        self.timer = (None if period is None else
                      node.create_timer(period, self.publish, clock=Clock(clock_type=ClockType.STEADY_TIME)))
        self.published = 0
        self.last: Report | None = None
        self._next = time.monotonic() + PERIOD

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
        s.values = [KeyValue(key=str(k), value=_text(v)) for k, v in r.values.items()]
        msg = DiagnosticArray(status=[s])
        msg.header.stamp = self._node.get_clock().now().to_msg()
        self.publisher.publish(msg)
        self.published += 1
        self.last = r

    def destroy(self) -> None:
        if self.timer is not None:
            self._node.destroy_timer(self.timer)
        self._node.destroy_publisher(self.publisher)


class Window:
    """Counts since the previous call, from cumulative counters."""

    def __init__(self):
        self._last: dict[str, int | float] = {}

    def delta(self, counts: Mapping[str, int | float]) -> dict[str, int | float]:
        """``counts`` minus their values at the previous call (0 before the first)."""
        out = {k: v - self._last.get(k, 0) for k, v in counts.items()}
        self._last = dict(counts)
        return out
