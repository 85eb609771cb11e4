"""The onboard identification of the spring rate (service/stiffness.py): on an exact
heave law, on simulated drives with the file's rates off, its holds and restarts, and
what it does for the rollover band under the mismatch table's ks −20 %."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from service.observer import ObserverGains, SlidingModeObserver
from service.stiffness import (
    N_RUN,
    SID_SIZE,
    SUMS,
    WARM_CYCLES,
    spring_scale,
    stiffness_table,
    stiffness_update,
)
from sim.evaluation import mismatched
from sim.metrics import ltr_band
from sim.sensed import run_estimator, simulate

DT = 0.01
SPEED = 20.0


def _synthetic(vehicle, c: float, d: float, n: int, bias_m: float = 0.0) -> np.ndarray:
    """Measurements (n, 8) that obey Ms·z̈ = −c·Σks·q − d·Σcs·q̇ exactly: each level a
    sum of sines (0.7 … 2.5 Hz, a different phase per wheel) plus a constant bias
    [m], the heave its analytic double integral; roll zero."""
    tab = stiffness_table(vehicle, 30.0, DT, 12)
    ks, cs = tab[1, :6], tab[1, 6:]
    ms = sum(ax.sprung_kg for ax in vehicle.axles)
    t = np.arange(n) * DT
    y = np.zeros((n, 8))
    for f, amp in ((0.7, 12e-3), (1.3, 9e-3), (2.5, 3e-3)):
        w = 2 * math.pi * f
        for i in range(6):
            ph = 0.9 * i + f
            q, qd = amp * np.sin(w * t + ph), amp * w * np.cos(w * t + ph)
            y[:, i] += q + bias_m
            # z̈ = −(c·ks·q + d·cs·q̇)/Ms, so z = (c·ks·q + d·cs·q̇)/(Ms·w²) per sine
            y[:, 6] += (c * ks[i] * q + d * cs[i] * qd) / (ms * w * w)
    return y


def _identify(vehicle, y: np.ndarray, speed: float = SPEED) -> tuple[float, np.ndarray]:
    tab = stiffness_table(vehicle, 30.0, DT, 12)
    sid = np.zeros(SID_SIZE)
    ms = sum(ax.sprung_kg for ax in vehicle.axles)
    c = 1.0
    for row in y:
        c = stiffness_update(sid, tab, row, DT, speed, ms)
    return c, sid


@pytest.mark.parametrize("c", [0.8, 1.0, 1.25])
def test_the_regression_recovers_the_spring_scale_of_an_exact_heave_law(vehicle, c):
    """Levels with a 5 mm bias and heave built from the law with scale c (and dampers
    10 % off): 60 s recover c within 1 % (the differences' O((ω·dt)²) and the prior)."""
    got, _ = _identify(vehicle, _synthetic(vehicle, c, 0.9, 6000, bias_m=5e-3))
    assert got == pytest.approx(c, rel=0.01)


def test_the_regression_holds_without_speed_at_a_standstill_and_restarts_after_a_gap(vehicle):
    """No speed or below 1 m/s: the state and the scale do not move; a missing level
    restarts the chain's filters but keeps the sums; the scale is held within 0.5 … 2;
    stiffness_s = 0 is the file's rates."""
    y = _synthetic(vehicle, 1.25, 1.0, 2000)
    c, sid = _identify(vehicle, y)
    assert c == pytest.approx(1.25, rel=0.02)
    tab = stiffness_table(vehicle, 30.0, DT, 12)
    for speed in (math.nan, 0.5):
        before = sid.copy()
        assert stiffness_update(sid, tab, y[0], DT, speed, 36e3) == c
        np.testing.assert_array_equal(sid[SUMS:], before[SUMS:])
        assert sid[N_RUN] == 0.0
    sid[N_RUN] = WARM_CYCLES + 5
    gap = y[1].copy()
    gap[3] = math.nan
    sums = sid[SUMS:].copy()
    stiffness_update(sid, tab, gap, DT, SPEED, 36e3)
    assert sid[N_RUN] == 0.0 and np.array_equal(sid[SUMS:], sums)
    stiffness_update(sid, tab, y[1], 2.0 * DT, SPEED, 36e3)  # not the designed period
    assert sid[N_RUN] == 0.0
    far, _ = _identify(vehicle, _synthetic(vehicle, 4.0, 1.0, 2000))
    assert far == 2.0
    off = stiffness_table(vehicle, 0.0, DT, 12)
    assert stiffness_update(np.zeros(SID_SIZE), off, y[5], DT, SPEED, 36e3) == 1.0


@pytest.mark.parametrize(("scale", "want"), [(0.8, 1.25), (1.0, 1.0), (1.2, 1 / 1.2)])
def test_the_observer_identifies_the_plant_spring_rate_on_a_rough_road(vehicle, scale, want):
    """The observer's file with every ks scaled, the plant at the true rates, CAN.md's
    sensor noise: after 20 s of class C road at 80 km/h the identified scale is the
    plant's over the file's within 3 % (measured 1.24, 0.99, 0.83)."""
    true = _noise_aware(vehicle)
    wrong = mismatched(true, ks=scale)
    data = simulate(
        "straight-iso-c", seed=2, duration_s=20.0, vehicle=true, estimator_vehicle=wrong
    )
    obs = SlidingModeObserver(wrong)
    run_estimator(obs, data)
    assert obs.spring_scale == pytest.approx(want, rel=0.03)
    assert SlidingModeObserver(vehicle).spring_scale == 1.0  # the model form: the file's


def _noise_aware(vehicle, **keys):
    sections = dict(vehicle.sections)
    sections["observer"] = {**sections["observer"], "form": "noise-aware", **keys}
    return replace(vehicle, sections=sections)


def test_the_identified_rate_keeps_the_rollover_band_under_soft_file_springs(vehicle):
    """The mismatch table's ks −20 % on double-lane-change: with the identification the
    worst axle group's band error while |LTR| ≥ 0.5 is within the issue's 0.05
    (measured 0.022), without it not (0.055)."""
    true = _noise_aware(vehicle)
    wrong = mismatched(true, ks=0.8)
    data = simulate("double-lane-change", seed=1, vehicle=true, estimator_vehicle=wrong)
    gains = ObserverGains.from_table(wrong.sections["observer"])

    def worst(g: ObserverGains) -> float:
        band = ltr_band(run_estimator(SlidingModeObserver(wrong, g), data), data)
        return max(x for x in band.axle_rmse_high if x is not None)

    assert worst(gains) < 0.035 and worst(replace(gains, stiffness_s=0.0)) > 0.05
    assert spring_scale(np.zeros(SID_SIZE)) == 1.0
