# SPDX-License-Identifier: Apache-2.0
"""The simulated plant on the wall clock: each period integrated ahead, redone where a command lands.

``plant_simulator`` in real time divides each period T into ``substeps`` RK4
steps of h = T / substeps. Substep j of period k starts at the *boundary*
s = t_k + j h (in whole ns, rounded down) and holds one input: the newest
command applied among those that arrived at or before s, or the safe command
once the watchdog has tripped
(:class:`~hosm_ros.drivers.safety.CommandWatchdog`, checked at every boundary
after the commands that arrived by then; the rules of a hardware driver). The
node tells the watchdog where its loop is (``CommandWatchdog.alive``) before it
passes commands or ends a period: a stall of its own is then known before the
boundaries within it are committed, and holds the command in force (what was
integrated ahead with the safe command from the old deadline on is integrated
again, as for any change of the inputs).

The state published at t_{k+1} needs all the substeps of period k, and the last
one's input is known only at t_{k+1} - h. Integrated then, in one go, the state
went out 0.1-0.4 ms after its instant (the integration takes about 0.13 ms of
Python), and that delay was the loop's. Instead :class:`TimedPlant` integrates
each period ahead, with the inputs that the commands known so far give (the
command in force; the safe command from the watchdog's deadline on), and keeps
the state at each boundary. A command that arrives changes the inputs from its
boundary on: only the substeps from there are integrated (again), at once. At
t_{k+1} the state is normally ready. ``plant_simulator`` calls :meth:`integrate`
once the command answering the state at t_k has come (its :meth:`receive` has
integrated the period already, unless a transport delay applies it in the next
one), or half a period after t_k without one: a
period integrated as soon as the state was out kept the loop's CPU busy when the
command came, and its reception waited (``plant_simulator.INTEGRATE_AFTER``).

What the plant gets is the same as integrating boundary after boundary with the
rule above (``test/test_timed_plant.py`` compares the two bit for bit); only
when it is computed changes. A command taken after a boundary it arrived before
was committed (its middleware reception stamp older than the last drain: one
received just before a boundary, taken after it) applies from the next boundary.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable

from hosm_ros.core.plant import Plant, PlantParams
from hosm_ros.drivers.safety import APPLIED, RETRACTED, SAFE_COMMAND, CommandWatchdog, command_verdict

__all__ = ["TimedPlant"]


class TimedPlant:
    """The plant of the real-time simulator, driven by commands stamped with their arrival (ns).

    Parameters
    ----------
    params : PlantParams
        The plant; its ``sampling_period`` is T, its ``substeps`` the substeps, its
        ``delay`` the transport delay: each command applies ``delay`` T after its
        arrival (the watchdog counts from there; the verdict, the counts and the
        retraction rule from the arrival). A delayed command is taken when it
        arrives, the boundaries before its application committed then.
    t0_ns : int
        ns, instant of sample 0 (the clock of the commands' reception stamps).
    watchdog : CommandWatchdog
        Checked at every boundary; told of each command applied or retracted.
    u_max : float
        V, commands beyond it (or not finite) are rejected.
    on_trip : callable, optional
        ``on_trip(silence_s)`` when the watchdog trips (at a boundary being committed).
    on_command : callable, optional
        ``on_command(verdict, received_ns, sample, previous, resumed)`` for each command
        taken: its verdict (:func:`~hosm_ros.drivers.safety.command_verdict`), the sample
        the command in force answered before it, and the silence (s) it ended if it ended
        a watchdog trip, else None.

    Use: ``watchdog.alive`` at each check point of the loop (before a wait, with its
    end; before commands are passed; before a period is ended), :meth:`receive` for each
    command as it is taken (in arrival order), then at each t_k :meth:`end_period`
    (every command received by then passed) for the plant at t_k, publish it, then
    :meth:`integrate` to compute the next period ahead (at once, or after the answer).
    """

    def __init__(self, params: PlantParams, t0_ns: int, watchdog: CommandWatchdog, u_max: float,
                 on_trip: Callable[[float], None] | None = None,
                 on_command: Callable[[str, int, int, int, float | None], None] | None = None):
        self.substeps = params.substeps
        # One RK4 step per Plant.step: the same arithmetic as Plant.step with h = T / substeps.
        self.plant = Plant(replace(params, sampling_period=params.sampling_period / self.substeps, substeps=1))
        self.period_ns = round(params.sampling_period * 1e9)
        self.delay_ns = params.delay * self.period_ns
        self.t0_ns = t0_ns
        self.watchdog = watchdog
        self.u_max = u_max
        self.on_trip = on_trip
        self.on_command = on_command
        # (applies, received, sample, u_p, u_n, published) of commands applying after this period's end
        self._inbox: list[tuple[int, int, int, float, float, int]] = []
        self.u = SAFE_COMMAND  # V, in force after the last committed event
        self.in_force = -1  # sample the command in force answers (-1: none yet)
        self.period = 0  # k: the period being integrated runs from t_k to t_k+1
        self._committed = 0  # boundaries of this period whose input is final
        self._inputs: list[tuple[float, float]] = []  # input of each committed substep
        self._states = [self.plant.snapshot()]  # plant at boundaries 0..len-1 (integrated with _used)
        self._used: list[tuple[float, float]] = []  # inputs the integrated substeps had

    def boundary_ns(self, j: int) -> int:
        """ns, instant of boundary ``j`` of the current period (j = substeps: its end, the
        next period's boundary 0), t_k + floor(j T / substeps): integers, so that the two
        names of an instant are one number (floats of 1.8e18 ns are 256 ns apart)."""
        return self.t0_ns + self.period * self.period_ns + j * self.period_ns // self.substeps

    # -- events ----------------------------------------------------------------------
    def _commit_before(self, t_ns: int, inclusive: bool) -> None:
        """Fix the inputs of the boundaries before ``t_ns`` (or at it, ``inclusive``):
        every command that arrived by then has been taken; the watchdog checks each."""
        wd = self.watchdog
        while self._committed < self.substeps:
            s = self.boundary_ns(self._committed)
            if s > t_ns or (s == t_ns and not inclusive):
                return
            silence = wd.expired(s)
            if silence is not None:
                self.u = SAFE_COMMAND
                if self.on_trip is not None:
                    self.on_trip(silence)
            self._inputs.append(self.u)
            self._committed += 1

    def receive(self, received_ns: int, sample: int, u_p: float, u_n: float, published: int) -> None:
        """A command (V) answering ``sample`` was taken, received at ``received_ns``, the
        newest sample published being ``published``. Taken at once (the substeps from its
        boundary on integrated again) unless it applies after this period's end: then
        when the period ends. ``on_command`` tells the verdict."""
        self._inbox.append((received_ns + self.delay_ns, received_ns, sample, u_p, u_n, published))
        if self._take():
            self.integrate()

    def _take(self) -> bool:
        """Take the commands applying by the end of this period, in arrival order; whether
        the inputs changed. Each applies from the first boundary at or after its arrival
        (plus the delay) not committed yet (the boundaries before it are committed first)."""
        inbox, end, changed = self._inbox, self.boundary_ns(self.substeps), False
        while inbox and inbox[0][0] <= end:
            applies, received, sample, u_p, u_n, published = inbox.pop(0)
            self._commit_before(applies, inclusive=False)
            previous = self.in_force
            verdict = command_verdict(sample, u_p, u_n, in_force=previous, published=published,
                                      u_max=self.u_max, safe_now=self.u == SAFE_COMMAND,
                                      held=self.watchdog.holds(received))
            resumed = None
            if verdict == APPLIED:
                self.u, self.in_force = (u_p, u_n), sample
                resumed = self.watchdog.command(applies)
                changed = True
            elif verdict == RETRACTED:
                self.u = SAFE_COMMAND
                self.watchdog.command(applies)
                changed = True
            if self.on_command is not None:
                self.on_command(verdict, received, sample, previous, resumed)
        return changed

    def end_period(self) -> Plant:
        """Every command received by the period's end has been passed to :meth:`receive`:
        commit the rest of the period, finish integrating it, move on to the next. Returns
        the plant at the period's end (for :meth:`Plant.measure`, :meth:`Plant.truth`);
        the next period is integrated by :meth:`integrate`, once that state is out."""
        self._commit_before(self.boundary_ns(self.substeps - 1), inclusive=True)
        self.integrate()
        self.period += 1
        self._committed = 0
        self._inputs = []
        self._states = [self._states[-1]]
        self._used = []
        self._take()  # commands that arrived after the period's end
        return self.plant

    # -- integration -----------------------------------------------------------------
    def _planned(self, j: int) -> tuple[float, float]:
        """Input of substep ``j``: final if committed, else what the commands taken so far
        give it (the one in force, the safe command past the watchdog's deadline)."""
        if j < self._committed:
            return self._inputs[j]
        deadline = self.watchdog.deadline()
        if deadline is not None and self.boundary_ns(j) > deadline:
            return SAFE_COMMAND
        return self.u

    def integrate(self) -> None:
        """Integrate the current period to its end with the planned inputs, from the first
        substep whose input changed since it was integrated."""
        used, states, plant = self._used, self._states, self.plant
        for j in range(len(used)):
            if used[j] != self._planned(j):
                del used[j:], states[j + 1:]
                break
        plant.restore(states[-1])
        for j in range(len(used), self.substeps):
            u = self._planned(j)
            plant.step(*u)
            used.append(u)
            states.append(plant.snapshot())
