"""``hosm-sweep``: robustness over Table 1, corners and a seeded Monte Carlo.

Every run is the Figure 2 task with sensor noise on, the controller tuned for
the nominal plant, and the true plant's Table 1 multipliers (mass, viscous and
dry friction, phi, psi) at the corners of their ranges or drawn uniformly
inside them. The runs of each mode are simulated together
(:func:`hosm_ros.core.batch.simulate_batch`), in as many batches as there are
worker processes.

Example::

    hosm-sweep                     # 32 corners + 200 draws, both modes
    hosm-sweep --draws 20 --no-corners --mode siso --json
"""

from __future__ import annotations

import argparse
import itertools
import os
import random
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from ..core.batch import simulate_batch
from ..core.control import ControllerParams
from ..core.errors import HosmError
from ..core.gains import load_gain_table
from ..core.plant import TABLE1, PlantParams
from ..core.trajectory import Trajectory, TrajectoryParams
from . import json_text
from .sim import gains_path

__all__ = ["main", "table1_corners", "table1_draws", "run_sweep", "SweepSummary"]


def table1_corners() -> list[dict[str, float]]:
    """The 2^5 corners of Table 1 as multiplier dicts."""
    names = sorted(TABLE1)
    return [
        {n: 1.0 + s * TABLE1[n] for n, s in zip(names, signs)}
        for signs in itertools.product((-1.0, 1.0), repeat=len(names))
    ]


def table1_draws(n: int, seed: int) -> list[dict[str, float]]:
    """``n`` uniform draws inside Table 1, reproducible from ``seed``."""
    rng = random.Random(seed)
    names = sorted(TABLE1)
    return [{k: rng.uniform(1.0 - TABLE1[k], 1.0 + TABLE1[k]) for k in names} for _ in range(n)]


def _run_batch(job: tuple) -> list[dict]:
    """One batch of runs of one mode: a row (mode, seed, factors, metrics) per run."""
    mode, runs, gains, duration = job
    plants = [replace(PlantParams(seed=seed), **factors) for factors, seed in runs]
    result = simulate_batch(
        plants, ControllerParams(mode=mode), load_gain_table(gains), Trajectory(TrajectoryParams()), duration=duration
    )
    return [{"mode": mode, "seed": seed, **factors, **m.to_dict()} for (factors, seed), m in zip(runs, result.metrics)]


@dataclass(frozen=True)
class SweepSummary:
    """One line of the robustness table."""

    mode: str
    kind: str  # "corners" or "monte carlo"
    runs: int
    diverged: int  # max error above DIVERGENCE_ERROR
    outside_limits: int  # left the stroke or the [p_exhaust, p_supply] pressure range
    worst_max_error_m: float
    median_max_error_m: float
    worst_rest_error_m: float  # worst rest_max_error_m
    worst_pressure_error_pa: float  # worst pressure_error_max_pa (MIMO)


def summarize(mode: str, kind: str, rows: list[dict]) -> SweepSummary:
    max_err = np.array([r["max_error_m"] for r in rows])
    return SweepSummary(
        mode=mode,
        kind=kind,
        runs=len(rows),
        diverged=sum(bool(r["diverged"]) for r in rows),
        outside_limits=sum(not r["within_limits"] for r in rows),
        worst_max_error_m=float(np.max(max_err)),
        median_max_error_m=float(np.median(max_err)),
        worst_rest_error_m=float(np.max([r["rest_max_error_m"] for r in rows])),
        worst_pressure_error_pa=float(np.max([r["pressure_error_max_pa"] for r in rows])),
    )


