"""The electropneumatic actuator: cylinder, two servovalves and sensors.

Model (1) of Laghrouche, Smaoui, Plestan and Brun (Int. J. Control 79(2), 2006),
with the physics the paper's affine form (2) approximates:

.. math::

    \\dot p_P = \\frac{k r T}{V_P(y)} \\left[q_m(u_P, p_P) - \\frac{S_P}{r T} p_P v\\right],\\quad
    \\dot p_N = \\frac{k r T}{V_N(y)} \\left[q_m(u_N, p_N) + \\frac{S_N}{r T} p_N v\\right],

    \\dot v = \\frac{1}{M}\\left[S_P p_P - S_N p_N - b v - F_f - F_{ext}\\right],\\quad \\dot y = v.   (1)

The valve mass flow is a physical law (ISO 6358 sonic conductance, one supply
and one exhaust orifice per three-way valve, opening proportional to the
voltage), not the paper's polynomial: the controller's nominal model
(:mod:`hosm_ros.core.nominal`) is fitted to it, so the controller sees a real
model mismatch. The Table 1 uncertainties are explicit multipliers in
:class:`PlantParams`.

Integration is classical RK4 with ``substeps`` fixed steps per sampling period
and the command held between samples (zero-order hold). The state is a plain
list of floats: one step costs tens of microseconds, which a 1 kHz simulator
node needs.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, fields, replace

from .errors import ParameterError, check_finite, check_positive, check_range

__all__ = [
    "PlantParams",
    "ChamberVolumes",
    "Measurement",
    "Truth",
    "Plant",
    "orifice_flow",
    "valve_conductances",
    "valve_flow",
    "TABLE1",
    "BENCH_RANGES",
    "PLANT_PRESETS",
    "plant_preset",
    "SEED_MAX",
]

# ISO 6358 reference conditions.
RHO_0 = 1.185  # kg/m^3, air density at the reference conditions
T_0 = 293.15  # K, reference temperature

# Table 1 of the paper: relative uncertainty of each multiplier.
TABLE1 = {
    "viscous_factor": 0.20,
    "dry_friction_factor": 0.90,
    "phi_factor": 0.20,
    "psi_factor": 0.15,
    "mass_factor": 0.50,
}

# What a bench adds to Table 1 (docs/bench-plant.md): the servovalves' bandwidth (Hz)
# and the loop's transport delay (whole sampling periods), as (low, high).
BENCH_RANGES = {
    "valve_bandwidth": (50.0, 150.0),
    "delay": (0, 2),
}

# Named plants (docs/bench-plant.md gives each number's source). "paper" is the
# paper's model (1) as it stands: ideal valves, no delay; it is PlantParams().
# "bench" adds what a bench has: spool dynamics of about 100 Hz with a rate limit,
# so that large steps are slower than small ones, and one period of delay.
PLANT_PRESETS = {
    "paper": {},
    "bench": {"valve_bandwidth": 100.0, "valve_damping": 0.7, "valve_rate_limit": 4000.0, "delay": 1},
}

# State vector layout (indices into Plant.x).
P_P, P_N, VEL, POS, XVP, DXVP, XVN, DXVN, VFILT, AIR = range(10)


SEED_MAX = 2**31 - 1  # largest noise seed: a ROS integer parameter's, as the simulator node takes it


class ChamberVolumes:
    """Chamber volumes from the stroke, for anything with ``stroke``,
    ``dead_volume_p``/``_n`` and ``area_p``/``_n`` (plant and nominal model).
    Positions beyond the stroke (end-stop contact) count as the stroke's end.
    """

    def volume_p(self, y: float) -> float:
        """m^3, V_P(y) = V_dP + S_P (stroke/2 + y)."""
        y = min(max(y, -self.stroke / 2), self.stroke / 2)
        return self.dead_volume_p + self.area_p * (self.stroke / 2 + y)

    def volume_n(self, y: float) -> float:
        """m^3, V_N(y) = V_dN + S_N (stroke/2 - y)."""
        y = min(max(y, -self.stroke / 2), self.stroke / 2)
        return self.dead_volume_n + self.area_n * (self.stroke / 2 - y)


@dataclass(frozen=True)
class PlantParams(ChamberVolumes):
    """Every physical number of the bench, SI units.

    Geometry and tuning of the paper's bench (section 2.1, 4.2); the rest are
    the physically grounded choices of ``shared/notes/bench-model.md``.
    Effective values (``mass``, ``viscous``, ``coulomb`` ...) are the nominal
    ones times the Table 1 multipliers.
    """

    # Cylinder (section 2.1): bore 32 mm, rod 20 mm, stroke 500 mm.
    bore: float = 0.032  # m
    rod: float = 0.020  # m
    stroke: float = 0.5  # m, position in [-stroke/2, stroke/2]
    dead_volume_p: float = 2.0e-5  # m^3, chamber P volume at y = -stroke/2
    dead_volume_n: float = 2.0e-5  # m^3, chamber N volume at y = +stroke/2
    # Air.
    k: float = 1.2  # polytropic constant
    r: float = 287.0  # J/(kg K)
    T: float = 293.0  # K, chamber temperature
    p_supply: float = 7.0e5  # Pa, absolute
    p_exhaust: float = 1.0e5  # Pa, absolute
    p_atm: float = 1.0e5  # Pa, acting on the rod's end face (F_ext)
    # Servovalves: ISO 6358 sonic conductance, opening proportional to u.
    conductance: float = 5.0e-8  # m^3/(s Pa), C_max at |u| = u_max (5 dm^3/(s bar))
    critical_ratio: float = 0.3  # b, critical pressure ratio
    leak: float = 0.01  # fraction of C_max open at u = 0, each orifice
    u_max: float = 10.0  # V, input range +-u_max
    # Hz, second-order valve lag. 0 = none, as the paper's model assumes
    # ("the dynamics of the servo-distributor are neglected"); a bench's
    # valves are about 100 Hz (see README: the sampled loop then needs a
    # slower surface).
    valve_bandwidth: float = 0.0
    valve_damping: float = 0.7
    # V/s, largest spool speed of the lag (in volts of opening per second; 0 = none):
    # a full-span step (2 u_max) takes at least 2 u_max / valve_rate_limit.
    valve_rate_limit: float = 0.0
    # Transport delay, whole sampling periods: a command the plant would apply from
    # instant t applies from t + delay T. Applied by whoever owns the sample clock
    # (closedloop.simulate, the simulator node), not by Plant.step.
    delay: int = 0
    # Load (section 4.2): 32 kg nominal, b = 140 N/(m/s).
    mass_nominal: float = 32.0  # kg
    viscous_nominal: float = 140.0  # N/(m/s)
    coulomb_nominal: float = 40.0  # N
    stiction_nominal: float = 50.0  # N, breakaway force
    stribeck_velocity: float = 0.01  # m/s
    friction_smoothing: float = 1.0e-3  # m/s, tanh width around v = 0
    end_stop_stiffness: float = 1.0e6  # N/m
    end_stop_damping: float = 2.0e3  # N/(m/s)
    # Table 1 multipliers (1 = nominal).
    mass_factor: float = 1.0
    viscous_factor: float = 1.0
    dry_friction_factor: float = 1.0
    phi_factor: float = 1.0
    psi_factor: float = 1.0
    # Sensors.
    noise: bool = True
    position_noise: float = 1.0e-5  # m, standard deviation
    position_resolution: float = 0.5 / 65536  # m, 16-bit potentiometer ADC
    velocity_time_constant: float = 1.0e-3  # s, analog differentiator's low-pass
    velocity_noise: float = 1.0e-3  # m/s, standard deviation
    pressure_noise: float = 500.0  # Pa, standard deviation
    pressure_resolution: float = 1.0e6 / 65536  # Pa, 16-bit over 10 bar
    seed: int = 0  # in [0, SEED_MAX]
    # Integration.
    sampling_period: float = 1.0e-3  # s
    substeps: int = 5  # RK4 steps per sampling period
    # Initial condition: at rest, at the default trajectory's start.
    y0: float = -0.125  # m
    p_p0: float = 2.85e5  # Pa, chamber P (chamber N balances the load)

    def __post_init__(self):
        for name in (
            "bore", "stroke", "dead_volume_p", "dead_volume_n", "k", "r", "T",
            "p_supply", "p_exhaust", "conductance", "u_max", "valve_damping",
            "mass_nominal", "sampling_period", "mass_factor", "viscous_factor",
            "dry_friction_factor", "phi_factor", "psi_factor",
            "stribeck_velocity", "friction_smoothing", "end_stop_stiffness",
        ):
            check_positive(name, getattr(self, name))
        for name in (
            "viscous_nominal", "coulomb_nominal", "stiction_nominal", "leak",
            "valve_bandwidth", "valve_rate_limit", "position_noise", "position_resolution",
            "velocity_time_constant", "velocity_noise", "pressure_noise",
            "pressure_resolution", "end_stop_damping", "p_atm",
        ):
            value = check_finite(name, getattr(self, name))
            if value < 0.0:
                raise ParameterError(name, f"must be >= 0, got {value}")
        check_range("rod", self.rod, 0.0, self.bore * 0.999)
        check_range("critical_ratio", self.critical_ratio, 0.0, 0.99)
        check_range("leak", self.leak, 0.0, 1.0)
        if not self.p_exhaust < self.p_supply:
            raise ParameterError(
                "p_exhaust", f"must be below p_supply={self.p_supply} Pa, got {self.p_exhaust} Pa"
            )
        check_range("y0", self.y0, -self.stroke / 2, self.stroke / 2)
        check_range("p_p0", self.p_p0, self.p_exhaust, self.p_supply)
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ParameterError("substeps", f"must be an integer >= 1, got {self.substeps!r}")
        if isinstance(self.delay, bool) or not (isinstance(self.delay, int) and self.delay >= 0):
            raise ParameterError("delay", f"must be an integer >= 0 (sampling periods), got {self.delay!r}")
        if self.stiction_nominal < self.coulomb_nominal:
            raise ParameterError(
                "stiction_nominal",
                f"must be >= coulomb_nominal={self.coulomb_nominal} N, got {self.stiction_nominal} N",
            )

    # Derived quantities -------------------------------------------------------
    @property
    def area_p(self) -> float:
        """m^2, piston area on the P side, S_P."""
        return math.pi * self.bore**2 / 4.0

    @property
    def area_n(self) -> float:
        """m^2, annular area on the N (rod) side, S_N."""
        return self.area_p - math.pi * self.rod**2 / 4.0

    @property
    def f_ext(self) -> float:
        """N, atmospheric pressure on the rod's end face, F_ext of eq (1)."""
        return self.p_atm * (self.area_p - self.area_n)

    @property
    def mass(self) -> float:
        """kg, moving mass M."""
        return self.mass_nominal * self.mass_factor

    @property
    def viscous(self) -> float:
        """N/(m/s), viscous friction b."""
        return self.viscous_nominal * self.viscous_factor

    @property
    def coulomb(self) -> float:
        """N, Coulomb friction."""
        return self.coulomb_nominal * self.dry_friction_factor

    @property
    def stiction(self) -> float:
        """N, breakaway friction."""
        return self.stiction_nominal * self.dry_friction_factor

    def with_table1(self, **factors: float) -> "PlantParams":
        """A copy with Table 1 multipliers replaced (names as in :data:`TABLE1`)."""
        unknown = set(factors) - set(TABLE1)
        if unknown:
            raise ParameterError(sorted(unknown)[0], f"not a Table 1 factor; known: {sorted(TABLE1)}")
        return replace(self, **factors)

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


