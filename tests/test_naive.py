"""The naive estimate (static load minus suspension force) against its own physics."""

from __future__ import annotations

import dataclasses
import inspect
import math
from typing import Protocol, runtime_checkable

import numpy as np
import pytest

from service.errors import EstimationError
from service.estimation.estimator import Estimator, Measurement, make_estimator
from service.estimation.naive import DEFAULT_TAU_S, NaiveEstimator
from service.vehicle.model import (
    ARB,
    CS_BOUND,
    GEO,
    KS,
    MU,
    PARTNER,
    S,
    Y,
    ltr,
    ltr_into,
    model_arrays,
)
from sim.sensed import EstimationData, run_estimator, simulate, stack
from sim.sensors import SensorSpec

DT = 0.01


@runtime_checkable
class RuntimeEstimator(Estimator, Protocol):
    """The service's protocol, checkable with isinstance (members present)."""


@pytest.fixture(scope="module")
def rough() -> EstimationData:
    return simulate("straight-iso-c", seed=1, duration_s=20.0)


def wheel_inertial_force(d: EstimationData) -> np.ndarray:
    """mu_i·z̈_w,i of the truth [N] (n, 6), z̈_w = z̈ + y·cos θ·θ̈ − y·sin θ·θ̇² − q̈_i."""
    w = model_arrays(d.nominal).wheel
    c = d.truth
    th, thd, thdd = c.q[:, 7:8], c.qd[:, 7:8], c.qdd[:, 7:8]
    zw_dd = (
        c.qdd[:, 6:7] + w[:, Y] * np.cos(th) * thdd - w[:, Y] * np.sin(th) * thd**2 - c.qdd[:, :6]
    )
    return w[:, MU] * zw_dd


def test_exact_at_static_equilibrium(vehicle):
    est = NaiveEstimator(vehicle)
    fc = model_arrays(vehicle).fc
    out = stack([est.step(Measurement(k * DT, np.zeros(8), 0.0, 20.0), DT) for k in range(20)])
    np.testing.assert_array_equal(out.fn, np.broadcast_to(fc, out.fn.shape))
    np.testing.assert_array_equal(out.ltr_axles, 0.0)
    assert np.all(out.ltr_vehicle == 0.0)
    assert np.all(np.isnan(out.u)) and np.all(np.isnan(out.qdd))
    warm = est.warmup(DT)
    assert not out.valid[:warm].any() and out.valid[warm:].all()


def test_matches_the_formula(vehicle):
    """Against MODEL.md §5 without the inertial term, written out with numpy: the
    filtered difference q̇_k = a·q̇_k−1 + (1 − a)·Δq/dt and F̂n = Fc + s·ΔFgeo − F̂s."""
    rng = np.random.default_rng(5)
    m = model_arrays(vehicle)
    w = m.wheel
    n = 200
    q = np.cumsum(rng.normal(0, 1e-3, (n, 8)), axis=0)
    ay_meas = rng.normal(0, 1.0, n)
    est = NaiveEstimator(vehicle)
    got = stack([est.step(Measurement(k * DT, q[k], ay_meas[k]), DT) for k in range(n)])
    a = math.exp(-DT / DEFAULT_TAU_S)
    qd = np.zeros(8)
    part = w[:, PARTNER].astype(int)
    for k in range(n):
        if k:
            qd = a * qd + (1 - a) * (q[k] - q[k - 1]) / DT
        ay = (ay_meas[k] - vehicle.g * math.sin(q[k, 7])) / math.cos(q[k, 7])
        qw = q[k, :6]
        fs = w[:, KS] * qw + w[:, CS_BOUND] * qd[:6] + w[:, ARB] * (qw - qw[part])
        fn = np.maximum(0.0, m.fc + w[:, S] * w[:, GEO] * ay - fs)
        np.testing.assert_allclose(got.qd[k], qd, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got.fn[k], fn, rtol=1e-12)
    axles, veh = ltr(got.fn)
    np.testing.assert_allclose(got.ltr_axles, axles, rtol=1e-12)
    np.testing.assert_allclose(got.ltr_vehicle, veh, rtol=1e-12)


def test_compiled_ltr_matches_the_model(vehicle):
    rng = np.random.default_rng(9)
    cases = [rng.uniform(0, 1e5, 6) for _ in range(20)]
    cases += [np.array([0.0, 0.0, 5e4, 6e4, 1e5, 0.0]), np.zeros(6)]
    for fn in cases:
        out = np.empty(3)
        veh = ltr_into(fn, out)
        axles, veh_ref = ltr(fn)
        np.testing.assert_allclose(out, axles, rtol=1e-15)
        assert (math.isnan(veh) and math.isnan(veh_ref)) or veh == pytest.approx(veh_ref, rel=1e-15)


def test_quasi_static_in_a_steady_turn(vehicle):
    """ISO 14792 circle at 0.2 g: after the ramp the naive LTR is within 3 % of truth
    (only the plant's progressive springs and the sensor biases separate them: a 0.3 mm
    level bias per sensor is worth ~1.5 % of the drive axle's LTR through ks and Karb)."""
    d = simulate("steady-turn", seed=1, duration_s=20.0)
    s = run_estimator(NaiveEstimator(vehicle), d)
    keep = d.truth.t >= 8.0
    axles, veh = ltr(d.truth.fn[keep])
    assert veh.mean() > 0.4  # a real load transfer, right wheels loaded
    assert s.ltr_vehicle[keep].mean() == pytest.approx(veh.mean(), rel=0.03)
    np.testing.assert_allclose(s.ltr_axles[keep].mean(axis=0), axles.mean(axis=0), rtol=0.03)


