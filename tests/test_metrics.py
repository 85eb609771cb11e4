"""The figures of sim/metrics.py on cases with a known answer, and the truth at
output time of sim/sensed.py."""

from dataclasses import replace

import numpy as np
import pytest

from service.errors import SimulationError
from service.estimation.band import BAND_HZ, BAND_ORDER
from service.vehicle.model import ltr
from sim.metrics import (
    band_filter,
    fn_nrmse_output,
    fn_rel_sigma,
    ltr_band,
    rms_over,
)
from sim.plant import PlantChunk
from sim.sensed import CYCLE, EstimateSeries, EstimationData, simulate
from sim.sensors import SensorSpec

FS = 1.0 / CYCLE


def _data(vehicle, fn, fn_output=None):
    """A run whose truth is the wheel loads ``fn`` (n, 6) sampled every cycle."""
    n = len(fn)
    t = np.arange(n) * CYCLE
    z8, z6 = np.zeros((n, 8)), np.zeros((n, 6))
    chunk = PlantChunk(t, z8, z8, z8, fn, z6, np.zeros(n), np.full(n, 20.0))
    return EstimationData("synthetic", 0, vehicle, vehicle, chunk, [], False, None, fn_output)


def _series(fn):
    axles, veh = ltr(fn)
    n = len(fn)
    z = np.zeros((n, 8))
    return EstimateSeries(np.zeros(n), z, z, z, fn, np.zeros((n, 6)), axles, veh, np.ones(n, bool))


def _sine_loads(vehicle, f_hz, amp, n, shift_s=0.0):
    """Fc_i + amp_i·sin(2π f (t + shift)) per wheel (n, 6) [N]."""
    data = _data(vehicle, np.zeros((n, 6)))
    t = np.arange(n) * CYCLE + shift_s
    return data.fc + np.sin(2 * np.pi * f_hz * t)[:, None] * amp


def test_a_perfect_estimate_scores_zero(vehicle):
    rng = np.random.default_rng(11)
    fn = 30e3 + 2e3 * rng.standard_normal((500, 6))
    data = _data(vehicle, fn, fn_output=fn.copy())
    est = _series(fn.copy())
    np.testing.assert_array_equal(fn_rel_sigma(est, data), np.zeros(6))
    np.testing.assert_array_equal(fn_nrmse_output(est, data), np.zeros(6))
    band = ltr_band(est, data)
    assert band.vehicle_rmse == 0.0 and band.axle_rmse == [0.0] * 3


def test_a_constant_bias_gives_bias_over_sigma(vehicle):
    rng = np.random.default_rng(12)
    fn = 30e3 + 2e3 * rng.standard_normal((800, 6))
    bias = np.array([100.0, -200.0, 300.0, 50.0, -500.0, 1000.0])
    data = _data(vehicle, fn)
    keep = data.truth.t >= 1.0
    expected = np.abs(bias) / fn[keep].std(axis=0)
    np.testing.assert_allclose(fn_rel_sigma(_series(fn + bias), data), expected, rtol=1e-12)


def test_a_load_that_does_not_vary_has_no_ratio(vehicle):
    fn = np.full((300, 6), 3e4)
    fn[:, 0] += np.arange(300.0)  # only wheel 0 varies
    rel = fn_rel_sigma(_series(fn + 10.0), _data(vehicle, fn))
    assert rel[0] == pytest.approx(10.0 / fn[100:, 0].std()) and np.isnan(rel[1:]).all()


def test_one_cycle_late_on_a_sinusoid_gives_the_known_error(vehicle):
    """An estimate one cycle late on Fc + A·sin(2πft): RMS error √2·A·|sin(πfT)|;
    against the truth at output time L later, √2·A·|sin(πf(T + L))|."""
    f, n, latency = 1.25, 2100, 0.005  # 1 s skipped, 20 s scored: 25 whole periods
    amp = np.array([1e3, 2e3, 3e3, 1e3, 2e3, 3e3])
    truth = _sine_loads(vehicle, f, amp, n)
    late = _sine_loads(vehicle, f, amp, n, shift_s=-CYCLE)
    at_output = _sine_loads(vehicle, f, amp, n, shift_s=latency)
    data = _data(vehicle, truth, fn_output=at_output)
    est = _series(late)
    expected = np.sqrt(2) * amp * abs(np.sin(np.pi * f * (CYCLE + latency))) / data.fc
    np.testing.assert_allclose(fn_nrmse_output(est, data), expected, rtol=1e-9)
    # the same estimate read at its sample instant: the one-cycle delay alone
    at_sample = _data(vehicle, truth, fn_output=truth)
    expected = np.sqrt(2) * amp * abs(np.sin(np.pi * f * CYCLE)) / data.fc
    np.testing.assert_allclose(fn_nrmse_output(est, at_sample), expected, rtol=1e-9)


def test_output_error_needs_the_truth_at_output_time(vehicle):
    data = _data(vehicle, np.full((200, 6), 3e4))
    with pytest.raises(SimulationError, match="no truth at output time"):
        fn_nrmse_output(_series(data.truth.fn), data)


