"""The sampled closed loop of :func:`hosm_ros.core.closedloop.simulate`, vectorized over runs.

A batch is N runs that share the controller (parameters, gain table, nominal
model), the trajectory and the duration, and differ in their
:class:`~hosm_ros.core.plant.PlantParams`: Table 1 multipliers, seed, noise on
or off, the valve lag (``valve_bandwidth``, ``valve_damping``,
``valve_rate_limit``), the transport ``delay`` and any other field that is a
plain float except ``sampling_period`` (one clock for all runs; ``substeps``
is shared too). Every per-sample quantity is a numpy array over the runs, so
one numpy operation advances N runs; the equations and the order of their
IEEE operations are those of the scalar modules, equation numbers included:

* plant, eq (1): :meth:`hosm_ros.core.plant.Plant._build_rhs` (ISO 6358
  orifices, Table 1 phi/psi factors, clamped chamber volumes, Stribeck
  friction, end stops, the analog velocity filter, the air drawn, the
  spools' second-order lag within their rate limit), RK4 with ``substeps``
  steps per sample and the command held. A batch in which no run has a lag
  carries no spool rows; in a mixed batch the runs without one open their
  valves at the command itself, as the scalar plant;
* delay: :func:`hosm_ros.core.closedloop.simulate` applies the command of
  sample k over period k + ``delay`` (zeros before), per run;
* sensors: :meth:`hosm_ros.core.plant.Plant.measure` (the noise stream of
  ``random.Random(seed).gauss``, four draws per sample, then quantization);
* control law: :meth:`hosm_ros.core.control.SlidingModeController.update`
  (eqs (31)-(32) SISO, (34)-(42) MIMO, the three-step algorithm of section 3
  per run, the explicit or implicit switching term, every acceleration
  source, saturation);
* metrics: :func:`hosm_ros.core.metrics.compute_metrics` per run.

numpy's vectorized ``exp``, ``tanh`` and ``log`` may differ from the C
library's (the scalar modules' ``math``) in the last bit, and ``w ** 2`` is
computed as ``w * w``, so a batch run equals its scalar run to rounding, not
bit for bit (``test/test_batch.py`` measures how close).
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace

import numpy as np

from .control import (
    PHASE_CONVERGING,
    PHASE_HOLDING,
    PHASE_REACHING,
    ControllerParams,
    SlidingModeController,
    position_gain,
)
from .errors import ParameterError, check_finite
from .gains import GainTable
from .metrics import Metrics, compute_metrics, rest_mask
from .nominal import PRESSURE_SCALE, NominalModel, fit_nominal_model
from .plant import (
    AIR, DXVN, DXVP, P_N, P_P, POS, RHO_0, T_0, TABLE1, VEL, VFILT, XVN, XVP, Plant, PlantParams,
)
from .trajectory import ReferenceSample, Trajectory

__all__ = ["BatchResult", "simulate_batch", "BATCH_SIGNALS", "NOISE_BLOCK"]

# Recorded signals (names as closedloop.SIGNALS), shape (N, n): what the metrics need.
BATCH_SIGNALS = (
    "position", "pressure_p", "true_pressure_n", "air_consumed", "u_p", "u_n", "saturated",
    "u_p_applied", "u_n_applied",
)
# Samples of sensor noise drawn at once per run (4 normal draws per sample).
NOISE_BLOCK = 512

# Row layout of the batch state, shape (LAGLESS_ROWS, N) when no run has a valve
# lag, else (10, N): the plant's state, pressures first so that x[CHAMBERS] is
# (2, N), the spool rows last and P before N so that x[SPOOLS] is (2, N) too.
CHAMBERS = slice(0, 2)  # B_P_P, B_P_N
SPOOLS = slice(6, 8)  # B_XVP, B_XVN
SPOOL_SPEEDS = slice(8, 10)  # B_DXVP, B_DXVN
# Pa, Pa, m/s, m, m/s, kg, V, V, V/s, V/s
B_P_P, B_P_N, B_VEL, B_POS, B_VFILT, B_AIR, B_XVP, B_XVN, B_DXVP, B_DXVN = range(10)
LAGLESS_ROWS = 6  # the rows before the spools'
PLANT_ROWS = (P_P, P_N, VEL, POS, VFILT, AIR, XVP, XVN, DXVP, DXVN)  # the same rows in Plant.x


@dataclass
class BatchResult:
    """The runs of one batch, in the order of their ``plant_params``.

    Attributes
    ----------
    metrics : list of Metrics
        One per run, as :attr:`ClosedLoopResult.metrics`.
    t : ndarray, shape (n,)
        s, the sample instants (shared).
    reference : dict of str to ndarray, shape (n,)
        The references at the samples (``position``, ``velocity``, ``pressure_p``
        ...: the :class:`~hosm_ros.core.trajectory.ReferenceSample` fields).
    signals : dict of str to ndarray, shape (N, n)
        Per run, keyed by :data:`BATCH_SIGNALS`: measured position (m) and
        pressure_p (Pa), true pressure_n (Pa), cumulative air (kg), the
        saturated commands u_p, u_n (V), the saturation flag and the valves'
        openings u_p_applied, u_n_applied (V, after the delay and the spools).
    warning : str or None
        The gain table's sampled-relay warning (``force_table``), shared.
    """

    metrics: list[Metrics]
    t: np.ndarray = field(repr=False)
    reference: dict[str, np.ndarray] = field(repr=False)
    signals: dict[str, np.ndarray] = field(repr=False)
    warning: str | None = None


def _column(runs: Sequence[PlantParams], value) -> np.ndarray:
    """``value(p)`` for each run, shape (N,)."""
    return np.array([value(p) for p in runs], dtype=float)


def _resolution(values: np.ndarray) -> np.ndarray:
    """Quantization steps for :func:`_quantize`: a resolution of 0 (none) becomes NaN."""
    return np.where(values > 0.0, values, np.nan)


def _quantize(value: np.ndarray, resolution: np.ndarray) -> np.ndarray:
    """:func:`hosm_ros.core.plant._quantize` per run; no quantization where ``resolution`` is NaN.

    ``np.rint`` rounds half to even, as Python's ``round``; ``value / NaN``
    raises no floating-point warning, unlike ``value / 0``.
    """
    return np.where(resolution > 0.0, np.rint(value / resolution) * resolution, value)


def _sign(x: np.ndarray) -> np.ndarray:
    """:func:`hosm_ros.core.control._sign`: 1 where ``x >= 0``, else -1 (NaN too)."""
    return np.where(x >= 0.0, 1.0, -1.0)


class _Noise:
    """The sensor noise of each run, blocks of ``NOISE_BLOCK`` samples at a time.

    The stream of ``random.Random(seed).gauss`` (the plant's sensors draw four
    per sample: position, velocity, pressure_p, pressure_n): the uniforms come
    from a numpy Mersenne Twister given the state of ``random.Random(seed)``
    (the same generator and the same 53-bit doubles), then the pairs of
    ``random.gauss`` (Box-Muller: ``cos`` first, ``sin`` kept for the next
    draw), so each run draws what its scalar plant draws.
    """

    def __init__(self, runs: Sequence[PlantParams]):
        self._noisy = np.array([p.noise for p in runs], dtype=bool)
        self._generators = []
        for p in runs:
            if p.noise:
                state = random.Random(p.seed).getstate()[1]  # 624 words, then the position
                rng = np.random.RandomState()
                rng.set_state(("MT19937", np.array(state[:-1], dtype=np.uint32), state[-1]))
                self._generators.append(rng)
        # Standard deviations per draw, shape (4, N); 0 for runs without noise.
        self.sigma = np.array(
            [_column(runs, lambda p, name=name: getattr(p, name) if p.noise else 0.0)
             for name in ("position_noise", "velocity_noise", "pressure_noise", "pressure_noise")]
        )

    def block(self, samples: int) -> np.ndarray:
        """The noise of the next ``samples`` samples, shape (samples, 4, N), in sensor units."""
        z = np.zeros((samples, 4, self._noisy.size))
        if not self._generators:
            return z
        u = np.stack([rng.random_sample(4 * samples) for rng in self._generators]).reshape(-1, samples, 2, 2)
        x2pi = u[..., 0] * (2.0 * math.pi)  # first uniform of each pair: the angle
        g2rad = np.sqrt(-2.0 * np.log(1.0 - u[..., 1]))  # second: the radius
        pairs = np.empty(u.shape)
        np.multiply(np.cos(x2pi), g2rad, out=pairs[..., 0])  # draws 0, 2 of a sample
        np.multiply(np.sin(x2pi), g2rad, out=pairs[..., 1])  # draws 1, 3
        z[:, :, self._noisy] = pairs.reshape(-1, samples, 4).transpose(1, 2, 0)
        z *= self.sigma  # gauss(0, sigma) = 0 + z sigma
        return z


class _BatchPlant:
    """N plants of eq (1) and their sensors, as :class:`Plant`: :meth:`measure`, then :meth:`step`.

    The state ``x`` is shape (len(rows), N) (rows ``CHAMBERS``, ``B_VEL`` ...;
    ``rows`` are their indices in :attr:`Plant.x`: without the spool rows unless
    a run has a valve lag). The constants of :meth:`Plant._build_rhs` hold one
    value per run, stored at the shape of the arrays they meet (numpy
    broadcasts slowly on small arrays).
    """

    def __init__(self, runs: Sequence[PlantParams]):
        n = len(runs)
        self.substeps = runs[0].substeps  # shared (checked by _check_batch)
        self.h = runs[0].sampling_period / self.substeps  # s, RK4 step
        self.h2, self.h6 = 0.5 * self.h, self.h / 6.0

        def col(value, rows: int = 0) -> np.ndarray:
            """``value(p)`` per run, shape (N,), or repeated to (rows, N)."""
            c = _column(runs, value)
            return np.tile(c, (rows, 1)) if rows else c

        def chambers(value_p, value_n) -> np.ndarray:
            """Shape (2, N): the P chamber's value per run, then the N chamber's."""
            return np.stack([_column(runs, value_p), _column(runs, value_n)])

        # Valve lag (runs without one have w = 0: their spool rows stay at rest, unused).
        self.lag = col(lambda p: p.valve_bandwidth, 2) > 0.0
        self.any_lag = bool(self.lag.any())
        self.rows = PLANT_ROWS if self.any_lag else PLANT_ROWS[:LAGLESS_ROWS]
        self.x = np.array([Plant(p).x for p in runs]).T[list(self.rows)]  # Plant.reset's state
        if self.any_lag:
            w = col(lambda p: 2.0 * math.pi * p.valve_bandwidth, 2)  # rad/s
            self.w2 = w * w
            self.zw2 = col(lambda p: 2.0 * p.valve_damping, 2) * w  # 2 zeta w
            self.rate = col(lambda p: p.valve_rate_limit if p.valve_rate_limit > 0.0 else math.inf, 2)  # V/s
            self.minus_rate = -self.rate
        self.krt = col(lambda p: p.k * p.r * p.T, 2)
        self.area = chambers(lambda p: p.area_p, lambda p: p.area_n)  # S_P, S_N
        # k S_P and -k S_N: the chamber drifts of eq (1) are krT q - (+-k S) p v.
        self.ka = chambers(lambda p: p.k * p.area_p, lambda p: -(p.k * p.area_n))
        self.half = col(lambda p: p.stroke / 2)
        self.minus_half = -self.half
        self.dead_volume = chambers(lambda p: p.dead_volume_p, lambda p: p.dead_volume_n)
        self.f_ext, self.mass = col(lambda p: p.f_ext), col(lambda p: p.mass)
        self.viscous, self.coulomb = col(lambda p: p.viscous), col(lambda p: p.coulomb)
        self.stiction_excess = col(lambda p: p.stiction - p.coulomb)
        self.stribeck = col(lambda p: p.stribeck_velocity)
        self.smoothing = col(lambda p: p.friction_smoothing)
        self.k_stop, self.d_stop = col(lambda p: p.end_stop_stiffness), col(lambda p: p.end_stop_damping)
        # Valves: the four orifices in the rows supply P, supply N, exhaust P, exhaust N.
        self.u_max = col(lambda p: p.u_max, 2)
        self.leak, self.c_max = col(lambda p: p.leak, 4), col(lambda p: p.conductance, 4)
        self.flow_k = col(lambda p: RHO_0 * math.sqrt(T_0 / p.T), 4)  # q = C flow_k p_up Phi
        self.c0_k = col(lambda p: p.conductance * p.leak, 4) * self.flow_k  # the leak alone
        self.b_c = col(lambda p: p.critical_ratio, 4)
        self.one_minus_b = 1.0 - self.b_c
        self.phi_f, self.psi_f = col(lambda p: p.phi_factor, 2), col(lambda p: p.psi_factor, 2)
        unit = (self.phi_f == 1.0) & (self.psi_f == 1.0)  # runs with the plain law
        self.plain_law = unit.all()
        self.unit_factors = unit if unit.any() and not self.plain_law else None  # a mixed batch
        tau_v = col(lambda p: p.velocity_time_constant)
        self.filtered = tau_v > 0.0  # the velocity sensor reads the filter state
        self.tau_v = np.where(self.filtered, tau_v, np.inf)  # d(filter)/dt = 0 without filter
        self._up = np.empty((4, n))
        self._down = np.empty((4, n))
        self._up[0:2] = col(lambda p: p.p_supply)
        self._down[2:4] = col(lambda p: p.p_exhaust)
        self.ck = np.empty((4, n))  # C flow_k of each orifice under the held command
        self.command(np.zeros((2, n)))
        # Sensors.
        self._noise = _Noise(runs)
        self._position_res = _resolution(col(lambda p: p.position_resolution))
        self._pressure_res = _resolution(col(lambda p: p.pressure_resolution, 2))
        self.sample = 0
        self._k = [np.empty_like(self.x) for _ in range(5)]  # RK4 slopes k1-k4 and a stage

    def measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample the sensors now (:meth:`Plant.measure`): filtered velocity, noise, quantization.

        Returns position (m) and velocity (m/s), shape (N,), and the pressures p_P,
        p_N (Pa), shape (2, N).
        """
        i = self.sample % NOISE_BLOCK
        if i == 0:
            self._z = self._noise.block(NOISE_BLOCK)
        z, x = self._z[i], self.x
        y = _quantize(x[B_POS] + z[0], self._position_res)
        v = np.where(self.filtered, x[B_VFILT], x[B_VEL]) + z[1]
        p = _quantize(x[CHAMBERS] + z[2:4], self._pressure_res)
        return y, v, p

    def openings(self, u: np.ndarray) -> np.ndarray:
        """V, shape (2, N): the valves' openings now under the command ``u`` (V, shape (2, N))
        last applied (:meth:`Plant.openings`): the spools where a run has a lag."""
        return np.where(self.lag, self.x[SPOOLS], u) if self.any_lag else u

    def acceleration(self) -> np.ndarray:
        """m/s^2, the true acceleration now (with the command last applied), shape (N,)."""
        return self.rhs(self.x, np.empty_like(self.x))[B_VEL]

    def step(self, u: np.ndarray) -> None:
        """Advance one sampling period with the command ``u`` (V, shape (2, N)) held: RK4."""
        self.command(u)
        x, f = self.x, self.rhs
        k1, k2, k3, k4, stage = self._k
        for _ in range(self.substeps):
            f(x, k1)
            np.multiply(k1, self.h2, out=stage)
            f(np.add(x, stage, out=stage), k2)
            np.multiply(k2, self.h2, out=stage)
            f(np.add(x, stage, out=stage), k3)
            np.multiply(k3, self.h, out=stage)
            f(np.add(x, stage, out=stage), k4)
            # x + h/6 (k1 + 2 (k2 + k3) + k4)
            k2 += k3
            k2 *= 2.0
            k2 += k1
            k2 += k4
            k2 *= self.h6
            x += k2
        self.sample += 1

    def command(self, u: np.ndarray) -> None:
        """Hold the valve voltages ``u`` (V, shape (2, N): u_P, u_N) until the next call."""
        if self.any_lag:
            self.u = u  # the openings of the runs without a lag
            self.target = np.clip(u, -self.u_max, self.u_max)  # V, where the spools go
        else:
            self._open(u)

    def _open(self, opening: np.ndarray) -> None:
        """The conductances ``ck`` of the four orifices at the valve openings (V, shape (2, N))."""
        ck = self.ck
        o = np.divide(opening, self.u_max, out=ck[0:2])  # clamped to [-1, 1] (valve_flow)
        np.maximum(o, -1.0, out=o)
        np.minimum(o, 1.0, out=o)
        np.negative(o, out=ck[2:4])
        # Supply orifices C_max (max(o, 0) + leak), exhaust orifices C_max (max(-o, 0) + leak).
        np.maximum(ck, 0.0, out=ck)
        ck += self.leak
        ck *= self.c_max
        ck *= self.flow_k

    def rhs(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """d/dt of the batch state ``x`` under the held command, written to ``out``."""
        p, v, y = x[CHAMBERS], x[B_VEL], x[B_POS]
        if self.any_lag:
            self._open(np.where(self.lag, x[SPOOLS], self.u))
        up, down = self._up, self._down
        up[2:4] = p
        down[0:2] = p
        # ISO 6358 orifices (orifice_flow): q = sign C flow_k p_up Phi(p_down / p_up),
        # p_up the higher pressure. Phi = sqrt(1 - s^2), s = (x - b) / (1 - b) clamped
        # at 0 (choked: Phi = 1 exactly); x <= 1, so 1 - s^2 >= 0 needs no clamp.
        hi = np.maximum(up, down)
        phi = np.minimum(up, down)
        phi /= hi
        phi -= self.b_c
        phi /= self.one_minus_b
        np.maximum(phi, 0.0, out=phi)
        phi *= phi
        np.subtract(1.0, phi, out=phi)
        np.sqrt(phi, out=phi)
        np.copysign(phi, up - down, out=phi)  # reverse flow (Phi = 0 at equal pressures)
        q4 = self.ck * hi
        q4 *= phi
        q_in = q4[0:2]
        q = q_in - q4[2:4]  # net flow into each chamber, q_m(u, p) of eq (1)
        q_s = q_in
        if not self.plain_law:
            # Table 1: phi_f q(0, p) + psi_f (q(u, p) - q(0, p)), and the supply draw likewise.
            q04 = self.c0_k * hi
            q04 *= phi
            q0_in = q04[0:2]
            q0 = q0_in - q04[2:4]
            q_t = q - q0
            q_t *= self.psi_f
            q0 *= self.phi_f
            q_t += q0
            q_s = q_in - q0_in
            q_s *= self.psi_f
            q0_in *= self.phi_f
            q_s += q0_in
            np.fmax(q_s, 0.0, out=q_s)  # NaN too gives 0, as "q_s if q_s > 0 else 0"
            if self.unit_factors is not None:
                np.copyto(q_t, q, where=self.unit_factors)
                np.copyto(q_s, q_in, where=self.unit_factors)
            q = q_t
        # Chamber volumes, V_dP + S_P (stroke/2 + y) and V_dN + S_N (stroke/2 - y), y clamped.
        yc = np.maximum(y, self.minus_half)
        np.minimum(yc, self.half, out=yc)
        vol = np.empty_like(p)
        np.add(self.half, yc, out=vol[0])
        np.subtract(self.half, yc, out=vol[1])
        vol *= self.area
        vol += self.dead_volume
        # Eq (1), chambers: (krT q_m -+ k S p v) / V.
        dp = out[CHAMBERS]
        np.multiply(self.krt, q, out=dp)
        pv = self.ka * p
        pv *= v
        dp -= pv
        dp /= vol
        # Eq (1), piston: S_P p_P - S_N p_N - b v - F_f - F_ext, Stribeck friction
        # (coulomb + (stiction - coulomb) exp(-(v / v_s)^2)) tanh(v / v_t).
        w = v / self.stribeck
        w *= w
        np.negative(w, out=w)
        np.exp(w, out=w)
        w *= self.stiction_excess
        w += self.coulomb
        w *= np.tanh(v / self.smoothing)
        sp = self.area * p
        force = sp[0] - sp[1]
        force -= self.viscous * v
        force -= w
        force -= self.f_ext
        excess = y - yc  # past an end stop: y - stroke/2 or y + stroke/2
        if np.count_nonzero(excess):  # (faster than excess.any())
            force -= np.where(excess != 0.0, self.k_stop * excess + self.d_stop * v, 0.0)
        np.divide(force, self.mass, out=out[B_VEL])
        out[B_POS] = v
        np.subtract(v, x[B_VFILT], out=out[B_VFILT])
        out[B_VFILT] /= self.tau_v  # analog differentiator's low-pass
        np.add(q_s[0], q_s[1], out=out[B_AIR])  # supply mass flow
        if self.any_lag:
            # Spool: x'' = w^2 (u - x) - 2 zeta w x', its speed x' held within the
            # rate limit (no acceleration outward at the limit: no wind-up).
            speed = x[SPOOL_SPEEDS]
            acc = np.subtract(self.target, x[SPOOLS], out=out[SPOOL_SPEEDS])
            acc *= self.w2
            acc -= self.zw2 * speed
            limited = np.abs(speed) >= self.rate
            if np.count_nonzero(limited):
                # At the limit (|x'| >= rate > 0), outward is the speed's own sign.
                np.copyto(acc, 0.0, where=limited & (((speed > 0.0) & (acc > 0.0)) | ((speed < 0.0) & (acc < 0.0))))
                np.clip(speed, self.minus_rate, self.rate, out=out[SPOOLS])
            else:
                out[SPOOLS] = speed
        return out


class _BatchController:
    """N copies of :class:`SlidingModeController` stepped together, one phase per run."""

    def __init__(self, params: ControllerParams, model: NominalModel, table: GainTable, n: int):
        ctrl = SlidingModeController(params, model, table)  # checks the table, gives the warning
        self.warning = ctrl.warning
        self.params = params
        self.model = model
        self.alpha = position_gain(params)
        self.source = params.acceleration_source
        self.filter_gain = ctrl.filter_gain
        self.model_gains = ctrl.model_gains
        self.levant_gains = ctrl.levant_gains  # (lambda_0 L m/s^3, lambda_1 L^(1/2) m^(1/2)/s^(3/2))
        self.truth = self.source == "truth"
        self.implicit = ctrl.implicit
        self.lambda_0 = tuple(float(g) for g in table.lambda_0)
        self.lambda_end = tuple(float(g) for g in table.lambda_F_eps)
        self.table = table
        self.tau_end = table.tau_end
        m = model
        self.krt = m.krt
        self.half = m.stroke / 2
        self.area = np.array([[m.area_p], [m.area_n]])
        self.dead_volume = np.array([[m.dead_volume_p], [m.dead_volume_n]])
        self.ka = np.array([[m.k * m.area_p], [-(m.k * m.area_n)]])  # as _BatchPlant.ka
        self.s_m = np.array([[m.area_p / m.mass], [m.area_n / m.mass]])  # S_P / M, S_N / M
        # eq (2) polynomials, highest power first, shape (degree + 1, 3, 1, 1): phi, psi+, psi-.
        self.coeffs = np.array([m.phi_coeffs, m.psi_pos_coeffs, m.psi_neg_coeffs]).T[:, :, None, None]
        self.phase = np.full(n, PHASE_REACHING)
        self.t0 = np.zeros(n)
        self.last_s0 = np.zeros(n)
        self.last_velocity = np.zeros(n)
        self.accel = np.zeros(n)
        self.v_hat = np.zeros(n)  # m/s, "model": the observer's velocity
        self.bias = np.zeros(n)  # m/s^2, "model": what a_0 misses
        self.last_model = np.zeros(n)  # m/s^2, "model": a_0 at the previous sample
        self.z = None  # "levant": (z_0 m/s, z_1 m/s^2), the differentiator's state
        self.all_holding = False

    def _acceleration(self, k: int, t: np.ndarray, velocity: np.ndarray, model: np.ndarray) -> np.ndarray:
        """m/s^2, :meth:`SlidingModeController._acceleration` of every source but "truth".

        Over the actual interval ``t[k] - t[k-1]`` (s), as the scalar controller;
        ``model`` is eq (1)'s nominal force balance a_0 (m/s^2, shape (N,)).
        """
        if self.source == "levant":
            if k == 0:
                self.z = (velocity, np.zeros_like(velocity))  # start on the measurement, at rest
            else:
                # Levant 2003, eq (9) with n = 1, explicit Euler over the interval.
                z0, z1 = self.z
                e = z0 - velocity
                s = np.where(e == 0.0, 0.0, _sign(e))
                interval = t[k] - t[k - 1]
                k0, k1 = self.levant_gains
                self.z = (z0 + interval * (z1 - k1 * np.sqrt(np.abs(e)) * s), z1 - interval * k0 * s)
            self.accel = self.z[1]
            return self.accel
        if self.source == "model":  # a = a_0 + b_hat, the observer of the velocity driven by a_0
            if k > 0:
                interval = t[k] - t[k - 1]
                k_v, k_b = self.model_gains
                v_hat = self.v_hat + interval * (self.last_model + self.bias)  # predict
                e = velocity - v_hat
                self.v_hat = v_hat + k_v * interval * e  # correct
                self.bias = self.bias + k_b * interval * e
            else:
                self.v_hat = velocity
            self.last_model = model
            self.accel = model + self.bias
            return self.accel
        raw = (velocity - self.last_velocity) / (t[k] - t[k - 1]) if k > 0 else np.zeros_like(velocity)
        self.last_velocity = velocity
        if self.source == "derivative":
            self.accel = raw
        else:  # filtered
            self.accel = self.accel + self.filter_gain * (raw - self.accel)
        return self.accel

    def _gains(self, k: int, t: float, sigma, sigma_dot, sigma_ddot):
        """The algorithm of section 3 per run: (lambda_1, lambda_2), each shape (N,) or a float."""
        if self.all_holding:
            return self.lambda_end
        phase = self.phase
        reaching = phase == PHASE_REACHING
        if np.count_nonzero(reaching):
            l1, l2 = self.lambda_0
            s0 = sigma_ddot + l1 * sigma + l2 * sigma_dot  # S0 = Z2 + lambda_0 Z1
            if k > 0:  # every run has its previous S0 from sample 1 on
                reached = reaching & ((s0 == 0.0) | ((s0 > 0.0) != (self.last_s0 > 0.0)))
                phase[reached] = PHASE_CONVERGING  # S0 reached: t = t0, step (ii)
                self.t0[reached] = t
                reaching &= ~reached
            np.copyto(self.last_s0, s0, where=reaching)
        tau = t - self.t0
        ended = (phase == PHASE_CONVERGING) & (tau >= self.tau_end)
        phase[ended] = PHASE_HOLDING  # step (iii)
        converging = phase == PHASE_CONVERGING
        lam = np.where(reaching[:, None], self.lambda_0, self.lambda_end)
        if np.count_nonzero(converging):
            lam[converging] = self.table.at_many(tau[converging])  # GainTable.at, run by run
        self.all_holding = bool(np.all(phase == PHASE_HOLDING))
        return lam[:, 0], lam[:, 1]

    def update(self, k: int, t: np.ndarray, y, v, p, ref, true_accel):
        """:meth:`SlidingModeController.update` at sample ``k`` for every run.

        ``t`` holds the sample instants (s), ``y`` (m) and ``v`` (m/s) are shape (N,),
        ``p`` (Pa) shape (2, N) (p_P, p_N), ``ref`` the ReferenceSample at ``t[k]``,
        ``true_accel`` the plant's true acceleration (m/s^2, shape (N,)) or None.
        Returns the saturated commands (V, shape (2, N): u_P, u_N) and the
        saturation flags (shape (N,)).
        """
        m = self.model
        prm = self.params
        # Nominal force balance of eq (1): a_0 = (S_P p_P - S_N p_N - b v - F_ext) / M.
        sp = self.area * p
        a0 = (sp[0] - sp[1] - m.viscous * v - m.f_ext) / m.mass
        a = true_accel if self.truth else self._acceleration(k, t, v, a0)
        # Sliding variable and its derivatives, eq (6) / (33): Z1 = [sigma, sigma_dot], Z2 = sigma_ddot.
        sigma = y - ref.position
        sigma_dot = v - ref.velocity
        sigma_ddot = a - ref.acceleration
        l1, l2 = self._gains(k, t[k], sigma, sigma_dot, sigma_ddot)
        surface = sigma_ddot + l1 * sigma + l2 * sigma_dot  # S, eq (22)

        # eq (2) polynomials (Horner, as nominal._horner): phi, psi+, psi- at p_P and p_N.
        xp = p / PRESSURE_SCALE
        c = self.coeffs
        poly = c[0] * xp + c[1]
        for ci in c[2:]:
            poly *= xp
            poly += ci
        phi, psi_pos, psi_neg = poly
        # Nominal drifts, eq (4) with the nominal k_0i of eq (3).
        yc = np.minimum(np.maximum(y, -self.half), self.half)
        vol = np.stack([self.half + yc, self.half - yc])
        vol *= self.area
        vol += self.dead_volume
        dp0 = self.krt * phi
        dp0 -= self.ka * p * v
        dp0 /= vol
        sdp = self.area * dp0
        beta0 = (sdp[0] - sdp[1]) / m.mass - m.viscous / m.mass * a0 - ref.jerk  # eq (31)
        # Input gains per chamber (psi > 0 for either sign): g_P = krT psi(p_P)/V_P, g_N likewise.
        g = self.krt / vol
        sg = self.s_m * g  # S_P g_P / M, S_N g_N / M
        # The switching terms: sign(S), sign(sigma_2) (explicit), or the implicit
        # law's solutions of the set-valued sign one horizon ahead (control.py's docstring).
        h = prm.implicit_horizon
        if self.implicit:
            w1 = np.clip((surface + h * (l1 * sigma_dot + l2 * sigma_ddot)) / (h * self.alpha), -1.0, 1.0)
        else:
            w1 = _sign(surface)

        u = np.empty_like(p)
        if prm.mode == "siso":
            # eq (32): u_bar = gamma_0^-1 [-beta_0 - alpha sign(S)], u_P = -u_N = u_bar.
            num = -beta0 - self.alpha * w1
            pos = num >= 0.0
            gamma0 = sg[0] * np.where(pos, psi_pos[0], psi_neg[0]) + sg[1] * np.where(pos, psi_neg[1], psi_pos[1])
            np.divide(num, gamma0, out=u[0])
            np.negative(u[0], out=u[1])
        else:
            # eq (41): v_2 = -alpha_2 sign(sigma_2); eq (34)-(36) second row:
            # sigma_2_dot = beta_20 + gamma_21 u_P, beta_20 = dp_P0 - dp_ref.
            sigma_2 = p[0] - ref.pressure_p
            w2 = np.clip(sigma_2 / (prm.pressure_horizon * prm.alpha_2), -1.0, 1.0) if self.implicit else _sign(sigma_2)
            num2 = -prm.alpha_2 * w2 - (dp0[0] - ref.pressure_p_rate)
            gamma21 = g[0] * np.where(num2 >= 0.0, psi_pos[0], psi_neg[0])
            np.divide(num2, gamma21, out=u[0])
            # First row of (36): gamma_11 u_P + gamma_12 u_N = v_1 - beta_10, v_1 = -alpha_1 sign(S_1).
            gamma11 = sg[0] * np.where(u[0] >= 0.0, psi_pos[0], psi_neg[0])
            num1 = -self.alpha * w1 - beta0 - gamma11 * u[0]
            # gamma_12 = -S_N krT psi(p_N, sign u_N) / (M V_N) < 0, so sign(u_N) = -sign(num1).
            gamma12 = -sg[1] * np.where(num1 <= 0.0, psi_pos[1], psi_neg[1])
            np.divide(num1, gamma12, out=u[1])
        sat = np.clip(u, -prm.u_max, prm.u_max)
        saturated = (sat[0] != u[0]) | (sat[1] != u[1])
        return sat, saturated


def _check_batch(runs: Sequence[PlantParams]) -> list[PlantParams]:
    """The runs as a list; ParameterError unless they can share one batch."""
    runs = list(runs)
    if not runs:
        raise ParameterError("plant_params", "must hold at least one run, got an empty batch")
    for i, p in enumerate(runs):
        if not isinstance(p, PlantParams):
            raise ParameterError("plant_params", f"run {i} is a {type(p).__name__}, not PlantParams")
    for name in ("sampling_period", "substeps"):
        values = {getattr(p, name) for p in runs}
        if len(values) > 1:
            raise ParameterError(name, f"must be the same for every run of a batch, got {sorted(values)}")
    return runs


# Fields fit_nominal_model ignores besides Table 1 (the seed, the valves' dynamics and
# the delay), at PlantParams' defaults: runs that differ only in them share one fit.
FIT_IGNORES = ("seed", "valve_bandwidth", "valve_damping", "valve_rate_limit", "delay")


def _shared_model(runs: list[PlantParams]) -> NominalModel:
    """The model each scalar run would fit (fit_nominal_model ignores Table 1 and FIT_IGNORES)."""
    default = PlantParams()
    ignored = {name: getattr(default, name) for name in FIT_IGNORES}
    nominal = {replace(p, **ignored, **{name: 1.0 for name in TABLE1}) for p in runs}
    models = {fit_nominal_model(p) for p in nominal}
    if len(models) > 1:
        raise ParameterError(
            "model", "the runs fit different nominal models (they differ in more than Table 1 and the "
            "seed): pass the controller's model explicitly"
        )
    return models.pop()


def simulate_batch(
    plant_params: Sequence[PlantParams],
    controller_params: ControllerParams,
    table: GainTable,
    trajectory: Trajectory,
    duration: float | None = None,
    model: NominalModel | None = None,
) -> BatchResult:
    """Run :func:`~hosm_ros.core.closedloop.simulate` for each of ``plant_params`` at once.

    Parameters
    ----------
    plant_params : sequence of PlantParams
        One per run, N >= 1; they must agree on ``sampling_period`` and
        ``substeps``. The valve lag and the delay may differ from run to run.
    controller_params : ControllerParams
        Shared; any ``law`` and ``acceleration_source``.
    table : GainTable
        Shared, order 3.
    trajectory : Trajectory
        Shared.
    duration : float, optional
        s, default the trajectory's.
    model : NominalModel, optional
        The controller's; default the one :func:`fit_nominal_model` gives each
        run (an error if the runs' models differ).

    Returns
    -------
    BatchResult
        The metrics of run i equal ``simulate(plant_params[i], ...).metrics``
        to rounding.

    Raises
    ------
    ParameterError
        Naming ``plant_params`` (an empty batch, not PlantParams),
        ``sampling_period`` or ``substeps`` (differing between runs),
        ``duration``, ``model``, or what the controller refuses.
    """
    runs = _check_batch(plant_params)
    if model is None:
        model = _shared_model(runs)
    ctrl = _BatchController(controller_params, model, table, len(runs))
    plant = _BatchPlant(runs)
    dt = runs[0].sampling_period
    duration = trajectory.duration if duration is None else check_finite("duration", duration)
    if duration < 0.0:
        raise ParameterError("duration", f"must be >= 0 s, got {duration}")
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt  # Plant.t = sample * sampling_period
    refs = [trajectory.sample(tk) for tk in t.tolist()]
    rec = {name: np.empty((n, len(runs)), dtype=bool if name == "saturated" else float) for name in BATCH_SIGNALS}
    # The commands computed, not yet applied: the last max(delay) + 1 samples' (V), a ring
    # (zeros where none was computed yet, as simulate's pending commands).
    delay = np.array([p.delay for p in runs])
    pending = np.zeros((int(delay.max()) + 1, 2, len(runs)))
    columns = np.arange(len(runs))
    last_applied = np.zeros((2, len(runs)))  # V, the command over the period before (none before sample 0)
    for k in range(n):
        y, v, p = plant.measure()
        true_accel = plant.acceleration() if ctrl.truth else None
        u, saturated = ctrl.update(k, t, y, v, p, refs[k], true_accel)
        rec["position"][k] = y
        rec["pressure_p"][k] = p[0]
        rec["true_pressure_n"][k] = plant.x[B_P_N]
        rec["air_consumed"][k] = plant.x[B_AIR]
        rec["u_p"][k], rec["u_n"][k] = u
        rec["saturated"][k] = saturated
        pending[k % len(pending)] = u
        # The openings at t_k under the command of the period before (simulate's, Plant.truth()'s).
        rec["u_p_applied"][k], rec["u_n_applied"][k] = plant.openings(last_applied)
        last_applied = pending[(k - delay) % len(pending), :, columns].T  # computed at k - delay
        plant.step(last_applied)
    reference = {f.name: np.array([getattr(r, f.name) for r in refs]) for f in fields(ReferenceSample) if f.name != "t"}
    rest = rest_mask(t, reference["velocity"])
    mimo = controller_params.mode == "mimo"
    signals = {name: rec[name].T for name in BATCH_SIGNALS}
    metrics = [
        compute_metrics(
            t,
            signals["position"][i],
            reference["position"],
            signals["u_p"][i],
            signals["u_n"][i],
            signals["saturated"][i],
            rest,
            pressure_p=signals["pressure_p"][i] if mimo else None,
            pressure_ref=reference["pressure_p"] if mimo else None,
            pressure_n=signals["true_pressure_n"][i],
            air_consumed=signals["air_consumed"][i],
            u_p_applied=signals["u_p_applied"][i],
            u_n_applied=signals["u_n_applied"][i],
            stroke=p.stroke,
            p_min=p.p_exhaust,
            p_max=p.p_supply,
        )
        for i, p in enumerate(runs)
    ]
    return BatchResult(metrics=metrics, t=t, reference=reference, signals=signals, warning=ctrl.warning)
