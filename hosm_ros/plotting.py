"""The paper's figures (3-7) from sampled signals: one PNG per figure, or all in one.

Axes in mm, bar and V, as in the paper's Figures 3-7 (Laghrouche et al. 2006):
position and reference, tracking error, chamber-P pressure and its error, the two
valve inputs, the switching surface. Time starts at the first sample.

* :func:`plot_figures`: one PNG per figure (:data:`FIGURES`) for one run, or for
  several runs overlaid (one colour per run), as ``hosm-analyze --plot`` writes them;
* :func:`plot_run`: the five panels stacked in one PNG (``hosm-sim --plot``).

``signals`` are arrays keyed as :data:`hosm_ros.core.closedloop.SIGNALS` (``t``,
``position``, ``position_ref``, ``pressure_p``, ``pressure_n``, ``pressure_ref``,
``u_p``, ``u_n``, ``surface``, ``phase``), as ``simulate`` returns them and
:func:`hosm_ros.bag.reader.signals_from_bag` reads them back; a figure or a curve
whose signals are missing is left out. matplotlib is imported only here, on demand,
with the Agg backend (no display needed).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["FIGURES", "Run", "plot_figures", "plot_run"]

# File name suffix and what the figure shows (together, the content of the paper's
# Figures 3-7).
FIGURES = {
    "position": "position and its reference (mm)",
    "error": "tracking error (mm)",
    "pressure": "chamber-P pressure, its reference and error (bar)",
    "inputs": "valve inputs u_P, u_N (V)",
    "surface": "switching surface S (m/s^2) and algorithm phase",
}

M_TO_MM = 1e3
PA_TO_BAR = 1e-5
U_LIMIT = 10.0  # V, the servovalve input range (+-)
PHASES = ("reaching", "converging", "holding", "fault")  # ControllerStatus.PHASE_*
SINGLE_SIZE = (9.0, 3.6)  # in, one panel
DOUBLE_SIZE = (9.0, 6.0)  # in, two panels (pressure, overlaid inputs)
DPI = 100
_THIN = 0.8  # line width of measured signals; 1 kHz data is dense


@dataclass(frozen=True)
class Run:
    """One run to draw: a legend label, its signals, and whether p_P has a reference.

    ``pressure_controlled`` is True for MIMO: the p_P reference and error are drawn
    only then (SISO leaves the pressure level free, its "reference" means nothing).
    """

    label: str
    signals: dict
    pressure_controlled: bool = True


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _time(s: dict) -> np.ndarray:
    t = np.asarray(s["t"], float)
    return t - t[0] if t.size else t


def _has(s: dict, *keys: str) -> bool:
    return all(k in s and np.size(s[k]) and np.any(np.isfinite(np.asarray(s[k], float))) for k in keys)


def _max_abs(values) -> float:
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    return float(np.max(np.abs(values))) if values.size else float("nan")


# --- panels: each draws one run (or several) onto an axes -----------------------------

def _draw_position(ax, runs: Sequence[Run]) -> None:
    first = runs[0].signals
    if _has(first, "position_ref"):
        ax.plot(_time(first), np.asarray(first["position_ref"]) * M_TO_MM, "k--", lw=1.2, label="reference")
    for run in runs:
        s = run.signals
        label = "measured" if len(runs) == 1 else run.label
        ax.plot(_time(s), np.asarray(s["position"]) * M_TO_MM, lw=_THIN, label=label)
    ax.set_ylabel("position (mm)")
    ax.legend(loc="best", fontsize="small")


def _draw_error(ax, runs: Sequence[Run]) -> None:
    for run in runs:
        s = run.signals
        err = (np.asarray(s["position"]) - np.asarray(s["position_ref"])) * M_TO_MM
        name = "y - y_ref" if len(runs) == 1 else run.label
        ax.plot(_time(s), err, lw=_THIN, label=f"{name} (max |e| {_max_abs(err):.3g} mm)")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel("tracking error (mm)")
    ax.legend(loc="best", fontsize="small")


def _draw_pressures(ax, runs: Sequence[Run]) -> None:
    for run in runs:
        s = run.signals
        t = _time(s)
        if len(runs) == 1:
            ax.plot(t, np.asarray(s["pressure_p"]) * PA_TO_BAR, lw=_THIN, label="p_P")
            if _has(s, "pressure_n"):
                ax.plot(t, np.asarray(s["pressure_n"]) * PA_TO_BAR, lw=_THIN, label="p_N")
        else:
            ax.plot(t, np.asarray(s["pressure_p"]) * PA_TO_BAR, lw=_THIN, label=f"p_P {run.label}")
    ref_run = next((r for r in runs if r.pressure_controlled and _has(r.signals, "pressure_ref")), None)
    if ref_run is not None:
        s = ref_run.signals
        ax.plot(_time(s), np.asarray(s["pressure_ref"]) * PA_TO_BAR, "k--", lw=1.2, label="p_P reference")
    ax.set_ylabel("pressure (bar abs)")
    ax.legend(loc="best", fontsize="small")


def _draw_pressure_error(ax, runs: Sequence[Run]) -> bool:
    drawn = False
    for run in runs:
        s = run.signals
        if not (run.pressure_controlled and _has(s, "pressure_ref")):
            continue
        err = (np.asarray(s["pressure_p"]) - np.asarray(s["pressure_ref"])) * PA_TO_BAR
        name = "p_P - p_P_ref" if len(runs) == 1 else run.label
        ax.plot(_time(s), err, lw=_THIN, label=f"{name} (max |e| {_max_abs(err):.3g} bar)")
        drawn = True
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel("p_P error (bar)")
    if drawn:
        ax.legend(loc="best", fontsize="small")
    else:
        ax.text(0.5, 0.5, "no pressure reference tracked (SISO)", transform=ax.transAxes,
                ha="center", va="center", color="0.4")
    return drawn


def _draw_inputs(ax, runs: Sequence[Run], which: str = "both") -> None:
    for run in runs:
        s = run.signals
        t = _time(s)
        prefix = "" if len(runs) == 1 else f"{run.label} "
        if which in ("both", "u_p"):
            ax.plot(t, s["u_p"], lw=0.5, label=f"{prefix}u_P")
        if which in ("both", "u_n"):
            ax.plot(t, s["u_n"], lw=0.5, label=f"{prefix}u_N", alpha=0.7 if which == "both" else 1.0)
    ax.set_ylabel({"both": "input (V)", "u_p": "u_P (V)", "u_n": "u_N (V)"}[which])
    ax.set_ylim(-U_LIMIT - 0.5, U_LIMIT + 0.5)
    ax.legend(loc="upper right", fontsize="small")


def _draw_surface(ax, runs: Sequence[Run]) -> None:
    for run in runs:
        s = run.signals
        ax.plot(_time(s), s["surface"], lw=0.5, label="S" if len(runs) == 1 else run.label)
    ax.set_ylabel("surface S (m/s$^2$)")
    if len(runs) > 1:
        ax.legend(loc="upper right", fontsize="small")
    if len(runs) == 1 and _has(runs[0].signals, "phase"):
        s = runs[0].signals
        phase = np.asarray(s["phase"], float)
        phase = np.where(phase < 0, np.nan, phase)  # -1: no status for that sample
        ax2 = ax.twinx()
        ax2.step(_time(s), phase, "r", lw=0.8, where="post")
        ax2.set_ylabel("phase", color="r")
        ax2.set_yticks(range(len(PHASES)))
        ax2.set_yticklabels(PHASES, fontsize="small", color="r")
        ax2.set_ylim(-0.3, len(PHASES) - 0.7)


def _finish(fig, axes, title: str, path: Path) -> Path:
    for a in axes:
        a.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path


# --- figures -------------------------------------------------------------------------

def plot_figures(runs: Sequence[Run] | Run, directory: str | Path, prefix: str,
                 title: str = "") -> list[Path]:
    """Write one PNG per figure of :data:`FIGURES` to ``directory/<prefix>_<figure>.png``.

    Parameters
    ----------
    runs : Run or sequence of Run
        One run (every curve: p_N, both inputs, the phase) or several overlaid, one
        colour per run (p_P only; both inputs in two panels; no phase).
    directory : str or Path
        Created if missing.
    prefix : str
        File name prefix (the bag's stem, or ``overlay``).
    title : str
        Figure title prefix; the figure's subject is appended.

    Returns
    -------
    list of Path
        The files written (a figure whose signals are missing is left out).
    """
    runs = [runs] if isinstance(runs, Run) else list(runs)
    if not runs:
        raise ValueError("runs: at least one run is needed")
    plt = _pyplot()
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    head = f"{title}: " if title else ""
    several = len(runs) > 1
    written: list[Path] = []

    def single(name: str, subject: str, draw) -> None:
        fig, ax = plt.subplots(1, 1, figsize=SINGLE_SIZE)
        try:
            draw(ax, runs)
            written.append(_finish(fig, [ax], head + subject, out_dir / f"{prefix}_{name}.png"))
        finally:
            plt.close(fig)

    if all(_has(r.signals, "position") for r in runs):
        single("position", "position and reference", _draw_position)
        if all(_has(r.signals, "position_ref") for r in runs):
            single("error", "tracking error", _draw_error)
    if all(_has(r.signals, "pressure_p") for r in runs):
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=DOUBLE_SIZE, sharex=True)
        try:
            _draw_pressures(ax1, runs)
            _draw_pressure_error(ax2, runs)
            written.append(_finish(fig, [ax1, ax2], head + "chamber-P pressure and its error",
                                   out_dir / f"{prefix}_pressure.png"))
        finally:
            plt.close(fig)
    if all(_has(r.signals, "u_p", "u_n") for r in runs):
        if several:
            fig, (ax1, ax2) = plt.subplots(2, 1, figsize=DOUBLE_SIZE, sharex=True)
            try:
                _draw_inputs(ax1, runs, "u_p")
                _draw_inputs(ax2, runs, "u_n")
                written.append(_finish(fig, [ax1, ax2], head + "valve inputs", out_dir / f"{prefix}_inputs.png"))
            finally:
                plt.close(fig)
        else:
            single("inputs", "valve inputs", _draw_inputs)
    if all(_has(r.signals, "surface") for r in runs):
        single("surface", "switching surface" + ("" if several else " and phase"), _draw_surface)
    return written


def plot_run(signals: dict[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """Write position/reference, error, pressures, inputs and surface, stacked, to ``path``.

    ``signals`` as in the module docstring; the pressure reference is drawn when
    present. Used by ``hosm-sim --plot``.
    """
    plt = _pyplot()
    run = [Run("run", signals, pressure_controlled=True)]
    fig, axes = plt.subplots(5, 1, figsize=(10, 13), sharex=True)
    try:
        _draw_position(axes[0], run)
        _draw_error(axes[1], run)
        _draw_pressures(axes[2], run)
        _draw_inputs(axes[3], run)
        if _has(signals, "surface"):
            _draw_surface(axes[4], run)
        path = _finish(fig, list(axes), title, Path(path))
    finally:
        plt.close(fig)
    return path
