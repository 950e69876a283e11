"""Tests of hosm_ros.core.trajectory (references of Figure 2, Laghrouche et al. 2006)."""

import ast
import dataclasses
import math
import pathlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hosm_ros.core import trajectory as trajectory_module
from hosm_ros.core.errors import ParameterError
from hosm_ros.core.trajectory import (
    ReferenceSample,
    Trajectory,
    TrajectoryParams,
    move_duration,
    pressure_feasibility,
)

# Bench numbers restated here, not imported, so the module's constants are checked too.
S_P = math.pi * 0.032**2 / 4
S_N = S_P - math.pi * 0.020**2 / 4
B = 140.0
F_EXT = 31.4
M_NOM = 32.0
FIELDS = [f.name for f in dataclasses.fields(ReferenceSample)]


@pytest.fixture(scope="module")
def traj():
    return Trajectory()


def _dense(traj, n=400001):
    t = np.linspace(-0.5, traj.duration + 0.5, n)
    return t, traj.sample_array(t)


def _poly_peaks():
    """Peaks of |s'|, |s''| of 35t^4-84t^5+70t^6-20t^7 by brute force on a grid."""
    c = np.array([-20.0, 70.0, -84.0, 35.0, 0.0, 0.0, 0.0, 0.0])  # highest power first
    tau = np.linspace(0.0, 1.0, 2000001)
    return (np.abs(np.polyval(np.polyder(c, 1), tau)).max(),
            np.abs(np.polyval(np.polyder(c, 2), tau)).max())


# --- constants and timing ------------------------------------------------------------------

def test_bench_constants():
    assert trajectory_module.S_P == pytest.approx(8.042e-4, rel=1e-4)
    assert trajectory_module.S_N == pytest.approx(4.901e-4, rel=1e-4)
    assert trajectory_module.F_EXT == pytest.approx(F_EXT, rel=1e-3)
    assert trajectory_module.S_P == pytest.approx(S_P, rel=1e-12)


def test_peak_coefficients_match_brute_force():
    peak1, peak2 = _poly_peaks()
    assert trajectory_module.PEAK_S1 == pytest.approx(peak1, rel=1e-9)
    assert trajectory_module.PEAK_S2 == pytest.approx(peak2, rel=1e-9)


def test_move_duration_is_smallest_meeting_both_limits():
    peak1, peak2 = _poly_peaks()
    D = 0.25
    T_expected = max(peak1 * D / 0.6, math.sqrt(peak2 * D / 2.2))
    T = move_duration(D, 0.6, 2.2)
    assert T == pytest.approx(T_expected, rel=1e-9)
    assert T == pytest.approx(0.924, abs=1e-3)  # bench-model.md: about 0.92 s
    # Velocity-bound case: a generous acceleration limit.
    assert move_duration(D, 0.6, 100.0) == pytest.approx(peak1 * D / 0.6, rel=1e-9)


def test_cycle_timing(traj):
    T = traj.move_duration
    assert traj.duration == pytest.approx(1.0 + T + 2.0 + T + 1.2, rel=1e-12)
    assert 5.5 < traj.duration < 6.5
    segs = traj.segments
    assert len(segs) == 2
    (a0, a1, ya0, ya1), (b0, b1, yb0, yb1) = segs
    assert (a0, ya0, ya1, yb0, yb1) == (1.0, -0.125, 0.125, 0.125, -0.125)
    assert a1 - a0 == pytest.approx(T) and b1 - b0 == pytest.approx(T)
    assert b0 - a1 == pytest.approx(2.0)
    assert traj.duration - b1 == pytest.approx(1.2)


def test_cycles_repeat_periodically():
    one = Trajectory(TrajectoryParams(cycles=1))
    three = Trajectory(TrajectoryParams(cycles=3))
    period = one.duration - one.params.rest_initial
    assert three.duration == pytest.approx(one.params.rest_initial + 3 * period)
    assert len(three.segments) == 6
    t = np.linspace(0.9, one.duration, 5001)
    a = three.sample_array(t)
    for k in (1, 2):
        b = three.sample_array(t + k * period)
        for name in FIELDS[1:]:
            scale = np.abs(a[name]).max()
            np.testing.assert_allclose(b[name], a[name], rtol=1e-9, atol=1e-9 * scale)


