"""The control laws: the three-step algorithm on an ideal triple integrator,
the derivation of beta_0/gamma_0 against a second implementation, the MIMO
pressure loop alone, and bounded outputs for any input."""

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hosm_ros.core.control import (
    PAPER_LAW,
    PHASE_CONVERGING,
    PHASE_HOLDING,
    PHASE_REACHING,
    ControllerParams,
    SlidingModeController,
)
from hosm_ros.core.errors import ParameterError
from hosm_ros.core.gains import compute_gain_table
from hosm_ros.core.nominal import fit_nominal_model
from hosm_ros.core.plant import Plant, PlantParams

T = 1e-3


@dataclass
class Ref:
    position: float = 0.0
    velocity: float = 0.0
    acceleration: float = 0.0
    jerk: float = 0.0
    pressure_p: float = 3e5
    pressure_p_rate: float = 0.0


@dataclass
class Meas:
    position: float
    velocity: float
    pressure_p: float
    pressure_n: float
    acceleration: float | None = None


@pytest.fixture(scope="module")
def model():
    return fit_nominal_model(PlantParams())


@pytest.fixture(scope="module")
def table():
    return compute_gain_table(3, np.diag([1.0, 1.0, 7e-3]), t_F=0.1, epsilon=0.03)


def sigma3_second_implementation(m, meas, u_p, u_n):
    """sigma''' of model (1) with the affine flow (2), written out independently.

    d/dt of a = (S_P p_P - S_N p_N - b v - F_ext)/M along (1).
    """
    y, v, pp, pn = meas.position, meas.velocity, meas.pressure_p, meas.pressure_n
    krt = m.k * m.r * m.T
    vp = m.dead_volume_p + m.area_p * (m.stroke / 2 + y)
    vn = m.dead_volume_n + m.area_n * (m.stroke / 2 - y)
    dpp = krt / vp * (m.flow(u_p, pp) - m.area_p / (m.r * m.T) * pp * v)
    dpn = krt / vn * (m.flow(u_n, pn) + m.area_n / (m.r * m.T) * pn * v)
    a = (m.area_p * pp - m.area_n * pn - m.viscous * v - m.f_ext) / m.mass
    return (m.area_p * dpp - m.area_n * dpn - m.viscous * a) / m.mass


def test_siso_law_gives_sigma3_equal_minus_alpha_sign_s(model, table):
    # Eq (32) inverts the nominal model: plugging its output back into an
    # independent sigma''' must give exactly -alpha sign(S) (+ y_ref''').
    ctrl = SlidingModeController(ControllerParams(**{**PAPER_LAW, "mode": "siso", "alpha": 50.0}), model, table)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(50):
        meas = Meas(rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.5), rng.uniform(2e5, 5e5), rng.uniform(2e5, 5e5), 0.0)
        ref = Ref(position=meas.position + rng.uniform(-1e-3, 1e-3), jerk=rng.uniform(-10, 10))
        ctrl.reset()
        out = ctrl.update(0.0, meas, ref)
        if out.saturated:
            continue
        checked += 1
        s3 = sigma3_second_implementation(model, meas, out.u_p, out.u_n) - ref.jerk
        assert out.u_n == -out.u_p
        assert s3 == pytest.approx(-50.0 * math.copysign(1.0, out.surface), rel=1e-9, abs=1e-9)
    assert checked > 10  # a law saturating everywhere (a wrong gamma_0) would check nothing


