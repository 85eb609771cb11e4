"""Tests of service.road.iri: the Sayers golden-car IRI against analytic results."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.errors import RoadError
from service.road.iri import IriStream, iri, iri_from_time_series, rectified_slope
from sim.road import iso8608_road

V = 80.0 / 3.6  # golden car speed [m/s]


def _golden_matrices() -> tuple[np.ndarray, np.ndarray]:
    """Golden car written out again here (Sayers 1986), independent of the module."""
    k1, k2, c, mu = 653.0, 63.3, 6.0, 0.15
    a = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k2, -c, k2, c],
            [0.0, 0.0, 0.0, 1.0],
            [k2 / mu, c / mu, -(k1 + k2) / mu, -c / mu],
        ]
    )
    return a, np.array([0.0, 0.0, 0.0, k1 / mu])


def _suspension_velocity_gain(f_hz: np.ndarray) -> np.ndarray:
    """|ż_s − ż_u| per unit road elevation at temporal frequencies f [Hz] [1/s]."""
    a, b = _golden_matrices()
    s = 2j * np.pi * np.atleast_1d(f_hz)
    x = np.linalg.solve(
        s[:, None, None] * np.eye(4) - a, np.broadcast_to(b, (s.size, 4))[..., None]
    )
    return np.abs(s * (x[:, 0, 0] - x[:, 2, 0]))


def _loop_rectified_slope(y: np.ndarray, dx: float) -> np.ndarray:
    """The World Bank recursion step by step (the reference for the vectorised one)."""
    import scipy.linalg

    a, b = _golden_matrices()
    st = scipy.linalg.expm(a * dx / V)
    pr = np.linalg.solve(a, (st - np.eye(4)) @ b)
    k = max(1, round(0.25 / dx))
    i11 = round(11.0 / dx)
    s0 = (y[i11] - y[0]) / (i11 * dx)
    z = np.array([s0, 0.0, s0, 0.0])
    out = []
    for i in range(y.size - k):
        u = (y[i + k] - y[i]) / (k * dx)
        z = st @ z + pr * u
        out.append(abs(z[0] - z[2]))
    return np.array(out)


def test_flat_and_ramp_are_zero() -> None:
    assert iri(np.zeros(1000), 0.25) == 0.0
    np.testing.assert_array_equal(iri(np.zeros((2, 4000)), 0.05), [0.0, 0.0])
    # A steady grade: the 11 m slope initialisation puts the car in steady state.
    x = np.arange(0.0, 500.0, 0.05)
    assert iri(0.03 * x + 1.0, 0.05) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("wavelength_m", [1.0, 2.4, 5.0, 15.0, 30.0])
def test_sinusoid_matches_steady_state_response(wavelength_m: float) -> None:
    """IRI of y = Y·sin(2πx/λ): (1000/v)·(2/π)·Y·|H(v/λ)|·|sinc(0.25 m/λ)| in m/km.

    H: frequency response of ż_s − ż_u to the road; the sinc is the 250 mm
    moving average; the mean of |sin| is 2/π. 2 km is an integer number of
    wavelengths and long enough for the start transient to be negligible.
    """
    dx, amp = 0.01, 0.002
    length = wavelength_m * round(2000.0 / wavelength_m)
    x = np.arange(0.0, length + dx / 2, dx)
    y = amp * np.sin(2 * np.pi * x / wavelength_m)
    gain = _suspension_velocity_gain(np.array([V / wavelength_m]))[0]
    expected = 1000.0 / V * (2 / np.pi) * amp * gain * abs(np.sinc(0.25 / wavelength_m))
    assert iri(y, dx) == pytest.approx(expected, rel=0.02)


def test_vectorised_recursion_equals_loop() -> None:
    rng = np.random.default_rng(6)
    for dx in (0.05, 0.1, 0.25, 0.3):
        y = np.cumsum(rng.normal(0.0, 1e-3, 2000))
        ref = _loop_rectified_slope(y, dx)
        got = rectified_slope(y, dx)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * ref.max())
        both = rectified_slope(np.vstack([y, -2 * y]), dx)
        np.testing.assert_allclose(both[1], 2 * got, rtol=1e-9, atol=1e-12 * ref.max())


def _random_vibration_iri(road_class: str, seed: int) -> tuple[float, np.ndarray]:
    """(predicted IRI from the road's own lines, simulated IRI per track) [m/km].

    Prediction: the output is a sum of many sinusoids, close to Gaussian, so
    E|z1 − z3| = sqrt(2/π)·σ with σ² = Σ_k (A_k²/2)·(|H(v·n_k)|/v)²·sinc²(0.25·n_k).
    """
    road = iso8608_road(road_class, 20_000.0, seed=seed)
    n, a, _, _ = road.sinusoids()
    sigma2 = np.sum(0.5 * a**2 * (_suspension_velocity_gain(V * n) / V * np.sinc(0.25 * n)) ** 2)
    predicted = 1000.0 * math.sqrt(2 / math.pi) * math.sqrt(sigma2)
    x = np.arange(0.0, 20_000.0, 0.05)
    return predicted, np.asarray(iri(road.elevation(x), 0.05))


def test_iso_classes() -> None:
    values = {}
    # plausible ranges [m/km] (the class limits map to about 0.54·sqrt(Gd(n0)/1e-6 m^3))
    plausible = {"A": (1.0, 3.5), "B": (2.0, 7.0), "C": (4.0, 14.0), "D": (8.0, 28.0)}
    for seed, road_class in enumerate("ABCD"):
        predicted, simulated = _random_vibration_iri(road_class, seed=20 + seed)
        lo, hi = plausible[road_class]
        assert ((simulated > lo) & (simulated < hi)).all(), (road_class, simulated)
        np.testing.assert_allclose(simulated, predicted, rtol=0.05)
        values[road_class] = float(simulated.mean())
    ordered = [values[c] for c in "ABCD"]
    assert ordered == sorted(ordered)
    # Gd(n0) x4 per class -> IRI x2 (different seeds, so not trivially exact)
    np.testing.assert_allclose(np.array(ordered[1:]) / ordered[:-1], 2.0, rtol=0.08)


def test_doubling_amplitude_doubles_iri() -> None:
    road = iso8608_road("C", 3_000.0, seed=1)
    h = road.elevation(np.arange(0.0, 3_000.0, 0.05))
    np.testing.assert_allclose(iri(2.0 * h, 0.05), 2.0 * np.asarray(iri(h, 0.05)), rtol=1e-12)


def test_time_series_at_speed() -> None:
    road = iso8608_road("C", 6_000.0, seed=2)
    reference = np.asarray(iri(road.elevation(np.arange(0.0, 5_000.0, 0.05)), 0.05))
    fs = 100.0
    # constant 25 m/s: 0.25 m between samples, no smoothing; Sayers' method is
    # meant to agree to a few per cent between 0.05 m and 0.25 m spacing
    t = np.arange(0.0, 200.0, 1.0 / fs)
    got = np.asarray(iri_from_time_series(road.elevation(25.0 * t), fs, 25.0))
    np.testing.assert_allclose(got, reference, rtol=0.05)
    # varying speed 15..25 m/s with a stop in the middle (standing samples dropped)
    v = 20.0 + 5.0 * np.sin(2 * np.pi * t / 60.0)
    v[5000:5200] = 0.0
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) / fs)])
    assert dist[-1] > 3_500.0
    got_v = np.asarray(iri_from_time_series(road.elevation(dist), fs, v))
    ref_v = np.asarray(iri(road.elevation(np.arange(0.0, dist[-1], 0.05)), 0.05))
    np.testing.assert_allclose(got_v, ref_v, rtol=0.05)
    single = iri_from_time_series(road.elevation(25.0 * t)[0], fs, 25.0)
    assert isinstance(single, float) and single == pytest.approx(got[0])


def test_errors() -> None:
    with pytest.raises(RoadError, match="shorter than the 11 m"):
        iri(np.zeros(100), 0.1)
    with pytest.raises(RoadError, match="NaN"):
        iri(np.full(1000, np.nan), 0.1)
    with pytest.raises(RoadError, match="spacing"):
        iri(np.zeros(1000), 0.0)
    with pytest.raises(RoadError, match="speed"):
        iri_from_time_series(np.zeros(1000), 100.0, -1.0)
    with pytest.raises(RoadError, match="did not move"):
        iri_from_time_series(np.zeros(1000), 100.0, 0.0)


def test_stream_equals_offline_recursion_and_restarts_on_gaps() -> None:
    rng = np.random.default_rng(9)
    for dx in (0.25, 0.05):
        y = np.cumsum(rng.normal(0.0, 1e-3, (2, 3000)), axis=1)
        y[1, 1000] = np.nan  # track 1 breaks; track 0 runs on
        stream = IriStream(dx, tracks=2)
        out = np.array([stream.push(y[:, j]) for j in range(y.shape[1])])
        lag = stream.lag_samples
        assert lag == round(11.0 / dx)
        assert np.isnan(out[:lag]).all()
        ref0 = rectified_slope(y[0], dx)
        np.testing.assert_allclose(out[lag:, 0], ref0[: 3000 - lag], rtol=1e-9, atol=1e-12)
        assert np.isnan(out[1000 : 1001 + lag, 1]).all()
        ref1 = rectified_slope(y[1, 1001:], dx)
        np.testing.assert_allclose(out[1001 + lag :, 1], ref1[: 1999 - lag], rtol=1e-9, atol=1e-12)
    with pytest.raises(RoadError, match="spacing"):
        IriStream(0.0)


def test_push_many_is_push_sample_by_sample_whatever_the_blocks() -> None:
    rng = np.random.default_rng(4)
    y = np.cumsum(rng.normal(0.0, 1e-3, (3000, 3)), axis=0)
    y[700:705, 2] = np.nan
    y[1500] = np.nan
    one = IriStream(0.25, tracks=3)
    expected = np.array([one.push(row) for row in y])
    many = IriStream(0.25, tracks=3)
    cuts = np.sort(rng.choice(np.arange(1, 3000), 25, replace=False))
    got = np.concatenate([many.push_many(part) for part in np.split(y, cuts)])
    np.testing.assert_array_equal(got, expected)
    assert np.isfinite(got[-1]).all() and np.isnan(got[1500]).all()