# --- limits, boundary values ------------------------------------------------------------------

def test_peak_velocity_and_acceleration_within_limits_one_tight(traj):
    _, r = _dense(traj)
    v_peak = np.abs(r["velocity"]).max()
    a_peak = np.abs(r["acceleration"]).max()
    assert v_peak <= 0.6 * (1 + 1e-12)
    assert a_peak <= 2.2 * (1 + 1e-12)
    assert a_peak >= 0.99 * 2.2 or v_peak >= 0.99 * 0.6
    # bench-model.md: about 0.59 m/s and 2.20 m/s^2.
    assert v_peak == pytest.approx(0.59, abs=0.005)
    assert a_peak == pytest.approx(2.20, abs=0.005)


def test_velocity_tight_when_acceleration_generous():
    tr = Trajectory(TrajectoryParams(a_max=10.0, kappa=0.3))
    _, r = _dense(tr)
    v_peak = np.abs(r["velocity"]).max()
    assert 0.99 * 0.6 <= v_peak <= 0.6 * (1 + 1e-12)
    assert np.abs(r["acceleration"]).max() <= 10.0


def test_rest_values_exact(traj):
    (a0, a1, _, _), (b0, b1, _, _) = traj.segments
    p_c = traj.params.p_center
    checks = [(-3.0, -0.125), (0.0, -0.125), (0.5, -0.125), (a0, -0.125),
              (a1, 0.125), (0.5 * (a1 + b0), 0.125), (b0, 0.125),
              (b1, -0.125), (traj.duration, -0.125), (traj.duration + 100.0, -0.125)]
    for t, y in checks:
        s = traj.sample(t)
        assert s.position == y, t
        assert (s.velocity, s.acceleration, s.jerk, s.pressure_p_rate) == (0.0, 0.0, 0.0, 0.0), t
        assert s.pressure_p == p_c, t
        r = traj.sample_array(np.array([t]))
        assert r["position"][0] == y and r["velocity"][0] == 0.0 and r["jerk"][0] == 0.0
        assert r["pressure_p"][0] == p_c and r["pressure_p_rate"][0] == 0.0


def test_position_stays_between_rest_positions(traj):
    _, r = _dense(traj)
    assert r["position"].min() >= -0.125 - 1e-12
    assert r["position"].max() <= 0.125 + 1e-12


def test_before_zero_and_after_duration_hold_rest(traj):
    for t in (-1e6, -1.0, -1e-9):
        s = traj.sample(t)
        assert s.t == t and s.position == traj.params.y_low and s.velocity == 0.0
    end = traj.sample(traj.duration)
    for t in (traj.duration + 1e-9, traj.duration + 10.0, 1e6):
        s = traj.sample(t)
        assert dataclasses.replace(s, t=end.t) == end


def test_midpoint_of_move(traj):
    a0, a1, y0, y1 = traj.segments[0]
    s = traj.sample(0.5 * (a0 + a1))
    assert s.position == pytest.approx(0.5 * (y0 + y1), abs=1e-15)
    assert s.velocity == pytest.approx(35 / 16 * (y1 - y0) / (a1 - a0), rel=1e-12)
    assert s.acceleration == pytest.approx(0.0, abs=1e-12)


# --- derivatives ------------------------------------------------------------------------------

@pytest.mark.parametrize("lower, upper", [
    ("position", "velocity"),
    ("velocity", "acceleration"),
    ("acceleration", "jerk"),
    ("pressure_p", "pressure_p_rate"),
])
def test_derivative_matches_central_difference(traj, lower, upper):
    h = 1e-5
    t = np.linspace(-0.2, traj.duration + 0.2, 20011)
    fd = (traj.sample_array(t + h)[lower] - traj.sample_array(t - h)[lower]) / (2 * h)
    exact = traj.sample_array(t)[upper]
    scale = np.abs(exact).max()
    assert scale > 0
    np.testing.assert_allclose(fd, exact, rtol=0, atol=1e-5 * scale)
    # The scalar path too, at a few instants inside the moves.
    for ti in np.linspace(1.01, 4.8, 23):
        d = (getattr(traj.sample(ti + h), lower) - getattr(traj.sample(ti - h), lower)) / (2 * h)
        assert d == pytest.approx(getattr(traj.sample(ti), upper), abs=1e-5 * scale)


