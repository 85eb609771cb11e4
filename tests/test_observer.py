"""The sliding mode observer: fast kernel vs reference, finite-time convergence,
bounded errors under noise, road reconstruction, wheel loads against the plant; the
road-state Kalman filter (``kf``, on the same cycle): its kernel vs its reference, its
design from the sensor figures, its convergence and accuracy, the compiled pipeline
running it."""

import itertools
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from observer_reference import kf_cycle_reference, smo_cycle_reference
from vehicles import with_observer

from service.chain.pipeline import RolloverPipeline
from service.errors import ConfigError, EstimationError
from service.estimation.estimator import Measurement, make_estimator
from service.estimation.observer.cycle import RoadStateKalmanFilter, SlidingModeObserver
from service.estimation.observer.design import (
    _linear_model,
    corner_frequency,
    kf_design,
    kf_gain_table,
    road_inputs,
    start_gains,
)
from service.estimation.observer.gains import ObserverGains
from service.estimation.observer.identification import onboard_table
from service.estimation.observer.kalman import _interpolate_design, kf_cycle
from service.estimation.observer.layout import (
    KF_BLOCK,
    KF_COLS,
    KF_EPS,
    KF_KNP,
    KF_S2,
    KF_START,
    KF_W,
    N_GRID,
    N_ID,
    N_KF,
    N_KF_PV,
    N_SMO_ROWS,
    N_ST,
    N_START,
    SMO_ID,
    WM,
    YP,
)
from service.estimation.observer.model_form import smo_cycle
from service.vehicle.model import GEO, Q0, ltr, model_arrays
from service.vehicle_file import load_vehicle_file
from sim.evaluation import CONVERGED_FRACTION, WRONG_START, mismatched
from sim.metrics import ltr_band
from sim.rate_study import gains_for_rate, smo_fn_nrmse
from sim.sensed import fn_nrmse, ltr_rmse, run_estimator, simulate
from sim.sensors import SensorSpec

NOISELESS = SensorSpec.noiseless()


