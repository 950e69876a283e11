# SPDX-License-Identifier: Apache-2.0
"""The executables of the graph's processes: a stop signal noted from their first instant.

Each node's console script (and ``fake_daq``'s) starts here rather than in its module:
:func:`note_signals` installs Python handlers for SIGINT and SIGTERM that only note the
signal in :data:`RECEIVED`, and only then is the module imported and its ``main()`` run.

Why: importing a node's modules (rclpy, numpy, the messages) takes about 1 s, several on
a busy machine, and Python's own SIGINT handler raises ``KeyboardInterrupt`` wherever the
main thread is. During an import that can be a weakref callback of importlib's module
locks, where Python drops it with ``Exception ignored in: <function
_get_module_lock.<locals>.cb ...>`` on stderr: the node then started and ran on with its
stop lost, until a SIGKILL (a driver sent SIGINT 0.34 s after its start beside two busy
processes, 2026-12-24). A SIGINT inherited as ignored (a background job of a
non-interactive shell) stayed ignored until ``rclpy.init`` installed rclpy's handler,
with the same end. A noted signal cannot be dropped or ignored:
:func:`~hosm_ros.nodes.spinning.run_node` looks at :data:`RECEIVED` once rclpy's handlers
are in place (and stops the node at once if a signal came before), so do ``bag_player``
and ``bag_recorder``, HotSubscriptions' waits look at it on every wake-up, and ``fake_daq``
stops on it as on a signal received later.

With these handlers in place no ``KeyboardInterrupt`` is raised at all: rclpy's handler
(installed by ``rclpy.init``) calls the previous handler, this one, and then shuts the
contexts down, which is what ends a node's loop. The window is shrunk, not closed: Python
installs its own SIGINT handler before it reads ``site`` and the venv's ``.pth`` files
(the editable install's finder, the ROS wheels' bootstrapper, which re-executes the
interpreter once when started from a plain shell), and a SIGINT in those first ~50 ms
still raises ``KeyboardInterrupt`` (a traceback, status -2 or 1), is lost across the
bootstrapper's re-execution, or, before any handler, ends the process (status -2).

Light on purpose: the standard library only, so that the handlers come before the heavy
imports. Without the console scripts: ``python -m hosm_ros.entry NAME [ARGS]`` runs the
executable ``NAME`` the same way (``python -m hosm_ros.nodes.NAME`` imports first, and a
signal during those imports can be lost: ``tools/middleware_probe.py starts``).
"""

from __future__ import annotations

import importlib
import signal

__all__ = ["MODULES", "RECEIVED", "note_signals"]

# executable -> the module whose main() it runs
MODULES = {
    "plant_simulator": "hosm_ros.nodes.plant_simulator",
    "controller": "hosm_ros.nodes.controller",
    "reference": "hosm_ros.nodes.reference",
    "bag_recorder": "hosm_ros.nodes.bag_recorder",
    "bag_player": "hosm_ros.nodes.bag_player",
    "hardware_driver": "hosm_ros.nodes.hardware_driver",
    "fake_daq": "hosm_ros.drivers.fake_daq",
}

RECEIVED: list[str] = []  # the names of the stop signals noted, in order ("SIGINT", "SIGTERM")
_NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}


def _note(signum, _frame) -> None:
    RECEIVED.append(_NAMES.get(signum, str(signum)))


def note_signals() -> list[str]:
    """Install the Python handlers of SIGINT and SIGTERM that only note the signal (again:
    no effect); returns :data:`RECEIVED`. Call before ``rclpy.init``, so that rclpy's
    handlers chain to these instead of Python's default SIGINT handler, which would raise
    ``KeyboardInterrupt`` anywhere (in the middle of a callback, or where it is dropped)."""
    for signum in _NAMES:
        signal.signal(signum, _note)
    return RECEIVED


def _entry(executable: str):
    module = MODULES[executable]

    def main() -> int | None:
        note_signals()
        return importlib.import_module(module).main()

    main.__name__ = main.__qualname__ = executable
    main.__doc__ = f"The ``{executable}`` executable: :func:`note_signals`, then ``{module}.main()``."
    return main


plant_simulator = _entry("plant_simulator")
controller = _entry("controller")
reference = _entry("reference")
bag_recorder = _entry("bag_recorder")
bag_player = _entry("bag_player")
hardware_driver = _entry("hardware_driver")
fake_daq = _entry("fake_daq")


if __name__ == "__main__":
    # Run as __main__ this file is a module of its own: the nodes import hosm_ros.entry,
    # and it is that module's RECEIVED they look at.
    import sys

    from hosm_ros import entry

    entry.note_signals()
    if len(sys.argv) < 2 or sys.argv[1] not in entry.MODULES:
        print(f"usage: python -m hosm_ros.entry {{{','.join(entry.MODULES)}}} [ARGS]", file=sys.stderr)
        sys.exit(2)
    executable = sys.argv.pop(1)
    sys.argv[0] = executable
    sys.exit(getattr(entry, executable)())
