"""Reference trajectories of Figure 2: position x_4^ref(t) and pressure x_1^ref(t).

Laghrouche, Smaoui, Plestan and Brun, "Higher order sliding mode control based
on optimal approach of an electropneumatic actuator", Int. J. Control 79(2),
119-131, 2006, section 2.5: the load moves
over 50 % of the stroke around the centre (here between ``y_low = -0.125`` m and
``y_high = +0.125`` m) with at most 0.60 m/s and 2.2 m/s^2, and the pressure of
chamber P follows a desired profile (MIMO problem, section 5). Figure 2 itself
is not in the text; this module rebuilds a task like it.

Position
    Each move is the 7th-order point-to-point polynomial

    .. math::

        s(\\tau) = 35\\tau^4 - 84\\tau^5 + 70\\tau^6 - 20\\tau^7,
        \\qquad \\tau = (t - t_0)/T \\in [0, 1],

    whose first three derivatives vanish at both ends, so the jerk is
    continuous (the controller of sections 4-5 needs :math:`x_4^{ref(3)}`).
    With :math:`D` the move length, :math:`\\max s' = 35/16` at
    :math:`\\tau = 1/2` and :math:`\\max |s''| = 84/(5\\sqrt 5)` at
    :math:`\\tau = (5 \\mp \\sqrt 5)/10`; the move time is the smallest meeting
    both limits,

    .. math::

        T = \\max\\left(\\frac{35 D}{16 v_{max}},
                         \\sqrt{\\frac{84 D}{5\\sqrt 5\\, a_{max}}}\\right),

    i.e. 0.924 s (acceleration-bound: 2.20 m/s^2, 0.592 m/s) for 250 mm.

Cycle
    Rest ``rest_initial`` at ``y_low``; then ``cycles`` times: move up, rest
    ``rest_middle`` at ``y_high``, move down, rest ``rest_final`` at ``y_low``.
    Defaults 1.0 / 0.924 / 2.0 / 0.924 / 1.2 s, 6.05 s in all.

Pressure of chamber P
    A nominal-force feedforward around a constant level,

    .. math::

        x_1^{ref}(t) = p_c + \\kappa\\,
            \\frac{M_{nom}\\,\\ddot x_4^{ref} + b\\,\\dot x_4^{ref}}{S_P},
        \\qquad
        \\dot x_1^{ref}(t) = \\kappa\\,
            \\frac{M_{nom}\\,x_4^{ref(3)} + b\\,\\ddot x_4^{ref}}{S_P},

    which is C^1 (the snap, hence the second pressure derivative, jumps at move
    ends). Chamber P supplies the share ``kappa`` of the force that accelerates
    the nominal load; chamber N, through the equation of motion in (1),

    .. math::

        p_N = (S_P p_P - M a - b v - F_f - F_{ext}) / S_N,

    takes the rest. The defaults ``p_center = 2.85e5`` Pa and ``kappa = 0.75``
    were chosen by scanning (p_c, kappa) with :func:`pressure_feasibility`:
    p_P stays in [1.70, 4.00] bar and, for every mass in 17-47 kg with a 40 N
    Coulomb friction (and +-40 N static friction at rest), p_N stays in
    [1.95, 6.12] bar, inside the [1.5, 6.5] bar margin band; with the +90 %
    friction of Table 1 (76 N) p_N stays in [1.22, 6.86] bar, still inside the
    physical [1, 7] bar. ``kappa = 0`` (constant 2.85 bar) is infeasible: at
    47 kg p_N would have to span 0.09-7.98 bar. The worst case is always the
    heaviest load at peak acceleration. The pressure rate peaks at 5.75 bar/s.
    A band of exactly [2, 4] bar for p_P (kappa <= 0.65) cannot keep p_N
    inside [1.5, 6.5] bar at 47 kg; the choice gives up 0.3 bar at the bottom
    of the p_P band for p_N margin.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np

from hosm_ros.core.errors import ParameterError, check_finite, check_positive, check_range

__all__ = [
    "TrajectoryParams",
    "ReferenceSample",
    "Trajectory",
    "PressureFeasibility",
    "pressure_feasibility",
    "move_duration",
    "S_P",
    "S_N",
]

# --- Bench geometry and limits (bench-model.md, section 4.2 of the paper) ---------------
STROKE_MIN = -0.25  # m, lower end of the stroke
STROKE_MAX = 0.25  # m, upper end of the stroke
P_ABS_MIN = 1.0e5  # Pa, lowest chamber pressure (exhaust, 1 bar absolute)
P_ABS_MAX = 7.0e5  # Pa, highest chamber pressure (supply, 7 bar absolute)
S_P = math.pi * 0.032**2 / 4.0  # m^2, piston area on the P side (bore 32 mm)
S_N = S_P - math.pi * 0.020**2 / 4.0  # m^2, annulus on the N side (rod 20 mm)
F_EXT = 1.0e5 * math.pi * 0.020**2 / 4.0  # N, atmosphere on the rod area (31.4 N)
VISCOUS_B = 140.0  # N/(m/s), viscous friction coefficient b
COULOMB = 40.0  # N, Coulomb friction (Table 1: +-90 %)
V_FRICTION = 0.01  # m/s, velocity scale of the smooth sign tanh(v / V_FRICTION)
MASS_NOMINAL = 32.0  # kg
MASSES = (17.0, 32.0, 47.0)  # kg, Table 1: nominal +-50 %
P_MARGIN_LOW = 1.5e5  # Pa, feasibility band for p_N (0.5 bar inside [1, 7] bar)
P_MARGIN_HIGH = 6.5e5  # Pa
FEASIBILITY_DT = 1.0e-3  # s, time grid of pressure_feasibility
DEFAULT_SETTLE = 0.2  # s, part of each rest after a move that rest_mask leaves out

# --- The 7th-order point-to-point polynomial s(tau) and its peaks ------------------------
# s = 35 t^4 - 84 t^5 + 70 t^6 - 20 t^7; s' = 140 u^3; s'' = 420 u^2 (1 - 2 t);
# s''' = 840 u (1 - 5 u); s'''' = 840 (1 - 2 t)(1 - 10 u), with u = t (1 - t).
PEAK_S1 = 35.0 / 16.0  # max s', at tau = 1/2
PEAK_S2 = 84.0 / (5.0 * math.sqrt(5.0))  # max |s''|, at tau = (5 -+ sqrt 5)/10
PEAK_S3 = 52.5  # max |s'''|, at tau = 1/2
PEAK_S4 = 840.0  # max |s''''|, at tau = 0 and 1 (where it jumps from 0)


def move_duration(distance: float, v_max: float, a_max: float) -> float:
    """Shortest duration of a polynomial move meeting the velocity and acceleration limits.

    .. math:: T = \\max\\left(\\frac{35 D}{16 v_{max}},
                  \\sqrt{\\frac{84 D}{5\\sqrt 5\\, a_{max}}}\\right)

    Parameters
    ----------
    distance : float
        Move length D (m), > 0.
    v_max : float
        Velocity limit (m/s), > 0.
    a_max : float
        Acceleration limit (m/s^2), > 0.

    Returns
    -------
    T : float
        Move duration (s); the peak velocity is ``PEAK_S1 * D / T`` and the peak
        acceleration ``PEAK_S2 * D / T**2``, one of them at its limit.
    """
    distance = check_positive("distance", distance)
    v_max = check_positive("v_max", v_max)
    a_max = check_positive("a_max", a_max)
    return max(PEAK_S1 * distance / v_max, math.sqrt(PEAK_S2 * distance / a_max))


def _force_shape_extremes(distance: float, T: float, m: float, b: float) -> Tuple[float, float]:
    """Exact min and max over one upward move of ``m a(t) + b v(t)`` (N).

    Both are found at the real roots in [0, 1] of the quintic
    ``m D s'''/T^3 + b D s''/T^2 = 0`` and at the ends.
    """
    # Coefficients in increasing powers of tau.
    s = np.polynomial.Polynomial([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0])
    s1, s2 = s.deriv(1), s.deriv(2)
    g = m * distance / T**2 * s2 + b * distance / T * s1
    candidates = [0.0, 1.0]
    for root in g.deriv().roots():
        if abs(root.imag) < 1e-9 and 0.0 <= root.real <= 1.0:
            candidates.append(float(root.real))
    values = g(np.asarray(candidates))
    return float(values.min()), float(values.max())


@dataclass(frozen=True)
class TrajectoryParams:
    """Parameters of the Figure-2-like task (SI units).

    Parameters
    ----------
    y_low, y_high : float
        Rest positions (m), ``STROKE_MIN <= y_low < y_high <= STROKE_MAX``.
    v_max : float
        Velocity limit (m/s), > 0.
    a_max : float
        Acceleration limit (m/s^2), > 0.
    rest_initial : float
        Rest at ``y_low`` before the first move (s), >= 0.
    rest_middle : float
        Rest at ``y_high`` between the up and down moves (s), >= 0.
    rest_final : float
        Rest at ``y_low`` after each down move (s), >= 0.
    cycles : int
        Number of up-rest-down-rest cycles, >= 1.
    p_center : float
        Level p_c of the chamber-P pressure reference at rest (Pa, absolute).
    kappa : float
        Share of the nominal force ``m_nominal a + b_nominal v`` given to
        chamber P (dimensionless).
    m_nominal : float
        Nominal moving mass of the feedforward (kg), > 0.
    b_nominal : float
        Viscous friction coefficient of the feedforward (N/(m/s)), >= 0.
    s_p : float
        Piston area of chamber P (m^2), > 0.

    Raises
    ------
    ParameterError
        Naming the offending field; ``"p_center"`` if it is outside
        [1e5, 7e5] Pa, ``"kappa"`` if the pressure reference leaves that band
        during a move.
    """

    y_low: float = -0.125
    y_high: float = 0.125
    v_max: float = 0.6
    a_max: float = 2.2
    rest_initial: float = 1.0
    rest_middle: float = 2.0
    rest_final: float = 1.2
    cycles: int = 1
    p_center: float = 2.85e5
    kappa: float = 0.75
    m_nominal: float = MASS_NOMINAL
    b_nominal: float = VISCOUS_B
    s_p: float = S_P

    def __post_init__(self) -> None:
        check_range("y_low", self.y_low, STROKE_MIN, STROKE_MAX)
        check_range("y_high", self.y_high, STROKE_MIN, STROKE_MAX)
        if not self.y_low < self.y_high:
            raise ParameterError(
                "y_high", f"must be > y_low = {self.y_low}, got {self.y_high}")
        check_positive("v_max", self.v_max)
        check_positive("a_max", self.a_max)
        for name in ("rest_initial", "rest_middle", "rest_final"):
            value = check_finite(name, getattr(self, name))
            if value < 0.0:
                raise ParameterError(name, f"must be >= 0 s, got {value}")
        if isinstance(self.cycles, bool) or not isinstance(self.cycles, (int, np.integer)):
            raise ParameterError("cycles", f"must be an integer, got {self.cycles!r}")
        if self.cycles < 1:
            raise ParameterError("cycles", f"must be >= 1, got {self.cycles}")
        check_range("p_center", self.p_center, P_ABS_MIN, P_ABS_MAX)
        check_finite("kappa", self.kappa)
        check_positive("m_nominal", self.m_nominal)
        b = check_finite("b_nominal", self.b_nominal)
        if b < 0.0:
            raise ParameterError("b_nominal", f"must be >= 0, got {b}")
        check_positive("s_p", self.s_p)
        p_low, p_high = self.pressure_range
        if p_low < P_ABS_MIN or p_high > P_ABS_MAX:
            found = p_low if p_low < P_ABS_MIN else p_high
            raise ParameterError(
                "kappa",
                f"kappa = {self.kappa} with p_center = {self.p_center} Pa makes the "
                f"pressure reference reach {found:.6g} Pa, outside "
                f"[{P_ABS_MIN:g}, {P_ABS_MAX:g}] Pa")

    @property
    def move_duration(self) -> float:
        """Duration of one move (s), see :func:`move_duration`."""
        return move_duration(self.y_high - self.y_low, self.v_max, self.a_max)

    @property
    def pressure_range(self) -> Tuple[float, float]:
        """Exact (min, max) of the pressure reference x_1^ref over the task (Pa)."""
        g_min, g_max = _force_shape_extremes(
            self.y_high - self.y_low, self.move_duration, self.m_nominal, self.b_nominal)
        # Up moves give p_c + kappa g, down moves p_c - kappa g; rests give p_c.
        reach = abs(self.kappa) * max(abs(g_min), abs(g_max)) / self.s_p
        return self.p_center - reach, self.p_center + reach


@dataclass(frozen=True)
class ReferenceSample:
    """The references at one instant.

    Attributes
    ----------
    t : float
        Time (s).
    position, velocity, acceleration, jerk : float
        x_4^ref (m) and its first three derivatives (m/s, m/s^2, m/s^3).
    pressure_p, pressure_p_rate : float
        x_1^ref (Pa, absolute) and its time derivative (Pa/s).
    """

    t: float
    position: float
    velocity: float
    acceleration: float
    jerk: float
    pressure_p: float
    pressure_p_rate: float


class Trajectory:
    """Position and chamber-P pressure references of the Figure-2-like task.

    Parameters
    ----------
    params : TrajectoryParams, optional
        Task parameters; the defaults give the 6.05 s cycle documented above.

    Attributes
    ----------
    params : TrajectoryParams
    move_duration : float
        Duration T of each move (s).
    duration : float
        End of the last rest (s). Beyond it, and before 0, the reference rests.
    """

    def __init__(self, params: TrajectoryParams | None = None):
        self.params = TrajectoryParams() if params is None else params
        p = self.params
        self.move_duration = p.move_duration
        T = self.move_duration
        moves: List[Tuple[float, float, float, float]] = []
        t = p.rest_initial
        for _ in range(p.cycles):
            moves.append((t, t + T, p.y_low, p.y_high))
            t += T + p.rest_middle
            moves.append((t, t + T, p.y_high, p.y_low))
            t += T + p.rest_final
        self.duration = t
        self._moves = tuple(moves)
        self._starts = [m[0] for m in moves]
        self._starts_arr = np.array(self._starts)
        self._ends_arr = np.array([m[1] for m in moves])
        self._from_arr = np.array([m[2] for m in moves])
        self._to_arr = np.array([m[3] for m in moves])
        self._delta_arr = np.array([m[3] - m[2] for m in moves])
        self._inv_T = 1.0 / T
        # Pressure feedforward gains: p = p_c + ka a + kv v, dp = ka j + kv a.
        self._ka = p.kappa * p.m_nominal / p.s_p
        self._kv = p.kappa * p.b_nominal / p.s_p

    @property
    def segments(self) -> List[Tuple[float, float, float, float]]:
        """The moves as ``(t_start, t_end, y_from, y_to)`` (s, s, m, m), in time order."""
        return list(self._moves)

    def sample(self, t: float) -> ReferenceSample:
        """References at time ``t`` (s), in pure-Python float arithmetic.

        Before 0 the initial rest is held, after :attr:`duration` the final one.
        """
        t = float(t)
        i = bisect_right(self._starts, t) - 1
        if i < 0:
            y = self.params.y_low
            return ReferenceSample(t, y, 0.0, 0.0, 0.0, self.params.p_center, 0.0)
        t0, t1, y0, y1 = self._moves[i]
        if t >= t1:
            return ReferenceSample(t, y1, 0.0, 0.0, 0.0, self.params.p_center, 0.0)
        inv_T = self._inv_T
        d = y1 - y0
        tau = (t - t0) * inv_T
        if tau > 1.0:  # rounding just before t1
            tau = 1.0
        u = tau * (1.0 - tau)
        tau2 = tau * tau
        pos = y0 + d * tau2 * tau2 * (35.0 + tau * (-84.0 + tau * (70.0 - 20.0 * tau)))
        dv = d * inv_T
        vel = dv * 140.0 * u * u * u
        da = dv * inv_T
        acc = da * 420.0 * u * u * (1.0 - 2.0 * tau)
        jerk = da * inv_T * 840.0 * u * (1.0 - 5.0 * u)
        ka, kv = self._ka, self._kv
        return ReferenceSample(t, pos, vel, acc, jerk,
                               self.params.p_center + ka * acc + kv * vel,
                               ka * jerk + kv * acc)

    def sample_array(self, t: np.ndarray) -> Dict[str, np.ndarray]:
        """References at the times ``t`` (s), vectorized.

        Parameters
        ----------
        t : array_like, shape (n,) or any shape
            Times (s), in any order.

        Returns
        -------
        dict of str to ndarray
            Keys as the :class:`ReferenceSample` fields, each of the shape of ``t``.
        """
        t = np.asarray(t, dtype=float)
        i = np.searchsorted(self._starts_arr, t, side="right") - 1
        before = i < 0
        ic = np.clip(i, 0, len(self._moves) - 1)
        t0 = self._starts_arr[ic]
        y0 = self._from_arr[ic]
        d = self._delta_arr[ic]
        inv_T = self._inv_T
        # Clipping tau to [0, 1] gives the rest values exactly: s(1) = 1, s^(k)(1) = 0.
        # After a move's end tau is set to 1 outright, as (t1 - t0) / T may round below 1.
        ended = t >= self._ends_arr[ic]
        tau = np.where(ended, 1.0, np.clip((t - t0) * inv_T, 0.0, 1.0))
        u = tau * (1.0 - tau)
        tau2 = tau * tau
        s0 = tau2 * tau2 * (35.0 + tau * (-84.0 + tau * (70.0 - 20.0 * tau)))
        pos = np.where(before, self.params.y_low, y0 + d * s0)
        # Pin rest positions to the exact end values (y0 + d may differ by an ulp).
        pos = np.where(ended, self._to_arr[ic], pos)
        dv = np.where(before, 0.0, d * inv_T)
        vel = dv * 140.0 * u * u * u
        da = dv * inv_T
        acc = da * 420.0 * u * u * (1.0 - 2.0 * tau)
        jerk = da * inv_T * 840.0 * u * (1.0 - 5.0 * u)
        pressure = self.params.p_center + self._ka * acc + self._kv * vel
        rate = self._ka * jerk + self._kv * acc
        return {"t": t, "position": pos, "velocity": vel, "acceleration": acc,
                "jerk": jerk, "pressure_p": pressure, "pressure_p_rate": rate}

    def rest_mask(self, t: np.ndarray, settle: float = DEFAULT_SETTLE) -> np.ndarray:
        """Where the reference rests, leaving out ``settle`` seconds after each move.

        Parameters
        ----------
        t : array_like
            Times (s).
        settle : float, optional
            Length (s) of the part of each rest, right after a move ends, that
            is not counted as rest (transient of the tracking error), >= 0.

        Returns
        -------
        ndarray of bool, shape of ``t``
            True at rest: before the first move, and from ``settle`` after each
            move end to the next move start (or for ever after the last one).
        """
        settle = check_finite("settle", settle)
        if settle < 0.0:
            raise ParameterError("settle", f"must be >= 0 s, got {settle}")
        t = np.asarray(t, dtype=float)
        i = np.searchsorted(self._starts_arr, t, side="right") - 1
        ic = np.clip(i, 0, len(self._moves) - 1)
        return (i < 0) | (t >= self._ends_arr[ic] + settle)


@dataclass(frozen=True)
class PressureFeasibility:
    """Result of :func:`pressure_feasibility`.

    Attributes
    ----------
    p_N_min, p_N_max : float
        Extremes over masses, friction cases and time of the implied p_N (Pa).
    p_P_min, p_P_max : float
        Extremes of the reference p_P = x_1^ref (Pa).
    feasible : bool
        True if p_N and p_P stay in ``[p_low, p_high]``.
    worst_mass : float
        Mass (kg) at which p_N comes closest to (or goes furthest past) the band.
    worst_time : float
        Time (s) at which that happens.
    margin : float
        Smallest distance of p_N to the band (Pa), negative when infeasible.
    p_low, p_high : float
        The band used (Pa).
    """

    p_N_min: float
    p_N_max: float
    p_P_min: float
    p_P_max: float
    feasible: bool
    worst_mass: float
    worst_time: float
    margin: float
    p_low: float
    p_high: float


def pressure_feasibility(
    traj: Trajectory,
    masses: Sequence[float] = MASSES,
    coulomb: float = COULOMB,
    *,
    viscous: float = VISCOUS_B,
    f_ext: float = F_EXT,
    s_p: float = S_P,
    s_n: float = S_N,
    v_friction: float = V_FRICTION,
    p_low: float = P_MARGIN_LOW,
    p_high: float = P_MARGIN_HIGH,
    dt: float = FEASIBILITY_DT,
) -> PressureFeasibility:
    """Check that the N-chamber pressure needed to follow the references is reachable.

    With p_P on its reference and the load on the position reference, the
    equation of motion in (1) gives

    .. math:: p_N = \\frac{S_P x_1^{ref} - M \\ddot x_4^{ref} - b \\dot x_4^{ref}
                          - F_f - F_{ext}}{S_N},

    with :math:`F_f = F_c \\tanh(\\dot x_4^{ref} / v_f)` and, where the
    reference rests, also the static cases :math:`F_f = \\pm F_c`. Since p_N is
    affine in M, the extreme masses of a range bound every mass between them.

    Parameters
    ----------
    traj : Trajectory
    masses : sequence of float, optional
        Moving masses M (kg), > 0. Default (17, 32, 47).
    coulomb : float, optional
        Coulomb friction force F_c (N), >= 0.
    viscous : float, optional
        Viscous friction coefficient b (N/(m/s)).
    f_ext : float, optional
        External force F_ext (N).
    s_p, s_n : float, optional
        Piston areas of chambers P and N (m^2), > 0.
    v_friction : float, optional
        Velocity scale v_f of the smooth sign (m/s), > 0.
    p_low, p_high : float, optional
        Band that p_N (and p_P) must stay in (Pa), ``p_low < p_high``.
    dt : float, optional
        Time grid step (s), > 0; move boundaries are always on the grid.

    Returns
    -------
    PressureFeasibility
    """
    masses_arr = np.atleast_1d(np.asarray(masses, dtype=float))
    if masses_arr.ndim != 1 or masses_arr.size == 0:
        raise ParameterError("masses", f"expected a non-empty sequence, got {masses!r}")
    if not np.all(np.isfinite(masses_arr)) or np.any(masses_arr <= 0.0):
        raise ParameterError("masses", f"must be finite and > 0, got {masses!r}")
    coulomb = check_finite("coulomb", coulomb)
    if coulomb < 0.0:
        raise ParameterError("coulomb", f"must be >= 0 N, got {coulomb}")
    viscous = check_finite("viscous", viscous)
    f_ext = check_finite("f_ext", f_ext)
    s_p = check_positive("s_p", s_p)
    s_n = check_positive("s_n", s_n)
    v_friction = check_positive("v_friction", v_friction)
    p_low = check_finite("p_low", p_low)
    p_high = check_finite("p_high", p_high)
    if not p_low < p_high:
        raise ParameterError("p_high", f"must be > p_low = {p_low}, got {p_high}")
    dt = check_positive("dt", dt)

    bounds = [0.0, traj.duration]
    for seg in traj.segments:
        bounds.extend(seg[:2])
    t = np.unique(np.concatenate([np.arange(0.0, traj.duration + dt, dt), bounds]))
    ref = traj.sample_array(t)
    v, a, p_p = ref["velocity"], ref["acceleration"], ref["pressure_p"]
    at_rest = traj.rest_mask(t, settle=0.0)
    moving_friction = coulomb * np.tanh(v / v_friction)
    # Friction cases, shape (3, n): moving law, and +-F_c where at rest.
    friction = np.stack([moving_friction,
                         np.where(at_rest, coulomb, moving_friction),
                         np.where(at_rest, -coulomb, moving_friction)])
    # p_N for each mass and friction case, shape (n_masses, 3, n).
    force = (s_p * p_p - viscous * v - f_ext)[None, None, :] \
        - masses_arr[:, None, None] * a[None, None, :] - friction[None, :, :]
    p_n = force / s_n
    margin_all = np.minimum(p_n - p_low, p_high - p_n)
    k_mass, _, k_time = np.unravel_index(np.argmin(margin_all), margin_all.shape)
    margin = float(margin_all[k_mass, :, k_time].min())
    p_p_min, p_p_max = float(p_p.min()), float(p_p.max())
    feasible = margin >= 0.0 and p_p_min >= p_low and p_p_max <= p_high
    return PressureFeasibility(
        p_N_min=float(p_n.min()), p_N_max=float(p_n.max()),
        p_P_min=p_p_min, p_P_max=p_p_max, feasible=bool(feasible),
        worst_mass=float(masses_arr[k_mass]), worst_time=float(t[k_time]),
        margin=margin, p_low=p_low, p_high=p_high)
