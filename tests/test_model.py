"""The model's equations: fast kernel against the MODEL.md reference, equilibrium, LTR."""

import numpy as np
import pytest

from service.vehicle.model import (
    FC,
    GEO,
    MU,
    S,
    Y,
    accelerations,
    accelerations_reference,
    jacobian,
    ltr,
    mass_matrix,
    model_arrays,
    wheel_positions,
)
from sim.plant import plant_arrays


def random_states(rng, n):
    for _ in range(n):
        q = np.concatenate([rng.normal(0, 0.03, 6), rng.normal(0, 0.03, 1), rng.normal(0, 0.1, 1)])
        qd = rng.normal(0, 0.3, 8)
        u = rng.normal(0, 0.02, 6)
        ud = rng.normal(0, 0.3, 6)
        yield q, qd, u, ud, rng.normal(0, 3.0)


@pytest.mark.parametrize("plant", [False, True])
def test_fast_kernel_matches_reference(vehicle, plant):
    m = plant_arrays(vehicle) if plant else model_arrays(vehicle)
    rng = np.random.default_rng(1)
    lifted_seen = 0
    for q, qd, u, ud, ay in random_states(rng, 300):
        fast, fn_fast = accelerations(q, qd, u, ud, ay, m)
        ref, fn_ref = accelerations_reference(q, qd, u, ud, ay, m)
        np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
        np.testing.assert_allclose(fn_fast, fn_ref, rtol=1e-12)
        lifted_seen += int((fn_fast == 0).any())
    assert lifted_seen > 10, "the random states must exercise lift-off too"


def test_static_equilibrium(vehicle):
    m = plant_arrays(vehicle)
    z8, z6 = np.zeros(8), np.zeros(6)
    qdd, fn = accelerations(z8, z8, z6, z6, 0.0, m)
    assert np.abs(qdd).max() < 1e-12
    np.testing.assert_allclose(fn, m.wheel[:, FC])
    assert fn.sum() == pytest.approx(vehicle.total_mass_kg * vehicle.g, rel=1e-12)


def test_vertical_momentum_balance(vehicle):
    """Summing the rows: Ms·z̈ + Σ mu_i·z̈_w,i = Σ ΔFt_i (the suspension is internal)."""
    m = model_arrays(vehicle)
    rng = np.random.default_rng(2)
    for q, qd, u, ud, ay in random_states(rng, 20):
        qdd, fn = accelerations_reference(q, qd, u, ud, ay, m)
        th, thd = q[7], qd[7]
        zw_dd = jacobian(th, m) @ qdd - m.wheel[:, Y] * np.sin(th) * thd**2
        # vertical balance of the whole vehicle: Ms·z̈ + Σ mu·z̈_w = Σ ΔFt
        geo_free = fn - m.wheel[:, FC] - m.wheel[:, S] * m.wheel[:, GEO] * ay
        total = vehicle.Ms * qdd[6] + (m.wheel[:, MU] * zw_dd).sum()
        assert total == pytest.approx(geo_free.sum(), rel=1e-9, abs=1e-6)


def test_mass_matrix_symmetric_positive_definite(vehicle):
    m = model_arrays(vehicle)
    for th in (-0.3, 0.0, 0.2):
        mm = mass_matrix(th, m)
        np.testing.assert_allclose(mm, mm.T, atol=1e-9)
        assert np.linalg.eigvalsh(mm).min() > 0


def test_ltr_sign_and_airborne():
    fn = np.array([10.0, 30.0, 20.0, 20.0, 0.0, 40.0])
    axles, veh = ltr(fn)
    np.testing.assert_allclose(axles, [0.5, 0.0, 1.0])
    assert veh == pytest.approx((20 + 0 + 40) / 120)
    axles, veh = ltr(np.array([0.0, 0.0, 1.0, 1.0, 1.0, 3.0]))
    assert np.isnan(axles[0]) and axles[2] == pytest.approx(0.5)


def test_wheel_positions_follow_roll_sign(vehicle):
    """θ > 0 lowers the right side (ISO 8855)."""
    m = model_arrays(vehicle)
    q = np.zeros(8)
    q[7] = 0.05
    zw = wheel_positions(q, m)
    assert (zw[0::2] > 0).all() and (zw[1::2] < 0).all()
