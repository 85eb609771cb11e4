"""The estimator protocol: measurements in SI units, the invalid estimate, the registry."""

import inspect
import math

import numpy as np
import pytest
from vehicles import with_observer

from service.errors import ConfigError
from service.estimation.estimator import (
    ESTIMATORS,
    MOTION_INPUTS,
    Estimate,
    Estimator,
    Measurement,
    make_estimator,
)
from service.estimation.inputs import INPUT_MESSAGES
from service.estimation.observer.gains import ObserverGains
from service.vehicle.model import specific_force


@pytest.mark.parametrize("theta", [-0.1, 0.0, 0.05, 0.2])
@pytest.mark.parametrize("ay", [-3.0, 0.0, 2.5])
def test_lateral_acceleration_inverts_the_imu_specific_force(theta, ay):
    """The IMU reads a_y·cos θ + g·sin θ; the measurement gives a_y back to rounding."""
    g = 9.81
    q = np.zeros(8)
    q[7] = theta
    m = Measurement(0.0, q, float(specific_force(ay, theta, g)))
    assert m.lateral_acceleration(g) == pytest.approx(ay, abs=1e-12)


def test_lateral_acceleration_without_a_roll_angle_is_the_raw_reading():
    q = np.zeros(8)
    q[7] = math.nan
    assert Measurement(0.0, q, 1.7).lateral_acceleration(9.81) == 1.7


def test_invalid_estimate_has_no_figures():
    q = np.arange(8.0)
    e = Estimate.invalid(Measurement(2.5, q, 0.0))
    assert e.t == 2.5 and not e.valid
    np.testing.assert_array_equal(e.q, q)
    assert e.q is not q, "a copy, not the caller's array"
    for arr in (e.qd, e.qdd, e.fn, e.ltr_axles, e.u):
        assert np.isnan(arr).all()
    assert math.isnan(e.ltr_vehicle)
    assert e.qd is not e.qdd and e.fn is not e.u, "no shared NaN buffers"


def test_motion_inputs_are_input_messages_but_not_the_speed():
    assert set(MOTION_INPUTS) <= set(INPUT_MESSAGES)
    assert "CCVS1" in INPUT_MESSAGES and "CCVS1" not in MOTION_INPUTS


@pytest.mark.parametrize("kind", sorted(ESTIMATORS))
def test_registry_builds_each_estimator_with_the_protocol(vehicle, kind):
    est = make_estimator(kind, vehicle)
    assert est.name == kind
    assert est.needs <= set(INPUT_MESSAGES)
    for meth in ("reset", "step"):
        want = list(inspect.signature(getattr(Estimator, meth)).parameters)[1:]
        assert list(inspect.signature(getattr(est, meth)).parameters) == want
    e = est.step(Measurement(0.0, np.zeros(8), 0.0, 20.0), 0.01)
    assert isinstance(e, Estimate) and e.t == 0.0
    assert e.fn.shape == (6,) and e.ltr_axles.shape == (3,)


def test_unknown_estimator_names_the_known_ones(vehicle):
    known = r"unknown estimator 'kalman' \(known: smo, kf, ukf, naive\)"
    with pytest.raises(ConfigError, match=known):
        make_estimator("kalman", vehicle)


@pytest.mark.parametrize(
    ("kind", "keys"),
    [("smo", {}), ("kf", {}), ("ukf", {}), ("naive", {})],
    ids=["smo", "kf", "ukf", "naive"],
)
def test_a_gap_costs_a_restart_never_an_integration(vehicle, kind, keys):
    """Issue 18 item 4: a cycle longer than ``[observer] max_gap_s`` restarts every
    estimator and integrates one nominal cycle, never the gap: the estimates after
    gaps of 30 s and 1e6 s are those after a gap just over max_gap_s, bit for bit
    (before: the SMO integrated a 1e6 s gap in 1 ms sub-steps for 406 s, the UKF a 30 s
    one for 0.32 s; the 30 s gap is tried first, so the unfixed code fails quickly)."""
    veh = with_observer(vehicle, **keys)
    max_gap_s = ObserverGains.from_table(veh.sections["observer"], veh.source).max_gap_s
    rng = np.random.default_rng(18)
    cycles = []
    for k in range(120):  # a gentle roll and heave with the sensors' noise
        q = np.full(8, 0.002 * math.sin(0.3 * k)) + rng.normal(0.0, 2e-4, 8)
        q[7] = 0.01 * math.sin(0.2 * k)
        cycles.append(Measurement(0.01 * k, q, 0.5 * math.sin(0.2 * k), speed=20.0))

    def run(gap_s: float) -> list[Estimate]:
        est = make_estimator(kind, veh)
        return [est.step(m, gap_s if k == 60 else 0.01) for k, m in enumerate(cycles)]

    reference = run(max_gap_s * 1.01)
    assert reference[59].valid or kind == "ukf"  # the UKF's own σ test may still wait
    for gap_s in (30.0, 1e6):
        got = run(gap_s)
        for a, b in zip(reference[60:], got[60:], strict=True):
            np.testing.assert_array_equal(a.q, b.q)
            np.testing.assert_array_equal(a.fn, b.fn)
            assert a.valid == b.valid
