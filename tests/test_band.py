"""The rollover band the warnings decide on: the per-cycle filter against scipy, and
what deciding on it changes (road ripple, one cycle of lift-off, a persisting one)."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.signal import butter, lfilter

from service.estimation.band import BAND_CYCLE_S, band_coefficients, band_step
from service.estimation.warning import WarningConfig, WarningLevel, WarningStateMachine

DT = BAND_CYCLE_S
BAND = WarningConfig()
"""The default: the levels decided on the 2 Hz band, a lift-off counted after 2 cycles."""
RAW = dataclasses.replace(BAND, band_hz=0.0, liftoff_cycles=1)
"""The same thresholds on the raw LTR, a lift-off counted at once (the rule before)."""


@pytest.mark.parametrize("hz", [0.5, 2.0, 10.0])
def test_the_per_cycle_filter_equals_scipy_lfilter_started_at_rest(hz):
    rng = np.random.default_rng(7)
    x = np.cumsum(rng.normal(0.0, 0.02, 800)) + 0.3
    b, a, zi = band_coefficients(hz)
    expected, _ = lfilter(b, a, x, zi=zi * x[0])
    z = zi * x[0]
    got = np.array([band_step(v, z, b, a) for v in x])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    # and the compiled step is the same arithmetic as its plain body
    z2 = zi * x[0]
    plain = np.array([band_step.py_func(v, z2, b, a) for v in x])
    np.testing.assert_allclose(plain, got, rtol=0, atol=1e-15)


def _levels(config, ltr_trailer, valid=True):
    m = WarningStateMachine(config)
    out = []
    for k, x in enumerate(ltr_trailer):
        out.append(m.update(k * DT, [0.1 * x, 0.5 * x, x], None, valid).level)
    return out


def test_one_cycle_of_lift_off_raises_nothing_on_the_band_but_did_on_the_raw_ltr():
    """A dropped frame and a short cycle after it drove a wheel load to 0 for one cycle
    (issue 20's false Critical): the band's rule ignores it."""
    trace = [0.4] * 100 + [1.0] * 6 + [0.4] * 100  # six cycles: more than the confirmation
    assert max(_levels(RAW, trace)) == WarningLevel.CRITICAL
    assert max(_levels(BAND, [0.4] * 100 + [1.0] + [0.4] * 100)) == WarningLevel.NONE
    assert max(_levels(BAND, [0.4] * 100 + [1.0] * 6 + [0.4] * 100)) == WarningLevel.CRITICAL


def test_an_airborne_group_counts_once_it_persists():
    m = WarningStateMachine(BAND)
    levels = []
    for k in range(200):
        trailer = 0.4 if k < 100 else math.nan
        levels.append(m.update(k * DT, [0.1, 0.2, trailer], None, True).level)
    first = levels.index(WarningLevel.CRITICAL)
    # two cycles of persistence, then the confirmation's 0.05 s
    assert 100 + BAND.liftoff_cycles - 1 <= first <= 100 + BAND.liftoff_cycles + 6


def test_wheel_hop_ripple_on_a_steady_turn_is_no_warning_on_the_band():
    """A steady turn at LTR 0.55 with σ 0.08 of 6-15 Hz ripple (wheel hop on a rough
    road; seeded): on the raw LTR the Warning is entered and held about half the time,
    on the band it never is."""
    rng = np.random.default_rng(3)
    b, a = butter(2, [6.0, 15.0], btype="band", fs=1.0 / DT)
    ripple = lfilter(b, a, rng.normal(0.0, 1.0, 30_000))
    trace = 0.55 + 0.08 * ripple / ripple.std()
    assert max(_levels(RAW, trace)) >= WarningLevel.WARNING
    assert max(_levels(BAND, trace)) == WarningLevel.CAUTION


def test_a_slow_rise_is_raised_within_the_band_filters_delay():
    """On a ramp of the LTR (0.1/s) the band raises each level at most its group delay
    (√2/(2π·2 Hz) ≈ 0.11 s for order 2) after the raw rule."""
    trace = np.minimum(0.2 + 0.1 * np.arange(1000) * DT, 0.95)
    raw, band = _levels(RAW, trace), _levels(BAND, trace)
    for level in (WarningLevel.CAUTION, WarningLevel.WARNING, WarningLevel.CRITICAL):
        delay = (band.index(level) - raw.index(level)) * DT
        assert 0.0 <= delay <= 0.13, (level, delay)


def test_the_warnings_band_is_the_one_eval_scores_in():
    """The machine's per-cycle band LTR equals ``sim.metrics.band_filter`` (eval's band,
    the band oracle's) over the same series, airborne cycles held alike."""
    from sim.metrics import band_filter

    rng = np.random.default_rng(11)
    ltr = np.clip(0.3 + np.cumsum(rng.normal(0.0, 0.01, (600, 3)), axis=0), -0.99, 0.99)
    ltr[200:203, 2] = np.nan  # the trailer airborne for three cycles
    valid = np.ones(len(ltr), bool)
    valid[400:404] = False  # four cycles not trusted (a burst of lost frames)
    m = WarningStateMachine(BAND)
    got = np.array([m.update(k * DT, ltr[k], None, valid[k]).ltr_band for k in range(len(ltr))])
    assert np.isnan(got[~valid]).all()  # under a sensor fault: no band LTR reported
    missing = np.where(valid[:, None], ltr, np.nan)  # eval's band holds through them
    np.testing.assert_allclose(got[valid], band_filter(missing)[valid], rtol=0, atol=1e-12)


def test_a_glitch_right_after_a_fault_raises_nothing():
    """The band runs on through a fault: the first cycle after four invalid ones, at LTR
    1 (a short cycle after lost frames), is filtered like any other, not the filter's
    new start (review finding: a restart there took the glitch as its rest value and
    confirmed Critical)."""
    m = WarningStateMachine(BAND)
    levels = []
    for k in range(300):
        x, ok = (1.0 if k == 104 else 0.4), not 100 <= k < 104
        levels.append(m.update(k * DT, [0.1 * x, 0.5 * x, x], None, ok).level)
    assert max(levels) == WarningLevel.NONE


def test_a_group_airborne_at_the_start_starts_its_band_when_it_lands():
    """A group with no LTR yet has no band LTR; its filter starts at rest at its first
    finite LTR (not at 0: a real Warning would come late)."""
    m = WarningStateMachine(BAND)
    first = m.update(0.0, [0.2, 0.3, math.nan], None, True)
    assert math.isnan(first.ltr_band[2]) and first.ltr_band[:2] == pytest.approx((0.2, 0.3))
    landed = m.update(DT, [0.2, 0.3, 0.9], None, True)
    assert landed.ltr_band[2] == pytest.approx(0.9)
