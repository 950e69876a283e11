"""The nominal affine model (2) against the plant's flow law it was fitted to."""

import numpy as np
import pytest

from hosm_ros.core.nominal import fit_nominal_model
from hosm_ros.core.plant import PlantParams, valve_flow


@pytest.fixture(scope="module")
def model():
    return fit_nominal_model(PlantParams())


def test_fit_error_is_small_off_the_fit_grid_and_not_understated(model):
    # The error measured here, at random points between the fit grid's, with the plant's
    # flow law: the model's own report (on its grid, which holds more of the extremes)
    # must not say less.
    params = PlantParams()
    rng = np.random.default_rng(7)
    u = rng.uniform(-params.u_max, params.u_max, 4000)
    p = rng.uniform(params.p_exhaust, params.p_supply, 4000)
    q = np.array([valve_flow(params, ui, pi)[0] for ui, pi in zip(u, p)])
    err = np.array([model.flow(ui, pi) for ui, pi in zip(u, p)]) - q
    full_scale = valve_flow(params, params.u_max, params.p_exhaust)[0]  # supply into an empty chamber
    rms, worst = np.sqrt(np.mean(err**2)) / full_scale, np.max(np.abs(err)) / full_scale
    assert rms < 0.01  # README: 0.45 % RMS of full-scale flow
    assert worst < 0.15  # worst near supply pressure, where the law has a sqrt
    assert model.fit.full_scale == pytest.approx(full_scale, rel=1e-9)
    assert rms <= model.fit.relative_rms and worst <= model.fit.relative_max * 1.05


def test_affine_model_reproduces_the_law_where_it_matters():
    params = PlantParams()
    model = fit_nominal_model(params)
    for p in np.linspace(1.5e5, 6e5, 10):
        for u in (-10.0, -3.0, 0.0, 3.0, 10.0):
            q, _ = valve_flow(params, u, p)
            assert model.flow(u, p) == pytest.approx(q, abs=0.05 * model.fit.full_scale)


def test_shapes_match_the_sister_bench(model):
    # bench-model.md: phi crosses zero near 5 bar, psi(+) falls and psi(-)
    # rises with pressure.
    p = np.linspace(1.2e5, 6.8e5, 50)
    phi = np.array([model.phi(x) for x in p])
    crossing = p[np.argmax(phi < 0)]
    assert 4e5 < crossing < 6.5e5
    pos = np.array([model.psi(x, True) for x in p])
    neg = np.array([model.psi(x, False) for x in p])
    assert pos[0] > pos[-1] and neg[0] < neg[-1]
    assert np.all(pos > 0) and np.all(neg > 0)


def test_model_ignores_table1_multipliers():
    a = fit_nominal_model(PlantParams())
    b = fit_nominal_model(PlantParams(psi_factor=1.15, mass_factor=0.5))
    assert a.phi_coeffs == b.phi_coeffs and a.mass == b.mass == 32.0


def test_fit_is_the_least_squares_fit_of_the_law_point_by_point():
    # fit_nominal_model builds its grid from the orifices' unit-conductance flows (an outer
    # product); a second implementation here fits the same grid from valve_flow called at
    # each of its 48k points, the affine form (2) by the definitions of its docstring.
    from hosm_ros.core.nominal import FIT_PRESSURES, FIT_VOLTAGES, POLY_DEGREE, PRESSURE_SCALE

    params = PlantParams(leak=0.02, critical_ratio=0.4)  # off the defaults: both terms matter
    model = fit_nominal_model(params)
    pressures = np.linspace(params.p_exhaust, params.p_supply, FIT_PRESSURES)
    x = pressures / PRESSURE_SCALE
    u = np.linspace(params.u_max / FIT_VOLTAGES, params.u_max, FIT_VOLTAGES)
    phi = np.array([valve_flow(params, 0.0, p)[0] for p in pressures])
    slopes = []
    for sign in (1.0, -1.0):
        dq = np.array([[valve_flow(params, sign * v, p)[0] for v in u] for p in pressures]) - phi[:, None]
        slopes.append(dq @ (sign * u) / (u @ u))  # least-squares slope through the origin
    for got, want in ((model.phi_coeffs, phi), (model.psi_pos_coeffs, slopes[0]),
                      (model.psi_neg_coeffs, slopes[1])):
        np.testing.assert_allclose(got, np.polyfit(x, want, POLY_DEGREE), rtol=1e-9, atol=0.0)
