"""The onboard identification of the spring rate (service/estimation/stiffness.py): on an exact
heave law, on simulated drives with the file's rates off, its holds and restarts, and
what it does for the rollover band under the mismatch table's ks −20 %."""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
from vehicles import with_observer

from service.chain.pipeline import RolloverPipeline
from service.estimation.estimator import Measurement
from service.estimation.observer.cycle import RoadStateKalmanFilter, SlidingModeObserver
from service.estimation.observer.gains import ObserverGains
from service.estimation.observer.identification import onboard_table, weighed_mass
from service.estimation.observer.layout import KF_W, N_ID, N_ST, SID, WM, YP
from service.estimation.stiffness import (
    BETA,
    DC,
    DEADBAND,
    FILLED,
    MAX_FILL,
    N_RUN,
    OPEN,
    SETTLE_CYCLES,
    SID_SIZE,
    SUMS,
    T_W0,
    T_W3,
    WARM_CYCLES,
    spring_scale,
    stiffness_table,
    stiffness_update,
)
from service.vehicle.model import GEO, K3, KS, Q0
from sim.evaluation import mismatched
from sim.sensed import run_estimator, simulate

DT = 0.01
HEAVE_VAR = ObserverGains().heave_noise_m ** 2
ZERO = np.zeros(3)
"""The axle groups' mean levels [m]."""
SPEED = 20.0
KEPT = slice(SUMS, BETA + 1)
"""The sums and what they identified: what survives every restart."""


def _synthetic(
    vehicle,
    c: float,
    d: float,
    n: int,
    bias_m: float = 0.0,
    scale: float = 1.0,
    beta: float = 0.0,
    roll_m: float = 0.0,
) -> np.ndarray:
    """Measurements (n, 8) that obey Ms·z̈ = −c·Σks·(q + β·δ³) − d·Σcs·q̇ exactly, δ the
    level from its group's mean (bias_m): each level a sum of sines (0.7 … 2.5 Hz, up
    to 16 mm × scale, a different phase per wheel), plus a body roll (a slow sine of
    roll_m amplitude, left up when right down) and the bias [m]; the heave the
    double integral of the law (cumulative sums: exact at the sample instants up to the
    differences' O(dt²)); roll angle zero."""
    tab = _table(vehicle)
    ks, cs = tab[1, :6], tab[1, 6:]
    ms = sum(ax.sprung_kg for ax in vehicle.axles)
    t = np.arange(n) * DT
    dev = np.zeros((n, 6))
    for i in range(6):
        side = 1.0 if i % 2 == 0 else -1.0
        dev[:, i] = side * roll_m * np.sin(2 * math.pi * 0.05 * t)
        for f, amp in ((0.7, 8e-3), (1.3, 6e-3), (2.5, 2e-3)):
            dev[:, i] += amp * scale * np.sin(2 * math.pi * f * t + 0.9 * i + f)
    qd = np.gradient(dev, DT, axis=0)
    force = (c * (dev + beta * dev**3)) @ ks + d * (qd @ cs)
    zdd = -force / ms
    zd = np.concatenate([[0.0], np.cumsum(zdd[1:-1]) * DT])
    z = np.concatenate([[0.0], np.cumsum(zd) * DT])
    z -= np.polyval(np.polyfit(t, z, 1), t)  # the heave reading has no drift
    y = np.zeros((n, 8))
    y[:, :6] = dev + bias_m
    y[:, 6] = z
    return y


def _table(vehicle, stiffness_s: float = 30.0) -> np.ndarray:
    return stiffness_table(vehicle, stiffness_s, DT, HEAVE_VAR, 12)