def test_pressure_rate_is_feedforward_derivative(traj):
    """x1_ref = p_c + kappa (M a + b v)/S_P, so its rate is kappa (M j + b a)/S_P."""
    t = np.linspace(0.0, traj.duration, 10001)
    r = traj.sample_array(t)
    k = traj.params.kappa
    feedforward = k * (M_NOM * r["acceleration"] + B * r["velocity"]) / S_P
    np.testing.assert_allclose(r["pressure_p"], traj.params.p_center + feedforward, rtol=1e-12)
    np.testing.assert_allclose(
        r["pressure_p_rate"], k * (M_NOM * r["jerk"] + B * r["acceleration"]) / S_P,
        rtol=1e-12, atol=1e-6)


@pytest.mark.parametrize("dt", [1e-3, 1e-4, 1e-6])
def test_jerk_and_pressure_rate_continuous_at_boundaries(traj, dt):
    D = 0.25
    T = traj.move_duration
    snap_max = 840.0 * D / T**4  # |s''''| <= 840, reached where the jerk leaves zero
    k = traj.params.kappa
    for t0, t1, _, _ in traj.segments:
        for tb in (t0, t1):
            left, right = traj.sample(tb - dt), traj.sample(tb + dt)
            assert abs(right.jerk - left.jerk) <= 2 * snap_max * dt * 1.001
            assert abs(right.acceleration - left.acceleration) <= snap_max * dt**2 * 1.001
            rate_jump = abs(right.pressure_p_rate - left.pressure_p_rate)
            assert rate_jump <= k * (M_NOM * 2 * snap_max * dt + B * snap_max * dt**2) / S_P * 1.001


def test_jerk_nonzero_inside_moves(traj):
    # Guards the continuity test against a trivially zero jerk.
    t0, t1, _, _ = traj.segments[0]
    assert abs(traj.sample(t0 + 0.5 * (t1 - t0)).jerk) > 10.0


# --- scalar vs vectorized ---------------------------------------------------------------------

def test_scalar_and_vector_agree_on_grid(traj):
    t = np.concatenate([np.linspace(-1.0, traj.duration + 1.0, 3001),
                        np.array([s[i] for s in traj.segments for i in (0, 1)])])
    r = traj.sample_array(t)
    for i, ti in enumerate(t):
        s = traj.sample(float(ti))
        for name in FIELDS:
            assert getattr(s, name) == pytest.approx(r[name][i], rel=1e-12, abs=1e-9), (name, ti)


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-10.0, max_value=20.0, allow_nan=False))
def test_scalar_and_vector_agree_random(t):
    traj = Trajectory(TrajectoryParams(cycles=2))
    s = traj.sample(t)
    r = traj.sample_array(np.array([t]))
    for name in FIELDS:
        assert getattr(s, name) == pytest.approx(r[name][0], rel=1e-12, abs=1e-9)


def test_sample_returns_python_floats(traj):
    s = traj.sample(np.float64(1.3))
    assert all(type(getattr(s, name)) is float for name in FIELDS)


def test_sample_array_keeps_shape(traj):
    t = np.linspace(0, 6, 12).reshape(3, 4)
    r = traj.sample_array(t)
    assert set(r) == set(FIELDS)
    assert all(v.shape == (3, 4) for v in r.values())


# --- rest mask --------------------------------------------------------------------------------