def test_mimo_law_decouples_position_and_pressure(model, table):
    # Eqs (36)-(41): sigma_1''' = -alpha_1 sign(S_1), sigma_2' = -alpha_2 sign(sigma_2).
    ctrl = SlidingModeController(ControllerParams(**{**PAPER_LAW, "mode": "mimo", "alpha_1": 30.0, "alpha_2": 2e4}), model, table)
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(50):
        meas = Meas(rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.5), rng.uniform(2e5, 5e5), rng.uniform(2e5, 5e5), 0.0)
        ref = Ref(pressure_p=meas.pressure_p + rng.uniform(-1e4, 1e4), pressure_p_rate=rng.uniform(-1e4, 1e4))
        ctrl.reset()
        out = ctrl.update(0.0, meas, ref)
        if out.saturated:
            continue
        checked += 1
        s3 = sigma3_second_implementation(model, meas, out.u_p, out.u_n)
        assert s3 == pytest.approx(-30.0 * math.copysign(1.0, out.surface), abs=1e-6)
        vp = model.dead_volume_p + model.area_p * (model.stroke / 2 + meas.position)
        dpp = model.krt / vp * (model.flow(out.u_p, meas.pressure_p) - model.area_p / (model.r * model.T) * meas.pressure_p * meas.velocity)
        assert dpp - ref.pressure_p_rate == pytest.approx(-2e4 * math.copysign(1.0, out.sigma_2), rel=1e-6)
    assert checked > 10


def test_three_steps_on_an_ideal_triple_integrator(model, table):
    # Plant: sigma''' given exactly by the nominal model (a triple integrator
    # under the equivalent control). S reaches 0 in finite time (step i), then
    # sigma reaches a small vicinity of 0 by t0 + t_F - epsilon (steps ii-iii).
    alpha = 200.0
    params = ControllerParams(**{**PAPER_LAW, "mode": "siso", "alpha": alpha, "acceleration_source": "truth"})
    ctrl = SlidingModeController(params, model, table)
    sig = np.array([2e-3, 0.0, 0.0])  # sigma, sigma_dot, sigma_ddot
    pp, pn = 3e5, 4.3e5
    phases, t_reach = [], None
    for k in range(400):
        meas = Meas(sig[0], sig[1], pp, pn, sig[2])
        out = ctrl.update(k * T, meas, Ref())
        phases.append(out.phase)
        if t_reach is None and out.phase == PHASE_CONVERGING:
            t_reach = k * T
        s3 = sigma3_second_implementation(model, meas, out.u_p, out.u_n)
        h = T  # exact ZOH integration of the chain
        sig = np.array([sig[0] + sig[1] * h + sig[2] * h * h / 2 + s3 * h**3 / 6,
                        sig[1] + sig[2] * h + s3 * h * h / 2, sig[2] + s3 * h])
    assert phases[0] == PHASE_REACHING and phases[-1] == PHASE_HOLDING
    s0 = table.lambda_0[0] * 2e-3  # |S_0(0)|
    assert t_reach is not None and t_reach <= s0 / alpha + 2 * T  # reaching time bound of section 3
    t_end = t_reach + table.tau_end
    assert phases[int(t_end / T) + 2] == PHASE_HOLDING
    assert abs(sig[0]) < 2e-3 * 0.01  # 2 mm -> below 20 um after t0 + t_F - epsilon


def test_mimo_pressure_loop_alone_tracks_within_the_sampled_band(table):
    # A very heavy load barely moves: only the pressure loop acts on p_P,
    # which must follow a 1 bar / 2 Hz sine within alpha_2 T plus noise.
    params = PlantParams(mass_factor=1000.0, p_p0=3e5)
    plant = Plant(params)
    ctrl = SlidingModeController(ControllerParams(mode="mimo", **PAPER_LAW), fit_nominal_model(params), table)
    errs = []
    for k in range(1000):
        meas = plant.measure()
        t = k * T
        ref = Ref(position=params.y0, pressure_p=3e5 + 0.5e5 * math.sin(4 * math.pi * t),
                  pressure_p_rate=0.5e5 * 4 * math.pi * math.cos(4 * math.pi * t))
        out = ctrl.update(t, meas, ref)
        plant.step(out.u_p, out.u_n)
        if t > 0.02:
            errs.append(abs(plant.x[0] - ref.pressure_p))
    band = ControllerParams().alpha_2 * T + 4 * params.pressure_noise
    assert max(errs) < 2 * band  # ~0.05 bar
    assert np.mean(errs) < band / 2


def test_table_of_wrong_order_is_refused(model):
    t2 = compute_gain_table(2, np.diag([1.0, 0.01]), t_F=0.1, epsilon=0.03)
    with pytest.raises(ParameterError, match="order"):
        SlidingModeController(ControllerParams(), model, t2)