def test_rough_road_error_is_the_unsprung_inertial_force(rough, vehicle):
    """F̂n − Fn = −mu·z̈_w + (Fs − F̂s): on a class C road the first term dominates. The
    error is strongly anti-correlated with the truth's mu·z̈_w and of its size; what
    is left (damper asymmetry of the plant, q̇ from noisy differences) is much smaller."""
    s = run_estimator(NaiveEstimator(vehicle), rough)
    keep = rough.truth.t >= 1.0
    err = (s.fn - rough.truth.fn)[keep]
    inertial = wheel_inertial_force(rough)[keep]
    rms = np.sqrt(np.mean(err**2, axis=0))
    rms_inertial = np.sqrt(np.mean(inertial**2, axis=0))
    assert np.all(rms_inertial > 0.05 * rough.fc)  # a rough road indeed
    assert np.all((0.8 * rms_inertial < rms) & (rms < 1.5 * rms_inertial)), (rms, rms_inertial)
    for i in range(6):
        assert np.corrcoef(err[:, i], -inertial[:, i])[0, 1] > 0.95
    residual = np.sqrt(np.mean((err + inertial) ** 2, axis=0))
    assert np.all(residual < 0.5 * rms_inertial)


def test_missing_entries_hold_and_are_reported(rough, vehicle):
    meas = [dataclasses.replace(m, q=m.q.copy()) for m in rough.measurements[:200]]
    for k in range(50, 60):
        meas[k].q[2] = np.nan
    meas[100].q[:] = np.nan
    est = NaiveEstimator(vehicle)
    out = stack([est.step(m, DT) for m in meas])
    has_nan = np.array([np.isnan(m.q).any() for m in meas])
    fresh = np.array([m.fresh for m in meas])
    assert np.all(np.isfinite(out.fn))
    warm = est.warmup(DT)
    np.testing.assert_array_equal(out.valid[warm:], fresh[warm:])  # predicted through
    assert has_nan.sum() >= 11  # the holes were there, and stayed valid
    np.testing.assert_array_equal(out.q[50:60, 2], out.q[49, 2])  # held
    assert est.missing == sum(int(np.isnan(m.q).sum()) for m in meas) >= 18


def test_satisfies_the_estimator_protocol(vehicle):
    est = make_estimator("naive", vehicle)
    assert isinstance(est, NaiveEstimator) and isinstance(est, RuntimeEstimator)
    assert est.name == "naive"
    for meth in ("reset", "step"):
        want = list(inspect.signature(getattr(Estimator, meth)).parameters)[1:]
        assert list(inspect.signature(getattr(est, meth)).parameters) == want
    with pytest.raises(EstimationError, match="x0"):
        est.reset(np.zeros(5))
    with pytest.raises(EstimationError, match="tau_s"):
        NaiveEstimator(vehicle, tau_s=-1.0)


def test_reset_to_a_known_state_differences_at_once(vehicle):
    est = NaiveEstimator(vehicle)
    x0 = np.zeros(16)
    x0[:6] = 0.01
    est.reset(x0)
    e = est.step(Measurement(0.0, np.r_[np.full(6, 0.011), 0.0, 0.0], 0.0), DT)
    a = math.exp(-DT / DEFAULT_TAU_S)
    np.testing.assert_allclose(e.qd[:6], (1 - a) * 0.001 / DT)


def test_estimation_data_converts_the_sensor_units(rough):
    """The shared helper, through the bus: with perfect sensors the measurement is the
    plant's q in SI (mm → m, deg → rad) to half a DBC step, the specific force
    a_y·cos θ + g·sin θ and the speed (CCVS1 held between its 100 ms frames); fresh
    once the parser has seen three good frames of every input; with the default
    sensors each cycle is read at t_k + latency, and a dropped frame keeps its
    message's last values (never NaN, never made up)."""
    clean = simulate("straight-iso-c", seed=1, duration_s=2.0, spec=SensorSpec.noiseless())
    c = clean.truth
    q = np.array([m.q for m in clean.measurements])
    steps = np.array([0.05e-3] * 6 + [0.1e-3, math.radians(0.001)])  # DBC resolutions
    assert np.all(np.abs(q - c.q)[1:] <= steps / 2 + 1e-12)
    ay = np.array([m.ay_meas for m in clean.measurements])
    g = clean.nominal.g
    np.testing.assert_allclose(
        ay, c.ay * np.cos(c.q[:, 7]) + g * np.sin(c.q[:, 7]), atol=0.5 / 2048 + 1e-12
    )
    # CCVS1 sorts after the four 10 ms frames of its instant: it reaches the cycle after
    speed = np.array([m.speed for m in clean.measurements])
    np.testing.assert_allclose(speed[1:], c.speed[:-1], atol=0.5 / 256 / 3.6 + 1e-12)
    fresh = np.array([m.fresh for m in clean.measurements])
    assert fresh[30:].all() and not fresh[0], "fresh after the parser's recovery frames"
    pairs = list(rough.pairs())
    assert len(pairs) == len(rough.truth.t)
    m, truth = pairs[10]
    assert m.t == pytest.approx(truth.t + SensorSpec().latency_s)
    assert not any(np.isnan(mm.q).any() for mm in rough.measurements[30:])
    err = np.array([mm.q for mm in rough.measurements]) - rough.truth.q
    spec = SensorSpec()
    np.testing.assert_allclose(np.nanstd(err[:, :6], axis=0), spec.level_noise_mm * 1e-3, rtol=0.1)
    np.testing.assert_allclose(np.nanstd(err[:, 6]), spec.heave_noise_mm * 1e-3, rtol=0.1)
    np.testing.assert_allclose(np.nanstd(err[:, 7]), math.radians(spec.roll_noise_deg), rtol=0.1)
