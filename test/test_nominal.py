"""The nominal affine model (2) against the plant's flow law it was fitted to."""

import numpy as np
import pytest

from hosm_ros.core.nominal import fit_nominal_model
from hosm_ros.core.plant import PlantParams, valve_flow


@pytest.fixture(scope="module")
def model():
    return fit_nominal_model(PlantParams())


def test_fit_error_is_reported_and_small(model):
    assert model.fit.relative_rms < 0.02
    assert model.fit.relative_max < 0.15  # worst near supply pressure, where the law has a sqrt
    assert model.fit.max_error >= model.fit.rms_error > 0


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
