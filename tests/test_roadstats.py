"""RoadStats against the offline IRI (service.road.iri) and the analytic DLC of a sinusoid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.errors import ConfigError
from service.estimation.estimator import Estimate, Measurement
from service.road.iri import iri, rectified_slope
from service.road.roadstats import RoadStats, road_stress_factor
from sim.road import iso8608_road

DT = 0.01
FN0 = np.array([30e3, 30e3, 50e3, 50e3, 40e3, 40e3])


def estimate(u: np.ndarray, fn: np.ndarray = FN0, valid: bool = True) -> Estimate:
    z8 = np.zeros(8)
    return Estimate(0.0, z8, z8, z8, fn, np.zeros(3), 0.0, u, valid)


def drive(road_class: str = "C", length_m: float = 1_100.0, seed: int = 4):
    """Cycles over an ISO 8608 road at 15..25 m/s: (speeds [m/s], distances [m], u (n, 6) [m])."""
    road = iso8608_road(road_class, length_m + 50.0, seed=seed)
    n = int(length_m / 20.0 / DT)
    t = np.arange(n) * DT
    v = 20.0 + 5.0 * np.sin(2 * np.pi * t / 17.0)
    s = np.cumsum(v * DT)  # the distance RoadStats integrates (v·dt per cycle)
    h = road.elevation(s)  # (2, n): left, right
    u = np.tile(h.T, (1, 3))  # MODEL.md wheel order: L, R per axle; every axle on the same track
    return road, v, s, u


def test_iri_equals_the_offline_recursion_on_the_same_profile() -> None:
    _, v, s, u = drive()
    stats = RoadStats(window_m=2_000.0)
    for k in range(v.size):
        stats.update(estimate(u[k]), float(v[k]), DT)
    # the profile RoadStats saw: linear interpolation of the cycles on the 0.25 m grid,
    # from the first grid point after the first cycle (before it, no previous sample)
    grid = np.arange(0.25, s[-1] + 1e-9, 0.25)
    grid = grid[grid > s[0]]
    profile = np.vstack([np.interp(grid, s, u[:, i]) for i in (0, 1)])
    rs = rectified_slope(profile, 0.25)
    steps = grid.size - 44  # the recursion runs 11 m (44 samples) behind
    assert 2_000 < steps < 8_000  # more than half the window, not wrapped yet
    expected = 1000.0 * rs[:, :steps].mean(axis=1)
    np.testing.assert_allclose(stats.iri_tracks, expected, rtol=1e-9)
    np.testing.assert_allclose(stats.iri_per_wheel, np.tile(expected, 3), rtol=1e-9)
    assert stats.iri_m_per_km == pytest.approx(expected.mean(), rel=1e-9)


@pytest.mark.parametrize(("road_class", "seed"), [("B", 1), ("C", 2), ("D", 3)])
def test_iri_matches_the_true_profile(road_class: str, seed: int) -> None:
    """Over 1 km of 10 ms samples against iri() of the true road at 0.05 m."""
    road, v, s, u = drive(road_class, 1_100.0, seed)
    stats = RoadStats(window_m=1_000.0)
    for k in range(v.size):
        stats.update(estimate(u[k]), float(v[k]), DT)
    end = s[-1] - 11.0  # the window ends 11 m back
    x = np.arange(end - 1_000.0 - 11.0, end + 1e-9, 0.05)
    reference = np.asarray(iri(road.elevation(x), 0.05))
    np.testing.assert_allclose(stats.iri_tracks, reference, rtol=0.05)


def test_sliding_window_and_nan_until_enough_distance() -> None:
    road, v, s, u = drive("C", 700.0)
    stats = RoadStats(window_m=100.0)
    values = []
    for k in range(v.size):
        stats.update(estimate(u[k]), float(v[k]), DT)
        values.append(stats.iri_m_per_km)
    values_a = np.array(values)
    first = int(np.argmax(np.isfinite(values_a)))
    assert s[first] == pytest.approx(11.0 + 50.0, abs=1.0)  # 11 m lag + half of 100 m
    assert np.isfinite(values_a[first:]).all()
    # the figure follows the road: the last 100 m, not everything since the start
    x = np.arange(s[-1] - 111.0, s[-1] - 11.0, 0.05)
    last_100_m = float(np.mean(iri(road.elevation(x), 0.05)))
    assert stats.iri_m_per_km == pytest.approx(last_100_m, rel=0.1)


def test_gaps_hold_the_figures() -> None:
    _, v, _, u = drive("C", 400.0)
    stats = RoadStats(window_m=100.0, dlc_window_s=5.0)
    rng = np.random.default_rng(0)
    for k in range(v.size):
        fn = FN0 * (1 + 0.1 * rng.standard_normal(6))
        stats.update(estimate(u[k], fn), float(v[k]), DT)
    held = (stats.iri_m_per_km, stats.dlc, stats.distance_m)
    assert all(math.isfinite(x) for x in held)
    for _ in range(500):  # CCVS1 missing: no distance, nothing added, even with wild inputs
        stats.update(estimate(np.full(6, 5.0), FN0 * 3), math.nan, DT)
    assert (stats.iri_m_per_km, stats.dlc, stats.distance_m) == held
    m = Measurement(t=0.0, q=np.zeros(8), ay_meas=0.0)
    for _ in range(100):  # an invalid estimate while moving: no samples, distance goes on
        stats.update(Estimate.invalid(m), 20.0, DT)
    assert stats.distance_m == pytest.approx(held[2] + 20.0)
    assert stats.dlc == held[1]
    assert stats.iri_m_per_km == pytest.approx(held[0], rel=0.5)  # 20 of 100 m missing
    for _ in range(300):  # 60 m more without a profile: too little left in the window
        stats.update(Estimate.invalid(m), 20.0, DT)
    assert math.isnan(stats.iri_m_per_km)


def test_dlc_of_a_sinusoidal_load() -> None:
    stats = RoadStats(dlc_window_s=10.0)
    amplitude = np.array([1.5e3, 3e3, 2e3, 4e3, 8e3, 1e3])
    t = np.arange(2_500) * DT
    for k, tk in enumerate(t):
        fn = FN0 + amplitude * np.sin(2 * np.pi * 1.3 * tk + 0.4)
        stats.update(estimate(np.zeros(6), fn), 20.0, DT)
        if k == 998:
            assert math.isnan(stats.dlc)  # 999 samples: the 10 s window is not full yet
    # 10 s at 1.3 Hz is 13 whole periods: σ = A/√2 exactly
    expected = amplitude / math.sqrt(2) / FN0
    np.testing.assert_allclose(stats.dlc_per_wheel, expected, rtol=1e-9)
    assert stats.dlc == pytest.approx(expected.max(), rel=1e-9)  # trailer left: 0.141
    phi = 1 + 6 * expected**2 + 3 * expected**4
    np.testing.assert_allclose(stats.road_stress_factor_per_wheel, phi, rtol=1e-9)
    assert stats.road_stress_factor == pytest.approx(phi.max(), rel=1e-9)
    assert road_stress_factor(0.0) == 1.0
    # standing still: load samples do not count, the figure is held
    before = stats.dlc
    for _ in range(200):
        stats.update(estimate(np.zeros(6), FN0 * 2), 0.0, DT)
    assert stats.dlc == before


def test_reset_and_config_errors() -> None:
    stats = RoadStats(dlc_window_s=0.05)
    for _ in range(10):
        stats.update(estimate(np.zeros(6)), 20.0, DT)
    assert stats.dlc == 0.0
    stats.reset()
    assert math.isnan(stats.dlc) and math.isnan(stats.iri_m_per_km) and stats.distance_m == 0.0
    with pytest.raises(ConfigError, match="window_m"):
        RoadStats(window_m=0.0)
    with pytest.raises(ConfigError, match="at least two"):
        RoadStats(dlc_window_s=0.01)
