# SPDX-License-Identifier: Apache-2.0
"""TimedPlant (the real-time simulator's plant, integrated ahead) against the rule it implements.

The second implementation is the plain one: boundary after boundary, take the
commands that arrived by then, check the watchdog, step. TimedPlant computes
the same inputs at other moments (ahead, then again where a command lands); the
plant states at every sample instant, the verdicts and the watchdog trips must
be identical, bit for bit, for command streams with late, missing, repeated and
retracted commands, silences that trip the watchdog, arrivals exactly on a
boundary, and commands passed only after the period they belong to (the node
woke late: a stall of its own, which the rule does not count as the
controller's silence, and through which it holds retractions).
"""

from __future__ import annotations

import random
from dataclasses import replace

import pytest

from hosm_ros.core.plant import Plant, PlantParams
from hosm_ros.drivers.safety import (APPLIED, HELD, RETRACTED, SAFE_COMMAND, STALL_PERIODS, CommandWatchdog,
                                     command_verdict)
from hosm_ros.drivers.timed_plant import TimedPlant

T0_NS = 1_700_000_000_000_000_000  # a system-clock instant on the 1 and 2 ms grids
U_MAX = 10.0


def sequential(params, timeout_ns, commands, periods, stalls=()):
    """The rule, boundary after boundary: states at t_1..t_periods, verdicts, trips.

    ``stalls``: (start, end) ns where the node itself was stalled. The controller's
    silence at an instant is the time since the command in force minus the stalled
    time within it; a trip when it exceeds the timeout. A retraction received in a
    stall or within the timeout after one is held."""
    S = params.substeps
    T_NS = round(params.sampling_period * 1e9)
    plant = Plant(replace(params, sampling_period=params.sampling_period / S, substeps=1))
    u, in_force = SAFE_COMMAND, -1
    last, armed, tripped = None, False, False  # the command in force's arrival; the watchdog's state

    def silence(t):
        stalled = sum(max(0, min(b, t) - max(a, last)) for a, b in stalls)
        return t - last - stalled

    inbox = list(commands)
    states, verdicts, trips = [], [], []
    for k in range(periods):
        for j in range(S):
            t_j = T0_NS + k * T_NS + j * T_NS // S  # whole ns
            while inbox and inbox[0][0] <= t_j:
                received, sample, u_p, u_n, published = inbox.pop(0)
                held = any(a < received <= b + timeout_ns for a, b in stalls)
                verdict = command_verdict(sample, u_p, u_n, in_force=in_force, published=published,
                                          u_max=U_MAX, safe_now=u == SAFE_COMMAND, held=held)
                resumed, previous = None, in_force
                if verdict in (APPLIED, RETRACTED):
                    resumed = (received - last) * 1e-9 if tripped else None
                    if verdict == APPLIED:
                        u, in_force = (u_p, u_n), sample
                    else:
                        u = SAFE_COMMAND
                    last, armed, tripped = received, True, False
                verdicts.append((verdict, received, sample, previous, resumed))
            if armed and silence(t_j) > timeout_ns:
                u, armed, tripped = SAFE_COMMAND, False, True
                trips.append((k, j, (t_j - last) * 1e-9))
            plant.step(*u)
        states.append(plant.x)
    return states, verdicts, trips


def timed(params, timeout_ns, commands, periods, late_drains, spins=None, receive_steps=None):
    """The node's use of TimedPlant: each command passed as it is taken, end_period at
    t_k less the spin (``spins[k]`` ns, default 0; what arrives in the spin after the
    last boundary is passed after it), integrate after publishing; the watchdog's
    ``alive`` at the node's clock before each. ``late_drains``: {period: periods} where the node woke
    that many periods late: commands that arrived by then are passed first.
    ``receive_steps``, a list: the RK4 substeps each ``receive`` ran are appended to it.
    Also returns the node's check points: (when it reached one, when it was due there)."""
    T_NS = round(params.sampling_period * 1e9)
    verdicts, trips = [], []
    stall_ns = STALL_PERIODS * T_NS
    wd = CommandWatchdog(timeout_ns, stall_ns)
    tp = TimedPlant(params, T0_NS, wd, U_MAX, on_trip=lambda s: trips.append((tp.period, None, s)),
                    on_command=lambda *a: verdicts.append(a))
    pending = list(commands)
    states = []
    steps = [0]
    step = tp.plant.step

    def counted(*u):
        steps[0] += 1
        step(*u)

    tp.plant.step = counted
    end_steps = []
    points = []  # the node's check points: (reached, due), its clock never going back

    def at(t, due):
        points.append((max(points[-1][0] if points else t, t), due))
        wd.alive(*points[-1])

    for k in range(periods):
        t_end = T0_NS + (k + 1) * T_NS
        # the node spins taking commands until past the last boundary, t_end - h at most
        due = max(t_end - (spins[k] if spins else 0), t_end - T_NS // params.substeps)
        taken_until = t_end + round(late_drains[k] * T_NS) if k in late_drains else due  # woke that late
        while pending and pending[0][0] <= taken_until:
            at(max(pending[0][0], taken_until if k in late_drains else 0), due)  # the callback
            before = steps[0]
            tp.receive(*pending.pop(0))
            if receive_steps is not None:
                receive_steps.append(steps[0] - before)
        at(taken_until, due)
        before = steps[0]
        states.append(tp.end_period().x)
        end_steps.append(steps[0] - before)
        tp.integrate()
    return states, verdicts, [(k, s) for k, _, s in trips], end_steps, points


def stalls_of(points, stall_ns):
    """The node's stalls, the rule's way: each check point reached more than ``stall_ns``
    after it was due is stalled from then to when it was reached; overlapping ones are
    one stall (the union)."""
    out = []
    for start, end in sorted((due, now) for now, due in points if now - due > stall_ns):
        if out and start <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], end))
        else:
            out.append((start, end))
    return out


