"""The higher-order sliding mode control laws of Laghrouche et al. (2006).

This module is the one place where the control law lives:

* SISO, section 4: 3rd-order sliding mode on the position error, eqs (31)-(32),
  with :math:`u_P = -u_N = \\bar u`.
* MIMO, section 5: 3-1 sliding mode on position and chamber-P pressure,
  eqs (34)-(42).

Both use the three-step algorithm of section 3 (reach :math:`S_0` with
:math:`\\lambda_0`; follow :math:`\\lambda(\\tau)` over
:math:`[t_0, t_0 + t_F - \\epsilon]`; keep :math:`\\lambda(t_F - \\epsilon)`
afterwards), the equivalent control from the nominal model
(:mod:`hosm_ros.core.nominal`) and saturation at :math:`\\pm u_{max}`.

Derivation of :math:`\\beta_0, \\gamma_0` (eq (31)), done here from model (1)
rather than copied, because the printed formula's signs do not survive
:math:`u_N = -u_P`. With nominal chamber drifts

.. math::

    \\dot p_{P,0} = \\frac{krT\\varphi(p_P) - kS_P p_P v}{V_P},\\quad
    \\dot p_{N,0} = \\frac{krT\\varphi(p_N) + kS_N p_N v}{V_N},

and :math:`a_0 = (S_P p_P - S_N p_N - b v - F_{ext})/M`, differentiating
:math:`\\dot v` once more gives

.. math::

    \\sigma^{(3)} = \\underbrace{\\frac{S_P \\dot p_{P,0} - S_N \\dot p_{N,0}}{M}
        - \\frac{b}{M} a_0 - y_{ref}^{(3)}}_{\\beta_0}
      + \\underbrace{\\frac{S_P krT\\psi(p_P, \\cdot)}{M V_P}}_{\\gamma_{11}} u_P
      \\underbrace{- \\frac{S_N krT\\psi(p_N, \\cdot)}{M V_N}}_{\\gamma_{12}} u_N .

With :math:`u_N = -\\bar u` the N-chamber term changes sign and *adds*:
:math:`\\gamma_0 = \\frac{krT}{M}\\left[\\frac{S_P\\psi(p_P, s)}{V_P}
+ \\frac{S_N\\psi(p_N, -s)}{V_N}\\right] > 0`, ``s = sign(u_bar)``.
Since :math:`\\psi` depends on the sign of the input it multiplies, the input
is solved for each sign: the numerator's sign fixes the input's sign because
every :math:`\\psi > 0`.

Implicit discretization of the switching term (``law = "implicit"``), after
Acary & Brogliato (Syst. Control Lett. 59, 2010), Huber, Acary, Brogliato &
Plestan (Control Eng. Practice 46, 2016) and Brogliato & Polyakov (Int. J.
Robust Nonlinear Control 31(9), 2021). Eq (32) with the sign taken at the
sample (the explicit law) makes the sampled input a relay: on the surface the
sign flips at almost every sample and the valve sees :math:`\\pm\\alpha/\\gamma_0`.
The implicit law takes the set-valued sign at the end of a step of length
:math:`h` instead. From eq (22),
:math:`\\dot S = \\sigma^{(3)} + \\lambda_1\\dot\\sigma + \\lambda_2\\ddot\\sigma`
(frozen gains), and with :math:`\\bar u = \\gamma_0^{-1}[-\\beta_0 - \\alpha w]` eq (31)
gives, nominally, :math:`\\sigma^{(3)} = -\\alpha w`. One backward-Euler step of
length :math:`h` with :math:`w \\in \\operatorname{Sgn}(S(t+h))`:

.. math::

    S(t+h) = \\underbrace{S + h(\\lambda_1\\dot\\sigma + \\lambda_2\\ddot\\sigma)}_{\\hat S}
             - h\\alpha w,\\qquad w \\in \\operatorname{Sgn}(S(t+h)).

Its unique solution is :math:`w = \\operatorname{proj}_{[-1,1]}(\\hat S / (h\\alpha))`: if
:math:`|\\hat S| \\le h\\alpha`, then :math:`S(t+h) = 0` and :math:`|w| \\le 1` is the
equivalent control's share of the switching term; otherwise :math:`w = \\operatorname{sign}(\\hat S)`,
the explicit law. So away from the surface both laws are eq (32), and on it the
implicit input tends to the equivalent control instead of chattering. With
:math:`h = T` it is Acary & Brogliato's implicit Euler (the surface is reached in
one sample, nominally). A bench's valves lag and its loop has delay: the input
reaches :math:`\\dot S` only after a few milliseconds, and the dead-beat step
:math:`h = T` then oscillates. A horizon :math:`h` longer than that lag
(``implicit_horizon``) makes the surface's approach, inside the band
:math:`|\\hat S| \\le h\\alpha`, the first-order :math:`\\dot S = -S/h`, which the lag
cannot destabilize (``hosm-tune`` chooses it; :func:`hosm_ros.core.gains.surface_holdable`
checks it with the valve lag and the delay).

MIMO (eq 41) does the same for both surfaces: :math:`S_1` as above with
:math:`\\alpha_1`, and :math:`\\sigma_2 = p_P - p_{P,ref}` of relative degree 1,
:math:`\\dot\\sigma_2 = -\\alpha_2 w_2` nominally, so
:math:`w_2 = \\operatorname{proj}_{[-1,1]}(\\sigma_2 / (h_2\\alpha_2))`, with a horizon
:math:`h_2` of its own (``pressure_horizon``): inside its band the input is
:math:`\\sigma_2 / (h_2\\gamma_{21})`, so the pressure sensors' noise reaches the valve
divided by :math:`h_2`, and the pressure surface tolerates a longer one than the position's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

from .errors import ParameterError, check_positive
from .gains import GainTable, SampledLoop, check_sampling
from .nominal import NominalModel

__all__ = [
    "ControllerParams",
    "ControlOutput",
    "position_gain",
    "sampled_loop",
    "SlidingModeController",
    "ACCELERATION_SOURCES",
    "LAWS",
    "PAPER_LAW",
    "SWITCHING_GAINS",
    "PHASE_REACHING",
    "PHASE_CONVERGING",
    "PHASE_HOLDING",
    "PHASE_FAULT",
]

# Algorithm steps of section 3 (same numbers as ControllerStatus.msg).
PHASE_REACHING = 0  # (i): S0 = Z2 + lambda_0 Z1, until it changes sign
PHASE_CONVERGING = 1  # (ii): lambda(tau), tau in [0, t_F - epsilon]
PHASE_HOLDING = 2  # (iii): lambda(t_F - epsilon)
PHASE_FAULT = 3  # no valid input; the caller publishes the safe command

# Where sigma_ddot's acceleration comes from (see SlidingModeController._acceleration).
ACCELERATION_SOURCES = ("derivative", "filtered", "levant", "model", "truth")

# Discretizations of the switching term (module docstring).
LAWS = ("explicit", "implicit")

# Levant's first-order robust exact differentiator (Levant 2003, eq (9) with n = 1):
# lambda_0 = 1.1, lambda_1 = 1.5, the values of Levant 2003 section 5.
LEVANT_LAMBDA = (1.1, 1.5)

VALVE_DAMPING = 0.7  # damping ratio of the valve lag the holdability test assumes (the bench preset's)

# The paper's controller as printed: eq (32) / (41) with sign(S) at each sample, the
# acceleration a backward difference of the measured velocity, its gains (alpha = 520 and
# alpha_2 = 4e5, section 6; alpha_1 = 300, not its 150, see ControllerParams.alpha_1),
# checked for the ideal valves of model (1). ControllerParams(**PAPER_LAW) is the
# baseline of every comparison, whatever the shipped tuning.
PAPER_LAW = {"law": "explicit", "acceleration_source": "derivative", "alpha": 520.0, "alpha_1": 300.0,
             "alpha_2": 4.0e5, "valve_bandwidth": 0.0, "loop_delay": 0}

# The ControllerParams fields SlidingModeController.set_switching_gains may change.
SWITCHING_GAINS = ("alpha", "alpha_1", "alpha_2")


@dataclass(frozen=True)
class ControllerParams:
    """Tuning of the controller (section 4.2 and 5.2 of the paper), SI units."""

    # The shipped tuning is what hosm-tune chose for both modes jointly over the extended
    # Table 1 on the bench preset (config/tuning_siso.yaml and tuning_mimo.yaml are its
    # files, with the command; docs/tuning.md the search): the implicit law over a 20 ms
    # horizon on the model acceleration with a 75 Hz velocity observer, alpha 520 and
    # alpha_1 300. ControllerParams(**PAPER_LAW) is the paper's controller.
    mode: str = "siso"  # "siso" (eqs 31-32) or "mimo" (eqs 34-42)
    alpha: float = 520.0  # m/s^3, SISO switching gain, eq (32)
    # m/s^3, MIMO position gain, eq (41). The paper's bench used 150; with this
    # simulator's valves, 150 loses the surface at the heavy Table 1 corners
    # (48 kg, low friction: up to 55 mm error in hosm-sweep with the explicit law).
    alpha_1: float = 300.0
    alpha_2: float = 4.0e5  # Pa/s, MIMO pressure gain, eq (41)
    sampling_period: float = 1.0e-3  # s
    u_max: float = 10.0  # V
    # Discretization of the switching term: "explicit" (the paper's sign(S) at the
    # sample) or "implicit" (the set-valued sign solved at t + implicit_horizon).
    law: str = "implicit"
    implicit_horizon: float = 20.0e-3  # s, h of the implicit law, >= sampling_period
    pressure_horizon: float = 15.0e-3  # s, h_2 of the implicit law on MIMO's pressure surface sigma_2
    acceleration_source: str = "model"  # one of ACCELERATION_SOURCES
    acceleration_cutoff: float = 200.0  # Hz, first-order filter for "filtered"
    levant_lipschitz: float = 200.0  # m/s^3, L of "levant": a bound on |d(acceleration)/dt|
    model_cutoff: float = 75.0  # Hz, "model": bandwidth of the velocity observer correcting a_0
    disturbance_ratio: float = 0.5  # design margin of the sampled-relay test
    # What the holdability test assumes between the command and the plant: the bench
    # preset's valves and delay (0 and 0: the paper's ideal valves).
    valve_bandwidth: float = 100.0  # Hz, second-order valve lag (damping VALVE_DAMPING)
    loop_delay: int = 1  # whole sampling periods of transport delay
    force_table: bool = False  # accept a table the sampled loop cannot hold

    def __post_init__(self):
        if self.mode not in ("siso", "mimo"):
            raise ParameterError("mode", f"must be 'siso' or 'mimo', got {self.mode!r}")
        if self.law not in LAWS:
            raise ParameterError("law", f"must be one of {LAWS}, got {self.law!r}")
        if self.acceleration_source not in ACCELERATION_SOURCES:
            raise ParameterError(
                "acceleration_source", f"must be one of {ACCELERATION_SOURCES}, got {self.acceleration_source!r}"
            )
        for name in ("alpha", "alpha_1", "alpha_2", "sampling_period", "u_max", "acceleration_cutoff",
                     "implicit_horizon", "pressure_horizon", "levant_lipschitz", "model_cutoff"):
            check_positive(name, getattr(self, name))
        if not (math.isfinite(self.valve_bandwidth) and self.valve_bandwidth >= 0.0):
            raise ParameterError("valve_bandwidth", f"must be >= 0 Hz, got {self.valve_bandwidth!r}")
        if isinstance(self.loop_delay, bool) or not (isinstance(self.loop_delay, int) and self.loop_delay >= 0):
            raise ParameterError("loop_delay", f"must be an integer >= 0 (sampling periods), got {self.loop_delay!r}")
        for name in ("implicit_horizon", "pressure_horizon"):
            if getattr(self, name) < self.sampling_period * (1.0 - 1e-9):
                raise ParameterError(
                    name, f"must be >= sampling_period={self.sampling_period:g} s, got {getattr(self, name):g} s"
                )


class ControlOutput(NamedTuple):
    """One control decision and what led to it (the ControllerStatus fields).

    A named tuple: immutable like a frozen dataclass, built in half the time, which
    counts at 1 kHz.
    """

    u_p: float  # V, saturated
    u_n: float  # V, saturated
    u_p_unsaturated: float  # V
    u_n_unsaturated: float  # V
    saturated: bool
    phase: int
    tau: float  # s
    sigma: float  # m
    sigma_dot: float  # m/s
    sigma_ddot: float  # m/s^2
    lambda_1: float  # 1/s^2
    lambda_2: float  # 1/s
    surface: float  # m/s^2
    sigma_2: float  # Pa


def position_gain(params: ControllerParams) -> float:
    """m/s^3, the gain of the position relay: alpha (SISO, eq 32) or alpha_1 (MIMO, eq 41)."""
    return params.alpha if params.mode == "siso" else params.alpha_1


def sampled_loop(params: ControllerParams) -> SampledLoop:
    """The loop the holdability test of :func:`~hosm_ros.core.gains.check_sampling` assumes for ``params``."""
    return SampledLoop(law=params.law, horizon=params.implicit_horizon, valve_bandwidth=params.valve_bandwidth,
                       valve_damping=VALVE_DAMPING, delay=params.loop_delay)


def _sign(x: float) -> float:
    return 1.0 if x >= 0.0 else -1.0


def _clip(x: float) -> float:
    """The projection onto [-1, 1]: the implicit law's solution of w in Sgn(...)."""
    return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)