def _identify(
    vehicle,
    y: np.ndarray,
    speed: float = SPEED,
    ref: np.ndarray = ZERO,
    prior: bool = True,
    linear: bool = False,
) -> tuple[float, float, np.ndarray]:
    """Run the regression over y (without the prior; or with the springs held linear
    by a huge weight on the cubic term's prior); the identified scale (before the dead
    band), β and the state."""
    tab = _table(vehicle)
    if not prior:
        tab[0, T_W0] = tab[0, T_W3] = 1e-9 * tab[0, T_W0]
    if linear:
        tab[0, T_W3] = 1e6 * tab[0, T_W0]
    sid = np.zeros(SID_SIZE)
    ms = sum(ax.sprung_kg for ax in vehicle.axles)
    used = 1.0
    for row in y:
        used = stiffness_update(sid, tab, row, ref, 0.0, DT, speed, ms)
    assert used == spring_scale(sid)
    return 1.0 + sid[DC], sid[BETA], sid


@pytest.mark.parametrize(("c", "beta"), [(0.8, 0.0), (1.0, 0.0), (1.25, 0.0), (1.0, 30.0)])
def test_the_regression_recovers_the_springs_of_an_exact_heave_law(vehicle, c, beta):
    """Levels 5 mm off the ride height (the axle groups' mean there), a slow 20 mm body
    roll and a heave built from the law with scale c, cubic coefficient β and the
    dampers 10 % off: without the prior, 60 s recover c within 0.5 % and β within
    3 /m² (the differences' O((ω·dt)²)); with it, c moves towards the file's rate by
    the prior's share of the sums (W0 / (S00 + W0), a few %)."""
    y = _synthetic(vehicle, c, 0.9, 6000, bias_m=5e-3, beta=beta, roll_m=0.02)
    got, got_beta, sid = _identify(vehicle, y, ref=np.full(3, 5e-3), prior=False)
    assert got == pytest.approx(c, rel=0.005)
    assert got_beta == pytest.approx(beta, abs=3.0)
    if beta == 0.0:
        pulled, _, _ = _identify(vehicle, y, ref=np.full(3, 5e-3))
        w0 = _table(vehicle)[0, T_W0]
        share = w0 / (sid[SUMS] + w0)
        assert 0.005 < share < 0.1
        want = c + share * (1.0 - c)
        assert pulled == pytest.approx(want, abs=0.3 * share * abs(1.0 - c) + 0.005)


def test_weak_excitation_leaves_the_file_springs_and_the_estimates_are_clipped(vehicle):
    """A road that hardly moves the body (levels 0.1 % of the test's) leaves the file's
    springs whatever the law (the prior); scales beyond 0.5 … 2 are held there, β
    within 0 … 100; a level beyond the linear range of its group's mean keeps the sums
    closed; stiffness_s = 0 is the file's springs."""
    weak, weak_beta, _ = _identify(vehicle, _synthetic(vehicle, 1.6, 1.0, 3000, scale=1e-3))
    assert weak == pytest.approx(1.0, abs=0.01) and weak_beta == pytest.approx(0.0, abs=1.0)
    assert _identify(vehicle, _synthetic(vehicle, 4.0, 1.0, 2000))[0] == 2.0
    assert _identify(vehicle, _synthetic(vehicle, 0.2, 1.0, 2000))[0] == 0.5
    soft = _synthetic(vehicle, 1.0, 1.0, 3000, beta=-300.0, roll_m=0.02)
    assert _identify(vehicle, soft, prior=False)[1] == 0.0
    far = _synthetic(vehicle, 1.25, 1.0, 2000)
    assert _identify(vehicle, far, ref=np.full(3, 0.07))[:2] == (1.0, 0.0)
    off = _table(vehicle, 0.0)
    assert stiffness_update(np.zeros(SID_SIZE), off, far[5], ZERO, 0.0, DT, SPEED, 36e3) == 1


