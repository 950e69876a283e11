# SPDX-License-Identifier: Apache-2.0
"""Managed (lifecycle) nodes that start themselves: the ``autostart`` parameter.

The controller and the hardware driver are ``rclpy.lifecycle.LifecycleNode``\\ s
(the ros2_control model: commands flow only while ACTIVE). No lifecycle
manager or ``ros2 lifecycle`` CLI is installed with the wheels, so by default
the node configures and activates itself at start (:func:`autostart`: the
controller at the end of its constructor, so that a node built in-process is
ready to answer; the driver at the start of ``run``, just before it serves
commands);
``-p autostart:=false`` leaves it *unconfigured*, for a manager to drive through
the standard ``~/change_state`` service (``lifecycle_msgs/srv/ChangeState``).

rclpy turns an exception raised in a transition callback into a bare ERROR
with the reason lost; the nodes' callbacks therefore catch their own errors
(a bad gain table, a board that does not open), keep them in
:class:`Transitions` and return FAILURE, and :func:`autostart` raises the kept
error, so that a node started with a bad file exits with status 2 naming it,
as for a bad parameter.
"""

from __future__ import annotations

from rclpy.lifecycle import TransitionCallbackReturn

from hosm_ros.core.errors import HosmError
from hosm_ros.ros_params import ParamSpec

__all__ = ["AUTOSTART", "Transitions", "autostart", "release_state_machine", "state_label"]

AUTOSTART = ParamSpec("autostart", bool, True, "", "configure and activate at start; false: stay "
                      "unconfigured until a lifecycle manager calls ~/change_state", read_only=True)


class Transitions:
    """The error of the last failed transition callback, for :func:`autostart` to raise."""

    def __init__(self):
        self.error: HosmError | None = None

    def run(self, step) -> TransitionCallbackReturn:
        """Call ``step()``; SUCCESS, or FAILURE keeping the :class:`HosmError` it raised."""
        try:
            step()
        except HosmError as exc:
            self.error = exc
            return TransitionCallbackReturn.FAILURE
        self.error = None
        return TransitionCallbackReturn.SUCCESS


def state_label(node) -> str:
    """The node's current lifecycle state: ``unconfigured``, ``inactive``, ``active`` ..."""
    return node._state_machine.current_state[1]


def release_state_machine(node) -> None:
    """After ``Node.destroy_node``: destroy the node's lifecycle state machine as well.

    It holds the node's rcl handle, and rclpy 7.1's ``LifecycleNode`` has no
    ``destroy_node`` of its own, so the handle, and with the process's last node its
    DDS participant, lived on until the interpreter's exit (the node's objects are
    frozen out of the GC: :func:`~hosm_ros.nodes.spinning.freeze_startup_objects`).
    There Fast DDS's static ``DomainParticipantFactory`` deleted the participant while
    rmw_fastrtps' graph listener thread still waited on it: a controller exited with
    SIGSEGV after its summary about once in 40 lock-step runs (core dump, 2026-12-24:
    that thread in ``node_listener`` -> ``__rmw_wait`` ->
    ``DataReaderHistory::get_first_untaken_info``, the main thread in
    ``~DomainParticipantFactory`` from ``exit``). Released here, the participant goes
    with the node, while the process still runs."""
    node._state_machine.destroy_when_not_in_use()


def autostart(node, transitions: Transitions) -> None:
    """Configure and activate ``node`` if its ``autostart`` parameter is true.

    Raises
    ------
    HosmError
        The error a transition callback kept (a ``ParameterError`` naming the
        parameter or file), or a plain :class:`HosmError` naming the transition
        that failed without one.
    """
    if not node.get_parameter(AUTOSTART.name).value:
        node.get_logger().info("autostart is false: unconfigured, waiting for ~/change_state")
        return
    for name, trigger in (("configure", node.trigger_configure), ("activate", node.trigger_activate)):
        if trigger() != TransitionCallbackReturn.SUCCESS:
            if transitions.error is not None:
                raise transitions.error
            raise HosmError(f"lifecycle transition {name} failed (state {state_label(node)})")
