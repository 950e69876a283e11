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
  taking back its answer, when it faults or is deactivated), ``held`` (such a
  retraction answering the driver's own stall, below: not applied), or
  ``ignored`` (anything else not newer: a duplicate, an older sample, a second
  non-safe answer).
* :class:`CommandWatchdog`: no command for more than ``timeout`` -> the safe
  command, counted, with the silence before each trip kept; the safe state ends
  with the next applied command. Clock-agnostic (ns of whatever clock the caller
  uses: the simulator compares middleware reception stamps on the system clock with
  its substep instants, the driver monotonic time).

The watchdog counts only a silence the controller caused. The controller can
answer only the states that go out, so a stall of the driver's own process (an
overrun, a descheduled or stopped process: its states do not go out, its board
holds the last command) is not the controller's silence. The driver tells the
watchdog where its loop is (:meth:`CommandWatchdog.alive`: at each of its check
points, when it should have been there: the end of the wait it planned, its
schedule's instant); reaching a point more than ``stall_ns`` after it was due is
its own **stall**, from then until it is back on schedule (the catching up
included: the states are not out until then), and:

* the stalled time does not count towards ``timeout``: a dead controller still
  gets the safe command after ``timeout`` of the driver's *live* time, so within
  ``timeout`` + one period of its last command when states go out on time (the
  bound of ``docs/hardware-contract.md``); a stall holds the last command;
* a silence of the driver side's board (``hardware_driver``: no new sample, so no
  state for the controller to answer, when the command in force expires) is not the
  controller's either: the safe command goes out all the same (nobody watches the
  valves then), counted as a **board silence**, not a trip (:meth:`CommandWatchdog.expired`
  with ``owed`` false); the end of every run whose board stops first is one. When the
  board sends again (:meth:`CommandWatchdog.resume`) the controller owes an answer to
  that state: the watchdog runs again from then, and trips after ``timeout`` without one
  (a controller that died during the board's silence is still found out);
* a retraction (the safe command answering the sample in force a second time)
  received during a stall or within ``timeout`` after one is ``held``, not
  applied: it is the controller's own state watchdog answering the driver's
  silence (``controller`` retracts after ``state_timeout`` without a state). The
  command in force stays, and the watchdog still trips if the controller answers
  nothing newer within ``timeout`` of live time.
"""

from __future__ import annotations

import math
from collections import deque

__all__ = ["SAFE_COMMAND", "APPLIED", "RETRACTED", "HELD", "REJECTED", "AHEAD", "IGNORED", "STALL_PERIODS",
           "command_valid", "command_verdict", "CommandWatchdog"]

SAFE_COMMAND = (0.0, 0.0)  # V: both valves centred (closed), the air is held
APPLIED, RETRACTED, HELD, REJECTED, AHEAD, IGNORED = "applied", "retracted", "held", "rejected", "ahead", "ignored"
SILENCES_KEEP = 100  # trips whose silence is kept (the last ones)
# A check point of the driver's loop reached more than this many sampling periods after
# it was due is the driver's own stall (stall_ns of CommandWatchdog). Below it nothing is
# discounted: a loop late by up to 2 periods plus the controller's 0.5 ms answer is far
# from the 5 ms timeout; above it a stall would eat the controller's budget.
STALL_PERIODS = 2
STALLS_KEEP = 16  # recent stalls kept for the retraction rule


def command_valid(u_p: float, u_n: float, u_max: float) -> bool:
    """Both voltages finite and within +-``u_max`` (V): anything else is rejected, never applied."""
    return math.isfinite(u_p) and math.isfinite(u_n) and abs(u_p) <= u_max and abs(u_n) <= u_max


def command_verdict(sample: int, u_p: float, u_n: float, *, in_force: int, published: int, u_max: float,
                    safe_now: bool, held: bool = False) -> str:
    """What to do with a command answering ``sample`` with ``u_p``, ``u_n`` (V).

    ``in_force``: the sample the command in force answers (-1: none yet);
    ``published``: the newest sample published; ``safe_now``: the valves are at
    the safe command already (a retraction would change nothing: ``ignored``);
    ``held``: the driver stalled just before (:meth:`CommandWatchdog.holds`), so a
    retraction is ``held``, not applied. A command answering a sample older than
    ``published`` but newer than ``in_force`` is applied however late: it is the
    controller's newest word.
    """
    if not command_valid(u_p, u_n, u_max):
        return REJECTED
    if sample > published:
        return AHEAD
    if sample > in_force:
        return APPLIED
    if sample == in_force and u_p == 0.0 and u_n == 0.0 and not safe_now:
        return HELD if held else RETRACTED
    return IGNORED


class CommandWatchdog:
    """The safe state when the controller falls silent; counts and the silence before each trip.

    Parameters
    ----------
    timeout_ns : int
        ns of the driver's live time without a new command after which
        :meth:`expired` trips (the ``command_timeout`` parameter; may be changed
        at run time).
    stall_ns : int
        ns: a check point of the driver's loop reached more than this late is its
        own stall (see the module docstring; :data:`STALL_PERIODS` periods).

    Before the first command, and after :meth:`hold`, the output is the safe
    command without a trip (``safe`` true, ``tripped`` false): nothing was
    commanded, nothing stopped. A trip sets both; the next :meth:`command` clears
    them.
    """

    def __init__(self, timeout_ns: int, stall_ns: int):
        self.timeout_ns = timeout_ns
        self.stall_ns = stall_ns
        self.last_ns: int | None = None  # when the command in force came
        self.safe = True  # the safe command is in force
        self.tripped = False  # ... because commands stopped
        self.trips = 0
        self.silences: deque[float] = deque(maxlen=SILENCES_KEEP)  # s, before each trip, oldest first
        self.silence_min = self.silence_max = math.nan
        self.stalled_last = math.nan  # s of the last trip's silence that were the driver's own stalls
        self.stalls = 0  # the driver's own stalls, counted
        self.board_silences = 0  # safe states entered with no state left to answer (expired(owed=False))
        self._board_silent = False  # in such a safe state, the board not heard from since
        self.rearmed = False  # safe after a board silence, but timing the controller again since resume()
        self.stalled_s = 0.0  # s, their total
        # (start, end) ns of the last stalls, in order (older ones forgotten: a deadline
        # then comes earlier, never later)
        self._recent: deque[tuple[int, int]] = deque(maxlen=STALLS_KEEP)

    def alive(self, now_ns: int, due_ns: int) -> bool:
        """The driver's loop reached a check point at ``now_ns`` that it should have reached
        by ``due_ns``; whether it was stalled: then (``due_ns``, ``now_ns``) is recorded, one
        stall with the last if they overlap (catching up: still behind its schedule)."""
        if now_ns - due_ns <= self.stall_ns:
            return False
        recent = self._recent
        if recent and due_ns <= recent[-1][1]:
            start, end = recent.pop()
            recent.append((start, max(end, now_ns)))
            self.stalled_s += max(now_ns - end, 0) * 1e-9
        else:
            recent.append((due_ns, now_ns))
            self.stalls += 1
            self.stalled_s += (now_ns - due_ns) * 1e-9
        return True

    def holds(self, received_ns: int) -> bool:
        """Whether a retraction received at ``received_ns`` answers the driver's own stall:
        received during one or within ``timeout_ns`` after its end."""
        return any(start < received_ns <= end + self.timeout_ns for start, end in self._recent)

    def command(self, now_ns: int) -> float | None:
        """A command was applied at ``now_ns``; the silence it ended (s) if the
        watchdog had tripped, else None."""
        resumed = (now_ns - self.last_ns) * 1e-9 if self.tripped else None
        self.last_ns, self.safe, self.tripped = now_ns, False, False
        self._board_silent = self.rearmed = False
        return resumed

    def hold(self) -> None:
        """The safe command is in force by decision (inactive, exiting), not a trip; the
        stalls before it no longer matter (the loop may have been stopped meanwhile)."""
        self.last_ns, self.safe, self.tripped = None, True, False
        self._board_silent = self.rearmed = False
        self._recent.clear()

    def resume(self, now_ns: int) -> None:
        """A state went out at ``now_ns``; after a board silence, the controller owes its
        answer from then: the watchdog runs again from ``now_ns`` (the output stays the
        safe command until a command is applied, or the trip after ``timeout_ns``)."""
        if self._board_silent:
            self._board_silent, self.rearmed = False, True
            self.last_ns = now_ns

    def deadline(self) -> int | None:
        """ns at which the command in force expires (None: safe already): ``timeout_ns``
        of live time after it came (or after :meth:`resume`), the stalls recorded since
        pushing it later."""
        last = self.last_ns  # once: hold() from another thread may clear it meanwhile
        if (self.safe and not self.rearmed) or last is None:
            return None
        t = last + self.timeout_ns
        for start, end in self._recent:  # in order
            if end <= last:
                continue
            start = max(start, last)
            if start > t:
                break
            t += end - start
        return t

    def expired(self, now_ns: int, owed: bool = True) -> float | None:
        """Trip if the command in force is past its :meth:`deadline` at ``now_ns``:
        return the silence (s, wall time since the command, or since :meth:`resume`)
        and enter the safe state; else None. ``owed``: whether the controller owed an
        answer then (a state newer than the one the command in force answers had gone
        out); if not, the silence is the board's: the safe state all the same, counted
        in ``board_silences``, not a trip."""
        deadline = self.deadline()
        if deadline is None or now_ns <= deadline:
            return None
        silence = (now_ns - self.last_ns) * 1e-9
        self.safe = True
        self.rearmed = False
        if not owed:
            self.board_silences += 1
            self._board_silent = True
            return silence
        self.stalled_last = (deadline - self.last_ns - self.timeout_ns) * 1e-9
        self.tripped = True
        self.trips += 1
        self.silences.append(silence)
        self.silence_min = silence if not self.silence_min <= silence else self.silence_min
        self.silence_max = silence if not self.silence_max >= silence else self.silence_max
        return silence

    @property
    def silence_last(self) -> float:
        return self.silences[-1] if self.silences else math.nan

    def describe(self) -> str:
        """``watchdog timeouts N (silence before each: min a / max b / last c ms); own stalls
        M (s ms)`` (``; board silences K`` if any), for summaries."""
        silences = (f"min {self.silence_min * 1e3:.2f} / max {self.silence_max * 1e3:.2f} / last "
                    f"{self.silence_last * 1e3:.2f} ms") if self.trips else "-"
        return (f"watchdog timeouts {self.trips} (silence before each: {silences}); own stalls {self.stalls} "
                f"({self.stalled_s * 1e3:.1f} ms)"
                + (f"; board silences {self.board_silences}" if self.board_silences else ""))