def test_the_sums_wait_for_the_warm_up_and_the_settling(vehicle):
    """A started chain adds nothing to the sums before WARM_CYCLES, nor before the sums
    have been open SETTLE_CYCLES cycles in a row."""
    y = _synthetic(vehicle, 1.25, 1.0, 400)
    tab = _table(vehicle)
    sid = np.zeros(SID_SIZE)
    for k, row in enumerate(y[: WARM_CYCLES + 1]):
        stiffness_update(sid, tab, row, ZERO, 0.0, DT, SPEED, 36e3)
        assert not sid[KEPT].any() or k >= WARM_CYCLES
    assert sid[KEPT].any()  # open since the start: SETTLE_CYCLES < WARM_CYCLES
    sid[OPEN] = 0.0
    before = sid[KEPT].copy()
    for row in y[WARM_CYCLES + 1 : WARM_CYCLES + 1 + SETTLE_CYCLES]:
        stiffness_update(sid, tab, row, ZERO, 0.0, DT, SPEED, 36e3)
    np.testing.assert_array_equal(sid[KEPT], before)
    stiffness_update(sid, tab, y[WARM_CYCLES + 1 + SETTLE_CYCLES], ZERO, 0.0, DT, SPEED, 36e3)
    assert not np.array_equal(sid[KEPT], before)


@pytest.mark.parametrize(
    ("speed", "dt", "am", "restarts"),
    [
        (math.nan, DT, 0.0, False),  # no speed
        (0.5, DT, 0.0, False),  # below MIN_SPEED_M_S
        (SPEED, DT, 3.5, False),  # a hard turn
        (SPEED, DT, math.nan, False),  # no lateral acceleration
        (SPEED, 2 * DT, 0.0, True),  # not the designed period
    ],
)
def test_a_gated_cycle_leaves_the_sums_and_only_a_broken_period_restarts(
    vehicle, speed, dt, am, restarts
):
    """Each gate alone, on a chain whose sums are open and settled: the sums and the
    estimates do not move; the chain runs on, but for a cycle off the designed
    period, which restarts it."""
    y = _synthetic(vehicle, 1.25, 1.0, 3000)
    _, _, sid = _identify(vehicle, y)
    tab = _table(vehicle)
    before, n = sid[KEPT].copy(), sid[N_RUN]
    assert sid[OPEN] > SETTLE_CYCLES
    stiffness_update(sid, tab, y[0], ZERO, am, dt, speed, 36e3)
    np.testing.assert_array_equal(sid[KEPT], before)
    assert sid[N_RUN] == (0.0 if restarts else n + 1)
    assert sid[OPEN] == 0.0


def test_short_losses_are_filled_and_longer_ones_restart_the_chain(vehicle):
    """A reading lost for up to MAX_FILL cycles in a row is filled (a level held, the
    heave extrapolated: the chain runs on, the sums take the cycles); one more
    restarts the chain; the sums survive."""
    y = _synthetic(vehicle, 1.25, 1.0, 3000)
    _, _, sid = _identify(vehicle, y)
    tab = _table(vehicle)
    for entry in (3, 6):  # a level, the heave
        n = sid[N_RUN]
        for k in range(MAX_FILL):
            lost = y[k].copy()
            lost[entry] = math.nan
            stiffness_update(sid, tab, lost, ZERO, 0.0, DT, SPEED, 36e3)
            assert sid[N_RUN] == n + 1 + k and sid[FILLED] == k + 1
            assert np.isfinite(sid).all()
        kept = sid[KEPT].copy()
        stiffness_update(sid, tab, lost, ZERO, 0.0, DT, SPEED, 36e3)
        assert sid[N_RUN] == 0.0 and np.array_equal(sid[KEPT], kept)
        for row in y[: WARM_CYCLES + SETTLE_CYCLES]:
            stiffness_update(sid, tab, row, ZERO, 0.0, DT, SPEED, 36e3)


