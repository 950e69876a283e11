"""The controller's nominal model: the paper's affine flow form (2) and eq (4).

.. math::

    q_m(u, p) = \\varphi(p) + \\psi(p, \\operatorname{sign} u)\\, u      (2)

with :math:`\\varphi` and :math:`\\psi(\\cdot, \\pm)` fifth-order polynomials in
``p``, fitted by least squares to the plant's ISO 6358 flow law
(:func:`hosm_ros.core.plant.valve_flow`) at nominal parameters, as the paper's
authors fitted theirs to measurements [28]. The mismatch between the affine
form and the physical law is part of the uncertainty the sliding mode absorbs;
:func:`fit_nominal_model` reports it.

Evaluation is pure-Python Horner: the controller calls it at 1 kHz.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ParameterError
from .plant import ChamberVolumes, PlantParams, orifice_flow, valve_conductances

__all__ = ["NominalModel", "FitReport", "fit_nominal_model"]

POLY_DEGREE = 5  # the paper's "polynomial functions (fifth order)"
PRESSURE_SCALE = 1.0e5  # Pa; polynomials are in p / 1 bar for conditioning
FIT_PRESSURES = 241  # grid points over [p_exhaust, p_supply]
FIT_VOLTAGES = 100  # grid points over (0, u_max] for each sign


def _horner(coeffs: tuple[float, ...], x: float) -> float:
    acc = 0.0
    for c in coeffs:
        acc = acc * x + c
    return acc


@dataclass(frozen=True)
class FitReport:
    """How well the affine form (2) matches the flow law over the fit grid."""

    max_error: float  # kg/s, max |q_m - q| over (u, p)
    rms_error: float  # kg/s
    full_scale: float  # kg/s, max |q| over the grid
    relative_max: float  # max_error / full_scale
    relative_rms: float  # rms_error / full_scale


@dataclass(frozen=True)
class NominalModel(ChamberVolumes):
    """What the controller knows of the plant (nominal values, eqs (3)-(4)).

    Polynomials are coefficient tuples, highest power first, in ``p / 1 bar``.
    """

    area_p: float  # m^2, S_P
    area_n: float  # m^2, S_N
    stroke: float  # m
    dead_volume_p: float  # m^3
    dead_volume_n: float  # m^3
    k: float  # polytropic constant
    r: float  # J/(kg K)
    T: float  # K
    mass: float  # kg, nominal M
    viscous: float  # N/(m/s), nominal b
    f_ext: float  # N
    phi_coeffs: tuple[float, ...]  # kg/s
    psi_pos_coeffs: tuple[float, ...]  # kg/(s V), u > 0
    psi_neg_coeffs: tuple[float, ...]  # kg/(s V), u < 0
    fit: FitReport

    def phi(self, p: float) -> float:
        """kg/s, :math:`\\varphi(p)` of eq (2)."""
        return _horner(self.phi_coeffs, p / PRESSURE_SCALE)

    def psi(self, p: float, positive: bool) -> float:
        """kg/(s V), :math:`\\psi(p, \\operatorname{sign} u)` of eq (2)."""
        return _horner(self.psi_pos_coeffs if positive else self.psi_neg_coeffs, p / PRESSURE_SCALE)

    def flow(self, u: float, p: float) -> float:
        """kg/s, the affine model (2)."""
        return self.phi(p) + self.psi(p, u >= 0.0) * u

    @property
    def krt(self) -> float:
        """J/kg, k r T."""
        return self.k * self.r * self.T


def fit_nominal_model(params: PlantParams | None = None) -> NominalModel:
    """Fit the affine form (2) to the plant's flow law at nominal parameters.

    :math:`\\varphi(p) = q(0, p)`; :math:`\\psi(p, \\pm)` is the least-squares
    slope of :math:`q(u, p) - \\varphi(p)` over ``u`` in ``(0, +-u_max]``; each
    is then fitted by a fifth-order polynomial in ``p`` over
    ``[p_exhaust, p_supply]``. Table 1 multipliers of ``params`` are ignored:
    the nominal model is what the controller believes, not the truth.
    """
    params = params or PlantParams()
    if params.p_supply <= params.p_exhaust:
        raise ParameterError("p_supply", "must exceed p_exhaust")
    pressures = np.linspace(params.p_exhaust, params.p_supply, FIT_PRESSURES)
    u_pos = np.linspace(params.u_max / FIT_VOLTAGES, params.u_max, FIT_VOLTAGES)
    voltages = np.concatenate([-u_pos[::-1], [0.0], u_pos])
    # The flow law (valve_flow) on the grid: each orifice's flow is its conductance times
    # the flow of a unit conductance (orifice_flow), so q(u, p) = c_s(u) f_in(p) - c_e(u)
    # f_out(p), an outer product: 2 x 241 orifice_flow calls and 201 valve_conductances
    # instead of 48k valve_flow calls (the controller's start-up: 0.16 s of CPU;
    # test_nominal checks it against valve_flow point by point).
    b, T = params.critical_ratio, params.T
    f_in = np.array([orifice_flow(1.0, params.p_supply, p, b, T) for p in pressures])
    f_out = np.array([orifice_flow(1.0, p, params.p_exhaust, b, T) for p in pressures])
    c_s, c_e = np.array([valve_conductances(params, u) for u in voltages]).T
    q = np.outer(f_in, c_s) - np.outer(f_out, c_e)
    i0 = FIT_VOLTAGES
    phi = q[:, i0]
    dq = q - phi[:, None]
    pos, neg = voltages > 0, voltages < 0
    psi_pos = (dq[:, pos] @ voltages[pos]) / (voltages[pos] @ voltages[pos])
    psi_neg = (dq[:, neg] @ voltages[neg]) / (voltages[neg] @ voltages[neg])
    x = pressures / PRESSURE_SCALE
    c_phi = np.polyfit(x, phi, POLY_DEGREE)
    c_pos = np.polyfit(x, psi_pos, POLY_DEGREE)
    c_neg = np.polyfit(x, psi_neg, POLY_DEGREE)
    model_q = (
        np.polyval(c_phi, x)[:, None]
        + np.where(voltages >= 0, np.polyval(c_pos, x)[:, None], np.polyval(c_neg, x)[:, None]) * voltages
    )
    err = model_q - q
    full = float(np.max(np.abs(q)))
    report = FitReport(
        max_error=float(np.max(np.abs(err))),
        rms_error=float(np.sqrt(np.mean(err**2))),
        full_scale=full,
        relative_max=float(np.max(np.abs(err))) / full,
        relative_rms=float(np.sqrt(np.mean(err**2))) / full,
    )
    return NominalModel(
        area_p=params.area_p,
        area_n=params.area_n,
        stroke=params.stroke,
        dead_volume_p=params.dead_volume_p,
        dead_volume_n=params.dead_volume_n,
        k=params.k,
        r=params.r,
        T=params.T,
        mass=params.mass_nominal,
        viscous=params.viscous_nominal,
        f_ext=params.f_ext,
        phi_coeffs=tuple(float(c) for c in c_phi),
        psi_pos_coeffs=tuple(float(c) for c in c_pos),
        psi_neg_coeffs=tuple(float(c) for c in c_neg),
        fit=report,
    )
