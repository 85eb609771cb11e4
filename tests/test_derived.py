"""Derived figures against their closed forms (MODEL.md §4)."""

import dataclasses
import math

import numpy as np
import pytest

from service.vehicle.derived import (
    derived_figures,
    modes,
    quasi_static,
    roll_stiffness,
    stiffness_matrix,
)
from service.vehicle.model import ARB, ITH, IZ, KS, KT, Y, mass_matrix, model_arrays


def test_stiffness_matrix_has_the_analytic_diagonal(vehicle):
    """K = −∂Q/∂q at rest: a wheel row ks + Karb/T² + kt, heave Σ kt, roll
    Σ kt·y² − Ms·g·h_r (the gravity moment destabilises)."""
    k = stiffness_matrix(vehicle)
    w = model_arrays(vehicle).wheel
    np.testing.assert_allclose(np.diag(k)[:6], w[:, KS] + w[:, ARB] + w[:, KT], rtol=1e-6)
    assert k[IZ, IZ] == pytest.approx(w[:, KT].sum(), rel=1e-6)
    roll = (w[:, KT] * w[:, Y] ** 2).sum() - vehicle.Ms * vehicle.g * vehicle.h_r
    assert k[ITH, ITH] == pytest.approx(roll, rel=1e-6)
    np.testing.assert_allclose(k, k.T, atol=1e-6 * np.abs(k).max())


def test_modes_solve_the_generalised_eigenproblem(vehicle):
    freq, vec = modes(vehicle)
    k, m = stiffness_matrix(vehicle), mass_matrix(0.0, model_arrays(vehicle))
    assert (np.diff(freq) >= 0).all() and freq[0] > 0, "stable: every mode oscillates"
    for j in range(len(freq)):
        lam = (2 * math.pi * freq[j]) ** 2
        np.testing.assert_allclose(k @ vec[:, j], lam * m @ vec[:, j], atol=1e-6 * lam)


def test_roll_stiffness_is_springs_in_series_with_tyres(vehicle):
    a = vehicle.axles[0]
    k_s = a.ks * a.track_m**2 / 2 + a.karb
    k_t = a.kt * a.track_m**2 / 2
    assert roll_stiffness(vehicle)[0] == pytest.approx(1 / (1 / k_s + 1 / k_t), rel=1e-12)
    stiff = dataclasses.replace(a, kt=1e12)  # rigid tyres: the suspension alone
    v = dataclasses.replace(vehicle, axles=(stiff, *vehicle.axles[1:]))
    assert roll_stiffness(v)[0] == pytest.approx(k_s, rel=1e-6)


def test_quasi_static_roll_is_linear_and_matches_its_formula(vehicle):
    theta1, ltr1 = quasi_static(vehicle, 1.0)
    theta3, ltr3 = quasi_static(vehicle, 3.0)
    assert theta3 == pytest.approx(3 * theta1, rel=1e-12)
    np.testing.assert_allclose(ltr3, 3 * ltr1, rtol=1e-12)
    den = roll_stiffness(vehicle).sum() - vehicle.Ms * vehicle.g * vehicle.h_r
    assert theta1 == pytest.approx(vehicle.Ms * vehicle.h_r / den, rel=1e-12)
    assert theta1 > 0 and (ltr1 > 0).all(), "a left turn rolls right, loads the right wheels"


def test_figures_are_consistent_with_each_other(vehicle):
    d = derived_figures(vehicle)
    theta_g, ltr_g = quasi_static(vehicle, vehicle.g)
    assert d["roll_gain_deg_per_g"] == pytest.approx(math.degrees(theta_g))
    # at the SRT the critical axle's |LTR| is exactly 1 (LTR is linear in a_y)
    _, at_srt = quasi_static(vehicle, d["srt_g"] * vehicle.g)
    assert np.abs(at_srt).max() == pytest.approx(1.0, rel=1e-12)
    names = [a.name for a in vehicle.axles]
    assert d["srt_critical_axle"] == names[int(np.argmax(np.abs(ltr_g)))]
    assert sum(d["static_wheel_load_n"]) == pytest.approx(vehicle.total_mass_kg * vehicle.g)
    assert d["bounce_hz"] in d["modes_hz"] and all(h in d["modes_hz"] for h in d["hop_hz"])
