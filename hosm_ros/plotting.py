"""The paper's figures (3-7) from sampled signals, as one PNG.

Axes in mm, bar and V, as in the paper. Used by ``hosm-sim --plot`` and bag
analysis; matplotlib is imported only here, on demand.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_run"]


def plot_run(signals: dict[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """Write position/reference, error, pressures, inputs and surface to ``path``.

    ``signals`` holds arrays keyed as :data:`hosm_ros.core.closedloop.SIGNALS`
    (``t``, ``position``, ``position_ref``, ``pressure_p``, ``pressure_n``,
    ``pressure_ref``, ``u_p``, ``u_n``, ``surface``, ``phase``); missing ones are
    left out.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = signals["t"]
    fig, axes = plt.subplots(5, 1, figsize=(10, 13), sharex=True)
    ax = axes[0]
    ax.plot(t, signals["position_ref"] * 1e3, "k--", lw=1, label="reference")
    ax.plot(t, signals["position"] * 1e3, lw=1, label="measured")
    ax.set_ylabel("position (mm)")
    ax.legend(loc="upper right")
    ax = axes[1]
    ax.plot(t, (signals["position"] - signals["position_ref"]) * 1e3, lw=0.8)
    ax.set_ylabel("tracking error (mm)")
    ax = axes[2]
    ax.plot(t, signals["pressure_p"] / 1e5, lw=0.8, label="p_P")
    ax.plot(t, signals["pressure_n"] / 1e5, lw=0.8, label="p_N")
    if "pressure_ref" in signals:
        ax.plot(t, signals["pressure_ref"] / 1e5, "k--", lw=1, label="p_P reference")
    ax.set_ylabel("pressure (bar abs)")
    ax.legend(loc="upper right")
    ax = axes[3]
    ax.plot(t, signals["u_p"], lw=0.5, label="u_P")
    ax.plot(t, signals["u_n"], lw=0.5, label="u_N", alpha=0.7)
    ax.set_ylabel("input (V)")
    ax.set_ylim(-10.5, 10.5)
    ax.legend(loc="upper right")
    ax = axes[4]
    ax.plot(t, signals["surface"], lw=0.5)
    ax.set_ylabel("surface S (m/s$^2$)")
    ax.set_xlabel("time (s)")
    if "phase" in signals:
        ax2 = ax.twinx()
        ax2.step(t, signals["phase"], "r", lw=0.8, where="post")
        ax2.set_ylabel("phase", color="r")
        ax2.set_yticks([0, 1, 2, 3])
    for a in axes:
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