def plant_preset(name: str, **fields) -> PlantParams:
    """The named plant of :data:`PLANT_PRESETS` with ``fields`` replaced.

    Raises
    ------
    ParameterError
        If ``name`` is not a preset (``plant``), or a field is invalid (named).
    """
    if name not in PLANT_PRESETS:
        raise ParameterError("plant", f"must be one of {sorted(PLANT_PRESETS)}, got {name!r}")
    return PlantParams(**{**PLANT_PRESETS[name], **fields})


def orifice_flow(conductance: float, p_up: float, p_down: float, critical_ratio: float, T: float) -> float:
    """ISO 6358 mass flow through one orifice, kg/s, signed (positive from up to down).

    .. math::

        q = C \\rho_0 p_{up} \\sqrt{T_0 / T}\\,\\Phi(p_{down}/p_{up}),\\quad
        \\Phi = 1 \\text{ if } x \\le b \\text{ else } \\sqrt{1 - ((x - b)/(1 - b))^2}
    """
    if p_down > p_up:
        return -orifice_flow(conductance, p_down, p_up, critical_ratio, T)
    if conductance <= 0.0 or p_up <= 0.0:
        return 0.0
    x = p_down / p_up
    if x <= critical_ratio:
        phi = 1.0
    else:
        s = (x - critical_ratio) / (1.0 - critical_ratio)
        phi = math.sqrt(max(1.0 - s * s, 0.0))
    return conductance * RHO_0 * p_up * math.sqrt(T_0 / T) * phi


