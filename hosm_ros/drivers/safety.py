# SPDX-License-Identifier: Apache-2.0
"""The driver side's command rules and command watchdog, shared by both implementations.

``plant_simulator`` (the model) and ``hardware_driver`` (the board) keep the same
contract for what they do with ``/actuator/command`` (``docs/hardware-contract.md``);
this module is that contract in code, ROS-free, so the two cannot drift apart:

* :func:`command_verdict`: what a received command is: ``rejected`` (a
  non-finite voltage or ``|u| > u_max``: never applied), ``ahead`` (answers a
  sample not published yet), ``applied`` (answers a sample newer than the one the
  command in force answers), ``retracted`` (a second command answering the SAME
  sample as the command in force, and it is the safe command: the controller
  taking back its answer, when it faults or is deactivated), or ``ignored``
  (anything else not newer: a duplicate, an older sample, a second non-safe
  answer).
* :class:`CommandWatchdog`: no command for more than ``timeout`` -> the safe
  command, counted, with the silence before each trip kept; the safe state ends
  with the next applied command. Clock-agnostic (ns of whatever clock the caller
  uses: the simulator compares kernel reception stamps on the system clock with
  its substep instants, the driver monotonic time).
"""

from __future__ import annotations

import math
from collections import deque

__all__ = ["SAFE_COMMAND", "APPLIED", "RETRACTED", "REJECTED", "AHEAD", "IGNORED", "command_valid",
           "command_verdict", "CommandWatchdog"]

SAFE_COMMAND = (0.0, 0.0)  # V: both valves centred (closed), the air is held
APPLIED, RETRACTED, REJECTED, AHEAD, IGNORED = "applied", "retracted", "rejected", "ahead", "ignored"
SILENCES_KEEP = 100  # trips whose silence is kept (the last ones)


def command_valid(u_p: float, u_n: float, u_max: float) -> bool:
    """Both voltages finite and within +-``u_max`` (V): anything else is rejected, never applied."""
    return math.isfinite(u_p) and math.isfinite(u_n) and abs(u_p) <= u_max and abs(u_n) <= u_max


def command_verdict(sample: int, u_p: float, u_n: float, *, in_force: int, published: int, u_max: float,
                    safe_now: bool) -> str:
    """What to do with a command answering ``sample`` with ``u_p``, ``u_n`` (V).

    ``in_force``: the sample the command in force answers (-1: none yet);
    ``published``: the newest sample published; ``safe_now``: the valves are at
    the safe command already (a retraction would change nothing: ``ignored``).
    A command answering a sample older than ``published`` but newer than
    ``in_force`` is applied however late: it is the controller's newest word.
    """
    if not command_valid(u_p, u_n, u_max):
        return REJECTED
    if sample > published:
        return AHEAD
    if sample > in_force:
        return APPLIED
    if sample == in_force and u_p == 0.0 and u_n == 0.0 and not safe_now:
        return RETRACTED
    return IGNORED


class CommandWatchdog:
    """The safe state when commands stop; counts and the silence before each trip.

    Parameters
    ----------
    timeout_ns : int
        ns without a new command after which :meth:`expired` trips (the
        ``command_timeout`` parameter; may be changed at run time).

    Before the first command, and after :meth:`hold`, the output is the safe
    command without a trip (``safe`` true, ``tripped`` false): nothing was
    commanded, nothing stopped. A trip sets both; the next :meth:`command` clears
    them.
    """

    def __init__(self, timeout_ns: int):
        self.timeout_ns = timeout_ns
        self.last_ns: int | None = None  # when the command in force came
        self.safe = True  # the safe command is in force
        self.tripped = False  # ... because commands stopped
        self.trips = 0
        self.silences: deque[float] = deque(maxlen=SILENCES_KEEP)  # s, before each trip, oldest first
        self.silence_min = self.silence_max = math.nan

    def command(self, now_ns: int) -> float | None:
        """A command was applied at ``now_ns``; the silence it ended (s) if the
        watchdog had tripped, else None."""
        resumed = (now_ns - self.last_ns) * 1e-9 if self.tripped else None
        self.last_ns, self.safe, self.tripped = now_ns, False, False
        return resumed

    def hold(self) -> None:
        """The safe command is in force by decision (inactive, exiting), not a trip."""
        self.last_ns, self.safe, self.tripped = None, True, False

    def deadline(self) -> int | None:
        """ns at which the command in force expires (None: safe already)."""
        last = self.last_ns  # once: hold() from another thread may clear it meanwhile
        return None if self.safe or last is None else last + self.timeout_ns

    def expired(self, now_ns: int) -> float | None:
        """Trip if the command in force is older than the timeout at ``now_ns``:
        return the silence (s) and enter the safe state; else None."""
        if self.safe or now_ns - self.last_ns <= self.timeout_ns:
            return None
        silence = (now_ns - self.last_ns) * 1e-9
        self.safe = self.tripped = True
        self.trips += 1
        self.silences.append(silence)
        self.silence_min = silence if not self.silence_min <= silence else self.silence_min
        self.silence_max = silence if not self.silence_max >= silence else self.silence_max
        return silence

    @property
    def silence_last(self) -> float:
        return self.silences[-1] if self.silences else math.nan

    def describe(self) -> str:
        """``watchdog timeouts N (silence before each: min a / max b / last c ms)``, for summaries."""
        silences = (f"min {self.silence_min * 1e3:.2f} / max {self.silence_max * 1e3:.2f} / last "
                    f"{self.silence_last * 1e3:.2f} ms") if self.trips else "-"
        return f"watchdog timeouts {self.trips} (silence before each: {silences})"
