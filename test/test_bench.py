"""``make bench``'s own formatting: the table that puts each real-time run against the floor.

The figures are the bench's to print (timing claims are not asserted in tests); what is
checked here is that the table says what its columns name, on rows whose values are known.
"""

from __future__ import annotations

from types import SimpleNamespace

from hosm_ros.bench import against_floor


def test_the_bench_table_puts_each_run_against_the_floor():
    """``make bench``'s table: points of answered-in-period below the tuned floor, p99 as a
    multiple of the floor's, the reference's CPU share as the run's speed gauge (n/a where
    no report of it was recorded)."""

    def row(in_period, p99_ms, cpu):
        loop = SimpleNamespace(driver_answered_in_period=in_period, driver_watchdog_trips=0, cpu_percent=cpu)
        return {"analysis": SimpleNamespace(loop=loop, metrics=SimpleNamespace(max_error_m=1.5e-4)),
                "latency_ms": (0.3, p99_ms, 1.0), "own_stalls": 0}

    rows = {"lockstep": None, "realtime-0": row(0.999, 0.5, {"reference": 12.34}), "loaded-0": row(0.98, 0.8, {})}
    loads = {name: SimpleNamespace(share={"steal": 0.01}) for name in rows}
    table = against_floor(rows, loads, {"answered_within_period": 1.0, "rtt_p99_ms": 0.4}).splitlines()
    assert "ref CPU" in table[1] and len(table) == 4  # the lock-step run has no row
    assert table[2].split() == ["realtime-0", "1", "%", "12.3", "%", "99.90", "%", "-0.10", "0.500", "1.25", "0",
                                "0", "0.150"]
    assert table[3].split()[:7] == ["loaded-0", "1", "%", "n/a", "98.00", "%", "-2.00"]
    assert table[3].split()[8] == "2.00"  # 0.8 / 0.4