def test_paper_table_refused_at_1ms_unless_forced(model):
    paper = compute_gain_table(3, np.diag([1.0, 1.0, 7e-3]), t_F=0.1, epsilon=5e-3)
    with pytest.raises(ParameterError, match="sampling_period"):
        SlidingModeController(ControllerParams(**PAPER_LAW), model, paper)
    ctrl = SlidingModeController(ControllerParams(force_table=True, **PAPER_LAW), model, paper)
    assert ctrl.warning


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=300, deadline=None)
@given(
    y=st.floats(-0.3, 0.3), v=st.floats(-2, 2), pp=st.floats(0.5e5, 8e5), pn=st.floats(0.5e5, 8e5),
    a=st.floats(-100, 100), ry=st.floats(-0.25, 0.25), rj=st.floats(-100, 100), rp=st.floats(1e5, 7e5),
    t=st.floats(0, 1), mode=st.sampled_from(["siso", "mimo"]),
)
def test_outputs_finite_and_within_limits(model, table, y, v, pp, pn, a, ry, rj, rp, t, mode):
    ctrl = SlidingModeController(ControllerParams(mode=mode, **{**PAPER_LAW, "acceleration_source": "truth"}), model, table)
    ctrl.update(0.0, Meas(y, v, pp, pn, a), Ref(position=ry, jerk=rj, pressure_p=rp))
    out = ctrl.update(t, Meas(y, v, pp, pn, a), Ref(position=ry, jerk=rj, pressure_p=rp))
    for u in (out.u_p, out.u_n):
        assert math.isfinite(u) and -10.0 <= u <= 10.0


def test_switching_gains_change_from_the_next_update(model, table):
    # Run-time tuning: after set_switching_gains the law is the one built with the new
    # gains (same inputs, same outputs to the bit); the algorithm's memory carries on.
    meas, ref = Meas(-0.1, 0.05, 3e5, 2.8e5), Ref(position=-0.1005, pressure_p=3.1e5)
    for mode in ("siso", "mimo"):
        tuned = SlidingModeController(ControllerParams(mode=mode), model, table)
        tuned.update(0.0, meas, ref)
        tuned.set_switching_gains(alpha=100.0, alpha_1=80.0, alpha_2=1e5)
        fresh = SlidingModeController(ControllerParams(mode=mode, alpha=100.0, alpha_1=80.0, alpha_2=1e5),
                                      model, table)
        fresh.update(0.0, meas, ref)
        assert tuned.update(T, meas, ref) == fresh.update(T, meas, ref)
        assert tuned.params == fresh.params


def test_switching_gains_refused_leave_the_law_as_it_was(model, table):
    # The output, not only the params record: a gain set before the check would show.
    meas, ref = Meas(-0.1, 0.05, 3e5, 2.8e5), Ref(position=-0.1005, pressure_p=3.1e5)
    for mode in ("siso", "mimo"):
        ctrl = SlidingModeController(ControllerParams(mode=mode), model, table)
        fresh = SlidingModeController(ControllerParams(mode=mode), model, table)
        assert ctrl.update(0.0, meas, ref) == fresh.update(0.0, meas, ref)
        with pytest.raises(ParameterError, match="alpha_2"):
            ctrl.set_switching_gains(alpha=1.0, alpha_1=1.0, alpha_2=-1.0)
        with pytest.raises(TypeError, match="u_max"):
            ctrl.set_switching_gains(u_max=5.0)
        assert ctrl.params == fresh.params
        assert ctrl.update(T, meas, ref) == fresh.update(T, meas, ref)


def test_reset_takes_no_derivative_across_the_gap(model, table):
    # After reset the first update behaves as a fresh controller's first update at the
    # same instant: acceleration estimate 0, step (i), whatever came before the gap.
    meas, ref = Meas(0.01, 0.2, 3e5, 2.8e5), Ref()
    ctrl = SlidingModeController(ControllerParams(), model, table)
    for k in range(5):
        ctrl.update(k * T, Meas(0.01, 0.2 + 0.1 * k, 3e5, 2.8e5), ref)
    ctrl.reset()
    fresh = SlidingModeController(ControllerParams(), model, table)
    assert ctrl.update(0.05, meas, ref) == fresh.update(0.05, meas, ref)
    after = Meas(0.01, 0.25, 3e5, 2.8e5)
    assert ctrl.update(0.05 + T, after, ref) == fresh.update(0.05 + T, after, ref)


