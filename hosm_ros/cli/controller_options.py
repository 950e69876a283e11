"""The controller options ``hosm-sim``, ``hosm-sweep`` and ``hosm-tune`` share: law, gains, acceleration source.

One definition, so that the same flags mean the same controller everywhere; the
defaults are the shipped tuning (:class:`~hosm_ros.core.control.ControllerParams`),
``--paper-law`` the paper's explicit law (:data:`~hosm_ros.core.control.PAPER_LAW`).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from ..core.control import ACCELERATION_SOURCES, LAWS, PAPER_LAW, ControllerParams
from ..core.errors import ParameterError
from ..core.plant import PlantParams

__all__ = ["add_controller_arguments", "controller_overrides", "controller_params", "describe_controller",
           "OPTION_OF_FIELD"]

# ControllerParams field -> its option (for error messages naming the option).
OPTION_OF_FIELD = {"alpha": "--alpha", "alpha_1": "--alpha1", "alpha_2": "--alpha2", "law": "--law",
                   "implicit_horizon": "--implicit-horizon", "pressure_horizon": "--pressure-horizon",
                   "acceleration_source": "--acceleration", "model_cutoff": "--model-cutoff",
                   "levant_lipschitz": "--levant-lipschitz", "acceleration_cutoff": "--acceleration-cutoff",
                   "force_table": "--force"}


def add_controller_arguments(ap: argparse.ArgumentParser) -> None:
    """``--paper-law --law --implicit-horizon --pressure-horizon --acceleration --model-cutoff
    --levant-lipschitz --acceleration-cutoff --alpha --alpha1 --alpha2 --force``; each left out
    keeps the shipped (or, with ``--paper-law``, the paper's) value."""
    c = ControllerParams()
    ap.add_argument("--paper-law", action="store_true",
                    help="the paper's controller as printed: explicit sign(S), backward-difference acceleration "
                    "(options given beside it still apply)")
    ap.add_argument("--law", choices=LAWS, default=None,
                    help=f"switching term: explicit sign(S) or implicit, solved one horizon ahead (default {c.law})")
    ap.add_argument("--implicit-horizon", type=float, default=None,
                    help=f"s, the implicit law's horizon h, >= the sampling period (default {c.implicit_horizon:g})")
    ap.add_argument("--pressure-horizon", type=float, default=None,
                    help=f"s, the implicit law's horizon h_2 on MIMO's pressure surface (default {c.pressure_horizon:g})")
    ap.add_argument("--acceleration", choices=ACCELERATION_SOURCES, default=None,
                    help=f"sigma_ddot's acceleration source (default {c.acceleration_source})")
    ap.add_argument("--model-cutoff", type=float, default=None,
                    help=f"Hz, 'model' source: bandwidth of its velocity observer (default {c.model_cutoff:g})")
    ap.add_argument("--levant-lipschitz", type=float, default=None,
                    help=f"m/s^3, 'levant' source: Lipschitz constant L (default {c.levant_lipschitz:g})")
    ap.add_argument("--acceleration-cutoff", type=float, default=None,
                    help=f"Hz, 'filtered' source: low-pass cut-off (default {c.acceleration_cutoff:g})")
    ap.add_argument("--alpha", type=float, default=None, help=f"m/s^3, SISO switching gain (default {c.alpha:g})")
    ap.add_argument("--alpha1", type=float, default=None, help=f"m/s^3, MIMO position gain (default {c.alpha_1:g})")
    ap.add_argument("--alpha2", type=float, default=None, help=f"Pa/s, MIMO pressure gain (default {c.alpha_2:g})")
    ap.add_argument("--force", action="store_true", help="accept a gain table the sampled loop cannot hold")


def controller_overrides(args: argparse.Namespace) -> dict:
    """The ControllerParams fields those options set (``--paper-law``'s first, the others over it)."""
    fields = dict(PAPER_LAW) if args.paper_law else {}
    for name, option in OPTION_OF_FIELD.items():
        value = getattr(args, option[2:].replace("-", "_"))
        if value is not None and value is not False:
            fields[name] = value
    return fields


def controller_params(args: argparse.Namespace, mode: str, plant: PlantParams | None = None,
                      base: ControllerParams | None = None) -> ControllerParams:
    """The :class:`ControllerParams` of those options for ``mode``, on ``base`` (default the shipped).

    The holdability check assumes ``plant``'s valve lag and delay (the plant preset's: the
    bench the controller is set up for); without a plant, ``base``'s.

    Raises
    ------
    ParameterError
        Naming the option (``--implicit-horizon``, not ``implicit_horizon``).
    """
    fields = controller_overrides(args)
    if plant is not None:
        fields.update(valve_bandwidth=plant.valve_bandwidth, loop_delay=plant.delay)
    try:
        return replace(base or ControllerParams(mode=mode), mode=mode, **fields)
    except ParameterError as exc:
        raise ParameterError(OPTION_OF_FIELD.get(exc.name, exc.name), exc.message) from None


def describe_controller(ctrl: ControllerParams) -> str:
    """One line: law, gains and acceleration source, as the tools' headers print them."""
    gains = (f"alpha={ctrl.alpha:g} m/s^3" if ctrl.mode == "siso" else
             f"alpha_1={ctrl.alpha_1:g} m/s^3, alpha_2={ctrl.alpha_2:g} Pa/s")
    law = ctrl.law if ctrl.law == "explicit" else f"implicit (h={ctrl.implicit_horizon * 1e3:g} ms" + (
        f", h_2={ctrl.pressure_horizon * 1e3:g} ms)" if ctrl.mode == "mimo" else ")")
    source = ctrl.acceleration_source
    constant = {"filtered": f" {ctrl.acceleration_cutoff:g} Hz", "levant": f" L={ctrl.levant_lipschitz:g} m/s^3",
                "model": f" {ctrl.model_cutoff:g} Hz"}.get(source, "")
    return f"{law} law, {gains}, acceleration {source}{constant}"
