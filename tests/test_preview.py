"""The wheelbase preview of the road-state Kalman filter: the Riccati solver against
scipy's, the distance ring against numpy's interpolation, what happens without a
speed or at standstill, and the accuracy it buys the rear groups against the truth."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg

from service.estimation.inputs import SPEED_INPUT
from service.estimation.observer.cycle import RoadStateKalmanFilter
from service.estimation.observer.design import (
    _design_model,
    filter_riccati,
    kf_design,
    preview_design,
    road_inputs,
)
from service.estimation.observer.gains import ObserverGains
from service.estimation.observer.layout import N_KF
from service.estimation.preview import (
    PV_COUNT,
    PV_LAG,
    PV_RING,
    PV_S,
    PV_SPACING_M,
    preview_advance,
    preview_lookup,
    preview_smooth,
    preview_state,
)
from service.vehicle.model import model_arrays
from sim.sensed import fn_nrmse, run_estimator, simulate

KF = ObserverGains()
NO_PREVIEW = replace(KF, preview=False)
X_M = np.repeat([0.0, 3.8, 11.0], 2)


def test_the_riccati_solver_equals_scipys(vehicle):
    """On the 30-state design (which scipy's QZ solver handles) the doubling algorithm
    gives scipy's covariance, on the smoothest and the roughest design road."""
    m = model_arrays(vehicle)
    for road in road_inputs(KF)[[0, -1]]:
        phi, q, c, r = _design_model(m, KF, float(road), 0.01)
        want = scipy.linalg.solve_discrete_are(phi.T, c.T, q, r)
        got = filter_riccati(phi, c, q, r)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9 * np.abs(want).max())


def test_the_preview_design_trusts_the_smoothed_steer_road(vehicle):
    """The smoothed steer road (PV_LAG cycles late) is known better than the filtered
    one, so the preview's σ is below the filter's own road uncertainty; a noisier
    track difference gives the preview less weight."""
    m = model_arrays(vehicle)
    road = float(road_inputs(KF)[5])
    k_lag, k_pv, sigma_p = preview_design(m, KF, road)
    assert k_lag.shape == (2 * PV_LAG, 8) and k_pv.shape == (N_KF + 4, 12)
    phi, q, c, r = _design_model(m, KF, road, 0.01)
    p = filter_riccati(phi, c, q, r)
    k, _ = kf_design(m, KF, road)
    post = p - k @ (c @ p @ c.T + r) @ k.T
    filtered = np.sqrt(post[16, 16])  # the steer road's filtered σ
    assert sigma_p < 0.6 * filtered
    _, loose, sigma_loose = preview_design(m, replace(KF, preview_track_m=5e-3), road)
    assert sigma_loose > sigma_p
    assert np.abs(loose[18:22, 8:]).max() < np.abs(k_pv[18:22, 8:]).max()


def _fill(pv: np.ndarray, speeds: np.ndarray, road: np.ndarray, load: float = 1.0) -> None:
    """Drive the store over cycles of 10 ms at these speeds with this steer road (n, 2)
    and the steer wheels at this share of their static load."""
    fn = np.full(6, load)
    for v, u in zip(speeds, road, strict=True):
        preview_advance(pv, np.r_[u, np.zeros(4)], v, 0.01)
        preview_smooth(pv, np.zeros((2 * PV_LAG, 8)), np.zeros(8), True, fn, np.ones(6))


def test_the_ring_gives_the_steer_road_at_the_rear_axles_distance():
    """The stored entries are the steer road PV_LAG cycles back with their distance;
    the lookup is numpy's linear interpolation of them at s − x_m, per side."""
    rng = np.random.default_rng(3)
    n = 400
    speeds = rng.uniform(15.0, 25.0, n)
    road = rng.normal(0, 0.01, (n, 2))
    pv = preview_state()
    _fill(pv, speeds, road)
    s = np.r_[0.0, np.cumsum(speeds * 0.01)]  # distance at the start of each cycle
    yp = np.empty(4)
    assert preview_lookup(pv, X_M, yp)
    for r, (axle_x, side) in enumerate([(3.8, 0), (3.8, 1), (11.0, 0), (11.0, 1)]):
        want = np.interp(pv[PV_S] - axle_x, s[:n], road[:, side])
        assert yp[r] == pytest.approx(want, abs=1e-15)