def _implicit_w(out, h, alpha):
    """The implicit law's switching term, from its own outputs (second implementation)."""
    s_hat = out.surface + h * (out.lambda_1 * out.sigma_dot + out.lambda_2 * out.sigma_ddot)
    return max(-1.0, min(1.0, s_hat / (h * alpha)))


@pytest.mark.parametrize("h", [1e-3, 20e-3])
def test_implicit_siso_law_solves_the_sign_one_horizon_ahead(model, table, h):
    # sigma''' = -alpha proj(S_hat / (h alpha)): S(t + h) = S_hat - h alpha w is 0 inside the band
    # and the explicit law's outside, where the outputs must be the explicit law's bit for bit.
    implicit = SlidingModeController(
        ControllerParams(**{**PAPER_LAW, "alpha": 50.0, "law": "implicit", "implicit_horizon": h}), model, table)
    explicit = SlidingModeController(ControllerParams(**{**PAPER_LAW, "alpha": 50.0}), model, table)
    rng = np.random.default_rng(3)
    inside = outside = 0
    for _ in range(200):
        meas = Meas(rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.5), rng.uniform(2e5, 5e5), rng.uniform(2e5, 5e5),
                    rng.uniform(-0.5, 0.5))
        ref = Ref(position=meas.position + rng.uniform(-2e-6, 2e-6) * 10 ** rng.uniform(0, 4),
                  velocity=meas.velocity + rng.uniform(-1e-4, 1e-4))
        implicit.reset()
        explicit.reset()
        out, out_e = implicit.update(0.0, meas, ref), explicit.update(0.0, meas, ref)
        if out.saturated:
            continue
        w = _implicit_w(out, h, 50.0)
        s3 = sigma3_second_implementation(model, meas, out.u_p, out.u_n)
        assert s3 == pytest.approx(-50.0 * w, rel=1e-9, abs=1e-9)
        if abs(w) < 1.0:
            inside += 1
        else:
            outside += 1
            assert out == out_e
    assert inside > 10 and outside > 10


def test_implicit_mimo_law_solves_both_signs(model, table):
    h = 5e-3
    ctrl = SlidingModeController(ControllerParams(mode="mimo", alpha_1=30.0, alpha_2=2e4, law="implicit",
                                                  implicit_horizon=h, pressure_horizon=2 * h,
                                                  acceleration_source="derivative"), model, table)
    rng = np.random.default_rng(4)
    inside = 0
    for _ in range(100):
        meas = Meas(rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.5), rng.uniform(2e5, 5e5), rng.uniform(2e5, 5e5), 0.0)
        ref = Ref(position=meas.position + rng.uniform(-1e-6, 1e-6), velocity=meas.velocity,
                  pressure_p=meas.pressure_p + rng.uniform(-200.0, 200.0), pressure_p_rate=rng.uniform(-1e4, 1e4))
        ctrl.reset()
        out = ctrl.update(0.0, meas, ref)
        if out.saturated:
            continue
        w1, w2 = _implicit_w(out, h, 30.0), max(-1.0, min(1.0, out.sigma_2 / (2 * h * 2e4)))
        inside += abs(w1) < 1.0 and abs(w2) < 1.0
        s3 = sigma3_second_implementation(model, meas, out.u_p, out.u_n)
        assert s3 == pytest.approx(-30.0 * w1, abs=1e-6)
        vp = model.dead_volume_p + model.area_p * (model.stroke / 2 + meas.position)
        dpp = model.krt / vp * (model.flow(out.u_p, meas.pressure_p)
                                - model.area_p / (model.r * model.T) * meas.pressure_p * meas.velocity)
        assert dpp - ref.pressure_p_rate == pytest.approx(-2e4 * w2, rel=1e-6, abs=1e-6)
    assert inside > 10


