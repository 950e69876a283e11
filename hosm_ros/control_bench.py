"""``make bench``'s control-law section: the shipped tuning against the paper's explicit law.

Three sets of figures, each computed here from off-line runs
(:func:`~hosm_ros.core.batch.simulate_batch`, which equals the scalar loop to rounding):

1. **Chattering at equal accuracy.** The paper's explicit law (``PAPER_LAW``, the
   relay of eqs (32), (41) on a backward-difference acceleration) against the shipped
   default (``ControllerParams()``), both with ``gains_default.csv``, on the
   ``paper`` plant and on the ``bench`` preset, SISO and MIMO: max error and mean
   |du| (command), spool reversals per second and spool travel, each the mean over
   ``--seeds`` noise seeds, and the ratio of the chattering.
2. **The smallest epsilon held at 1 ms**, per law and acceleration source: the gain
   table of each epsilon of :data:`EPSILONS` (the paper's Q and t_F), on the nominal
   plant with noise, over ``--eps-seeds`` seeds; "held" means every run's max error is
   within the paper's bench figure (1.38 mm SISO, 1.84 mm MIMO). The smallest epsilon
   from which every larger one of the grid is held is printed.
3. **Robustness**, ``hosm-sweep``'s figures for the shipped tuning on the bench preset
   (``--draws``; 0 leaves them out).

Usage: ``python -m hosm_ros.control_bench [--seeds N] [--eps-seeds N] [--draws N]``.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from .cli.sim import PAPER
from .core.batch import simulate_batch
from .core.control import ACCELERATION_SOURCES, LAWS, PAPER_LAW, ControllerParams
from .core.gains import PRESETS, compute_gain_table, load_gain_table
from .core.plant import plant_preset
from .core.trajectory import Trajectory, TrajectoryParams
from .paths import config_file

__all__ = ["main", "chattering_table", "smallest_epsilon"]

EPSILONS = (5e-3, 7.5e-3, 10e-3, 15e-3, 20e-3, 25e-3, 30e-3, 40e-3)  # s, the grid of part 2
HELD = {mode: PAPER[(mode, 32.0)]["max_error_m"] for mode in ("siso", "mimo")}  # m, the paper's bench max errors
SOURCES = tuple(s for s in ACCELERATION_SOURCES if s != "truth")


def _runs(plant: str, params: ControllerParams, table, seeds: int) -> dict[str, float]:
    """Mean metrics over ``seeds`` noise seeds of one plant preset (one batch)."""
    result = simulate_batch([plant_preset(plant, seed=s) for s in range(seeds)], params, table,
                            Trajectory(TrajectoryParams()))
    keys = ("max_error_m", "chattering_v", "spool_reversals_per_s", "spool_travel_v")
    out = {k: float(np.mean([getattr(m, k) for m in result.metrics])) for k in keys}
    out["worst_m"] = float(max(m.max_error_m for m in result.metrics))
    return out


def _chattering_job(job):
    plant, mode, which, seeds = job
    params = ControllerParams(mode=mode, **(PAPER_LAW if which == "paper" else {}))
    return job, _runs(plant, params, load_gain_table(config_file("gains_default.csv")), seeds)


def chattering_table(seeds: int, pool: ProcessPoolExecutor) -> str:
    """Part 1 as text."""
    jobs = [(plant, mode, which, seeds) for plant in ("paper", "bench") for mode in ("siso", "mimo")
            for which in ("paper", "shipped")]
    res = dict(pool.map(_chattering_job, jobs))
    lines = [f"chattering at equal accuracy, mean over {seeds} noise seeds (max error: mean, and worst of the seeds)",
             f"{'plant':<7}{'mode':<6}{'law':<34}{'max err mm':>11}{'worst mm':>10}{'|du| V':>8}"
             f"{'rev/s':>8}{'travel V':>10}{'ratio':>7}"]
    for plant in ("paper", "bench"):
        for mode in ("siso", "mimo"):
            base = res[(plant, mode, "paper", seeds)]
            for which, label in (("paper", "explicit, derivative (paper)"), ("shipped", _describe(mode))):
                r = res[(plant, mode, which, seeds)]
                ratio = base["chattering_v"] / r["chattering_v"] if which == "shipped" else 1.0
                lines.append(f"{plant:<7}{mode:<6}{label:<34}{r['max_error_m'] * 1e3:>11.3f}{r['worst_m'] * 1e3:>10.3f}"
                             f"{r['chattering_v']:>8.2f}{r['spool_reversals_per_s']:>8.0f}"
                             f"{r['spool_travel_v']:>10.0f}{ratio:>6.1f}x")
    return "\n".join(lines)


def _describe(mode: str) -> str:
    p = ControllerParams(mode=mode)
    return f"{p.law} h={p.implicit_horizon * 1e3:g} ms, {p.acceleration_source} (shipped)"


def _epsilon_job(job):
    plant, mode, law, source, eps, seeds = job
    preset = PRESETS["default"]
    table = compute_gain_table(3, preset["Q"], preset["t_F"], eps)
    base = dict(PAPER_LAW) if law == "explicit" else {}
    params = ControllerParams(mode=mode, **{**base, "law": law, "acceleration_source": source, "force_table": True})
    return job, _runs(plant, params, table, seeds)["worst_m"]


def smallest_epsilon(plant: str, mode: str, seeds: int, pool: ProcessPoolExecutor) -> dict[tuple[str, str], float]:
    """Part 2: (law, source) -> the smallest epsilon (s) of :data:`EPSILONS` held with all larger ones
    (inf if even the largest is not)."""
    jobs = [(plant, mode, law, source, eps, seeds) for law in LAWS for source in SOURCES for eps in EPSILONS]
    worst = {job[2:5]: w for job, w in pool.map(_epsilon_job, jobs)}
    out = {}
    for law in LAWS:
        for source in SOURCES:
            held = [worst[(law, source, eps)] <= HELD[mode] for eps in EPSILONS]
            smallest = float("inf")
            for eps, ok in zip(reversed(EPSILONS), reversed(held)):
                if not ok:
                    break
                smallest = eps
            out[(law, source)] = smallest
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hosm_ros.control_bench", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=16, help="noise seeds of part 1 (default 16)")
    ap.add_argument("--eps-seeds", type=int, default=2, help="noise seeds per epsilon of part 2 (default 2)")
    ap.add_argument("--draws", type=int, default=200, help="Monte Carlo draws of part 3, 0: leave it out")
    ap.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    args = ap.parse_args(argv)
    for name in ("seeds", "eps_seeds"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: must be at least 1, got {getattr(args, name)}")
    if args.draws < 0:
        ap.error(f"--draws: must be >= 0, got {args.draws}")
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        print(chattering_table(args.seeds, pool), flush=True)
        for plant in ("paper", "bench"):
            for mode in ("siso", "mimo"):
                eps = smallest_epsilon(plant, mode, args.eps_seeds, pool)
                print(f"smallest epsilon held at 1 ms, {plant} plant, {mode.upper()} "
                      f"(every run within {HELD[mode] * 1e3:g} mm, {args.eps_seeds} seeds; grid "
                      f"{', '.join(f'{e * 1e3:g}' for e in EPSILONS)} ms):", flush=True)
                for law in LAWS:
                    cells = "  ".join(f"{source} {'-' if v == float('inf') else f'{v * 1e3:g} ms'}"
                                      for (lw, source), v in eps.items() if lw == law)
                    print(f"  {law:<9} {cells}", flush=True)
    if args.draws:
        from .cli import sweep

        return sweep.main(["--draws", str(args.draws), "--mode", "both"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