@pytest.mark.parametrize(("scale", "want"), [(0.8, 1.25), (1.0, 1.0), (1.2, 1 / 1.2)])
def test_the_observer_identifies_the_plant_spring_rate_on_a_rough_road(vehicle, scale, want):
    """The observer's file with every ks scaled, the plant at the true rates, CAN.md's
    sensor noise: after 20 s of class C road at 80 km/h the scale in use is the
    plant's over the file's less the dead band, within 3 % (measured 1.21, 1.00,
    0.87)."""
    wrong = mismatched(vehicle, ks=scale)
    data = simulate(
        "straight-iso-c", seed=2, duration_s=20.0, vehicle=vehicle, estimator_vehicle=wrong
    )
    obs = RoadStateKalmanFilter(wrong)
    run_estimator(obs, data)
    sid = np.zeros(SID_SIZE)
    sid[DC] = want - 1.0
    assert obs.spring_scale == pytest.approx(spring_scale(sid), rel=0.03)
    assert SlidingModeObserver(vehicle).spring_scale == 1.0  # the smo: the file's
    unweighed = RoadStateKalmanFilter(mismatched(with_observer(vehicle, weigh_s=0.0), ks=scale))
    run_estimator(unweighed, data)  # no weighing, no mass: no identification
    assert unweighed.spring_scale == 1.0 and unweighed.spring_cubic == 0.0