def _accelerations(model, table, source, velocity, t, pressures=(3e5, 4.9e5), **params):
    """The acceleration estimates (sigma_ddot with a resting reference) of ``source`` for a velocity signal."""
    ctrl = SlidingModeController(ControllerParams(acceleration_source=source, force_table=True, **params),
                                 model, table)
    return np.array([ctrl.update(tk, Meas(0.0, vk, *pressures), Ref()).sigma_ddot for tk, vk in zip(t, velocity)])


def test_levant_differentiator_is_exact_up_to_its_sampling_band(model, table):
    # Levant (2003): with no noise and |d(acceleration)/dt| <= L, the error after the
    # transient is of order L T (here 1 m/s^3 of jerk amplitude, L = 20).
    t = np.arange(0.0, 6.0, T)
    v = 0.1 * np.sin(2.0 * t) + 0.05 * np.sin(5.0 * t + 1.0)
    a = 0.2 * np.cos(2.0 * t) + 0.25 * np.cos(5.0 * t + 1.0)
    est = _accelerations(model, table, "levant", v, t, levant_lipschitz=20.0)
    settled = t > 2.0
    assert np.max(np.abs(est[settled] - a[settled])) < 50 * 20.0 * T
    # and it is no derivative: with a Lipschitz constant too small it cannot follow
    slow = _accelerations(model, table, "levant", v, t, levant_lipschitz=0.05)
    assert np.max(np.abs(slow[settled] - a[settled])) > 0.1


def test_model_acceleration_is_the_force_balance_corrected_by_the_velocity(model, table):
    pp, pn = 3.2e5, 4.9e5
    def force_balance(v):  # eq (1)'s nominal a_0, m/s^2
        return (model.area_p * pp - model.area_n * pn - model.viscous * v - model.f_ext) / model.mass

    a0 = force_balance(0.0)
    t = np.arange(0.0, 0.3, T)
    # A velocity that a_0 explains (Euler steps of v' = a_0(v)): nothing to correct.
    v = np.zeros(t.size)
    for k in range(1, t.size):
        v[k] = v[k - 1] + T * force_balance(v[k - 1])
    agree = _accelerations(model, table, "model", v, t, pressures=(pp, pn), model_cutoff=20.0)
    np.testing.assert_allclose(agree, force_balance(v), rtol=1e-9, atol=1e-12)
    # At rest while the pressures say a_0 != 0 (friction holds the load): the observer's bias
    # takes a_0 out, critically damped at the cut-off (poles (s + w)^2: no overshoot worth the
    # name, within 1 % after 8 / w), leaving the velocity's derivative, 0.
    rest = _accelerations(model, table, "model", np.zeros_like(t), t, pressures=(pp, pn), model_cutoff=20.0)
    assert rest[0] == a0
    w = 2 * math.pi * 20.0
    settled = t >= 8.0 / w
    assert np.all(np.abs(rest[settled]) < 0.01 * abs(a0))
    assert np.all(rest * np.sign(a0) > -0.02 * abs(a0))  # (s + w)^2 overshoots by a discretization's worth
    # Its noise: the velocity's through the observer, well below the differenced velocity's.
    rng = np.random.default_rng(5)
    noisy = 1e-3 * rng.standard_normal(t.size)
    est = _accelerations(model, table, "model", v + noisy, t, pressures=(pp, pn), model_cutoff=20.0)
    raw = _accelerations(model, table, "derivative", v + noisy, t, pressures=(pp, pn))
    truth = force_balance(v)
    assert np.std(est[50:] - truth[50:]) < 0.1 * np.std(raw[50:] - truth[50:])


@pytest.mark.parametrize("field, value", [("law", "semi-implicit"), ("implicit_horizon", 5e-4),
                                          ("levant_lipschitz", 0.0), ("model_cutoff", -1.0),
                                          ("loop_delay", -1), ("valve_bandwidth", -5.0)])
def test_bad_law_parameters_name_themselves(field, value):
    with pytest.raises(ParameterError, match=field):
        ControllerParams(**{field: value})
