"""What the graph tests share (test_graph, test_ros2_cli): the one rule on when a
real-time run's tracking is judged, and the comparison of a bag's metrics with
``hosm-sim``'s."""

import math

import pytest

REALTIME_MAX_ERROR = 5e-3  # m, loose: the loop runs on a general-purpose kernel
REALTIME_SKIPPED = 0.05  # above this share of overruns the machine, not the code, is judged
REALTIME_IN_PERIOD = 0.9  # share of commands in period below which tracking is not judged
# s of the driver side's own stalls (the last command held, the plant running on it) above
# which tracking is not judged: one 59 ms stop of the simulator, its summary's "own stalls
# 1 (59.0 ms)", gave 5.4 mm (2026-12-24, the host slowed); the loop tolerates commands one
# or two periods late.
REALTIME_OWN_STALLS = 0.02


def require_held_loop(figures: str, *, skipped: float, in_period: float, watchdog_trips: int,
                      own_stalled: float = 0.0) -> None:
    """Skip the tracking judgment of a real-time run the machine did not let the loop hold.

    What the nodes guarantee whatever the machine (finite, bounded commands, the run's
    length, the answered share) is asserted before this; tracking is judged only where
    the loop had its schedule. ``skipped`` is the share of samples the driver side
    skipped as overruns, ``in_period`` the share of commands in period (both 0-1),
    ``watchdog_trips`` the driver side's count, ``own_stalled`` the s of its own stalls
    (its summary's ``own stalls N (X ms)``).
    """
    if skipped > REALTIME_SKIPPED:
        # The simulator itself could not keep its 1 kHz schedule: the machine is short of
        # CPU (other loads, or a host stealing the vCPUs), which no node can make up for.
        pytest.skip("this machine cannot hold 1 kHz now: " + figures)
    if in_period < REALTIME_IN_PERIOD:
        # A command later than one period acts a period late; off-line the loop tolerates
        # every command one or two periods late (hosm-sim --seeds 16 --delay 2: 0.347 mm on
        # average, 1.05 mm at worst) and not three.
        pytest.skip("too few commands in period on this machine to judge tracking: " + figures)
    if own_stalled > REALTIME_OWN_STALLS:
        # The driver side itself stopped: it held the last command through it, by the rule,
        # and the plant ran on it (docs/realtime.md, "Stops of the whole loop under load").
        pytest.skip(f"the driver side stopped for {own_stalled * 1e3:.1f} ms, the valves held: " + figures)
    if watchdog_trips:
        # A trip is 5 ms or more without a command, then 0 V: the loop was open, beyond the
        # two late periods it tolerates, because a process stalled (one CI run: 4 trips
        # beside a 47 ms overrun of the simulator, 96 % in period, 7.6 mm).
        pytest.skip(f"the machine's stalls opened the loop ({watchdog_trips} watchdog trips): " + figures)


def same_metric(a: float, b: float) -> bool:
    """Equal metrics: both NaN, equal, or floats equal to 1e-9 relative."""
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b or (isinstance(a, float) and math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0))