def test_rest_mask(traj):
    (a0, a1, _, _), (b0, b1, _, _) = traj.segments
    t = np.array([-1.0, 0.0, a0 - 1e-9, a0 + 1e-9, a1 - 1e-9, a1 + 0.1, a1 + 0.2 + 1e-9,
                  b0 - 1e-9, 0.5 * (b0 + b1), b1 + 0.19, b1 + 0.21, traj.duration, 100.0])
    expected = [True, True, True, False, False, False, True,
                True, False, False, True, True, True]
    assert traj.rest_mask(t).tolist() == expected
    # settle = 0: the whole rest counts.
    assert traj.rest_mask(np.array([a1 + 1e-9, b1 + 1e-9]), settle=0.0).tolist() == [True, True]
    with pytest.raises(ParameterError) as err:
        traj.rest_mask(t, settle=-0.1)
    assert err.value.name == "settle"


def test_rest_mask_agrees_with_zero_motion(traj):
    t, r = _dense(traj)
    mask = traj.rest_mask(t, settle=0.0)
    moving = (r["velocity"] != 0.0) | (r["acceleration"] != 0.0)
    assert not np.any(mask & moving)
    # Measure of the rest set = everything but the moves.
    assert mask.mean() == pytest.approx(1.0 - 2 * traj.move_duration / (t[-1] - t[0]), abs=1e-4)


# --- pressure reference and feasibility -------------------------------------------------------

def test_pressure_reference_band(traj):
    _, r = _dense(traj)
    p = r["pressure_p"]
    assert 1.6e5 <= p.min() and p.max() <= 4.1e5  # the 2-4 bar band, give or take 0.3 bar
    lo, hi = traj.params.pressure_range
    assert lo == pytest.approx(p.min(), rel=1e-6) and hi == pytest.approx(p.max(), rel=1e-6)
    assert lo <= p.min() and p.max() <= hi


def _p_n_reference(traj, masses, coulomb, dt=1e-3):
    """Brute-force p_N from the equation of motion, written independently of the module."""
    t = np.arange(0.0, traj.duration, dt)
    r = traj.sample_array(t)
    v, a, p_p = r["velocity"], r["acceleration"], r["pressure_p"]
    rest = (v == 0.0) & (a == 0.0)
    cases = [coulomb * np.tanh(v / 0.01)]
    cases += [np.where(rest, sgn * coulomb, cases[0]) for sgn in (1.0, -1.0)]
    out = []
    for M in masses:
        for f_f in cases:
            out.append((S_P * p_p - M * a - B * v - f_f - F_EXT) / S_N)
    return np.min(out), np.max(out)


def test_feasibility_for_all_masses(traj):
    masses = np.arange(17.0, 47.0 + 1e-9, 2.0)
    res = pressure_feasibility(traj, masses=masses, coulomb=40.0, f_ext=F_EXT)
    assert res.feasible
    assert 1.5e5 <= res.p_N_min and res.p_N_max <= 6.5e5
    lo, hi = _p_n_reference(traj, masses, 40.0)
    assert res.p_N_min == pytest.approx(lo, abs=100.0)  # grids differ: 1 ms vs 1 ms + boundaries
    assert res.p_N_max == pytest.approx(hi, abs=100.0)
    assert res.worst_mass in (17.0, 47.0)
    assert res.margin == pytest.approx(min(res.p_N_min - 1.5e5, 6.5e5 - res.p_N_max))


def test_feasibility_extreme_masses_bound_the_range(traj):
    """p_N is affine in M: the end masses give the extremes of any mass in between."""
    ends = pressure_feasibility(traj, masses=(17.0, 47.0))
    dense = pressure_feasibility(traj, masses=np.linspace(17.0, 47.0, 31))
    assert dense.p_N_min == pytest.approx(ends.p_N_min, rel=1e-12)
    assert dense.p_N_max == pytest.approx(ends.p_N_max, rel=1e-12)


def test_feasibility_with_table1_friction_inside_physical_band(traj):
    res = pressure_feasibility(traj, masses=(17.0, 47.0), coulomb=1.9 * 40.0,
                               p_low=1e5, p_high=7e5)
    assert res.feasible
    assert res.p_N_min >= 1e5 and res.p_N_max <= 7e5