def valve_conductances(params: PlantParams, u: float) -> tuple[float, float]:
    """m^3/(s Pa), the conductances of one three-way valve's supply and exhaust orifices at
    voltage ``u``: ``C_max (max(o, 0) + leak)`` and ``C_max (max(-o, 0) + leak)``, the opening
    ``o = u / u_max`` clamped to [-1, 1]."""
    opening = min(max(u / params.u_max, -1.0), 1.0)
    return (params.conductance * (max(opening, 0.0) + params.leak),
            params.conductance * (max(-opening, 0.0) + params.leak))


def valve_flow(params: PlantParams, u: float, p: float) -> tuple[float, float]:
    """Mass flow of one three-way valve into its chamber, kg/s, and its supply draw.

    Opening proportional to the voltage: the orifices of :func:`valve_conductances`.

    Returns
    -------
    q : float
        kg/s, net flow into the chamber, q_m(u, p) of eq (1) (nominal law,
        without Table 1 factors).
    q_supply : float
        kg/s, flow drawn from the supply (>= 0 unless the chamber is above
        supply pressure).
    """
    c_s, c_e = valve_conductances(params, u)
    q_in = orifice_flow(c_s, params.p_supply, p, params.critical_ratio, params.T)
    q_out = orifice_flow(c_e, p, params.p_exhaust, params.critical_ratio, params.T)
    return q_in - q_out, q_in