@pytest.mark.parametrize(("road_bw", "zdd0"), [(0.0, 0.0), (2.0, 0.0), (2.0, 1.5)])
def test_compiled_cycle_matches_the_reference(vehicle, road_bw, zdd0):
    """With the road model and without it (the paper's f without tyre terms), and with a
    weighed static heave acceleration taken out (zdd0, smo_weighing)."""
    obs = SlidingModeObserver(vehicle)
    w, sc = obs.m.wheel, obs.m.scalar
    rng = np.random.default_rng(4)
    for _ in range(20):
        state = [rng.normal(0, s, 8) for s in (0.01, 0.1, 0.5, 2.0, 0.01)]
        y0, y1 = rng.normal(0, 0.01, 8), rng.normal(0, 0.01, 8)
        am0, am1 = rng.normal(0, 2, 2)
        fast = [x.copy() for x in state]
        ref = [x.copy() for x in state]
        f, fs = np.zeros(8), np.zeros(6)
        g = obs.gain_table
        smo_cycle(*fast, y0, y1, am0, am1, 0.01, 10, g, road_bw, w, sc, f, fs, zdd0)
        f_ref = smo_cycle_reference(*ref, y0, y1, am0, am1, 0.01, 10, g, road_bw, obs.m, zdd0)
        for a, b in zip(fast, ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(f, f_ref, rtol=1e-9, atol=1e-9)
        # the road model acts: its tyre springs change the wheel rows' accelerations
        # (by kt·(u_r − z_w)/mu, some 10 m/s²), and only it moves the road states
        other = [x.copy() for x in state]
        f_other = np.zeros(8)
        smo_cycle(
            *other, y0, y1, am0, am1, 0.01, 10, obs.gain_table, 2.0 - road_bw, w, sc, f_other, fs
        )
        assert np.abs(f - f_other)[:6].max() > 1.0
        assert (fast[4] != state[4]).any() == (road_bw > 0)


def test_velocities_converge_in_finite_time_without_noise(vehicle, sensed):
    data = sensed("lane-change", 2, noiseless=True)
    obs = SlidingModeObserver(vehicle)
    x0 = np.concatenate([data.measurements[0].q, np.full(8, 0.05)])  # 5 cm/s wrong everywhere
    obs.reset(x0)
    est = run_estimator(obs, data)
    err = np.abs(est.qd - data.truth.qd)
    body = err[:, 6:]
    t = data.truth.t
    assert body[0].min() > 0.02, "starts wrong"
    assert body[(t > 0.5)].max() < 0.01, "heave and roll rates converge within 0.5 s"
    wheel_rms = np.sqrt((err[t > 0.5, :6] ** 2).mean(0))
    assert (wheel_rms < 0.3 * data.truth.qd[t > 0.5, :6].std(0)).all()


def test_errors_stay_bounded_with_noise(vehicle):
    data = simulate("straight-iso-c", seed=3)
    est = run_estimator(SlidingModeObserver(vehicle), data)
    err = est.fn - data.truth.fn
    t = data.truth.t
    first = np.sqrt((err[(t > 1) & (t < 20)] ** 2).mean())
    last = np.sqrt((err[t > 40] ** 2).mean())
    assert last < 1.5 * first, "no drift"
    # NaN is not clipped to a number (a non-finite load stays NaN), so this can fail
    assert np.isfinite(est.fn).all()
    # the loads carry about what the plant's tyres carry: Σ F̂n against Σ Fn, on average.
    # Regression bound: measured +1.8 % (seed 3, with sensor noise and biases); a lost
    # or doubled axle group would be 20-50 %.
    keep = t > 1
    total, true_total = est.fn[keep].sum(1), data.truth.fn[keep].sum(1)
    assert abs(total.mean() / true_total.mean() - 1) < 0.03


def test_equivalent_injection_reconstructs_the_road(vehicle):
    """The crossfall: the right track drops 82 mm over 30 m; û follows it."""
    data = simulate("crossfall", seed=1, spec=NOISELESS)
    est = run_estimator(SlidingModeObserver(vehicle), data)
    t = data.truth.t
    keep = t > 2
    du_true = data.truth.u[keep, 1] - data.truth.u[keep, 0]  # right minus left, steer
    du_est = est.u[keep, 1] - est.u[keep, 0]
    assert du_true.min() < -0.07
    lowpass = np.convolve(du_est - du_true, np.ones(50) / 50, mode="valid")
    assert np.abs(lowpass).max() < 0.005, "the road step is reconstructed within 5 mm"


@pytest.mark.parametrize(
    ("name", "nrmse_max", "ltr_max"),
    [
        ("steady-turn", 0.045, 0.02),
        ("crossfall", 0.045, 0.02),
        ("lane-change", 0.065, 0.025),
    ],
)
def test_wheel_loads_against_the_plant(vehicle, name, nrmse_max, ltr_max):
    """With sensor noise. Two bounds each: the physical one, the error of knowing
    nothing (the static loads Fc, LTR 0) that any estimator must beat clearly, and
    the regression bounds ``nrmse_max`` / ``ltr_max``, the measured figures
    (seed 1: 3.8 / 3.8 / 5.6 % and 0.017 / 0.015 / 0.020) plus margin, which catch
    a loss of accuracy; docs/results.md has today's numbers and docs/studies.md why
    the 2 % goal is out of reach on rough roads."""
    data = simulate(name, seed=1)
    smo = run_estimator(SlidingModeObserver(vehicle), data)
    keep = data.truth.t >= data.truth.t[0] + 1.0
    know_nothing_fn = np.sqrt(np.mean((data.truth.fn[keep] - data.fc) ** 2, axis=0)) / data.fc
    know_nothing_ltr = float(np.sqrt(np.nanmean(ltr(data.truth.fn[keep])[1] ** 2)))
    nrmse = fn_nrmse(smo, data)
    assert nrmse.mean() < 0.7 * know_nothing_fn.mean(), "physical: better than no estimate"
    assert ltr_rmse(smo, data) < 0.5 * know_nothing_ltr
    assert nrmse.max() < nrmse_max, "regression bound"
    assert ltr_rmse(smo, data) < ltr_max, "regression bound"


@pytest.mark.parametrize("name", ["straight-iso-c", "pothole", "lane-change", "measured-road"])
def test_wheel_loads_meet_the_2_percent_goal_in_the_papers_setting(vehicle, name):
    """The paper's setting: the observer's model is the plant's and y = q is measured
    exactly and fast (1 kHz). There the SMO reaches the 2 % goal; through CAN.md's
    10 ms frames it cannot (docs/studies.md's sensor-rate study says why)."""
    nrmse = smo_fn_nrmse(vehicle, name, 1000.0, refined=False, seed=1)
    assert nrmse.max() <= 0.02


def test_the_kalman_filter_meets_the_2_percent_goal_in_the_papers_setting(vehicle):
    """The same for the road-state Kalman filter, its gains designed for the 1 ms sample period
    and ideal sensors (gains_for_rate): straight-iso-c, the roughest of the four
    (measured 1.21 %; with the bus's 10 ms designs it was 11.7 %)."""
    nrmse = smo_fn_nrmse(vehicle, "straight-iso-c", 1000.0, refined=False, seed=1, kalman=True)
    assert nrmse.max() <= 0.02


def test_ideal_measurements_carry_the_payload_level_offset(vehicle):
    """payload-offset on a flat road: with exact sensors whose zero is the nominal ride
    height, the SMO finds the heavier loads (through the level offset) almost exactly."""
    nrmse = smo_fn_nrmse(vehicle, "payload-offset", 100.0, refined=False, seed=1)
    assert nrmse.max() < 0.005


def test_gains_for_rate_speed_up_the_wheel_rows_at_the_same_damping():
    def omega(g, i):
        return np.sqrt(g.h1[i] * g.h2[i] / (g.eps1[i] * g.eps2[i]))

    def zeta(g, i):
        return 0.5 * np.sqrt(g.h1[i] * g.eps2[i] / (g.h2[i] * g.eps1[i]))

    base = ObserverGains()
    fast = gains_for_rate(base, 1000.0)
    assert omega(fast, 0) == pytest.approx(8 * omega(base, 0))
    assert zeta(fast, 0) == pytest.approx(zeta(base, 0))
    assert fast.tau1[0] == pytest.approx(base.tau1[0] / 8)
    assert fast.tau2[0] == pytest.approx(base.tau2[0] / 8)
    assert (fast.h1[1:], fast.h2[1:], fast.tau2[1:]) == (base.h1[1:], base.h2[1:], base.tau2[1:])
    assert gains_for_rate(base, 100.0) == base


def test_wheel_load_error_falls_as_the_sensor_rate_rises(vehicle):
    """Sampling is what limits the SMO at 100 Hz: every faster rate does better."""
    errs = [
        smo_fn_nrmse(vehicle, "pothole", rate, refined=False, seed=2).max()
        for rate in (100.0, 250.0, 500.0, 1000.0)
    ]
    assert all(a > b for a, b in itertools.pairwise(errs)), errs
    assert errs[0] > 2.5 * errs[-1], errs


def test_steady_turn_ltr_is_unbiased(vehicle):
    data = simulate("steady-turn", seed=1)
    est = run_estimator(SlidingModeObserver(vehicle), data)
    steady = data.truth.t > 10
    axles_true, _ = ltr(data.truth.fn[steady])
    bias = est.ltr_axles[steady].mean(0) - axles_true.mean(0)
    assert np.abs(bias).max() < 0.01
    assert axles_true.mean(0).min() > 0.4, "a real turn (0.2 g)"


def test_missing_entries_are_predicted_through_stale_inputs_are_invalid(vehicle):
    """A dropped frame (NaN entries, inputs still fresh) is held at its last value and
    the estimate stays valid; stale inputs (fresh = False) make it invalid."""
    obs = make_estimator("smo", vehicle)
    for k in range(100):
        q = np.full(8, 1e-4 * k)
        e = obs.step(Measurement(k * 0.01, q, 0.0), 0.01)
    assert e.valid
    bad = np.full(8, 1e-4 * 100)
    bad[3] = np.nan
    e = obs.step(Measurement(1.0, bad, np.nan), 0.01)
    assert e.valid and np.isfinite(e.fn).all()
    assert e.q[3] == pytest.approx(1e-4 * 99) and e.q[2] == pytest.approx(1e-4 * 100)
    assert obs.missing == 2  # one level entry, one a_y
    e = obs.step(Measurement(1.01, np.full(8, 0.0101), 0.0, fresh=False), 0.01)
    assert not e.valid
    assert obs.step(Measurement(1.02, np.full(8, 0.0102), 0.0), 0.01).valid


def test_convergence_wait_starts_with_the_first_usable_measurement(vehicle):
    obs = make_estimator("smo", vehicle)
    gap = np.full(8, np.nan)
    for k in range(100):  # one second with nothing usable
        assert not obs.step(Measurement(k * 0.01, gap, np.nan), 0.01).valid
    t0 = 1.0  # the first usable measurement: the wait of converge_s starts here
    converge_s = obs.gains.converge_s
    steps = round(converge_s / 0.01)
    for k in range(steps):
        assert not obs.step(Measurement(t0 + k * 0.01, np.zeros(8), 0.0), 0.01).valid
    assert obs.step(Measurement(t0 + converge_s, np.zeros(8), 0.0), 0.01).valid
    with pytest.raises(EstimationError, match="x0"):
        obs.reset(np.full(16, np.nan))


def test_gain_table_validation():
    assert ObserverGains.from_table({"substeps": 5}).substeps == 5
    with pytest.raises(ConfigError, match=r"observer\.h1"):
        ObserverGains.from_table({"h1": [1.0, -1.0, 1.0]})
    with pytest.raises(ConfigError, match=r"unknown key 'observer\.gain'"):
        ObserverGains.from_table({"gain": 1})
    with pytest.raises(ConfigError, match=r"observer\.h2\[1\]. \(heave\) must be a number"):
        ObserverGains.from_table({"h2": [1.0, "x", 1.0]})
    with pytest.raises(ConfigError, match=r"observer\.road_bw' must be >= 0"):
        ObserverGains.from_table({"road_bw": -1.0})
    assert ObserverGains.from_table({"road_bw": 0}).road_bw == 0.0


KF = ObserverGains()
"""The file's defaults, run by the road-state Kalman filter below."""


def test_kf_cycle_matches_the_reference(vehicle):
    """Random states, innovations inside and outside the boundary layer, missing entries."""
    obs = RoadStateKalmanFilter(vehicle, KF)
    w, sc = obs.m.wheel, obs.m.scalar
    rng = np.random.default_rng(5)
    outside = 0
    for k in range(24):
        block = k % N_GRID * KF_BLOCK
        g = obs.gain_table[block : block + KF_BLOCK]
        sizes = ((0.01, 8), (0.1, 8), (0.01, 12), (0.5, 2), (0.002, 4))
        x = np.concatenate([rng.normal(0, s, n) for s, n in sizes])
        y = x[:8] + rng.normal(0, 0.003, 8)
        if k % 3 == 0:
            y[rng.integers(8)] = np.nan
        yp = x[18:22] - x[30:] + rng.normal(0, 0.002, 4)  # the preview, or none
        if k % 2 == 1:
            yp[rng.integers(4)] = np.nan
        am0, am1 = rng.normal(0, 2, 2)
        x1, x2, ur, sr = x[:8].copy(), x[8:16].copy(), x[16:22].copy(), x[22:28].copy()
        d, b = np.r_[np.zeros(6), x[28:30]], x[30:].copy()
        f, fn, phi = np.zeros(8), np.zeros(6), np.zeros(8)
        start = k % 4 == 2  # with a complete preview (odd k have a NaN in it)
        ms = kf_cycle(x1, x2, ur, sr, d, b, y, yp, start, am0, am1, 0.01, 2, g, w, sc, f, fn, phi)
        x_ref, fn_ref, ms_ref = kf_cycle_reference(x, y, yp, start, am0, am1, 0.01, 2, g, obs.m)
        got = np.concatenate([x1, x2, ur, sr, d[6:], b])
        np.testing.assert_allclose(got, x_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fn, fn_ref, rtol=1e-9, atol=1e-6)
        assert ms == pytest.approx(ms_ref, rel=1e-9, nan_ok=True)
        assert (d[:6] == 0).all()
        outside += int((np.abs(y - x[:8]) > g[KF_EPS, :8]).sum())
    assert outside > 0, "the sign injection was exercised"


def test_kf_gains_come_from_the_sensor_figures_and_the_vehicle(vehicle):
    """A stable steady-state design; noisier levels get a smaller level gain, a stiffer
    tyre another gain, a rougher design road a faster road state."""
    m = model_arrays(vehicle)
    road = 128e-6 * 22.0  # class B/C at 80 km/h [m³/s]
    k, sigma = kf_design(m, KF, road)
    assert k.shape == (N_KF, 8)
    assert (sigma[:6] > KF.level_noise_m).all()  # the innovation: noise + prediction
    noisy, _ = kf_design(m, replace(KF, level_noise_m=0.8e-3), road)
    assert (np.diag(noisy)[:6] < 0.9 * np.diag(k)[:6]).all()
    rough, _ = kf_design(m, KF, 8 * road)
    assert np.abs(rough[16:22, :6]).max() > 1.5 * np.abs(k[16:22, :6]).max()
    axles = [replace(a, kt=2 * a.kt) for a in vehicle.axles]
    stiff, _ = kf_design(model_arrays(replace(vehicle, axles=axles)), KF, road)
    assert np.abs(stiff - k).max() > 0.01 * np.abs(k).max()
    # the table: one design per road input, their innovation variances rising with it
    table = kf_gain_table(m, KF, np.repeat([0.0, 3.8, 11.0], 2))
    roads = road_inputs(KF)
    assert roads[0] == pytest.approx(16e-6 * 8.0) and roads[-1] == pytest.approx(1024e-6 * 30.0)
    k3, sigma3 = kf_design(m, KF, float(roads[3]))
    knp = 3 * KF_BLOCK + KF_KNP
    np.testing.assert_array_equal(table[knp : knp + N_KF, :8], k3)
    eps = table[3 * KF_BLOCK + KF_EPS, :8]
    np.testing.assert_allclose(eps, KF.layer_sigmas * sigma3)
    assert (np.diff(table[KF_S2, :N_GRID]) > 0).all()


def test_kf_converges_in_finite_time_from_a_wrong_start(vehicle, sensed):
    """Velocities 5 cm/s wrong and levels 2 cm wrong (far outside the layer): by
    converge_s the rates and the wheel loads are those of a run started right (the
    eval's criterion: loads within 1 % of Fc), and the rates track the plant's."""
    data = sensed("lane-change", 2, noiseless=True)
    right = run_estimator(RoadStateKalmanFilter(vehicle, KF), data)
    obs = RoadStateKalmanFilter(vehicle, KF)
    q0 = data.measurements[0].q + np.r_[np.full(6, 0.02), 0.0, 0.0]
    obs.reset(np.concatenate([q0, np.full(8, 0.05)]))
    wrong = run_estimator(obs, data)
    t = data.truth.t
    late = t > t[0] + KF.converge_s
    assert np.abs(wrong.qd - right.qd)[0, 6:].min() > 0.02, "starts wrong"
    assert np.abs(wrong.qd - right.qd)[late].max() < 0.01
    assert (np.abs(wrong.fn - right.fn)[late] < 0.01 * data.fc).all()
    err = np.abs(right.qd - data.truth.qd)
    assert err[late, 6:].max() < 0.01, "heave and roll rates"
    wheel_rms = np.sqrt((err[late, :6] ** 2).mean(0))
    assert (wheel_rms < 0.4 * data.truth.qd[late, :6].std(0)).all()


def test_the_sign_injection_reaches_the_layer_sooner(vehicle):
    """A level that jumps by 3 cm (a matched disturbance far beyond the noise): with the
    injection outside the layer the estimate is back inside it in fewer cycles than
    with the linear (Kalman) correction alone (outer_gain = 0)."""

    def cycles_to_layer(gains: ObserverGains) -> int:
        obs = RoadStateKalmanFilter(vehicle, gains)
        eps = obs.gain_table[KF_EPS::KF_BLOCK][:N_GRID, :8]
        q = np.zeros(8)
        for k in range(20):
            obs.step(Measurement(k * 0.01, q, 0.0), 0.01)
        q = q.copy()
        q[2] = 0.03
        for k in range(200):
            e = obs.step(Measurement(0.2 + k * 0.01, q, 0.0), 0.01)
            if np.abs(q - obs.x1).max() <= eps.min() and np.isfinite(e.fn).all():
                return k
        return 200

    linear = cycles_to_layer(replace(KF, outer_gain=0.0))
    sliding = cycles_to_layer(KF)
    assert sliding < linear < 200, (sliding, linear)


@pytest.mark.parametrize(
    ("name", "bound"),
    [
        ("straight-iso-c", 0.095),
        ("j-turn", 0.086),
        ("steady-turn", 0.029),
        ("payload-offset", 0.012),
    ],
)
def test_kf_wheel_loads_beat_the_smo_and_the_naive_estimate(vehicle, name, bound):
    """Seed 1, CAN.md noise: the road-state Kalman filter is more accurate than the SMO
    (9.65 / 9.28 / 3.80 / 3.13 %) and than the naive estimate (14.1 / 9.28 / 3.26 /
    1.37 %), and meets its regression bound (measured 9.31 / 8.41 / 2.64 / 1.08 %)."""
    data = simulate(name, seed=1)
    model = fn_nrmse(run_estimator(SlidingModeObserver(vehicle), data), data).max()
    naive = fn_nrmse(run_estimator(make_estimator("naive", vehicle), data), data).max()
    aware = fn_nrmse(run_estimator(RoadStateKalmanFilter(vehicle, KF), data), data).max()
    assert aware < model
    assert aware < naive
    assert aware < bound, "regression bound"


def test_the_design_follows_the_road(vehicle):
    """The innovation picks a smoother design on steady-turn (class A, 60 km/h) than on
    straight-iso-c (class C, 80 km/h), inside the range; every design between two
    neighbours on the grid is stable (spectral radius of the closed loop < 1)."""
    chosen = {}
    for name in ("steady-turn", "straight-iso-c"):
        obs = RoadStateKalmanFilter(vehicle, KF)
        run_estimator(obs, simulate(name, seed=1, duration_s=10.0))
        chosen[name] = float(obs.v2[1])
    assert 0 < chosen["steady-turn"] < chosen["straight-iso-c"] - 1 < N_GRID - 2, chosen
    table = obs.gain_table
    phi = scipy.linalg.expm(_linear_model(obs.m, corner_frequency(KF)) * 0.01)
    c = np.zeros((8, N_KF))
    c[:, :8] = np.eye(8)
    phi_pv = scipy.linalg.block_diag(phi, np.eye(4))  # with the preview and its offsets
    c_pv = np.zeros((KF_COLS, N_KF_PV))
    c_pv[:8, :8] = np.eye(8)
    c_pv[8:, 18:22] = np.eye(4)
    c_pv[8:, N_KF:] = -np.eye(4)
    for k in range(N_GRID - 1):
        for a in (0.0, 0.5):
            block = np.empty((KF_BLOCK, KF_COLS))
            s2 = table[KF_S2, k] ** (1 - a) * table[KF_S2, k + 1] ** a
            assert _interpolate_design(table, s2, block) == pytest.approx(k + a)
            loop = (np.eye(N_KF) - block[KF_KNP : KF_KNP + N_KF, :8] @ c) @ phi
            assert np.abs(np.linalg.eigvals(loop)).max() < 1.0
            loop = (np.eye(N_KF_PV) - block[:N_KF_PV] @ c_pv) @ phi_pv
            assert np.abs(np.linalg.eigvals(loop)).max() < 1.0


def test_a_block_runs_the_kf_as_its_steps(vehicle, sensed):
    """The pipeline over a block equals its steps bit for bit with the road-state Kalman
    filter, through missing entries, a stale stretch and a gap (restart)."""
    data = sensed("lane-change", 1)
    ms = data.measurements[:900]
    t = np.array([m.t for m in ms])
    q = np.array([m.q for m in ms])
    q[100:103, 2] = np.nan
    am = np.array([m.ay_meas for m in ms])
    am[200] = np.nan
    fresh = np.ones(len(ms), bool)
    fresh[300:320] = False
    t[600:] += 0.3
    dt = np.diff(t, prepend=t[0] - 0.01)
    speed = np.array([m.speed for m in ms])
    speed[400:405] = np.nan  # the preview's distances lost: it starts over
    assert np.nanmin(speed) > 15.0
    pipe = RolloverPipeline(vehicle, "kf")
    want = [
        pipe.step(Measurement(t[i], q[i], am[i], speed[i], bool(fresh[i])), dt[i]).estimate
        for i in range(len(ms))
    ]
    fast = RolloverPipeline(vehicle, "kf")
    got = fast.run(t, q, am, speed, fresh, dt)
    assert pipe.estimator.restarts == fast.estimator.restarts == 1
    for name in ("qd", "qdd", "fn", "u", "ltr_axles", "q"):
        np.testing.assert_array_equal(
            getattr(got, name), np.array([getattr(e, name) for e in want])
        )
    np.testing.assert_array_equal(got.valid, [e.valid for e in want])
    model = RolloverPipeline(vehicle).run(t, q, am, speed, fresh, dt)
    assert not np.array_equal(model.fn, got.fn), "the estimator matters"


@pytest.mark.parametrize("form", ["model", "noise-aware"])
def test_the_former_form_key_is_refused_naming_the_kf(form, vehicle, tmp_path):
    """Issue 20: ``[observer] form`` is gone (the noise-aware form is the estimator kf):
    a table or a vehicle file that still has it is refused, naming the key, the file and
    what to run instead."""
    with pytest.raises(ConfigError, match=r"\[observer\]: key 'observer\.form' is gone"):
        ObserverGains.from_table({"form": form})
    text = (Path(__file__).parents[1] / "service" / "vehicle.toml").read_text()
    old = tmp_path / "old.toml"
    old.write_text(text.replace("\n[observer]\n", f'\n[observer]\nform = "{form}"\n'))
    gone = r"old\.toml: key 'observer\.form' is gone.*--estimator kf"
    with pytest.raises(ConfigError, match=gone):
        load_vehicle_file(str(old))


def test_gain_validation_and_substeps():
    with pytest.raises(ConfigError, match=r"observer\.level_noise_m' must be > 0"):
        ObserverGains.from_table({"level_noise_m": 0.0})
    assert ObserverGains().substeps_for(0.02, kalman=True) == 4
    assert ObserverGains().substeps_for(0.02) == 20


def test_the_start_up_gains_are_the_kalman_transient(vehicle):
    """From an uncertain start the gains start higher and fall to the steady-state
    gain of the same design: the motion and road rows within the N_START cycles, the
    unknown heave and roll accelerations (random walks) on their way down."""
    m = model_arrays(vehicle)
    road = float(road_inputs(KF)[N_GRID // 2])
    k_ss, _ = kf_design(m, KF, road)
    k = start_gains(m, KF, road)
    assert k.shape == (N_START, N_KF, 8)
    table = RoadStateKalmanFilter(vehicle, KF).gain_table  # where kf_step reads them
    for c in (0, 7, N_START - 1):
        np.testing.assert_array_equal(
            table[KF_START + c * N_KF : KF_START + (c + 1) * N_KF, :8], k[c]
        )
    assert (np.diag(k[0][:8]) > np.diag(k_ss[:8])).all()
    np.testing.assert_allclose(k[-1][:28], k_ss[:28], atol=0.01 * np.abs(k_ss).max())
    d_rows = [k[i][[28, 29], [6, 7]] for i in (N_START // 2, N_START - 1)]
    assert (d_rows[0] > d_rows[1]).all() and (d_rows[1] > k_ss[[28, 29], [6, 7]]).all()


@pytest.mark.parametrize(("factor", "fast"), [(10.0, True), (1.0, False)])
def test_a_wrong_start_converges_as_fast_as_the_smo(vehicle, sensed, factor, fast):
    """eval's criterion (loads within 1 % of Fc of a run started right, from eval's
    wrong start): the start-up gains bring the road-state Kalman filter there within
    the SMO's 0.10 s (measured 0.08 s); with the steady-state gain from the first cycle
    (start_sigma_factor = 1) it takes longer (0.15 s)."""
    data = sensed("lane-change", 1, 3.0)
    gains = replace(KF, start_sigma_factor=factor)
    right = run_estimator(RoadStateKalmanFilter(vehicle, gains), data)
    obs = RoadStateKalmanFilter(vehicle, gains)
    obs.reset(np.concatenate([data.measurements[0].q, np.zeros(8)]) + WRONG_START)
    wrong = run_estimator(obs, data)
    off = (np.abs(wrong.fn - right.fn) > CONVERGED_FRACTION * data.fc).any(axis=1)
    t = data.truth.t
    settled = t[np.nonzero(off)[0][-1] + 1] - t[0]
    assert (settled <= 0.10) == fast, settled


NO_Y = np.full(8, np.nan)
"""No measurement this cycle (the spring rate's identification holds)."""


def test_the_weighing_scales_the_roll_centre_transfer_by_the_levels(vehicle):
    """A trailer group 2 cm low on both sides carries 2·ks·0.02/g more sprung mass: its
    roll-centre coefficient grows by that share of its sprung part, the other groups
    keep theirs; the ratio is held within 0.5 … 2; with weigh_s = 0 nothing changes."""
    obs = RoadStateKalmanFilter(vehicle, KF)
    g, w = obs.gain_table[KF_W : KF_W + N_ID], obs.m.wheel  # the identification table
    st = np.zeros((N_ST, 8))
    st[YP, 4:6] = -0.02
    out = onboard_table(st, g, w, NO_Y, 0.0, 0.01, math.nan)
    ax = vehicle.axles[2]
    extra = 2 * ax.ks * 0.02 / vehicle.g
    want = w[4, GEO] + extra * vehicle.h_rc / ax.track_m
    assert out[4, GEO] == pytest.approx(want) and out[5, GEO] == pytest.approx(want)
    np.testing.assert_array_equal(out[:4], w[:4])
    others = [k for k in range(w.shape[1]) if k not in (GEO, Q0)]  # Q0: the mean level
    np.testing.assert_array_equal(out[:, others], w[:, others])
    assert st[WM, 3] == 1.0 and st[WM, 2] == pytest.approx(-0.02)  # started at the level
    st[YP, 4:6] = 0.0  # then a first-order filter of weigh_s: one 10 ms step of 1/1000
    onboard_table(st, g, w, NO_Y, 0.0, 0.01, math.nan)
    assert st[WM, 2] == pytest.approx(-0.02 * (1 - 0.01 / KF.weigh_s))
    st[:] = 0.0
    st[YP, 4:6] = -1.0  # a metre low: absurd, held at twice the sprung mass
    out = onboard_table(st, g, w, NO_Y, 0.0, 0.01, math.nan)
    assert out[4, GEO] == pytest.approx(w[4, GEO] + ax.sprung_kg * vehicle.h_rc / ax.track_m)
    off = RoadStateKalmanFilter(vehicle, replace(KF, weigh_s=0.0)).gain_table[KF_W:]
    assert onboard_table(st, off, w, NO_Y, 0.0, 0.01, math.nan) is w


@pytest.mark.parametrize(
    ("case", "off", "without"),
    [({"sprung": 0.8}, "weigh_s", 0.06), ({"ks": 0.8}, "stiffness_s", 0.05)],
)
def test_the_onboard_identification_keeps_the_rollover_band_under_a_wrong_file(
    vehicle, case, off, without
):
    """The mismatch table's Ms −20 % (the observer's file 20 % light, the levels zeroed
    at its ride height) and ks −20 % on double-lane-change: with the onboard weighing,
    resp. the spring identification, the worst axle group's band error while |LTR| ≥
    0.5 is within the issue's 0.05 (measured 0.039 and 0.034), without it not (0.073
    and 0.055)."""
    wrong = mismatched(vehicle, **case)
    data = simulate("double-lane-change", seed=1, vehicle=vehicle, estimator_vehicle=wrong)
    gains = ObserverGains.from_table(wrong.sections["observer"])

    def worst(g: ObserverGains) -> float:
        band = ltr_band(run_estimator(RoadStateKalmanFilter(wrong, g), data), data)
        return max(x for x in band.axle_rmse_high if x is not None)

    assert worst(gains) < 0.045 and worst(replace(gains, **{off: 0.0})) > without


OLD_BODY_GAINS = {
    "h1": [1.2, 0.16, 0.08],
    "eps1": [0.002, 0.002, 0.001],
    "h2": [180.0, 1.6, 0.8],
    "eps2": [1.2, 0.08, 0.04],
}
"""The body rows' gains before issue 20 (h2 below a 20 % payload's unexplained weight)."""


def _invalid_and_diverged(estimator_vehicle, plant) -> tuple[float, int]:
    data = simulate("lane-change", seed=1, vehicle=plant, estimator_vehicle=estimator_vehicle)
    pipe = RolloverPipeline(estimator_vehicle, "smo")
    valid, diverged = [], 0
    for m, dt in data.steps():
        r = pipe.step(m, dt)
        valid.append(r.estimate.valid)
        diverged += int(r.diverged)
    late = np.array([m.t for m in data.measurements]) >= data.measurements[0].t + 1.0
    return float(1.0 - np.mean(np.array(valid)[late])), diverged


@pytest.mark.parametrize(
    ("file_scale", "plant_scale"), [(0.8, 1.0), (1.2, 1.0), (1.0, 0.35)], ids=str
)
def test_the_smo_injections_dominate_the_bounded_unknown_inputs(vehicle, file_scale, plant_scale):
    """Issue 20: with the file's sprung mass 20 % light or heavy, or an empty plant (× 0.35)
    against the full-load file, the SMO is valid on every cycle after the first second and
    never diverges on lane-change (its body rows' h2 above the unknown heave and roll
    accelerations, their layers holding the linear part's steady error); with the old
    body gains the file 20 % light was invalid a third of the time (12 divergences)."""
    wrong = mismatched(vehicle, sprung=file_scale)
    plant = mismatched(vehicle, sprung=plant_scale)
    invalid, diverged = _invalid_and_diverged(wrong, plant)
    assert invalid == 0.0 and diverged == 0, (invalid, diverged)
    if file_scale == 0.8:
        old, old_diverged = _invalid_and_diverged(with_observer(wrong, **OLD_BODY_GAINS), plant)
        assert old > 0.2 and old_diverged > 5, (old, old_diverged)


def test_the_weighing_takes_a_payload_out_of_the_smo_heave_row(vehicle):
    """smo_weighing: a truck at rest 2 cm low on every spring (a payload the file does not
    have): without the weighing the heave row's equivalent injection carries the springs'
    extra load, Σ 2·ks_j·0.02/Ms ≈ 2.4 m/s², as an unknown input; with it (the static
    spring load of the weighed payload out of the model) almost nothing, and the mass
    the weighing shows scales the body's mass in the model."""
    q = np.zeros(8)
    q[:7] = -0.02  # levels and heave 2 cm low, the wheels where they were

    def heave_injection(weighing: bool) -> float:
        obs = SlidingModeObserver(with_observer(vehicle, smo_weighing=weighing))
        for k in range(300):
            obs.step(Measurement(k * 0.01, q, 0.0, 20.0), 0.01)
        return float(obs.v2[6])

    extra = sum(2 * ax.ks * 0.02 for ax in vehicle.axles) / sum(a.sprung_kg for a in vehicle.axles)
    assert heave_injection(False) == pytest.approx(-extra, rel=0.05)
    assert abs(heave_injection(True)) < 0.05 * extra
    table = SlidingModeObserver(with_observer(vehicle, smo_weighing=True)).gain_table
    assert table.shape == (N_SMO_ROWS, 12) and table[SMO_ID + 1, 6] == 1.0 / KF.weigh_s
    assert not SlidingModeObserver(vehicle).gain_table[SMO_ID:].any()