def test_static_friction_at_rest_is_checked():
    # Slow moves (|v| <= 5 mm/s, so the smooth friction stays below 0.5 F_c): the extremes
    # of p_N come from the static +-F_c case at rest.
    traj = Trajectory(TrajectoryParams(v_max=0.005, a_max=0.001, kappa=0.0))
    res = pressure_feasibility(traj, masses=(32.0,), coulomb=40.0, f_ext=F_EXT, dt=0.01)
    p_c = traj.params.p_center
    assert res.p_N_max == pytest.approx((S_P * p_c + 40.0 - F_EXT) / S_N, rel=1e-9)
    assert res.p_N_min == pytest.approx((S_P * p_c - 40.0 - F_EXT) / S_N, rel=1e-9)


def test_infeasible_designs_are_reported():
    # A constant pressure (no feedforward) cannot carry 47 kg at 2.2 m/s^2.
    res = pressure_feasibility(Trajectory(TrajectoryParams(kappa=0.0)), masses=(17.0, 47.0))
    assert not res.feasible
    assert res.margin < 0 and res.worst_mass == 47.0
    assert res.p_N_min < 1.5e5 or res.p_N_max > 6.5e5


def test_feasibility_validates_arguments(traj):
    with pytest.raises(ParameterError) as err:
        pressure_feasibility(traj, masses=())
    assert err.value.name == "masses"
    with pytest.raises(ParameterError) as err:
        pressure_feasibility(traj, masses=(17.0, -1.0))
    assert err.value.name == "masses"
    with pytest.raises(ParameterError) as err:
        pressure_feasibility(traj, coulomb=-1.0)
    assert err.value.name == "coulomb"
    with pytest.raises(ParameterError) as err:
        pressure_feasibility(traj, p_low=6e5, p_high=2e5)
    assert err.value.name == "p_high"


# --- parameter validation ---------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [
    ("p_center", 7.5e5),
    ("p_center", 0.5e5),
    ("p_center", float("nan")),
    ("kappa", 3.0),
    ("kappa", float("inf")),
    ("y_low", -0.3),
    ("y_high", 0.26),
    ("y_high", -0.125),
    ("v_max", 0.0),
    ("a_max", -2.2),
    ("rest_initial", -1.0),
    ("rest_middle", -0.1),
    ("rest_final", float("nan")),
    ("cycles", 0),
    ("cycles", 1.5),
    ("m_nominal", 0.0),
    ("b_nominal", -1.0),
    ("s_p", 0.0),
])
def test_bad_parameters_raise_naming_the_field(field, value):
    with pytest.raises(ParameterError) as err:
        TrajectoryParams(**{field: value})
    assert err.value.name == field
    assert isinstance(err.value, ValueError)


def test_kappa_limit_is_exact():
    """The range check finds the true extremum: just inside passes, just outside fails."""
    base = Trajectory(TrajectoryParams(kappa=1.0))
    _, r = _dense(base, n=2000001)
    reach = np.abs(r["pressure_p"] - base.params.p_center).max()  # Pa per unit kappa
    p_c = base.params.p_center
    kappa_c = min(p_c - 1e5, 7e5 - p_c) / reach
    TrajectoryParams(kappa=kappa_c * (1 - 1e-4))
    with pytest.raises(ParameterError) as err:
        TrajectoryParams(kappa=kappa_c * (1 + 1e-4))
    assert err.value.name == "kappa"
    # Above 7 bar: a high centre and a large share.
    with pytest.raises(ParameterError) as err:
        TrajectoryParams(p_center=6.0e5, kappa=1.0)
    assert err.value.name == "kappa"
    assert "7e+05" in str(err.value) or "700000" in str(err.value)


def test_params_frozen():
    p = TrajectoryParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.kappa = 0.1


def test_core_module_imports_no_ros():
    tree = ast.parse(pathlib.Path(trajectory_module.__file__).read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    assert names <= {"__future__", "math", "bisect", "dataclasses", "typing", "numpy", "hosm_ros"}