class SlidingModeController:
    """The controller core: :meth:`update` once per state sample.

    Parameters
    ----------
    params : ControllerParams
    model : NominalModel
        The nominal plant, eqs (2)-(4).
    table : GainTable
        Switching-surface gains of order 3 (eqs 14-22).

    Raises
    ------
    ParameterError
        If the table is not of order 3, or if the sampled loop cannot hold it
        at ``params.sampling_period`` (unless ``params.force_table``).
    """

    def __init__(self, params: ControllerParams, model: NominalModel, table: GainTable):
        if table.order != 3:
            raise ParameterError("gain_table", f"must be of order 3 (relative degree of position), got {table.order}")
        self.warning = check_sampling(
            table, params.sampling_period, disturbance_ratio=params.disturbance_ratio, force=params.force_table,
            loop=sampled_loop(params),
        )
        self.params = params
        self.model = model
        self.table = table
        self._alpha = position_gain(params)
        dt = params.sampling_period
        wc = 2.0 * math.pi * params.acceleration_cutoff
        # Backward-Euler first-order low-pass of the "filtered" acceleration source.
        self.filter_gain = wc * dt / (1.0 + wc * dt)
        wm = 2.0 * math.pi * params.model_cutoff
        self.model_gains = (2.0 * wm, wm * wm)  # "model"'s observer, (s + w_m)^2: 1/s, 1/s^2
        self.implicit = params.law == "implicit"
        # Levant's differentiator gains, lambda_i L^(1/(i+1)) (Levant 2003, eq (9)): lambda_0 L m/s^3,
        # lambda_1 L^(1/2) m^(1/2)/s^(3/2).
        lam0, lam1 = LEVANT_LAMBDA
        self.levant_gains = (lam0 * params.levant_lipschitz, lam1 * math.sqrt(params.levant_lipschitz))
        # Steps (i) and (iii) of the algorithm use fixed rows: as floats, once.
        self._lambda_0 = tuple(float(g) for g in table.lambda_0)
        self._lambda_end = tuple(float(g) for g in table.lambda_F_eps)
        self.reset()

    def set_switching_gains(self, **gains: float) -> None:
        """Change ``alpha``, ``alpha_1`` and/or ``alpha_2`` from the next :meth:`update` on.

        Run-time tuning: the switching gains only scale the relay terms of eqs (32)
        and (41), and the sampled-relay test of the table is homogeneous in them
        (the disturbance is a fraction of alpha), so the table needs no new check
        and the algorithm's phase and memory carry on.

        Raises
        ------
        ParameterError
            If a gain is not positive (the parameters are left as they were).
        TypeError
            If a name is not one of :data:`SWITCHING_GAINS`.
        """
        unknown = sorted(set(gains) - set(SWITCHING_GAINS))
        if unknown:
            raise TypeError(f"not switching gains: {', '.join(unknown)}")
        self.params = p = replace(self.params, **gains)  # ControllerParams checks them
        self._alpha = position_gain(p)

    def reset(self) -> None:
        """Back to step (i) of the algorithm, forgetting the acceleration estimate.

        The caller's clock goes on (the law's time comes from the samples' stamps):
        only the phase, t_0 and the memory of the previous sample (velocity, filter)
        are dropped, so that no derivative is taken across a gap in the samples.
        """
        self.phase = PHASE_REACHING
        self.t0 = 0.0
        self._last_s0 = None
        self._last_velocity = None
        self._last_t = 0.0
        self._accel = 0.0
        self._v_hat = None  # m/s, "model": the observer's velocity
        self._bias = 0.0  # m/s^2, "model": the observer's estimate of what a_0 misses
        self._last_model = 0.0  # m/s^2, "model": a_0 at the previous sample
        self._z = None  # "levant": (z_0 m/s, z_1 m/s^2), the differentiator's state

    # -------------------------------------------------------------------------
    def _acceleration(self, t: float, velocity: float, truth: float | None, model: float) -> float:
        """m/s^2: the acceleration sigma_ddot needs, from the configured source.

        * ``derivative``: backward difference of the measured velocity, as on the
          paper's bench, over the actual interval (a missed sample does not double it);
        * ``filtered``: that difference through a first-order low-pass
          (``acceleration_cutoff``, backward Euler);
        * ``levant``: Levant's first-order robust exact differentiator of the
          measured velocity (Levant 2003, eq (9) with n = 1; explicit Euler, which
          for n = 1 is Livne & Levant 2014's discretization), tuned by its
          Lipschitz constant L (``levant_lipschitz``, a bound on the jerk),

          .. math::

              \\dot z_0 = -\\lambda_1 L^{1/2} |z_0 - v|^{1/2} \\operatorname{sign}(z_0 - v) + z_1,\\quad
              \\dot z_1 = -\\lambda_0 L \\operatorname{sign}(z_0 - v);

        * ``model``: eq (1)'s force balance from the measured pressures with the
          nominal friction, :math:`a_0 = (S_P p_P - S_N p_N - b v - F_{ext}) / M`
          (``model``, computed by the caller), plus what it misses (dry friction,
          the mass's error), :math:`\\hat b`, from an observer of the measured velocity
          driven by :math:`a_0`:

          .. math::

              \\dot{\\hat v} = a_0 + \\hat b + 2\\omega_m (v - \\hat v),\\quad
              \\dot{\\hat b} = \\omega_m^2 (v - \\hat v),\\qquad a = a_0 + \\hat b,

          poles :math:`(s + \\omega_m)^2`, :math:`\\omega_m = 2\\pi` ``model_cutoff``
          (one Euler step per sample: predict with the previous :math:`a_0`, then
          correct). Below :math:`\\omega_m` the estimate is the velocity's derivative,
          above it :math:`a_0`. The pressures' noise reaches :math:`a_0` scaled by
          S / M (about 0.02 m/s^2 here); the velocity's through a second-order roll-off,
          not a differentiation;
        * ``truth``: the simulator's acceleration (comparison only).
        """
        src = self.params.acceleration_source
        if src == "truth":
            if truth is None:
                raise ParameterError("acceleration_source", "'truth' needs a simulator's true acceleration")
            return truth
        interval = t - self._last_t if self._last_velocity is not None and t > self._last_t else 0.0
        if src == "levant":
            if self._z is None or interval == 0.0:
                self._z = (velocity, 0.0)  # start (or restart) on the measurement, at rest
            else:
                z0, z1 = self._z
                e = z0 - velocity
                k0, k1 = self.levant_gains
                s = _sign(e) if e != 0.0 else 0.0
                self._z = (z0 + interval * (z1 - k1 * math.sqrt(abs(e)) * s), z1 - interval * k0 * s)
            self._accel = self._z[1]
        else:
            raw = (velocity - self._last_velocity) / interval if interval > 0.0 else 0.0
            if src == "derivative":
                self._accel = raw
            elif src == "filtered":
                self._accel += self.filter_gain * (raw - self._accel)
            else:  # model
                if interval > 0.0:
                    k_v, k_b = self.model_gains
                    v_hat = self._v_hat + interval * (self._last_model + self._bias)  # predict
                    e = velocity - v_hat
                    self._v_hat = v_hat + k_v * interval * e  # correct
                    self._bias += k_b * interval * e
                else:
                    self._v_hat = velocity  # start (or restart) on the measurement
                self._last_model = model
                self._accel = model + self._bias
        self._last_velocity = velocity
        self._last_t = t
        return self._accel

    def _gains(self, t: float, sigma: float, sigma_dot: float, sigma_ddot: float) -> tuple[float, float, float]:
        """The algorithm of section 3: returns (tau, lambda_1, lambda_2)."""
        if self.phase == PHASE_REACHING:
            l1, l2 = self._lambda_0
            s0 = sigma_ddot + l1 * sigma + l2 * sigma_dot  # S0 = Z2 + lambda_0 Z1
            if self._last_s0 is not None and (s0 == 0.0 or (s0 > 0.0) != (self._last_s0 > 0.0)):
                self.phase = PHASE_CONVERGING  # S0 reached: t = t0, step (ii)
                self.t0 = t
            else:
                self._last_s0 = s0
                return 0.0, l1, l2
        if self.phase == PHASE_CONVERGING:
            tau = t - self.t0
            if tau < self.table.tau_end:
                l1, l2 = self.table.at(tau).tolist()
                return tau, l1, l2
            self.phase = PHASE_HOLDING  # step (iii)
        l1, l2 = self._lambda_end
        return t - self.t0, l1, l2

    def update(self, t: float, measurement, reference) -> ControlOutput:
        """Compute the two valve voltages for one state sample.

        Parameters
        ----------
        t : float
            s, the sample instant (the algorithm's clock).
        measurement : object
            With ``position`` (m), ``velocity`` (m/s), ``pressure_p``,
            ``pressure_n`` (Pa) and optionally ``acceleration`` (m/s^2, truth).
        reference : object
            With ``position``, ``velocity``, ``acceleration``, ``jerk``
            (m, m/s, m/s^2, m/s^3), ``pressure_p`` (Pa), ``pressure_p_rate`` (Pa/s),
            for the instant ``t``.
        """
        m = self.model
        p = self.params
        y, v = measurement.position, measurement.velocity
        pp, pn = measurement.pressure_p, measurement.pressure_n
        # Nominal force balance of eq (1): a_0 = (S_P p_P - S_N p_N - b v - F_ext) / M.
        a0 = (m.area_p * pp - m.area_n * pn - m.viscous * v - m.f_ext) / m.mass
        a = self._acceleration(t, v, getattr(measurement, "acceleration", None), a0)
        # Sliding variable and its derivatives, eq (6) / (33): Z1 = [sigma, sigma_dot], Z2 = sigma_ddot.
        sigma = y - reference.position
        sigma_dot = v - reference.velocity
        sigma_ddot = a - reference.acceleration
        tau, l1, l2 = self._gains(t, sigma, sigma_dot, sigma_ddot)
        surface = sigma_ddot + l1 * sigma + l2 * sigma_dot  # S, eq (22)

        # Nominal drifts, eq (4) with the nominal k_0i of eq (3).
        krt = m.krt
        vol_p, vol_n = m.volume_p(y), m.volume_n(y)
        dpp0 = (krt * m.phi(pp) - m.k * m.area_p * pp * v) / vol_p
        dpn0 = (krt * m.phi(pn) + m.k * m.area_n * pn * v) / vol_n
        beta0 = (m.area_p * dpp0 - m.area_n * dpn0) / m.mass - m.viscous / m.mass * a0 - reference.jerk  # eq (31)
        # Input gains per chamber (psi > 0 for either sign): g_P = krT psi(p_P)/V_P, g_N likewise.
        g_p = krt / vol_p
        g_n = krt / vol_n
        sp_m = m.area_p / m.mass
        sn_m = m.area_n / m.mass
        sigma_2 = pp - reference.pressure_p if p.mode == "mimo" else 0.0
        # The switching terms: sign(S), sign(sigma_2) (explicit), or the implicit
        # law's solutions of the set-valued sign one horizon ahead (module docstring).
        if self.implicit:
            h = p.implicit_horizon
            w1 = _clip((surface + h * (l1 * sigma_dot + l2 * sigma_ddot)) / (h * self._alpha))
            w2 = _clip(sigma_2 / (p.pressure_horizon * p.alpha_2))
        else:
            w1 = _sign(surface)
            w2 = _sign(sigma_2)

        if p.mode == "siso":
            # eq (32): u_bar = gamma_0^-1 [-beta_0 - alpha sign(S)], u_P = -u_N = u_bar.
            num = -beta0 - self._alpha * w1
            pos = num >= 0.0
            gamma0 = sp_m * g_p * m.psi(pp, pos) + sn_m * g_n * m.psi(pn, not pos)
            u_p = num / gamma0
            u_n = -u_p
        else:
            # eq (41): v_2 = -alpha_2 sign(sigma_2); eq (34)-(36) second row:
            # sigma_2_dot = beta_20 + gamma_21 u_P, beta_20 = dp_P0 - dp_ref.
            num2 = -p.alpha_2 * w2 - (dpp0 - reference.pressure_p_rate)
            gamma21 = g_p * m.psi(pp, num2 >= 0.0)
            u_p = num2 / gamma21
            # First row of (36): gamma_11 u_P + gamma_12 u_N = v_1 - beta_10, v_1 = -alpha_1 sign(S_1).
            gamma11 = sp_m * g_p * m.psi(pp, u_p >= 0.0)
            num1 = -self._alpha * w1 - beta0 - gamma11 * u_p
            # gamma_12 = -S_N krT psi(p_N, sign u_N) / (M V_N) < 0, so sign(u_N) = -sign(num1).
            gamma12 = -sn_m * g_n * m.psi(pn, num1 <= 0.0)
            u_n = num1 / gamma12
        umax = p.u_max
        sat_p = min(max(u_p, -umax), umax)
        sat_n = min(max(u_n, -umax), umax)
        return ControlOutput(
            u_p=sat_p,
            u_n=sat_n,
            u_p_unsaturated=u_p,
            u_n_unsaturated=u_n,
            saturated=(sat_p != u_p) or (sat_n != u_n),
            phase=self.phase,
            tau=tau,
            sigma=sigma,
            sigma_dot=sigma_dot,
            sigma_ddot=sigma_ddot,
            lambda_1=l1,
            lambda_2=l2,
            surface=surface,
            sigma_2=sigma_2,
        )
