"""Time-to-rollover: the model-based prediction against a fine-step plant run, the
a_y rate hold, and the Kalman trend fallback on synthetic LTR traces."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from service.errors import ConfigError
from service.estimation.estimator import Estimate
from service.estimation.ttr import (
    SOURCE_MODEL,
    SOURCE_TREND,
    TrendFilter,
    TtrConfig,
    TtrPredictor,
)
from service.vehicle.derived import derived_figures
from service.vehicle.model import FC, ltr, model_arrays
from service.vehicle.params import load_vehicle
from sim.plant import DriveInputs, Plant

DT = 0.01  # estimator cycle [s]
ROOT = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def srt(vehicle):
    """Static rollover threshold [m/s²]."""
    return derived_figures(vehicle)["srt_g"] * vehicle.g


def inputs(ay_of_t, speed=20.0):
    """Flat road, lateral acceleration ay_of_t(t) [m/s²]."""

    def f(t):
        n = len(t)
        return DriveInputs(np.zeros((n, 6)), np.zeros((n, 6)), ay_of_t(t), np.full(n, speed))

    return f


def plant_ttr(vehicle, ay_of_t, x0=None, duration=3.2):
    """First time max_j |LTR_j| ≥ 1 in a 0.5 ms nominal-plant run sampled at 2 kHz."""
    run, _ = Plant(vehicle, refinements=False, dt=5e-4, sample_hz=2000.0).simulate(
        inputs(ay_of_t), duration, x0=x0
    )
    mx = np.nanmax(np.abs(ltr(run.fn)[0]), axis=1)
    hit = np.nonzero(mx >= 1.0)[0]
    return (float(run.t[hit[0]]) if len(hit) else math.inf), float(mx.max())


def settled_state(vehicle, ay):
    """Nominal-model state after a slow ramp to a_y [m/s²] and 15 s of settling."""
    run, _ = Plant(vehicle, refinements=False).simulate(
        inputs(lambda t: ay * np.clip(t / 3.0, 0.0, 1.0)), 18.0
    )
    assert np.abs(run.qd[-1]).max() < 1e-6
    return run.q[-1].copy(), run.qd[-1].copy()


def estimate_at(vehicle, t, q, qd, fn, u=None, valid=True):
    axles, veh = ltr(fn)
    return Estimate(
        t=t,
        q=np.asarray(q, float),
        qd=np.asarray(qd, float),
        qdd=np.zeros(8),
        fn=np.asarray(fn, float),
        ltr_axles=axles,
        ltr_vehicle=float(veh),
        u=np.zeros(6) if u is None else u,
        valid=valid,
    )


def test_model_ttr_from_rest_matches_fine_plant(vehicle, srt):
    ay = 1.2 * srt
    ttr = TtrPredictor(vehicle).predict_model(np.zeros(8), np.zeros(8), np.zeros(6), ay)
    ref, _ = plant_ttr(vehicle, lambda t: np.full(len(t), ay))
    assert math.isfinite(ref) and 0.0 < ttr < 3.0
    assert ttr == pytest.approx(ref, rel=0.02)


def test_ttr_through_update_from_static_equilibrium(vehicle, srt):
    """The same, through the service entry point: a held a_y above the SRT."""
    fn = model_arrays(vehicle).wheel[:, FC]
    ay = 1.1 * srt
    pred = TtrPredictor(vehicle)
    ttr = pred.update(estimate_at(vehicle, 0.0, np.zeros(8), np.zeros(8), fn), ay, DT)
    ref, _ = plant_ttr(vehicle, lambda t: np.full(len(t), ay))
    assert pred.source == SOURCE_MODEL
    assert ttr is not None and ttr == pytest.approx(ref, rel=0.02)


@pytest.mark.parametrize("ay_factor", [0.98, 1.05])
def test_model_ttr_from_a_steady_turn_matches_fine_plant(vehicle, srt, ay_factor):
    """From the steady turn at 0.6 SRT, a_y stepped to near/above the SRT and held."""
    q, qd = settled_state(vehicle, 0.6 * srt)
    ay = ay_factor * srt
    ttr = TtrPredictor(vehicle).predict_model(q, qd, np.zeros(6), ay)
    ref, _ = plant_ttr(vehicle, lambda t: np.full(len(t), ay), x0=np.concatenate([q, qd]))
    assert math.isfinite(ref)
    assert ttr == pytest.approx(ref, rel=0.02)


def test_rate_hold_matches_plant_on_the_same_ramp(vehicle, srt):
    """a_y extrapolated at 1 m/s³ from a steady turn: lift-off after ~1.5 s, past the
    fine-step part of the propagation (10 ms for 0.5 s, then 20 ms)."""
    q, qd = settled_state(vehicle, 0.6 * srt)
    ay0, rate = 0.6 * srt, 1.0
    cfg = TtrConfig(ay_extrapolate_s=3.0)
    ttr = TtrPredictor(vehicle, config=cfg).predict_model(q, qd, np.zeros(6), ay0, rate)
    ref, _ = plant_ttr(vehicle, lambda t: ay0 + rate * t, x0=np.concatenate([q, qd]))
    assert 1.0 < ref < 3.0
    assert ttr == pytest.approx(ref, rel=0.01)


def test_well_below_the_srt_predicts_none(vehicle, srt):
    fn = model_arrays(vehicle).wheel[:, FC]
    ay = 0.4 * srt
    pred = TtrPredictor(vehicle)
    ttr = pred.update(estimate_at(vehicle, 0.0, np.zeros(8), np.zeros(8), fn), ay, DT)
    ref, max_ltr = plant_ttr(vehicle, lambda t: np.full(len(t), ay))
    assert ttr is None and pred.source == SOURCE_MODEL
    assert ref == math.inf and max_ltr < 0.9  # the plant agrees, with margin


def test_rising_ay_rate_hold_predicts_earlier_than_pure_hold(vehicle, srt):
    """A plant run of a_y rising at 3 m/s³ fed as the estimate, with IMU noise on
    the a_y given to the predictor: the rate hold sees the rollover coming."""
    rate = 3.0
    t_end = 0.8 * srt / rate
    run, _ = Plant(vehicle, refinements=False).simulate(inputs(lambda t: rate * t), t_end + 1e-9)
    rng = np.random.default_rng(7)
    ay_meas = run.ay + rng.normal(0.0, 0.05, len(run.t))
    held = TtrPredictor(vehicle, config=TtrConfig(ay_rate_hold=False))
    ramp = TtrPredictor(vehicle)
    for k in range(len(run.t)):
        est = estimate_at(vehicle, float(run.t[k]), run.q[k], run.qd[k], run.fn[k])
        t_held = held.update(est, float(ay_meas[k]), DT)
        t_ramp = ramp.update(est, float(ay_meas[k]), DT)
    assert ramp.ay_rate == pytest.approx(rate, rel=0.15)
    assert t_ramp is not None
    assert t_held is None or t_ramp < t_held
    # and the plant, continued on the ramp the predictor assumed (its filtered a_y and
    # clipped rate, applied for ay_extrapolate_s), lifts off at the predicted time
    ay0 = ramp.ay_filter.value(0)
    r_used = ramp.extrapolation_rate(ay0)
    assert 0.0 < r_used <= ramp.config.ay_rate_max
    ref, _ = plant_ttr(
        vehicle,
        lambda t: ay0 + r_used * np.minimum(t, ramp.config.ay_extrapolate_s),
        x0=np.concatenate([run.q[-1], run.qd[-1]]),
    )
    assert t_ramp == pytest.approx(ref, rel=0.02)


def test_falling_ay_is_held_not_extrapolated(vehicle):
    pred = TtrPredictor(vehicle)
    pred.ay_filter.x[0, 1] = -1.0
    assert pred.extrapolation_rate(-2.0) == 0.0, "the filter has not started"
    pred.ay_filter.on[0] = 1.0
    assert pred.extrapolation_rate(2.0) == 0.0
    assert pred.extrapolation_rate(-2.0) == pytest.approx(-1.0)
    pred.ay_filter.x[0, 1] = 9.0
    assert pred.extrapolation_rate(2.0) == pytest.approx(pred.config.ay_rate_max)


def test_decimated_model_is_aged_in_between(vehicle, srt):
    fn = model_arrays(vehicle).wheel[:, FC]
    pred = TtrPredictor(vehicle, config=TtrConfig(model_every=5, ay_rate_hold=False))
    est = estimate_at(vehicle, 0.0, np.zeros(8), np.zeros(8), fn)
    first = pred.update(est, 1.2 * srt, DT)
    assert first is not None
    for k in range(1, 5):
        est = dataclasses.replace(est, t=k * DT)
        assert pred.update(est, 1.2 * srt, DT) == pytest.approx(max(0.0, first - k * DT))
        assert pred.source == SOURCE_MODEL


def ramp_trace(slopes, l0, n, rng, noise=0.02):
    t = np.arange(n) * DT
    clean = np.asarray(l0)[None, :] + t[:, None] * np.asarray(slopes)[None, :]
    return t, clean + rng.normal(0.0, noise, clean.shape)


@pytest.mark.parametrize("first_missing", [False, True])
def test_trend_filter_is_filterpys_kalman_filter(first_missing):
    """The compiled 2-state step against filterpy's KalmanFilter on the same model:
    three signals with gaps (NaN entries, whole cycles missing), a change of dt, and
    a start on a complete or on a partly missing first measurement (a missing signal
    starts at 0)."""
    from filterpy.common import Q_continuous_white_noise
    from filterpy.kalman import KalmanFilter

    noise, psd = 0.02, 0.005
    ours = TrendFilter(3, noise, psd, value_sigma0=noise, rate_sigma0=1.0)
    rng = np.random.default_rng(7)
    z = rng.normal(0.0, 0.3, (400, 3)) + np.linspace(0, 1, 400)[:, None]
    z[rng.random((400, 3)) < 0.1] = np.nan
    z[200:205] = np.nan
    z[0] = [0.1, np.nan, 0.3] if first_missing else [0.1, 0.2, 0.3]
    refs = []
    for k in range(3):
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x = np.array([[0.0 if np.isnan(z[0, k]) else z[0, k]], [0.0]])
        kf.P = np.diag([noise**2, 1.0])
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[noise**2]])
        refs.append(kf)
    ours.update(z[0], 0.01)
    assert ours.started
    for i in range(1, len(z)):
        dt = 0.01 if i < 300 else 0.02
        ours.update(z[i], dt)
        for k, kf in enumerate(refs):
            kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            kf.Q = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=psd)
            kf.predict()
            kf.update(None if np.isnan(z[i, k]) else z[i, k])
    for k, kf in enumerate(refs):
        np.testing.assert_allclose(ours.x[k], kf.x[:, 0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ours.p[k], kf.P, rtol=1e-12, atol=1e-15)
        assert ours.rate_sigma(k) == pytest.approx(math.sqrt(kf.P[1, 1]), rel=1e-12)


def test_kf_trend_recovers_a_noisy_linear_ramp(vehicle):
    """1.5 s of LTR ramps with white noise σ = 0.01 (the SMO's LTR noise class)."""
    rng = np.random.default_rng(3)
    slopes = np.array([0.25, 0.3, -0.4])  # the trailer loads the left wheels
    l0 = np.array([0.05, 0.1, -0.1])
    t, trace = ramp_trace(slopes, l0, 151, rng, noise=0.01)
    pred = TtrPredictor(vehicle, config=TtrConfig())
    for z in trace:
        pred.trend.update(z, DT)
    for j in range(3):
        assert pred.trend.rate(j) == pytest.approx(slopes[j], rel=0.10)
    lt = l0 + slopes * t[-1]
    true_ttr = np.min((1.0 - np.abs(lt)) / np.abs(slopes))
    assert pred.trend_ttr() == pytest.approx(true_ttr, rel=0.10)


def test_invalid_estimate_falls_back_to_the_trend(vehicle):
    """valid = False (and a missing level sensor): TtrPredictor answers from the KF."""
    rng = np.random.default_rng(5)
    slopes, l0 = np.array([0.1, 0.3, 0.2]), np.array([0.0, 0.1, 0.05])
    t, trace = ramp_trace(slopes, l0, 151, rng, noise=0.01)
    pred = TtrPredictor(vehicle)
    q = np.zeros(8)
    q[2] = np.nan
    for k in range(len(t)):
        est = Estimate(
            t=float(t[k]),
            q=q,
            qd=np.zeros(8),
            qdd=np.zeros(8),
            fn=np.full(6, np.nan),
            ltr_axles=trace[k],
            ltr_vehicle=math.nan,
            u=np.full(6, np.nan),
            valid=k % 2 == 0,
        )
        ttr = pred.update(est, 0.0, DT)
    assert pred.source == SOURCE_TREND
    lt = l0 + slopes * t[-1]
    true_ttr = float(np.min((1.0 - np.abs(lt)) / np.abs(slopes)))
    assert ttr == pytest.approx(true_ttr, rel=0.10)


@pytest.mark.parametrize("level", [0.0, 0.3, -0.5, 0.8])
def test_kf_trend_ignores_a_flat_noisy_trace(vehicle, level):
    rng = np.random.default_rng(11)
    pred = TtrPredictor(vehicle, config=TtrConfig())
    n = 6000  # 60 s
    trace = level + rng.normal(0.0, 0.02, (n, 3))
    seen = []
    for k, z in enumerate(trace):
        pred.trend.update(z, DT)
        if k >= 50:
            seen.append(pred.trend_ttr())
    assert all(math.isinf(x) for x in seen)


def test_model_state_already_lifted_is_zero(vehicle, srt):
    """A wheel already off the ground: TTR 0."""
    pred = TtrPredictor(vehicle)
    q = np.zeros(8)
    q[7] = 0.2  # 11° of roll on a flat road: the left wheels are in the air
    assert pred.predict_model(q, np.zeros(8), np.zeros(6), 0.5 * srt) == 0.0


def test_ttr_config_validation(vehicle):
    with pytest.raises(ConfigError, match=r"key 'warning\.ttr\.horizon_s' must be > 0"):
        TtrConfig(horizon_s=-1.0)
    with pytest.raises(ConfigError, match=r"key 'warning\.ttr\.step_s' must be in \(0, 0\.025\]"):
        TtrConfig(step_s=0.05)
    with pytest.raises(ConfigError, match=r"key 'warning\.ttr\.ay_rate_hold' must be true or"):
        TtrConfig.from_table({"ay_rate_hold": 1})
    with pytest.raises(ConfigError, match=r"warning\.ttr\.model_every"):
        TtrConfig(model_every=0)
    with pytest.raises(ConfigError, match=r"unknown key 'warning\.ttr\.horizon'"):
        TtrConfig.from_table({"horizon": 2.0})
    bad = dataclasses.replace(vehicle, sections={"warning": {"ttr": {"ay_limit": "x"}}})
    with pytest.raises(ConfigError, match=r"vehicle\.toml: key 'warning\.ttr\.ay_limit'"):
        TtrPredictor(bad)
    ok = dataclasses.replace(vehicle, sections={"warning": {"ttr": {"horizon_s": 2.0}}})
    assert TtrPredictor(ok).config.horizon_s == 2.0
    assert TtrPredictor(ok, horizon_s=4.0).config.horizon_s == 4.0
    assert TtrPredictor(vehicle).config == TtrConfig()


def test_horizon_caps_the_prediction(vehicle, srt):
    """A lift-off at ~1.5 s is reported with a 3 s horizon and None with a 1 s one."""
    q, qd = settled_state(vehicle, 0.6 * srt)
    long = TtrPredictor(vehicle, config=TtrConfig(ay_extrapolate_s=3.0))
    short = TtrPredictor(vehicle, 1.0, config=TtrConfig(ay_extrapolate_s=3.0))
    assert math.isfinite(long.predict_model(q, qd, np.zeros(6), 0.6 * srt, 1.0))
    assert math.isinf(short.predict_model(q, qd, np.zeros(6), 0.6 * srt, 1.0))


def test_default_vehicle_file_loads(vehicle, srt):
    """The packaged file gives a working predictor: at rest no rollover, at 1.3 x the
    static rollover threshold one within the horizon."""
    pred = TtrPredictor(load_vehicle(ROOT / "service" / "vehicle.toml"))
    z8 = np.zeros(8)
    assert math.isinf(pred.predict_model(z8, z8, np.zeros(6), 0.0))
    assert 0.0 < pred.predict_model(z8, z8, np.zeros(6), 1.3 * srt) < pred.config.horizon_s


def test_screen_skips_the_model_only_far_from_rollover(vehicle, srt):
    """Straight driving: the model is not run (no cost), TTR none. At 0.45·SRT the
    screen (2 × quasi-static LTR < 1) fails and the model runs; at a Caution-level
    LTR it always runs."""
    fn = model_arrays(vehicle).wheel[:, FC]
    pred = TtrPredictor(vehicle)
    for k in range(50):
        assert (
            pred.update(estimate_at(vehicle, k * DT, np.zeros(8), np.zeros(8), fn), 0.3, DT) is None
        )
    assert math.isnan(pred.model_us), "far from rollover the model never ran"
    pred.update(estimate_at(vehicle, 0.5, np.zeros(8), np.zeros(8), fn), 0.55 * srt, DT)
    assert math.isfinite(pred.model_us)
    loaded = fn.copy()
    loaded[4:] = [0.4 * fn[4], 1.6 * fn[5]]  # trailer LTR 0.6 at a_y ~ 0
    cold = TtrPredictor(vehicle)
    cold.update(estimate_at(vehicle, 0.0, np.zeros(8), np.zeros(8), loaded), 0.0, DT)
    assert math.isfinite(cold.model_us)
    off = TtrPredictor(vehicle, config=TtrConfig(screen_overshoot=0.0))
    off.update(estimate_at(vehicle, 0.0, np.zeros(8), np.zeros(8), fn), 0.3, DT)
    assert math.isfinite(off.model_us)