def test_no_preview_before_the_rear_axles_reach_stored_road_or_without_speed():
    pv = preview_state()
    yp = np.empty(4)
    _fill(pv, np.full(40, 20.0), np.zeros((40, 2)))  # 8 m: the trailer is not there yet
    assert not preview_lookup(pv, X_M, yp) and np.isnan(yp).all()
    _fill(pv, np.full(40, 20.0), np.zeros((40, 2)))
    assert preview_lookup(pv, X_M, yp)
    _fill(pv, np.array([np.nan]), np.zeros((1, 2)))  # distances unknown: start over
    assert pv[PV_COUNT] == 0 and not preview_lookup(pv, X_M, yp)
    _fill(pv, np.full(100, 20.0), np.zeros((100, 2)))
    assert preview_lookup(pv, X_M, yp)
    _fill(pv, np.full(5, 0.5), np.zeros((5, 2)))  # crawling: the distance drifts
    assert not preview_lookup(pv, X_M, yp)


def test_no_preview_of_the_road_under_a_lifted_steer_wheel():
    """A steer wheel below a tenth of its static load does not see the road: the rear
    axles get no preview where it was (and again once they are past it)."""
    pv = preview_state()
    yp = np.empty(4)
    _fill(pv, np.full(60, 20.0), np.zeros((60, 2)))
    _fill(pv, np.full(5, 20.0), np.zeros((5, 2)), load=0.05)  # 1 m lifted
    _fill(pv, np.full(17, 20.0), np.zeros((17, 2)))  # the drive axle over that metre
    assert not preview_lookup(pv, X_M, yp) and np.isnan(yp).all()
    _fill(pv, np.full(60, 20.0), np.zeros((60, 2)))  # both axles past it
    assert preview_lookup(pv, X_M, yp)


def test_standstill_keeps_the_ring():
    """At standstill nothing is stored (no entry closer than PV_SPACING_M), so the road
    behind the vehicle survives a stop of any length."""
    pv = preview_state()
    _fill(pv, np.full(100, 20.0), np.zeros((100, 2)))
    _fill(pv, np.zeros(PV_LAG), np.zeros((PV_LAG, 2)))  # the lag drains into the ring
    count = pv[PV_COUNT]
    _fill(pv, np.zeros(5000), np.zeros((5000, 2)))
    assert pv[PV_COUNT] == count < PV_RING
    assert PV_SPACING_M * PV_RING > 11.0 * 4  # the ring covers the longest axle offset


@pytest.mark.parametrize("how", ["no speed", "stale CCVS1"])
def test_without_a_speed_the_observer_is_the_one_without_preview(vehicle, how):
    """No speed signal, or one the parser holds from a CCVS1 that timed out: bit for
    bit the estimate of preview = false (and the preview does work on this drive)."""
    data = simulate("pothole", seed=1, duration_s=6.0)
    stale = tuple(k != SPEED_INPUT for k in range(5))
    if how == "no speed":
        ms = [replace(m, speed=float("nan")) for m in data.measurements]
    else:
        ms = [replace(m, inputs_fresh=stale) for m in data.measurements]
    off = run_estimator(RoadStateKalmanFilter(vehicle, NO_PREVIEW), data)
    with_speed = run_estimator(RoadStateKalmanFilter(vehicle, KF), data)
    assert not np.array_equal(with_speed.fn, off.fn)
    data = replace(data, measurements=ms)
    off = run_estimator(RoadStateKalmanFilter(vehicle, NO_PREVIEW), data)
    on = run_estimator(RoadStateKalmanFilter(vehicle, KF), data)
    np.testing.assert_array_equal(on.fn, off.fn)


@pytest.mark.parametrize(("name", "ratio"), [("straight-iso-c", 0.6), ("pothole", 0.75)])
def test_the_preview_lowers_the_rear_groups_error(vehicle, name, ratio):
    """Seed 1, CAN.md noise, against the plant's wheel loads: the preview cuts the drive
    and trailer groups' Fn NRMSE (measured: straight-iso-c drive 9.3 → 4.8 %, trailer
    7.2 → 3.5 %; pothole 5.0 → 3.4 %, 3.9 → 2.3 %) and leaves the steer axle's as it
    was."""
    data = simulate(name, seed=1)
    off = fn_nrmse(run_estimator(RoadStateKalmanFilter(vehicle, NO_PREVIEW), data), data)
    on = fn_nrmse(run_estimator(RoadStateKalmanFilter(vehicle, KF), data), data)
    assert (on[2:] < ratio * off[2:]).all(), (on, off)
    np.testing.assert_allclose(on[:2], off[:2], rtol=0.01)