def _gain(f_hz):
    """Steady-state gain of band_filter at f_hz, from its response to a sinusoid."""
    n_settle, n = 1000, 4000  # 40 s scored at 100 Hz: whole periods of 0.25, 2, 10 Hz
    t = np.arange(n_settle + n) * CYCLE
    y = band_filter(np.sin(2 * np.pi * f_hz * t))[n_settle:]
    ts = t[n_settle:]
    a = 2 * np.mean(y * np.sin(2 * np.pi * f_hz * ts))
    b = 2 * np.mean(y * np.cos(2 * np.pi * f_hz * ts))
    return float(np.hypot(a, b))


@pytest.mark.parametrize("f_hz", [0.25, BAND_HZ, 10.0])
def test_band_filter_gain_is_the_butterworth_one(f_hz):
    """|H| = 1/√(1 + (tan(πf/fs)/tan(πfc/fs))^2n): a bilinear Butterworth with its
    corner pre-warped (1/√2 at 2 Hz exactly)."""
    ratio = np.tan(np.pi * f_hz / FS) / np.tan(np.pi * BAND_HZ / FS)
    expected = 1.0 / np.sqrt(1.0 + ratio ** (2 * BAND_ORDER))
    assert _gain(f_hz) == pytest.approx(expected, rel=1e-4)
    if f_hz == BAND_HZ:
        assert expected == pytest.approx(np.sqrt(0.5))


def test_band_filter_starts_at_rest_and_holds_gaps():
    x = np.full(300, 0.7)
    np.testing.assert_allclose(band_filter(x), x, rtol=1e-12)  # no start transient
    step = np.r_[np.zeros(100), np.ones(200)]
    gappy = step.copy()
    gappy[150:160] = np.nan  # held at 1
    gappy[:5] = np.nan  # leading gap: the first value there is
    np.testing.assert_allclose(band_filter(gappy), band_filter(step), atol=1e-15)
    cols = np.column_stack([step, 2 * step])
    np.testing.assert_allclose(band_filter(cols)[:, 1], 2 * band_filter(step))


def test_ltr_band_high_counts_only_while_the_filtered_truth_is_high(vehicle):
    n = 1500
    t = np.arange(n) * CYCLE
    fc = _data(vehicle, np.zeros((n, 6))).fc
    ltr_true = np.where(t > 8.0, 0.8, 0.1)  # every group, right side loaded
    fn = np.empty((n, 6))
    fn[:, 0::2] = fc[0::2] * (1 - ltr_true)[:, None]
    fn[:, 1::2] = fc[1::2] * (1 + ltr_true)[:, None]
    data = _data(vehicle, fn)
    est = _series(fn)
    est.ltr_axles = np.full((n, 3), 0.6)  # above 0.5 throughout: the truth decides
    band = ltr_band(est, data)
    filtered = band_filter(ltr_true)
    high = (np.abs(filtered) >= 0.5) & (t >= 1.0)
    assert 0.3 < high.mean() < 0.5
    expected = np.sqrt(np.mean((0.6 - filtered[high]) ** 2))
    assert band.axle_rmse_high == pytest.approx([expected] * 3, rel=1e-9)
    assert band.axle_rmse == pytest.approx([np.sqrt(np.mean((0.6 - filtered[t >= 1]) ** 2))] * 3)
    assert band.vehicle_rmse == 0.0
    calm = ltr_band(est, _data(vehicle, np.where(t[:, None] > 8.0, fn[0], fn)))
    assert calm.axle_rmse_high == [None] * 3


def test_rms_over_skips_missing_rows():
    err = np.array([[3.0, np.nan], [4.0, np.nan], [np.nan, np.nan]])
    out = rms_over(err, np.array([1.0, 1.0]))
    assert out[0] == pytest.approx(np.sqrt(12.5)) and np.isnan(out[1])


def test_truth_at_output_time_is_the_plant_latency_later():
    """With a 10 ms latency the truth at output time is the next cycle's truth; the
    plant is the same whatever the sensors' latency, and 5 ms lies between."""
    # 12 s: across the plant's 10 s chunks
    one = simulate("pothole", 1, 12.0, spec=replace(SensorSpec(), latency_s=CYCLE))
    assert one.output_latency_s == CYCLE
    np.testing.assert_array_equal(one.fn_output[:-1], one.truth.fn[1:])
    assert np.isnan(one.fn_output[-1]).all()
    half = simulate("pothole", 1, 12.0)
    assert half.output_latency_s == 0.005
    np.testing.assert_array_equal(half.truth.fn, one.truth.fn)
    before, after, out = one.truth.fn[:-1], one.truth.fn[1:], half.fn_output[:-1]

    def rms(x):
        return np.sqrt(np.mean(x**2))

    # nearer the midpoint of the two cycles than either (measured: 337 N against 1006 N)
    assert rms(out - 0.5 * (before + after)) < 0.5 * min(rms(out - before), rms(out - after))
    with pytest.raises(SimulationError, match="not a multiple of the plant step"):
        simulate("pothole", 1, 1.0, spec=replace(SensorSpec(), latency_s=0.0012))
