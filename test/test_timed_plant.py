# SPDX-License-Identifier: Apache-2.0
"""TimedPlant (the real-time simulator's plant, integrated ahead) against the rule it implements.

The second implementation is the plain one: boundary after boundary, take the
commands that arrived by then, check the watchdog, step. TimedPlant computes
the same inputs at other moments (ahead, then again where a command lands); the
plant states at every sample instant, the verdicts and the watchdog trips must
be identical, bit for bit, for command streams with late, missing, repeated and
retracted commands, silences that trip the watchdog, arrivals exactly on a
boundary, and commands passed only after the period they belong to.
"""

from __future__ import annotations

import random
from dataclasses import replace

import pytest

from hosm_ros.core.plant import Plant, PlantParams
from hosm_ros.drivers.safety import APPLIED, RETRACTED, SAFE_COMMAND, CommandWatchdog, command_verdict
from hosm_ros.drivers.timed_plant import TimedPlant

T0_NS = 1_700_000_000_000_000_000  # a system-clock instant on the 1 and 2 ms grids
U_MAX = 10.0


def sequential(params, timeout_ns, commands, periods):
    """The rule, boundary after boundary: states at t_1..t_periods, verdicts, trips."""
    S = params.substeps
    T_NS = round(params.sampling_period * 1e9)
    plant = Plant(replace(params, sampling_period=params.sampling_period / S, substeps=1))
    wd = CommandWatchdog(timeout_ns)
    u, in_force = SAFE_COMMAND, -1
    inbox = list(commands)
    states, verdicts, trips = [], [], []
    for k in range(periods):
        for j in range(S):
            t_j = T0_NS + k * T_NS + j * T_NS // S  # whole ns
            while inbox and inbox[0][0] <= t_j:
                received, sample, u_p, u_n, published = inbox.pop(0)
                verdict = command_verdict(sample, u_p, u_n, in_force=in_force, published=published,
                                          u_max=U_MAX, safe_now=u == SAFE_COMMAND)
                resumed = None
                if verdict == APPLIED:
                    previous, u, in_force = in_force, (u_p, u_n), sample
                    resumed = wd.command(received)
                else:
                    previous = in_force
                    if verdict == RETRACTED:
                        u = SAFE_COMMAND
                        wd.command(received)
                verdicts.append((verdict, received, sample, previous, resumed))
            silence = wd.expired(t_j)
            if silence is not None:
                u = SAFE_COMMAND
                trips.append((k, j, silence))
            plant.step(*u)
        states.append(plant.x)
    return states, verdicts, trips


def timed(params, timeout_ns, commands, periods, late_drains, spins=None, receive_steps=None):
    """The node's use of TimedPlant: each command passed as it is taken, end_period at
    t_k less the spin (``spins[k]`` ns, default 0; what arrives in the spin after the
    last boundary is passed after it), integrate after publishing. At the periods in ``late_drains`` the node
    woke late: commands that arrived up to 2.5 periods after t_k are passed first.
    ``receive_steps``, a list: the RK4 substeps each ``receive`` ran are appended to it."""
    T_NS = round(params.sampling_period * 1e9)
    verdicts, trips = [], []
    wd = CommandWatchdog(timeout_ns)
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
    for k in range(periods):
        t_end = T0_NS + (k + 1) * T_NS
        if k in late_drains:
            taken_until = t_end + 5 * T_NS // 2
        else:  # the node spins taking commands until past the last boundary, t_end - h at most
            taken_until = max(t_end - (spins[k] if spins else 0), t_end - T_NS // params.substeps)
        while pending and pending[0][0] <= taken_until:
            before = steps[0]
            tp.receive(*pending.pop(0))
            if receive_steps is not None:
                receive_steps.append(steps[0] - before)
        before = steps[0]
        states.append(tp.end_period().x)
        end_steps.append(steps[0] - before)
        tp.integrate()
    return states, verdicts, [(k, s) for k, _, s in trips], end_steps


def command_stream(rng, periods, S, T_NS, *, on_boundary):
    """(received_ns, sample, u_p, u_n, published) in arrival order: most samples answered
    0.1-1.6 periods after their instant, some not at all, some twice, some retracted, and
    silences of 3-9 periods (the watchdog's trips in the longer ones)."""
    out = []
    k = 0
    while k < periods:
        roll = rng.random()
        if roll < 0.04:
            k += rng.randint(3, 9)  # silence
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
    late = set(rng.sample(range(periods), 40))
    spins = [rng.choice((0, 150_000, rng.randint(0, T_NS // 2))) for _ in range(periods)]
    timeout_ns = round(timeout_ms * 1e6)
    ref_states, ref_verdicts, ref_trips = sequential(params, timeout_ns, commands, periods)
    states, verdicts, trips, _ = timed(params, timeout_ns, commands, periods, late, spins)
    assert len(ref_trips) >= 3, "the stream must trip the watchdog"
    assert {v[0] for v in ref_verdicts} >= {APPLIED, RETRACTED, "ignored"}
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
    *_, end_steps = timed(params, 5_000_000, commands, 51, late_drains=set(), receive_steps=received)
    assert end_steps == [0] * 51
    # Each mid-period command (0.5 T) redoes the substeps from boundary 3 (0.6 T) on, the
    # last command only the last substep; the first integrates its whole period (nothing
    # was integrated ahead of it).
    assert params.substeps == 5
    assert received == [5] + [2] * 49 + [1]
