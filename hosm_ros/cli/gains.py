"""``hosm-gains``: compute, check and write switching-surface gain tables.

Integrates (18)-(19) of Laghrouche et al. 2006 for the chosen Q, t_F,
epsilon, P_F (:func:`hosm_ros.core.gains.compute_gain_table`), reports
lambda_0, lambda(t_F - epsilon) and the largest sampling period at which the
sampled relay holds the surface, and writes the table (``--out``) or prints it
(``--print``). A table that a loop at ``--sampling-period`` cannot hold is
refused (exit status 2) unless ``--force``.

Examples::

    hosm-gains --preset default                  # writes gains_default.csv into hosm_ros' config/
    hosm-gains --preset paper --force --out config/gains_paper.csv
    hosm-gains --order 3 --q 1,1,7e-3 --tf 0.1 --eps 0.012 --print
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from hosm_ros.core import gains
from hosm_ros.core.errors import ParameterError, check_positive, check_range
from hosm_ros.paths import config_dir

__all__ = ["main", "build_parser"]


def _vector(name: str, text: str) -> list[float]:
    """"1,1,7e-3" -> [1.0, 1.0, 0.007]; ParameterError naming ``name`` otherwise."""
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise ParameterError(name, f"must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise ParameterError(name, f"must be comma-separated numbers, got {text!r}")
    return values


def _matrix(name: str, text: str) -> np.ndarray:
    """A JSON list of lists ("[[1, 0], [0, 2]]") or a diagonal ("1,2")."""
    text = text.strip()
    if text.startswith("["):
        try:
            M = np.array(json.loads(text), dtype=float)
        except (ValueError, TypeError) as exc:
            raise ParameterError(name, f"must be a JSON matrix like [[1, 0], [0, 2]], got {text!r} ({exc})") from None
        if M.ndim != 2:
            raise ParameterError(name, f"must be a 2-D matrix, got shape {M.shape}")
        return M
    return np.diag(_vector(name, text))


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``hosm-gains``."""
    p = argparse.ArgumentParser(
        prog="hosm-gains",
        description="Switching-surface gain tables of the LQ-based higher-order sliding mode "
        "controller (Laghrouche et al. 2006, eqs 14-22).",
    )
    p.add_argument("--preset", choices=sorted(gains.PRESETS),
                   help="start from a preset (other options override it); also names the default --out "
                        "file gains_<preset>.csv in hosm_ros' config/, where the controller finds it. "
                        "Without it, options override the 'default' preset and nothing is written unless "
                        "--out or --print")
    p.add_argument("--order", type=int, help="sliding order r >= 2 (relative degree)")
    q = p.add_mutually_exclusive_group()
    q.add_argument("--q", help='diagonal of Q (r values), e.g. "1,1,7e-3"')
    q.add_argument("--q-matrix", help='full Q (r x r) as JSON, e.g. "[[1,0,0],[0,1,0],[0,0,7e-3]]"')
    p.add_argument("--tf", type=float, help="t_F, convergence time of the cost (14) (s)")
    p.add_argument("--eps", type=float, help="epsilon: the table stops at t_F - epsilon (s)")
    p.add_argument("--pf", help='P_F = P(t_F) (r-1 x r-1): diagonal "0,0" or JSON matrix; default 0')
    p.add_argument("--step", type=float, help="grid step of the table (s); default 1e-4")
    p.add_argument("--sampling-period", type=float, default=gains.DEFAULT_SAMPLING_PERIOD,
                   help="controller sampling period T to check the table against (s); default 1e-3")
    p.add_argument("--disturbance-ratio", type=float, default=gains.DEFAULT_DISTURBANCE_RATIO,
                   help="|disturbance| / alpha assumed by the check, in [0, 1); default 0.5")
    p.add_argument("--force", action="store_true",
                   help="write the table even if the sampled relay cannot hold it at --sampling-period")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--out", help="write the table file (CSV with a commented header) here")
    out.add_argument("--print", action="store_true", dest="print_table",
                     help="print the rows 'tau l_1 ... l_{r-1}' to stdout")
    return p


def _problem(args) -> dict:
    """The keyword arguments of compute_gain_table from the preset and the options."""
    base = dict(gains.PRESETS[args.preset or "default"])
    if args.order is not None:
        base["order"] = args.order
    order = base["order"]
    if args.q is not None:
        base["Q"] = np.diag(_vector("Q", args.q))
    elif args.q_matrix is not None:
        base["Q"] = _matrix("Q", args.q_matrix)
    elif args.order is not None and np.shape(base["Q"]) != (order, order):
        raise ParameterError("Q", f"--order {order} needs --q or --q-matrix (the preset's Q is "
                                  f"{np.shape(base['Q'])[0]} x {np.shape(base['Q'])[1]})")
    if args.tf is not None:
        base["t_F"] = args.tf
    if args.eps is not None:
        base["epsilon"] = args.eps
    if args.pf is not None:
        base["P_F"] = _matrix("P_F", args.pf)
    if args.step is not None:
        base["step"] = args.step
    return base


def _fmt(row) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in row) + "]"


def main(argv=None) -> int:
    """Run ``hosm-gains``; returns the exit status (0 ok, 2 bad parameters or refused table)."""
    args = build_parser().parse_args(argv)
    try:
        problem = _problem(args)
        T = check_positive("sampling_period", args.sampling_period)
        rho = check_range("disturbance_ratio", args.disturbance_ratio, 0.0, 1.0)
        table = gains.compute_gain_table(**problem)
        limit = gains.max_sampling_period(table, rho)
        report = sys.stderr if args.print_table else sys.stdout  # stdout carries the rows with --print
        print(f"order {table.order}, t_F = {table.t_F:g} s, epsilon = {table.epsilon:g} s, "
              f"{table.tau.size} rows, step {table.step:.6g} s", file=report)
        print(f"lambda_0     = {_fmt(table.lambda_0)}", file=report)
        print(f"lambda_F_eps = {_fmt(table.lambda_F_eps)}", file=report)
        print(f"max sampling period = {limit * 1e3:.4g} ms (disturbance_ratio {rho:g})", file=report)
        warning = gains.check_sampling(table, T, rho, force=args.force)
        if warning:
            print(f"warning (--force): {warning}", file=sys.stderr)
        else:
            print(f"sampling_period {T * 1e3:g} ms: holdable", file=report)
        out = args.out or (config_dir() / f"gains_{args.preset}.csv" if args.preset and not args.print_table else None)
        if args.print_table:
            print(f"# order: {table.order} Q: {gains.format_matrix(table.Q)} t_F: {table.t_F!r} "
                  f"epsilon: {table.epsilon!r} P_F: {gains.format_matrix(table.P_F)}")
            print("\n".join(" ".join(repr(v) for v in row.tolist())
                            for row in np.column_stack([table.tau, table.lambda_])))
        elif out:
            try:
                gains.save_gain_table(table, out, rho)
            except OSError as exc:
                raise OSError(f"cannot write the table to {out}: {exc.strerror or exc}") from None
            print(f"wrote {out}", file=report)
    except ParameterError as exc:
        print(f"hosm-gains: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"hosm-gains: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