def command_stream(rng, periods, S, T_NS, *, on_boundary):
    """(received_ns, sample, u_p, u_n, published) in arrival order: most samples answered
    0.1-1.6 periods after their instant, some not at all, some twice, some retracted, and
    silences of 3-14 periods (the watchdog's trips in the longer ones)."""
    out = []
    k = 0
    while k < periods:
        roll = rng.random()
        if roll < 0.04:
            k += rng.randint(3, 14)  # silence
            continue
        t_k = T0_NS + k * T_NS
        if roll < 0.12:
            k += 1  # missing
            continue
        if on_boundary and rng.random() < 0.3:
            j = rng.randint(1, 2 * S - 1)  # exactly on a boundary, or 1 ns either side of it
            received = t_k + j // S * T_NS + j % S * T_NS // S + rng.choice((-1, 0, 0, 1))
        else:
            received = t_k + rng.randint(T_NS // 10, 16 * T_NS // 10)
        u = (rng.uniform(-U_MAX, U_MAX), rng.uniform(-U_MAX, U_MAX))
        published = (received - T0_NS) // T_NS
        out.append((received, k, *u, published))
        extra = rng.random()
        if extra < 0.05:
            out.append((received + rng.randint(1, T_NS // 5), k, 0.0, 0.0, published))  # retraction
        elif extra < 0.07:  # the controller's state watchdog: a retraction 5-6 ms after the state
            out.append((t_k + rng.randint(50, 60) * T_NS // 10, k, 0.0, 0.0, published))
        elif extra < 0.08:
            out.append((received + rng.randint(1, T_NS // 5), k, *u, published))  # repeated: ignored
        k += 1
    out.sort(key=lambda c: c[0])
    return out


@pytest.mark.parametrize("seed, period_ms, substeps, timeout_ms, on_boundary", [
    (1, 1.0, 5, 5.0, False), (2, 1.0, 5, 5.0, True), (3, 1.0, 3, 2.5, True), (4, 1.0, 8, 1.5, False),
    (5, 2.0, 7, 9.0, True)])  # 2 ms / 7: boundaries that are not whole ns
def test_timed_plant_equals_the_sequential_rule(seed, period_ms, substeps, timeout_ms, on_boundary):
    rng = random.Random(seed)
    periods = 400
    params = replace(PlantParams(), sampling_period=period_ms * 1e-3, substeps=substeps, noise=False)
    T_NS = round(period_ms * 1e6)
    # the last commands arrive before the end (a late drain would take those after it early)
    commands = command_stream(rng, periods - 3, substeps, T_NS, on_boundary=on_boundary)
    # the node woke late: by half a period (not a stall), by 2.5 periods or by 3-12 (long
    # stalls; the periods after, taken at once, late too: catching up)
    drains = rng.sample(range(periods), 40)
    late = {k: rng.choice((0.5, 0.5, 2.5)) if i >= 6 else rng.randint(3, 12) for i, k in enumerate(drains)}
    spins = [rng.choice((0, 150_000, rng.randint(0, T_NS // 2))) for _ in range(periods)]
    timeout_ns = round(timeout_ms * 1e6)
    states, verdicts, trips, _, points = timed(params, timeout_ns, commands, periods, late, spins)
    stalls = stalls_of(points, STALL_PERIODS * T_NS)
    ref_states, ref_verdicts, ref_trips = sequential(params, timeout_ns, commands, periods, stalls)
    assert len(ref_trips) >= 3, "the stream must trip the watchdog"
    assert len(stalls) >= 10, "the node must stall"
    assert {v[0] for v in ref_verdicts} >= {APPLIED, RETRACTED, HELD, "ignored"}
    assert verdicts == ref_verdicts
    assert [(k, s) for k, _, s in ref_trips] == trips
    assert states == ref_states  # every state variable, every sample, exactly
    moved = max(abs(a[3] - b[3]) for a, b in zip(ref_states, ref_states[1:]))
    assert moved > 1e-6, "the commands must move the piston"


def test_state_is_ready_at_the_sample_instant():
    """The point of integrating ahead: with each command passed when it arrives,
    end_period has nothing left to integrate, even for a command that lands in the
    period's last substep (that substep was redone when it arrived)."""
    params = replace(PlantParams(), noise=False)
    T_NS = round(params.sampling_period * 1e9)
    h = T_NS // params.substeps
    commands = [(T0_NS + k * T_NS + T_NS // 2, k, (-1.0) ** k, -(-1.0) ** k, k) for k in range(50)]
    commands.append((T0_NS + 50 * T_NS + T_NS - h - h // 2, 50, 2.0, -2.0, 50))
    received = []
    *_, end_steps, points = timed(params, 5_000_000, commands, 51, late_drains={}, receive_steps=received)
    assert stalls_of(points, STALL_PERIODS * T_NS) == []
    assert end_steps == [0] * 51
    # Each mid-period command (0.5 T) redoes the substeps from boundary 3 (0.6 T) on, the
    # last command only the last substep; the first integrates its whole period (nothing
    # was integrated ahead of it).
    assert params.substeps == 5
    assert received == [5] + [2] * 49 + [1]


def test_a_silence_with_no_state_to_answer_is_a_board_silence_not_a_trip():
    """``expired(owed=False)``: the command in force answered the newest state and no newer
    one went out (hardware_driver's board stopped sending): the safe state at the same
    deadline, counted as a board silence; the same silence with a state owed is a trip."""
    ms = 1_000_000
    wd = CommandWatchdog(5 * ms, 2 * ms)
    wd.command(0)
    assert wd.expired(5 * ms, owed=False) is None  # not past the deadline yet
    assert wd.expired(6 * ms, owed=False) == pytest.approx(6e-3)
    assert wd.safe and not wd.tripped and (wd.trips, wd.board_silences) == (0, 1) and not wd.silences
    assert wd.expired(7 * ms) is None  # safe already: nothing more to count
    assert wd.command(10 * ms) is None and not wd.safe  # no trip to resume from
    assert wd.expired(16 * ms) == pytest.approx(6e-3)  # owed (the default): a trip
    assert wd.tripped and (wd.trips, wd.board_silences) == (1, 1) and list(wd.silences) == [pytest.approx(6e-3)]
    assert wd.describe().endswith('; board silences 1'), wd.describe()


def test_after_a_board_silence_the_next_state_is_owed_an_answer():
    """The board sends again after its silence (``resume``): the watchdog runs from that
    state, the output still safe, so a controller that died meanwhile trips it after
    ``timeout``; one that answers ends the safe state as any command does."""
    ms = 1_000_000
    wd = CommandWatchdog(5 * ms, 2 * ms)
    wd.command(0)
    assert wd.expired(6 * ms, owed=False) is not None and wd.board_silences == 1
    assert wd.deadline() is None  # nothing to time while the board is silent
    wd.resume(50 * ms)  # the board's next state went out
    assert wd.safe and wd.deadline() == 55 * ms
    wd.resume(51 * ms)  # further states: the deadline stays that of the first
    assert wd.deadline() == 55 * ms and wd.expired(55 * ms) is None
    assert wd.expired(56 * ms) == pytest.approx(6e-3)  # 6 ms of the controller's silence since that state
    assert wd.tripped and wd.trips == 1 and wd.deadline() is None
    wd.resume(60 * ms)  # after a trip: nothing to re-arm
    assert wd.deadline() is None
    # An answer after the board's silence ends it; a resume then changes nothing.
    wd = CommandWatchdog(5 * ms, 2 * ms)
    wd.command(0)
    wd.expired(6 * ms, owed=False)
    wd.resume(50 * ms)
    assert wd.command(51 * ms) is None and not wd.safe and wd.deadline() == 56 * ms
    wd.resume(52 * ms)
    assert wd.deadline() == 56 * ms
    # hold() (deactivated) forgets the board's silence: no re-arm from a state then.
    wd.expired(57 * ms, owed=False)
    wd.hold()
    wd.resume(60 * ms)
    assert wd.deadline() is None


def test_a_command_taken_after_its_boundary_was_committed_applies_from_the_next():
    """A command stamped (by the middleware, on reception) before a boundary that was
    committed before it was taken, received just before a period's last boundary and
    taken after the period's end, applies from the first boundary not committed, the next
    period's first: the plant is the one a command stamped there gives. Taken in time, the
    same stamp applies from the last boundary of its own period."""
    params = replace(PlantParams(), noise=False, delay=0)
    T_NS = round(params.sampling_period * 1e9)
    t_2 = T0_NS + 2 * T_NS
    before_last_boundary = t_2 - T_NS // params.substeps - 1

    def run(stamp, taken_late):
        tp = TimedPlant(params, T0_NS, CommandWatchdog(5 * T_NS, STALL_PERIODS * T_NS), U_MAX)
        tp.receive(T0_NS + T_NS // 2, 0, 2.0, -2.0, 0)  # sample 0's answer, in period 0
        tp.end_period()
        tp.integrate()
        if not taken_late:
            tp.receive(stamp, 1, 5.0, -5.0, 1)
        x_2 = tp.end_period().x
        if taken_late:
            tp.receive(stamp, 1, 5.0, -5.0, 2)
        tp.integrate()
        return x_2, tp.end_period().x

    late = run(before_last_boundary, taken_late=True)
    assert late == run(t_2, taken_late=True)
    in_time = run(before_last_boundary, taken_late=False)
    assert in_time[0] != late[0] and in_time[1] != late[1]
