"""The floor of sim/floor.py: the FIR fit on synthetic systems with a known answer,
and on real sensed runs (causal, held gaps, never worse than a constant)."""

from dataclasses import replace

import numpy as np
import pytest

from service.errors import SimulationError
from sim.floor import (
    FEATURES,
    fit_fir,
    floor_estimate,
    floor_nrmse,
    group_signals,
    lagged,
    train_seeds,
    training_runs,
)
from sim.metrics import rms_over
from sim.sensed import simulate


def test_lagged_rows_hold_the_past_samples():
    x = np.arange(12.0).reshape(6, 2)
    d = lagged(x, 3)
    assert d.shape == (6, 7)
    np.testing.assert_array_equal(d[4], [8, 9, 6, 7, 4, 5, 1])  # rows 4, 3, 2, then 1
    np.testing.assert_array_equal(d[1], [2, 3, 0, 1, 0, 1, 1])  # before row 0: row 0


def test_the_fit_recovers_a_known_linear_system_exactly():
    """y = FIR(x) + c with a known 5-tap FIR on 3 inputs, two runs: the fit gives the
    system back (weights and outputs) to rounding."""
    rng = np.random.default_rng(7)
    taps, f = 5, 3
    w = rng.standard_normal((taps * f + 1, 2))
    xs = [rng.standard_normal((400, f)) * [1e-3, 1.0, 10.0] for _ in range(2)]
    ys = [lagged(x, taps) @ w for x in xs]
    keeps = [np.arange(400) >= taps for _ in xs]
    fit = fit_fir(xs, ys, keeps, taps)
    np.testing.assert_allclose(fit.weights / fit.scale[:, None], w, rtol=1e-8, atol=1e-8)
    fresh = rng.standard_normal((300, f))
    np.testing.assert_allclose(fit.predict(fresh), lagged(fresh, taps) @ w, rtol=1e-9, atol=1e-9)


def test_the_fit_is_never_worse_than_a_constant_where_it_was_fitted():
    """On targets that the inputs know nothing of, the least-squares FIR is at most as
    far off as the best constant (the mean) and far better than zero on its
    training rows; on a fresh run it stays within a few percent of the constant."""
    rng = np.random.default_rng(8)
    xs = [rng.standard_normal((2000, 4)) for _ in range(2)]
    ys = [30e3 + 1e3 * rng.standard_normal((2000, 1)) for _ in range(2)]
    keeps = [np.ones(2000, bool)] * 2
    fit = fit_fir(xs, ys, keeps, 8)
    for x, y in zip(xs, ys, strict=True):
        err = fit.predict(x) - y
        const = np.vstack(ys).mean() - y
        assert rms_over(err, np.ones(1))[0] <= rms_over(const, np.ones(1))[0] + 1e-9
        assert rms_over(err, np.ones(1))[0] < 0.1 * rms_over(y, np.ones(1))[0]
    x_new, y_new = rng.standard_normal((2000, 4)), 30e3 + 1e3 * rng.standard_normal((2000, 1))
    fresh = rms_over(fit.predict(x_new) - y_new, np.ones(1))[0]
    assert fresh < 1.05 * rms_over(np.vstack(ys).mean() - y_new, np.ones(1))[0]


def test_train_seeds_never_include_the_scored_one():
    for seed in range(5):
        assert seed not in train_seeds(seed) and len(set(train_seeds(seed))) == 2


@pytest.fixture(scope="module")
def lane_change(vehicle):
    """A short lane change on seed 1 and the floor's training runs for it."""
    return simulate("lane-change", 1, 8.0, vehicle=vehicle), training_runs(
        "lane-change", 1, 8.0, vehicle
    )


def test_the_floor_on_a_real_run_beats_the_static_load(lane_change):
    data, train = lane_change
    assert [r.seed for r in train] == list(train_seeds(1))
    floor = floor_nrmse(train, data, taps=16)
    keep = data.truth.t >= 1.0
    static = rms_over(data.fc - data.truth.fn[keep], data.fc)  # the static load: no estimate
    assert (floor < 0.8 * static).all()
    assert (floor < 1.0).all()


def test_the_floor_is_causal(lane_change):
    """Changing the measurements from cycle k on changes no estimate before k."""
    data, train = lane_change
    k = 400
    later = [replace(m, q=m.q + 0.01, ay_meas=m.ay_meas + 1.0) for m in data.measurements[k:]]
    changed = replace(data, measurements=data.measurements[:k] + later)
    a = floor_estimate(train, data, taps=16)
    b = floor_estimate(train, changed, taps=16)
    np.testing.assert_array_equal(a[:k], b[:k])
    assert not np.allclose(a[k:], b[k:])


def test_regressor_gaps_are_held(lane_change):
    data, _ = lane_change
    meas = list(data.measurements)
    q = meas[10].q.copy()
    q[:] = np.nan
    meas[10] = replace(meas[10], q=q)
    meas[0] = replace(meas[0], ay_meas=np.nan)
    sig = group_signals(replace(data, measurements=meas), 1)
    assert set(sig) == set(FEATURES)
    assert sig["q_left"][10] == data.measurements[9].q[2] and sig["z"][10] == meas[9].q[6]
    assert sig["ay"][0] == meas[1].ay_meas
    empty = [replace(m, ay_meas=np.nan) for m in meas]
    with pytest.raises(SimulationError, match="no value in the whole run"):
        group_signals(replace(data, measurements=empty), 0)