@dataclass(frozen=True)
class Measurement:
    """One sensor sample, what a hardware driver publishes (SI units).

    ``acceleration`` is the simulator's truth, for comparison only; a driver
    leaves it ``None``.
    """

    t: float  # s
    sample: int
    position: float  # m
    velocity: float  # m/s
    pressure_p: float  # Pa, absolute
    pressure_n: float  # Pa, absolute
    acceleration: float | None = None  # m/s^2, truth (simulation only)


@dataclass(frozen=True)
class Truth:
    """The simulator's ground truth at a sample instant."""

    t: float  # s
    sample: int
    position: float  # m
    velocity: float  # m/s
    acceleration: float  # m/s^2
    pressure_p: float  # Pa
    pressure_n: float  # Pa
    friction_force: float  # N, viscous + dry, opposing motion
    supply_mass_flow: float  # kg/s
    air_consumed: float  # kg
    u_p_applied: float  # V, valve opening after the valve dynamics
    u_n_applied: float  # V


class Plant:
    """The simulated bench: call :meth:`measure`, then :meth:`step` with the command.

    Parameters
    ----------
    params : PlantParams
        All numbers; ``params.seed`` seeds the sensor noise.
    """

    def __init__(self, params: PlantParams):
        self.params = params
        self._rng = random.Random(params.seed)
        self._rhs = self._build_rhs()
        self.reset()

    def reset(self) -> None:
        """Back to the initial condition: at rest at ``y0``, forces balanced."""
        p = self.params
        self._rng.seed(p.seed)
        # p_N balancing the load at rest with p_P = p_p0 (no friction needed).
        p_n = (p.area_p * p.p_p0 - p.f_ext) / p.area_n
        p_n = min(max(p_n, p.p_exhaust), p.p_supply)
        self.x = [p.p_p0, p_n, 0.0, p.y0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        self.t = 0.0
        self.sample = 0
        self.u = (0.0, 0.0)

    # Dynamics ----------------------------------------------------------------
    def friction(self, v: float) -> tuple[float, float]:
        """Viscous and dry friction, N, each opposing ``v`` (smooth Stribeck curve)."""
        p = self.params
        dry = (p.coulomb + (p.stiction - p.coulomb) * math.exp(-((v / p.stribeck_velocity) ** 2))) * math.tanh(
            v / p.friction_smoothing
        )
        return p.viscous * v, dry

    def openings(self, u_p: float, u_n: float) -> tuple[float, float]:
        """V, the valves' openings now under the command (V) last applied: the spool
        states with a valve lag, else the command itself."""
        if self.params.valve_bandwidth > 0.0:
            return self.x[XVP], self.x[XVN]
        return u_p, u_n

    def _build_rhs(self):
        """The right-hand side of eq (1) plus valve, sensor-filter and air states.

        Built once as a closure over precomputed constants: it runs
        ``4 * substeps`` times per sample.
        """
        p = self.params
        krt = p.k * p.r * p.T
        a_p, a_n = p.area_p, p.area_n
        ka_p, ka_n = p.k * a_p, p.k * a_n  # k S: krT * S / (r T)
        half = p.stroke / 2
        vd_p, vd_n = p.dead_volume_p, p.dead_volume_n
        f_ext, mass = p.f_ext, p.mass
        visc, coul, stic = p.viscous, p.coulomb, p.stiction
        vs, vt = p.stribeck_velocity, p.friction_smoothing
        k_stop, d_stop = p.end_stop_stiffness, p.end_stop_damping
        u_max, leak = p.u_max, p.leak
        c_max = p.conductance
        ps, pe, b_c = p.p_supply, p.p_exhaust, p.critical_ratio
        flow_k = RHO_0 * math.sqrt(T_0 / p.T)  # q = C flow_k p_up Phi
        phi_f, psi_f = p.phi_factor, p.psi_factor
        lag = p.valve_bandwidth > 0.0
        w = 2.0 * math.pi * p.valve_bandwidth
        w2, zw2 = w * w, 2.0 * p.valve_damping * w
        rate = p.valve_rate_limit if p.valve_rate_limit > 0.0 else math.inf
        tau_v = p.velocity_time_constant
        sqrt, exp, tanh = math.sqrt, math.exp, math.tanh
        one_minus_b = 1.0 - b_c

        def orifice(c: float, p_up: float, p_down: float) -> float:
            if p_down > p_up:
                p_up, p_down, sign = p_down, p_up, -1.0
            else:
                sign = 1.0
            x = p_down / p_up
            if x <= b_c:
                return sign * c * flow_k * p_up
            s = (x - b_c) / one_minus_b
            return sign * c * flow_k * p_up * sqrt(max(1.0 - s * s, 0.0))

        def chamber(u: float, pr: float) -> tuple[float, float]:
            # valve_conductances and valve_flow inlined: this runs at every RK4 stage.
            o = u / u_max
            o = 1.0 if o > 1.0 else (-1.0 if o < -1.0 else o)
            q_in = orifice(c_max * ((o if o > 0.0 else 0.0) + leak), ps, pr)
            q_out = orifice(c_max * ((-o if o < 0.0 else 0.0) + leak), pr, pe)
            if phi_f == 1.0 and psi_f == 1.0:
                return q_in - q_out, q_in
            # Table 1: phi_f q(0, p) + psi_f (q(u, p) - q(0, p)).
            q0_in = orifice(c_max * leak, ps, pr)
            q0_out = orifice(c_max * leak, pr, pe)
            q = phi_f * (q0_in - q0_out) + psi_f * ((q_in - q_out) - (q0_in - q0_out))
            q_s = phi_f * q0_in + psi_f * (q_in - q0_in)
            return q, (q_s if q_s > 0.0 else 0.0)

        def rhs(x: list[float], u_p: float, u_n: float) -> list[float]:
            pp, pn, v, y = x[0], x[1], x[2], x[3]
            if lag:
                op, on = x[4], x[6]
            else:
                op, on = u_p, u_n
            qp, qsp = chamber(op, pp)
            qn, qsn = chamber(on, pn)
            yc = half if y > half else (-half if y < -half else y)
            v_p = vd_p + a_p * (half + yc)
            v_n = vd_n + a_n * (half - yc)
            dpp = (krt * qp - ka_p * pp * v) / v_p
            dpn = (krt * qn + ka_n * pn * v) / v_n
            dry = (coul + (stic - coul) * exp(-(v / vs) ** 2)) * tanh(v / vt)
            force = a_p * pp - a_n * pn - visc * v - dry - f_ext
            if y > half:
                force -= k_stop * (y - half) + d_stop * v
            elif y < -half:
                force -= k_stop * (y + half) + d_stop * v
            dx = [dpp, dpn, force / mass, v, 0.0, 0.0, 0.0, 0.0, 0.0, qsp + qsn]
            if lag:
                up = u_max if u_p > u_max else (-u_max if u_p < -u_max else u_p)
                un = u_max if u_n > u_max else (-u_max if u_n < -u_max else u_n)
                # Spool: x'' = w^2 (u - x) - 2 zeta w x', its speed x' held within the
                # rate limit (no acceleration outward at the limit: no wind-up).
                sp, sn = x[5], x[7]
                ap = w2 * (up - x[4]) - zw2 * sp
                an = w2 * (un - x[6]) - zw2 * sn
                if (sp >= rate and ap > 0.0) or (sp <= -rate and ap < 0.0):
                    ap = 0.0
                if (sn >= rate and an > 0.0) or (sn <= -rate and an < 0.0):
                    an = 0.0
                dx[4] = rate if sp > rate else (-rate if sp < -rate else sp)
                dx[5] = ap
                dx[6] = rate if sn > rate else (-rate if sn < -rate else sn)
                dx[7] = an
            if tau_v > 0.0:
                dx[8] = (v - x[8]) / tau_v
            return dx

        return rhs

    def derivatives(self, x: list[float], u_p: float, u_n: float) -> list[float]:
        """d/dt of the state ``x`` (layout ``P_P, P_N, VEL, POS, ...``) under inputs (V)."""
        return self._rhs(x, u_p, u_n)

    def step(self, u_p: float, u_n: float) -> None:
        """Advance one sampling period with the command (V) held (zero-order hold)."""
        p = self.params
        h = p.sampling_period / p.substeps
        x = self.x
        f = self._rhs
        h2, h6 = 0.5 * h, h / 6.0
        for _ in range(p.substeps):
            k1 = f(x, u_p, u_n)
            k2 = f([a + h2 * b for a, b in zip(x, k1)], u_p, u_n)
            k3 = f([a + h2 * b for a, b in zip(x, k2)], u_p, u_n)
            k4 = f([a + h * b for a, b in zip(x, k3)], u_p, u_n)
            x = [a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
        self.x = x
        self.u = (u_p, u_n)
        self.sample += 1
        self.t = self.sample * p.sampling_period

    def snapshot(self) -> tuple:
        """The dynamic state (``x``, ``u``, ``sample``, ``t``), for :meth:`restore`; not the
        sensor noise generator. ``step`` replaces ``x``, never changes it in place."""
        return self.x, self.u, self.sample, self.t

    def restore(self, snapshot: tuple) -> None:
        """Back to a state :meth:`snapshot` returned."""
        self.x, self.u, self.sample, self.t = snapshot

    # Sensors -----------------------------------------------------------------
    def measure(self) -> Measurement:
        """Sample the sensors now: noise and quantization as on the bench."""
        p = self.params
        x = self.x
        y, v, pp, pn = x[POS], x[VEL], x[P_P], x[P_N]
        if p.velocity_time_constant > 0.0:
            v = x[VFILT]
        if p.noise:
            g = self._rng.gauss
            y += g(0.0, p.position_noise)
            v += g(0.0, p.velocity_noise)
            pp += g(0.0, p.pressure_noise)
            pn += g(0.0, p.pressure_noise)
        return Measurement(
            t=self.t,
            sample=self.sample,
            position=_quantize(y, p.position_resolution),
            velocity=v,
            pressure_p=_quantize(pp, p.pressure_resolution),
            pressure_n=_quantize(pn, p.pressure_resolution),
            acceleration=self.acceleration(),
        )

    def acceleration(self) -> float:
        """m/s^2, true acceleration now (with the command last applied)."""
        return self.derivatives(self.x, *self.u)[VEL]

    def truth(self) -> Truth:
        """Ground truth now."""
        x = self.x
        dx = self.derivatives(x, *self.u)
        visc, dry = self.friction(x[VEL])
        op, on = self.openings(*self.u)
        return Truth(
            t=self.t,
            sample=self.sample,
            position=x[POS],
            velocity=x[VEL],
            acceleration=dx[VEL],
            pressure_p=x[P_P],
            pressure_n=x[P_N],
            friction_force=visc + dry,
            supply_mass_flow=dx[AIR],
            air_consumed=x[AIR],
            u_p_applied=op,
            u_n_applied=on,
        )


def _quantize(value: float, resolution: float) -> float:
    if resolution <= 0.0:
        return value
    return round(value / resolution) * resolution
