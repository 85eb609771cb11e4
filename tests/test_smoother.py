"""The offline smoother: its model, its compiled passes against filterpy, its accuracy
against the simulator's truth, and its handling of dropped frames, gaps and config.

Accuracy (seed 1, 20 s, CAN.md sensor noise, worst wheel, after 1 s), measured
when this file was written: straight-iso-c 3.28 % (live SMO 9.6 %), lane-change
2.26 % (live 5.6 %). The issue's goals are ≤ 3.5 % on class C (met, asserted)
and ≤ 2 % on class B (not met by 0.03–0.26 points: asserted as a strict xfail,
so the day it is met the test says so); the regression bounds sit ~5 % above
the measured figures.

Wheelbase preview (same runs, per wheel steer L/R, drive L/R, trailer L/R, %):
straight-iso-c 2.84 2.88 3.23 3.27 2.67 2.76 without, 2.82 2.87 3.18 3.23 2.62 2.72
with; lane-change 1.96 1.93 2.25 2.25 1.81 1.87 without, 1.96 1.93 2.04 2.04 1.61
1.68 with. The class B goal stays missed: worst wheel 2.04 % (drive), the steer
wheels at 1.96 %.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from service.analysis.chains import ChainBlock
from service.analysis.cycle_blocks import CycleArrays
from service.analysis.drive import _WindowedSmoother
from service.analysis.smoother import (
    ID,
    IU,
    N_X,
    Smoother,
    backward_pass,
    continuous_model,
    design,
    forward_pass,
    forward_pass_c,
    smooth,
    smoother_config,
    usable_q,
)
from service.errors import ConfigError, EstimationError
from service.estimation.estimator import Measurement
from service.estimation.inputs import SPEED_INPUT
from service.estimation.observer.cycle import SlidingModeObserver
from service.vehicle.model import GEO, ITH, IZ, N_DOF, S, centripetal_ay, derivatives, model_arrays
from service.vehicle.params import Vehicle
from sim.sensed import EstimationData, fn_nrmse, run_estimator, simulate

RUN_S = 20.0
BOUND = {"straight-iso-c": 0.0345, "lane-change": 0.0238}
"""Regression bounds on the worst-wheel NRMSE (measured 3.28 % and 2.26 %)."""
GOAL = {"straight-iso-c": 0.035, "lane-change": 0.02}
"""The issue's goals."""


@pytest.fixture(scope="module")
def runs() -> dict[str, EstimationData]:
    """The two sensed runs every accuracy test shares."""
    return {name: simulate(name, 1, RUN_S) for name in BOUND}


@pytest.fixture(scope="module")
def smoother(vehicle: Vehicle) -> Smoother:
    return Smoother(vehicle)


def _with_section(vehicle: Vehicle, table: dict[str, object]) -> Vehicle:
    return dataclasses.replace(vehicle, sections={**vehicle.sections, "smoother": table})


# ---------------------------------------------------------------------- model
def test_linear_model_is_the_kernel_linearised(vehicle: Vehicle) -> None:
    """A·x + B·a_m equals the compiled nominal kernel's q̈ near equilibrium."""
    a, b, dft = continuous_model(model_arrays(vehicle))
    m = model_arrays(vehicle)
    rng = np.random.default_rng(5)
    x = np.zeros(N_X)
    x[:N_DOF] = rng.normal(0, 1e-3, N_DOF)
    x[ITH] = 2e-4
    x[N_DOF : 2 * N_DOF] = rng.normal(0, 1e-2, N_DOF)
    x[IU:ID] = rng.normal(0, 1e-3, 6)
    am = 0.3
    qdd, fn = np.empty(N_DOF), np.empty(6)
    ay = float(centripetal_ay(am, x[ITH], vehicle.g))
    derivatives(
        x[:N_DOF], x[N_DOF : 2 * N_DOF], x[IU:ID], np.zeros(6), ay, m.wheel, m.scalar, qdd, fn
    )
    lin = a @ x + b[:, 0] * am
    np.testing.assert_allclose(lin[N_DOF : 2 * N_DOF], qdd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lin[:N_DOF], x[N_DOF : 2 * N_DOF])
    geo = m.wheel[:, GEO] * m.wheel[:, S] * ay
    np.testing.assert_allclose(m.fc + geo + dft @ x, fn, rtol=1e-9)
    assert qdd[IZ] != 0.0