def test_the_observer_scales_its_springs_and_the_weighing_by_the_identified_rate(vehicle):
    """With c = 1.25 in use (1.28 identified, less the dead band) and β = 30 /m²: the
    wheel table's spring rates are 1.25 × the file's, its cubic coefficients 1.28·30·ks
    (as identified) about each group's mean level, the weighing's mass change per
    metre of mean level is 1.25 × −2·ks/g (in the regression's mass and in the
    roll-centre coefficient); the other columns are the file's."""
    obs = RoadStateKalmanFilter(vehicle)
    g, w = obs.gain_table[KF_W : KF_W + N_ID], obs.m.wheel  # the identification table
    st = np.zeros((N_ST, 8))
    st[SID + DC // 8, DC % 8] = 0.25 + DEADBAND
    st[SID + BETA // 8, BETA % 8] = 30.0
    st[YP, 4:6] = st[WM, 2] = -0.02  # the trailer group 2 cm low, its mean there
    st[WM, 3] = 1.0
    ax = vehicle.axles[2]
    extra = 1.25 * 2 * ax.ks * 0.02 / vehicle.g
    ms = sum(a.sprung_kg for a in vehicle.axles)
    assert weighed_mass(st, g, 1.25) == pytest.approx(ms + extra)
    out = onboard_table(st, g, w, np.full(8, np.nan), 0.0, DT, math.nan)
    np.testing.assert_allclose(out[:, KS], 1.25 * w[:, KS])
    want = w[4, GEO] + extra * vehicle.h_rc / ax.track_m
    assert out[4, GEO] == pytest.approx(want) and out[5, GEO] == pytest.approx(want)
    np.testing.assert_allclose(out[:, K3], (1.25 + DEADBAND) * 30.0 * w[:, KS])
    np.testing.assert_array_equal(out[:, Q0], [0.0, 0.0, 0.0, 0.0, -0.02, -0.02])
    keep = [k for k in range(w.shape[1]) if k not in (KS, GEO, K3, Q0)]
    np.testing.assert_array_equal(out[:, keep], w[:, keep])


@pytest.mark.parametrize(
    ("identified", "used"), [(1.02, 1.0), (0.975, 1.0), (1.25, 1.22), (0.8, 0.83)]
)
def test_the_observer_uses_the_identified_scale_less_a_dead_band(identified, used):
    """Within ±3 % of the file's rate the identification's own scatter: not used; beyond,
    the deviation less 3 %."""
    sid = np.zeros(SID_SIZE)
    sid[DC] = identified - 1.0
    assert spring_scale(sid) == pytest.approx(used)


def test_a_gap_restart_keeps_the_identified_rate_and_the_weighing_a_reset_does_not(vehicle):
    """After a gap (dt > max_gap_s) the observer restarts from the measurement but the
    vehicle has not changed: the spring rate in use and the weighing's mean levels are
    kept (the weighing's filter takes one cycle's step: a gap is not integrated);
    reset() starts them over."""
    wrong = mismatched(vehicle, ks=0.8)
    data = simulate(
        "straight-iso-c", seed=2, duration_s=20.0, vehicle=vehicle, estimator_vehicle=wrong
    )
    obs = RoadStateKalmanFilter(wrong)
    run_estimator(obs, data)
    used, levels = obs.spring_scale, obs._st[WM].copy()
    assert used > 1.15 and levels[3] == 1.0
    last = data.measurements[-1]
    kept = obs._st[SID:].ravel()[KEPT].copy()
    # a first cycle after the gap that cannot start the observer: the chain stays
    # restarted (its readings before the gap are not the last ones)
    other = copy.deepcopy(obs)
    lost = last.q.copy()
    lost[3] = math.nan
    other.step(replace(last, t=last.t + 1.0, q=lost), 1.0)
    other.step(replace(last, t=last.t + 1.01), DT)
    assert other.restarts == 1 and other._st[SID:].ravel()[N_RUN] == 1.0
    obs.step(replace(last, t=last.t + 1.0), 1.0)
    assert obs.restarts == 1 and obs.spring_scale == used
    sid = obs._st[SID:].ravel()
    # the restart's cycle is the chain's first; the weighing's filter takes one nominal
    # cycle's step, as every estimator integrates one cycle after a gap, never the gap
    assert sid[N_RUN] == 1.0 and np.array_equal(sid[KEPT], kept)
    step = DT / ObserverGains().weigh_s
    group = last.q[:6].reshape(3, 2).mean(axis=1)
    np.testing.assert_allclose(obs._st[WM, :3], levels[:3] + step * (group - levels[:3]))
    assert obs._st[WM, 3] == 1.0
    obs.reset()
    assert obs.spring_scale == 1.0 and not obs._st[WM].any()


def test_with_the_prior_the_cubic_moves_towards_the_law_and_a_held_one_refits_the_rate(vehicle):
    """With the prior on, 60 s of an exact law with β = 30 /m² take β part of the way
    (the prior holds the file's linear springs, σ 30 /m²) and c stays near 1; a
    linear law with c = 0.8 would fit a negative β, which is held at 0 with c fitted
    again with the cubic term held: then c is what a fit of the linear law alone
    finds."""
    roll = {"bias_m": 5e-3, "roll_m": 0.02}
    ref = np.full(3, 5e-3)
    c, beta, _ = _identify(vehicle, _synthetic(vehicle, 1.0, 1.0, 6000, beta=30.0, **roll), ref=ref)
    assert 3.0 < beta < 30.0 and c == pytest.approx(1.0, abs=0.03)
    soft = _synthetic(vehicle, 0.8, 1.0, 6000, **roll)
    held, held_beta, _ = _identify(vehicle, soft, ref=ref)
    alone, _, _ = _identify(vehicle, soft, ref=ref, linear=True)
    assert held_beta == 0.0 and held == pytest.approx(alone, abs=0.002)


def test_the_compiled_chain_keeps_and_restarts_the_identification_as_the_live_one(vehicle):
    """The pipeline over a block against its steps, bit for bit, with the file's springs 20 %
    soft (so the identified rate is in use), through a gap whose first cycle lacks a
    level (the observer cannot start on it) and a divergence-free run after it."""
    wrong = mismatched(vehicle, ks=0.8)
    data = simulate(
        "straight-iso-c", seed=2, duration_s=16.0, vehicle=vehicle, estimator_vehicle=wrong
    )
    ms = data.measurements
    t = np.array([m.t for m in ms])
    q = np.array([m.q for m in ms])
    am = np.array([m.ay_meas for m in ms])
    speed = np.array([m.speed for m in ms])
    t[1200:] += 0.5  # a gap
    q[1200, 2] = math.nan  # whose first cycle cannot start the observer
    dt = np.diff(t, prepend=t[0] - DT)
    fresh = np.ones(len(ms), bool)
    pipe = RolloverPipeline(wrong, "kf")
    want = [
        pipe.step(Measurement(t[i], q[i], am[i], speed[i], True), dt[i]).estimate
        for i in range(len(ms))
    ]
    assert pipe.estimator.spring_scale > 1.1 and pipe.estimator.restarts == 1
    got = RolloverPipeline(wrong, "kf").run(t, q, am, speed, fresh, dt)
    np.testing.assert_array_equal(got.fn, np.array([e.fn for e in want]))