def run_sweep(
    modes=("siso", "mimo"),
    draws: int = 200,
    corners: bool = True,
    seed: int = 1,
    gains: str = "default",
    duration: float | None = None,
    jobs: int | None = None,
) -> tuple[list[SweepSummary], list[dict]]:
    """Run the sweep; return the summary lines and every run's metrics."""
    path = gains_path(gains)
    load_gain_table(path)  # fail early, in this process, on a bad table
    sets = []
    if corners:
        sets.append(("corners", table1_corners()))
    if draws:
        sets.append(("monte carlo", table1_draws(draws, seed)))
    workers = jobs or os.cpu_count() or 1
    # Every mode's runs in batches of equal size, at least one batch per worker.
    per_mode = max(1, -(-workers // len(modes)))
    batches, index = [], []
    for mode in modes:
        runs = []
        for kind, factor_sets in sets:
            for i, factors in enumerate(factor_sets):
                runs.append((factors, seed * 100003 + i))
                index.append((mode, kind))
        size = max(1, -(-len(runs) // per_mode))
        batches += [(mode, runs[i:i + size], path, duration) for i in range(0, len(runs), size)]
    if workers > 1 and len(batches) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            rows = [row for batch in pool.map(_run_batch, batches) for row in batch]
    else:
        rows = [row for batch in map(_run_batch, batches) for row in batch]
    summaries = []
    for mode in modes:
        for kind, _ in sets:
            sel = [r for r, key in zip(rows, index) if key == (mode, kind)]
            summaries.append(summarize(mode, kind, sel))
    return summaries, rows


def format_summary(summaries: list[SweepSummary]) -> str:
    head = f"{'mode':<6}{'set':<13}{'runs':>6}{'diverged':>10}{'off limits':>12}{'worst max err':>15}"
    head += f"{'median max err':>16}"
    head += f"{'worst rest err':>16}{'worst p err':>13}"
    lines = [head, f"{'':<6}{'':<13}{'':>6}{'':>10}{'':>12}{'(mm)':>15}{'(mm)':>16}{'(um)':>16}{'(bar)':>13}"]
    for s in summaries:
        p = "-" if s.mode == "siso" else f"{s.worst_pressure_error_pa / 1e5:.3f}"
        lines.append(
            f"{s.mode:<6}{s.kind:<13}{s.runs:>6}{s.diverged:>10}{s.outside_limits:>12}{s.worst_max_error_m * 1e3:>15.3f}"
            f"{s.median_max_error_m * 1e3:>16.3f}{s.worst_rest_error_m * 1e6:>16.1f}{p:>13}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="hosm-sweep", description=__doc__.split("\n")[0])
    ap.add_argument("--mode", choices=("siso", "mimo", "both"), default="both")
    ap.add_argument("--draws", type=int, default=200, help="Monte Carlo draws per mode")
    ap.add_argument("--no-corners", action="store_true", help="skip the 32 Table 1 corners")
    ap.add_argument("--seed", type=int, default=1, help="seed of the draws and of the sensor noise")
    ap.add_argument("--gains", default="default", help="gain table: preset name or CSV path")
    ap.add_argument("--duration", type=float, default=None, help="s, default one Figure 2 cycle")
    ap.add_argument(
        "--jobs", type=int, default=None, help="worker processes, one batch of runs each (default: all cores)"
    )
    ap.add_argument("--json", action="store_true", help="print summaries and every run as JSON")
    args = ap.parse_args(argv)
    if args.draws < 0:
        print("hosm-sweep: error: --draws: must be >= 0", file=sys.stderr)
        return 2
    if args.draws == 0 and args.no_corners:
        print("hosm-sweep: error: --draws 0 with --no-corners: no run to sweep", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print(f"hosm-sweep: error: --duration: must be > 0 s, got {args.duration:g}", file=sys.stderr)
        return 2
    modes = ("siso", "mimo") if args.mode == "both" else (args.mode,)
    try:
        summaries, rows = run_sweep(
            modes, args.draws, not args.no_corners, args.seed, args.gains, args.duration, args.jobs
        )
    except HosmError as exc:
        print(f"hosm-sweep: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json_text({"summary": [s.__dict__ for s in summaries], "runs": rows}))
    else:
        print(format_summary(summaries))
    return 1 if any(s.diverged for s in summaries) else 0


if __name__ == "__main__":
    sys.exit(main())
