"""``hosm-sweep``: robustness over the extended Table 1, corners and a seeded Monte Carlo.

Every run is the Figure 2 task with the controller tuned for the nominal plant
and a true plant from the extended Table 1 (:mod:`hosm_ros.engine`): the 32
corners of the five multipliers (mass, viscous and dry friction, phi, psi) at
the plant preset's valve and delay (bench: 100 Hz and 1 period; with
``--corners-at hardest`` the hardest of the ranges, 50 Hz and 2 periods), and
``--draws`` Monte Carlo draws of all seven parameters (bench: valve bandwidth
uniform in 50-150 Hz, delay a uniform integer in 0-2 periods). As in
``hosm-sim``, the controller's holdability check assumes the plant preset's
valve and delay (``--paper-law`` on the bench is refused without ``--force``),
a ``--tuning`` file's controller its own. The runs are
chunks of :func:`hosm_ros.core.batch.simulate_batch` on the engine's
scheduler (a Dask LocalCluster by default); ``--results FILE`` keeps each run
as it completes, and the same command after a Ctrl-C resumes from it.

The table gives per mode and set the runs, the diverged ones, the worst and
median max error, and the worst chattering (mean |du| of the command), spool
reversals and spool travel. Exit status 1 if a run diverged.

Example::

    hosm-sweep                                  # bench plant, 32 corners + 200 draws, both modes
    hosm-sweep --plant paper --mode siso --law implicit --acceleration levant
    hosm-sweep --tuning config/tuning_siso.yaml --results siso.jsonl
    hosm-sweep --draws 20 --no-corners --scheduler tcp://127.0.0.1:8786 --json
"""

from __future__ import annotations

import argparse
import sys

from ..core.control import ControllerParams
from ..core.errors import HosmError, ParameterError
from ..core.gains import GainTable, load_gain_table
from ..core.plant import plant_preset
from ..engine import (
    DEFAULT_CHUNK, Engine, ResultsFile, RunSet, SetSummary, Setup, add_engine_arguments, add_run_set_arguments,
    engine_from_args, format_summary, interrupted, make_chunks, plant_runs, run_set_from_args, summaries_by_set,
    table1_corners, table1_draws,
)
from . import json_text
from .controller_options import add_controller_arguments, controller_params, describe_controller
from .sim import gains_path
from .tune import read_tuning

__all__ = ["main", "build_parser", "controllers_from_args", "run_sweep", "table1_corners", "table1_draws"]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hosm-sweep", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.split("\n")[2:]))
    ap.add_argument("--mode", choices=("siso", "mimo", "both"), default=None,
                    help="controller (default: both, or the modes of the --tuning files)")
    add_run_set_arguments(ap, draws=200)
    ap.add_argument("--tuning", metavar="FILE", action="append", default=[],
                    help="controller parameter YAML (hosm-tune's, or config/hosm.yaml): the controller and "
                    "gain table of its mode; once per mode; the options below go on top of it")
    ap.add_argument("--gains", default=None, help="gain table: preset name or CSV path (default 'default')")
    add_controller_arguments(ap)
    add_engine_arguments(ap)
    ap.add_argument("--json", action="store_true", help="print settings, summaries and every run as JSON")
    return ap


def controllers_from_args(args: argparse.Namespace, preset: str = "bench") -> dict[str, tuple[ControllerParams,
                                                                                              GainTable]]:
    """The controller and gain table of each mode to sweep, from ``--mode``, ``--tuning`` and the options.

    Without a tuning file the holdability check assumes the valve and delay of the
    plant ``preset`` (the bench's 100 Hz and one period; the paper's ideal valves).

    Raises
    ------
    ParameterError
        Naming the option: a tuning file twice for a mode or of another mode
        than ``--mode``, a bad value, an unreadable gain table.
    """
    tuned = {}
    for path in args.tuning:
        params, gains = read_tuning(path)
        if params.mode in tuned:
            raise ParameterError("--tuning", f"two files for mode {params.mode}: {tuned[params.mode][2]}, {path}")
        tuned[params.mode] = (params, gains, path)
    if args.mode is None:
        modes = tuple(tuned) or ("siso", "mimo")
    else:
        modes = ("siso", "mimo") if args.mode == "both" else (args.mode,)
        other = sorted(set(tuned) - set(modes))
        if other:
            raise ParameterError("--tuning", f"{tuned[other[0]][2]} is for mode {other[0]}, not --mode {args.mode}")
    plant = plant_preset(preset)
    out = {}
    for mode in modes:
        if mode in tuned:
            params, gains, _ = tuned[mode]
            params = controller_params(args, mode, base=params)
        else:
            params, gains = controller_params(args, mode, plant), gains_path("default")
        out[mode] = (params, load_gain_table(gains_path(args.gains) if args.gains else gains))
    return out


def run_sweep(controllers: dict[str, tuple[ControllerParams, GainTable]], run_set: RunSet, engine: Engine,
              results: ResultsFile | None = None, duration: float | None = None,
              chunk: int = DEFAULT_CHUNK) -> tuple[list[SetSummary], list[dict]]:
    """Run ``run_set`` for each mode's controller on ``engine`` (entered).

    Returns
    -------
    summaries : list of SetSummary
        Per mode: one per set, then ``all``.
    rows : list of dict
        Every run's row (:func:`hosm_ros.engine.evaluate_chunk`), mode by mode
        in the order of :func:`hosm_ros.engine.plant_runs`.
    """
    chunks = {mode: make_chunks(Setup(params, table, duration), plant_runs(run_set, mode), chunk)
              for mode, (params, table) in controllers.items()}
    done, _ = engine.run([c for cs in chunks.values() for c in cs], results)
    summaries, rows = [], []
    for mode, cs in chunks.items():
        mode_rows = [done[key] for c in cs for key, _, _ in c.runs]
        summaries += summaries_by_set(mode, mode_rows)
        rows += mode_rows
    return summaries, rows


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    engine = results = None
    try:
        run_set = run_set_from_args(args)
        controllers = controllers_from_args(args, run_set.preset)
        engine, results = engine_from_args(args, "hosm-sweep")
        with engine:
            summaries, rows = run_sweep(controllers, run_set, engine, results, args.duration, args.chunk)
    except HosmError as exc:
        print(f"hosm-sweep: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return interrupted("hosm-sweep", results)
    if args.json:
        settings = {"run_set": run_set.__dict__, "duration_s": args.duration, "controllers": {
            mode: {**params.__dict__, "epsilon_s": table.epsilon, "t_F_s": table.t_F}
            for mode, (params, table) in controllers.items()}}
        print(json_text({"settings": settings, "summary": [s.__dict__ for s in summaries], "runs": rows}))
    else:
        valve, delay = run_set.valve_range, run_set.delay_range
        print(f"hosm-sweep: plant {run_set.preset}, valve {valve[0]:g}-{valve[1]:g} Hz, delay {delay[0]}-{delay[1]} "
              f"periods, noise {'on' if run_set.noise else 'off'}, seed {run_set.seed}")
        for mode, (params, table) in controllers.items():
            print(f"  {mode}: {describe_controller(params)}, epsilon {table.epsilon * 1e3:g} ms")
        print(format_summary(summaries))
    return 1 if any(s.diverged for s in summaries) else 0


if __name__ == "__main__":
    sys.exit(main())