# ---------------------------------------------------------------------- passes vs filterpy
def test_compiled_passes_equal_filterpy(
    smoother: Smoother, runs: dict[str, EstimationData]
) -> None:
    """The steady-state forward pass (with inputs) equals filterpy's KalmanFilter
    started at the steady-state covariance, and the backward pass (no inputs) equals
    filterpy's rts_smoother, to rounding."""
    des = smoother.design
    data = runs["lane-change"]
    ms = data.measurements[:300]
    y = usable_q(np.array([m.q for m in ms]), np.array([m.fresh for m in ms]))
    y = y[np.isfinite(y).all(axis=1)][:200]
    m = len(y)
    b = 6
    bins = np.full(m, b, np.int64)
    x0 = np.zeros(N_X)
    x0[:N_DOF] = y[0]
    c = np.zeros((N_DOF, N_X))
    c[:, :N_DOF] = np.eye(N_DOF)
    rng = np.random.default_rng(2)
    for with_inputs in (True, False):
        inputs = rng.normal(0, 1.0, (m, des.bd.shape[1])) if with_inputs else np.zeros((m, 7))
        xf = np.empty((m, N_X))
        forward_pass(y, inputs, bins, des.phi, des.bd, des.k, x0, xf)
        kf = KalmanFilter(N_X, N_DOF, dim_u=inputs.shape[1])
        kf.F, kf.B, kf.H, kf.R, kf.Q = des.phi, des.bd, c, des.r, des.qd[b]
        kf.x, kf.P = x0.copy(), des.p[b].copy()
        xs, ps = np.empty((m, N_X)), np.empty((m, N_X, N_X))
        for t in range(m):
            if t:
                kf.predict(u=inputs[t])
            kf.update(y[t])
            xs[t], ps[t] = kf.x, kf.P
        np.testing.assert_allclose(xf, xs, rtol=1e-7, atol=1e-10)
        if not with_inputs:
            ref, *_ = kf.rts_smoother(xs, ps, np.repeat(des.phi[None], m, 0), None)
            backward_pass(xf, inputs, bins, des.phi, des.bd, des.g)
            np.testing.assert_allclose(xf, ref, rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("name", list(BOUND))
def test_smoothed_loads_beat_the_live_observer(
    name: str, runs: dict[str, EstimationData], vehicle: Vehicle, smoother: Smoother
) -> None:
    data = runs[name]
    s = smoother.smooth(data.measurements, data.dts)
    nrmse = fn_nrmse(s, data)
    live = fn_nrmse(run_estimator(SlidingModeObserver(vehicle), data), data)
    assert nrmse.max() <= BOUND[name]
    assert nrmse.max() <= 0.5 * live.max()
    assert np.all(nrmse < live)
    assert s.fn.shape == (len(data.measurements), 6)
    assert s.ltr_axles.shape == (len(data.measurements), 3)


def test_class_c_goal(runs: dict[str, EstimationData], smoother: Smoother) -> None:
    data = runs["straight-iso-c"]
    assert (
        fn_nrmse(smoother.smooth(data.measurements, data.dts), data).max() <= GOAL["straight-iso-c"]
    )


@pytest.mark.xfail(
    strict=True, reason="measured 2.04 % on lane-change (drive wheels): the 2 % goal is not met"
)
def test_class_b_goal(runs: dict[str, EstimationData], smoother: Smoother) -> None:
    data = runs["lane-change"]
    assert fn_nrmse(smoother.smooth(data.measurements, data.dts), data).max() <= GOAL["lane-change"]


def test_damper_asymmetry_pass_is_worth_it(
    runs: dict[str, EstimationData], vehicle: Vehicle, smoother: Smoother
) -> None:
    """One pass over the nominal (symmetric) model is worse by most of a point."""
    data = runs["straight-iso-c"]
    nominal = Smoother(_with_section(vehicle, {"plant_dampers": False}))
    one = fn_nrmse(nominal.smooth(data.measurements, data.dts), data).max()
    two = fn_nrmse(smoother.smooth(data.measurements, data.dts), data).max()
    assert two < one - 0.005


# ---------------------------------------------------------------------- wheelbase preview
PREVIEW_GAIN = {"straight-iso-c": 0.0002, "lane-change": 0.0015}
"""Least drop of each rear wheel's NRMSE with the preview [-] (measured 0.04–0.05 and
0.19–0.21 points)."""


@pytest.mark.parametrize("name", list(BOUND))
def test_preview_lowers_the_rear_wheels_error(
    name: str, runs: dict[str, EstimationData], vehicle: Vehicle, smoother: Smoother
) -> None:
    data = runs[name]
    without = Smoother(_with_section(vehicle, {"preview": False}))
    before = fn_nrmse(without.smooth(data.measurements, data.dts), data)
    after = fn_nrmse(smoother.smooth(data.measurements, data.dts), data)
    assert np.all(after[2:] <= before[2:] - PREVIEW_GAIN[name])
    np.testing.assert_allclose(after[:2], before[:2], rtol=0.01)


def test_without_speed_the_preview_changes_nothing(
    runs: dict[str, EstimationData], vehicle: Vehicle, smoother: Smoother
) -> None:
    data = runs["lane-change"]
    ms = data.measurements
    cols = (
        np.array([m.q for m in ms], float),
        np.array([m.ay_meas for m in ms], float),
        np.full(len(ms), np.nan),
        np.array([m.fresh for m in ms], bool),
        np.asarray(data.dts or [0.01] * len(ms), float),
    )
    without = Smoother(_with_section(vehicle, {"preview": False}))
    a, b = smoother.smooth_arrays(*cols), without.smooth_arrays(*cols)
    np.testing.assert_array_equal(a.fn, b.fn)
    np.testing.assert_array_equal(a.u, b.u)


def _stale_speed(ms: list[Measurement], lo: int, hi: int) -> tuple[list, list]:
    """The cycles lo..hi with CCVS1 stale (its speed held by the parser), and the same
    cycles with no speed at all."""
    stale, none = list(ms), list(ms)
    for k in range(lo, hi):
        flags = list(ms[k].inputs_fresh)
        flags[SPEED_INPUT] = False
        stale[k] = dataclasses.replace(ms[k], speed=ms[lo - 1].speed, inputs_fresh=tuple(flags))
        none[k] = dataclasses.replace(ms[k], speed=math.nan)
    return stale, none


def test_a_stale_speed_is_no_speed_to_the_preview(
    runs: dict[str, EstimationData], smoother: Smoother
) -> None:
    """While CCVS1 is stale the parser holds its last speed; the preview must not
    integrate it (bit-equal to no speed there), in smooth() and in analyze's windowed
    smoother (from the cycles' arrays)."""
    data = runs["lane-change"]
    stale, none = _stale_speed(list(data.measurements), 300, 600)
    a, b = smoother.smooth(stale, data.dts), smoother.smooth(none, data.dts)
    np.testing.assert_array_equal(a.fn, b.fn)
    held = [dataclasses.replace(m, inputs_fresh=none[k].inputs_fresh) for k, m in enumerate(stale)]
    assert not np.array_equal(smoother.smooth(held, data.dts).fn, a.fn)  # the test can fail
    windowed = [_windowed(smoother.vehicle, ms, data.dts) for ms in (stale, none)]
    np.testing.assert_array_equal(*windowed)


def _windowed(vehicle: Vehicle, ms: list[Measurement], dts) -> np.ndarray:
    """analyze's windowed smoother over the cycles of ms, one block: the wheel loads."""
    n = len(ms)
    cycles = CycleArrays(
        t=np.array([m.t for m in ms]),
        q=np.array([m.q for m in ms]),
        ay_meas=np.array([m.ay_meas for m in ms]),
        speed=np.array([m.speed for m in ms]),
        fresh=np.array([m.fresh for m in ms]),
        inputs_fresh=np.array([m.inputs_fresh for m in ms]),
        dt=np.asarray(dts, float),
        opened=np.zeros(n),
        closed_by=np.zeros(n, np.int8),
        restart=np.zeros(n, bool),
    )
    smoother = _WindowedSmoother(vehicle)
    smoother.push(ChainBlock(cycles, None))  # type: ignore[arg-type]  # results unused
    out = smoother.push(None)
    assert out is not None
    return out[1]


def test_previews_are_the_steer_road_a_wheelbase_back(vehicle: Vehicle, smoother: Smoother) -> None:
    """On a made-up state the previews are the steer road at s − x_m, and NaN before
    x_m is driven, below 1 m/s and after an unknown speed until x_m is driven again."""
    n = 400
    xs = np.zeros((n, N_X))
    xs[:, IU] = np.arange(n) * 1e-5  # left steer road: 10 µm per row
    xs[:, IU + 1] = -np.arange(n) * 1e-5
    speed = np.full(n, 20.0)  # 0.2 m a row: drive 19 rows, trailer 55 rows back
    speed[200] = np.nan
    speed[350:] = 0.5
    p = smoother._previews(xs, speed, np.zeros(n))
    x_m = [ax.x_m for ax in vehicle.axles]
    lag = [x_m[1] / 0.2, x_m[1] / 0.2, x_m[2] / 0.2, x_m[2] / 0.2]
    for j in range(4):
        lo = int(lag[j])  # the row at exactly x_m is NaN or not by rounding
        assert np.isnan(p[:lo, j]).all() and np.isfinite(p[lo + 1 : 200, j]).all()
        rows = np.arange(lo + 1, 200)
        sign = 1.0 if j % 2 == 0 else -1.0
        np.testing.assert_allclose(p[rows, j], sign * (rows - lag[j]) * 1e-5, atol=1e-12)
        assert np.isnan(p[200 : 201 + lo, j]).all()
        assert np.isfinite(p[202 + lo : 350, j]).all()
        assert np.isnan(p[350:, j]).all()


def test_general_forward_pass_is_the_plain_one(smoother: Smoother) -> None:
    des = smoother.design
    rng = np.random.default_rng(4)
    m = 50
    y = rng.normal(0, 1e-3, (m, N_DOF))
    y[5, 2] = np.nan
    inputs = rng.normal(0, 1.0, (m, 7))
    bins = np.full(m, 3, np.int64)
    c = np.zeros((N_DOF, N_X))
    c[:, :N_DOF] = np.eye(N_DOF)
    a, b = np.empty((m, N_X)), np.empty((m, N_X))
    forward_pass(y, inputs, bins, des.phi, des.bd, des.k, np.zeros(N_X), a)
    forward_pass_c(y, inputs, bins, des.phi, des.bd, des.k, c, np.zeros(N_X), b)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------------- missing data
def test_dropped_frames_and_a_gap(runs: dict[str, EstimationData], smoother: Smoother) -> None:
    """NaN entries, held (repeated) frames, a stale cycle and a 1 s gap: finite, and as
    accurate as the clean run away from the gap."""
    data = runs["lane-change"]
    rng = np.random.default_rng(11)
    meas = [dataclasses.replace(m, q=np.array(m.q, float)) for m in data.measurements]
    dts = list(data.dts or [0.01] * len(meas))
    for k in rng.choice(np.arange(1, len(meas)), 40, replace=False):
        meas[k].q[rng.integers(0, 8)] = np.nan
    for k in rng.choice(np.arange(1, len(meas)), 20, replace=False):
        meas[k].q[:4] = meas[k - 1].q[:4]  # a dropped tractor-level frame, held
    meas[300] = dataclasses.replace(meas[300], fresh=False)
    gap = slice(900, 1000)  # 1 s without any cycle
    keep = [k for k in range(len(meas)) if not gap.start <= k < gap.stop]
    dts[gap.stop] = 1.01
    out = smoother.smooth([meas[k] for k in keep], [dts[k] for k in keep])
    assert np.all(np.isfinite(out.fn)) and np.all(np.isfinite(out.u))
    assert np.all(np.isfinite(out.ltr_vehicle))
    fc = data.fc
    idx = np.array(keep)
    for lo, hi in ((100, 900), (1100, len(meas))):
        rows = (idx >= lo) & (idx < hi)
        err = out.fn[rows] - data.truth.fn[idx[rows]]
        assert (np.sqrt(np.mean(err**2, axis=0)) / fc).max() <= BOUND["lane-change"] * 1.1


def test_usable_q_drops_repeats_nan_and_stale() -> None:
    q0 = np.arange(8, dtype=float) * 1e-3
    q1 = q0.copy()
    q1[6] += 1e-4  # body motion moved, levels repeated
    q2 = q1 + 1e-4
    q2[2] = np.nan
    ms = [Measurement(0.0, q0, 0.0), Measurement(0.01, q1, 0.0), Measurement(0.02, q2, 0.0)]
    ms.append(Measurement(0.03, q2 + 1e-4, 0.0, fresh=False))
    y = usable_q(np.array([m.q for m in ms]), np.array([m.fresh for m in ms]))
    assert np.isnan(y[1, :6]).all() and np.isfinite(y[1, 6:]).all()
    assert np.isnan(y[2, 2]) and np.isfinite(np.delete(y[2], 2)).all()
    assert np.isnan(y[3]).all()


def test_bad_inputs_raise(vehicle: Vehicle) -> None:
    m = Measurement(0.0, np.zeros(8), 0.0)
    with pytest.raises(EstimationError, match="dts"):
        smooth([m, m], [0.01], vehicle)
    with pytest.raises(EstimationError, match="dt"):
        smooth([m], [0.0], vehicle)
    empty = smooth([Measurement(0.0, np.full(8, np.nan), math.nan)], [0.01], vehicle)
    assert np.isnan(empty.fn).all()


# ---------------------------------------------------------------------- config
def test_config_defaults_and_validation(vehicle: Vehicle) -> None:
    cfg = smoother_config(_with_section(vehicle, {"road_gd0_m3": 64e-6, "plant_dampers": False}))
    assert cfg["road_gd0_m3"] == 64e-6 and cfg["plant_dampers"] is False
    assert smoother_config(vehicle)["level_noise_m"] == 0.2e-3
    bad: list[tuple[dict[str, object], str]] = [
        ({"nope": 1.0}, "unknown key 'smoother.nope'"),
        ({"level_noise_m": "x"}, "smoother.level_noise_m' must be a number"),
        ({"level_noise_m": -1.0}, "must be > 0"),
        ({"speed_bins": 2.5}, "integer"),
        ({"plant_dampers": 1}, "true or false"),
        ({"preview": "yes"}, "true or false"),
        ({"preview_track_m": -1e-3}, "must be > 0"),
        ({"min_speed_m_s": 30.0}, "fallback_speed_m_s"),
        ({"max_gap_s": 0.001}, "max_gap_s"),
    ]
    for table, message in bad:
        with pytest.raises(ConfigError, match=message):
            smoother_config(_with_section(vehicle, table))


def test_design_is_solved_once_per_inputs(vehicle: Vehicle) -> None:
    """The same vehicle gets the same design back; other noise figures get their own."""
    first = design(vehicle)
    assert design(vehicle) is first
    noisier = dataclasses.replace(
        vehicle, sections={**vehicle.sections, "smoother": {"level_noise_m": 1e-3}}
    )
    other = design(noisier)
    assert other is not first
    assert not np.allclose(other.k, first.k)
