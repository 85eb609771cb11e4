"""The warning state machine on synthetic LTR / TTR traces."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.errors import ConfigError
from service.estimation.warning import (
    AXLE_NONE,
    LEVEL_NAMES,
    WarningConfig,
    WarningEvent,
    WarningLevel,
    WarningStateMachine,
)
from service.vehicle.params import load_vehicle

DT = 0.01
RAW = WarningConfig(warning_ltr=0.7, critical_ltr=0.85, band_hz=0.0, liftoff_cycles=1)
"""The state machine's rules on the raw LTR (no band, a lift-off counted at once), with
the thresholds these traces were written for; the band and the lift-off persistence
have tests of their own."""
IMMEDIATE = dataclasses.replace(RAW, confirm_s=0.0)
"""The hold, release and hysteresis rules alone: a level raised at its first demanding
cycle (the entry confirmation has tests of its own)."""
ROOT = Path(__file__).parent.parent
N, C, W, X = (WarningLevel.NONE, WarningLevel.CAUTION, WarningLevel.WARNING, WarningLevel.CRITICAL)


def run(machine, trace, t0=0.0, ttr=None, valid=True):
    """Feed |LTR| values (on the trailer group) at 100 Hz; return the states."""
    out = []
    for k, x in enumerate(trace):
        tt = ttr[k] if isinstance(ttr, list | np.ndarray) else ttr
        vv = valid[k] if isinstance(valid, list | np.ndarray) else valid
        out.append(machine.update(t0 + k * DT, [0.1 * x, 0.5 * x, x], tt, bool(vv)))
    return out


def test_thresholds_step_up_immediately():
    m = WarningStateMachine(IMMEDIATE)
    ramp = np.linspace(0.0, 0.95, 951)  # 0.001 per cycle
    states = run(m, ramp)
    levels = np.array([s.level for s in states])
    for level, thr in ((C, 0.5), (W, 0.7), (X, 0.85)):
        first = int(np.argmax(levels >= level))
        assert ramp[first] >= thr - 1e-12 and ramp[first - 1] < thr
        assert states[first].changed and states[first].name == LEVEL_NAMES[level]
    assert sum(s.changed for s in states) == 3


def test_hysteresis_keeps_warning_at_0_66_and_drops_at_0_64():
    m = WarningStateMachine(IMMEDIATE)
    run(m, [0.72])
    keep = run(m, [0.66] * 200, t0=DT)  # 2 s at 0.66: above 0.70 − 0.05
    assert all(s.level == W for s in keep)
    m = WarningStateMachine(IMMEDIATE)
    run(m, [0.72])  # Warning entered at t = 0
    drop = run(m, [0.64] * 100, t0=DT)
    levels = [s.level for s in drop]
    k = levels.index(C)  # 0.64 still holds Caution (≥ 0.50 − 0.05)
    assert drop[k].t == pytest.approx(0.5)
    assert all(lv == W for lv in levels[:k]) and all(lv == C for lv in levels[k:])


def test_minimum_hold_after_a_spike():
    m = WarningStateMachine(IMMEDIATE)
    states = run(m, [0.1] * 10 + [0.9] + [0.1] * 100)
    levels = [s.level for s in states]
    assert levels[10] == X
    up_t, down = states[10].t, next(s for s in states[11:] if s.changed)
    assert down.level == N  # straight back to None: nothing supports a lower level
    assert down.t - up_t == pytest.approx(0.5)
    assert all(lv == X for lv in levels[10:60])


def test_hold_restarts_after_each_step_down():
    cfg = dataclasses.replace(RAW, min_hold_s=0.3, release_s=0.0, confirm_s=0.0)  # the hold alone
    m = WarningStateMachine(cfg)
    states = run(m, [0.9] + [0.6] * 35 + [0.1] * 100)  # |LTR| 0.1 from t = 0.36 s
    changes = [(round(s.t, 6), s.level) for s in states if s.changed]
    # Critical at 0, Caution after its hold at 0.30; Caution is then held 0.30 s too,
    # although nothing supports it from 0.36 s on
    assert changes == [(0.0, X), (0.3, C), (0.6, N)]


def test_ttr_triggers_warning_and_critical_at_low_ltr():
    # steps at the first cycle
    m = WarningStateMachine(dataclasses.replace(RAW, release_s=0.0, confirm_s=0.0))
    s = m.update(0.0, [0.05, 0.1, 0.2], 1.4, True)
    assert s.level == W and s.ttr == 1.4 and s.axle == 2
    s = m.update(0.01, [0.05, 0.1, 0.2], 0.7, True)
    assert s.level == X and s.changed
    # TTR hysteresis: 0.8 s ≤ 0.75·1.1 keeps Critical well past the hold
    for k in range(2, 100):
        s = m.update(k * DT, [0.05, 0.1, 0.2], 0.8, True)
    assert s.level == X
    s = m.update(1.0, [0.05, 0.1, 0.2], 0.9, True)
    assert s.level == W  # 0.9 s: not Critical, but Warning (≤ 1.5 s)
    for k in range(101, 200):
        s = m.update(k * DT, [0.05, 0.1, 0.2], 1.6, True)
    assert s.level == W  # 1.6 ≤ 1.5·1.1
    states = [m.update(2.0 + k * DT, [0.05, 0.1, 0.2], None, True) for k in range(60)]
    first = next(s for s in states if s.changed)
    assert first.level == N and first.t == pytest.approx(2.0)
    assert first.ttr is None


def test_a_short_dip_under_the_stay_threshold_keeps_the_level():
    """A Critical held past its hold time is not dropped by a dip under 0.80 shorter
    than release_s (the ripple of a rising LTR); a dip that lasts is, after release_s."""
    m = WarningStateMachine(IMMEDIATE)  # hold 0.5 s, release 0.3 s
    dips = [0.9] * 60 + ([0.78] * 2 + [0.9] * 3) * 10  # 20 ms dips every 50 ms, 0.6..1.1 s
    states = run(m, dips)
    assert all(s.level == X for s in states)
    states = run(m, [0.78] * 40, t0=len(dips) * DT)
    changes = [(round(s.t - len(dips) * DT, 6), s.level) for s in states if s.changed]
    assert changes == [(0.3, W)]


def test_invalid_input_suppresses_and_flags_then_recovers():
    events = []
    m = WarningStateMachine(IMMEDIATE, on_event=events.append)
    run(m, [0.75] * 10)
    assert m.level == W
    faulty = run(m, [0.95] * 30, t0=0.1, valid=False)
    assert faulty[0].level == N and faulty[0].changed  # at once, no hold
    assert all(s.level == N and s.sensor_fault for s in faulty)
    assert all(s.axle == AXLE_NONE and math.isnan(s.ltr_critical) for s in faulty)
    back = run(m, [0.75] * 10, t0=0.4)
    assert back[0].level == W and back[0].changed and not back[0].sensor_fault
    assert [(round(e.t, 6), e.level) for e in events] == [(0.0, W), (0.1, N), (0.4, W)]
    msg = events[1].to_message()
    assert math.isnan(msg.pop("ltr"))  # no critical axle: null in the log, not 0.0
    assert msg == {
        "t": 0.1,
        "level": 0,
        "name": "None",
        "ttr": None,
        "axle": 3,
    }


def test_all_nan_ltr_is_a_fault_but_one_airborne_group_is_critical():
    """A group carrying no load at all in a valid estimate has lifted both wheels:
    |LTR| = 1, Critical on that axle (its signed LTR is undefined: NaN, not a number)."""
    m = WarningStateMachine(IMMEDIATE)
    s = m.update(0.0, [np.nan, np.nan, np.nan], None, True)
    assert s.sensor_fault and s.level == N
    s = m.update(0.01, [np.nan, 0.3, -0.55], None, True)
    assert not s.sensor_fault and s.axle == 0 and s.level == X
    assert math.isnan(s.ltr_critical)


def test_critical_axle_and_sign():
    m = WarningStateMachine(IMMEDIATE)
    s = m.update(0.0, [0.2, -0.75, 0.6], None, True, ltr_vehicle=-0.1)
    assert s.level == W and s.axle == 1 and s.ltr_critical == -0.75
    assert s.ltr_vehicle == -0.1
    s = m.update(0.01, [0.87, -0.75, 0.6], None, True)
    assert s.level == X and s.axle == 0 and s.ltr_critical == 0.87
    assert s.event == WarningEvent(0.01, X, 0.87, None, 0)
    assert s.event.to_message() == {
        "t": 0.01,
        "level": 3,
        "name": "Critical",
        "ltr": 0.87,
        "ttr": None,
        "axle": 0,
    }


def test_events_on_each_change_only():
    events = []
    m = WarningStateMachine(IMMEDIATE, on_event=events.append)
    trace = np.concatenate(
        [np.linspace(0, 0.9, 90), np.full(100, 0.9), np.linspace(0.9, 0, 90), np.zeros(100)]
    )
    states = run(m, trace, ttr=None)
    assert [e.level for e in events] == [s.level for s in states if s.changed]
    assert len(events) >= 4
    assert all(e.name == LEVEL_NAMES[e.level] for e in events)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"caution_ltr": 1.2}, r"key 'warning\.caution_ltr' must be in \(0, 1\)"),
        ({"critical_ltr": 0.0}, r"key 'warning\.critical_ltr' must be in \(0, 1\)"),
        ({"critical_ltr": 1.0}, r"key 'warning\.critical_ltr' must be in \(0, 1\)"),
        ({"warning_ltr": 0.4}, r"key 'warning\.warning_ltr' must lie between"),
        ({"critical_ttr_s": 2.0}, r"'warning\.critical_ttr_s' must be below 'warning\.warning"),
        ({"warning_ttr_s": -1.0}, r"key 'warning\.warning_ttr_s' must be > 0"),
        ({"ltr_hysteresis": 0.6}, r"key 'warning\.ltr_hysteresis' must be below 'warning\.caut"),
        ({"min_hold_s": -0.1}, r"key 'warning\.min_hold_s' must be >= 0"),
        ({"ttr_hysteresis": -0.1}, r"key 'warning\.ttr_hysteresis' must be >= 0"),
        ({"min_hold_s": True}, r"key 'warning\.min_hold_s' must be a number"),
        ({"caution_ltr": "0.5"}, r"key 'warning\.caution_ltr' must be a number"),
        ({"caution": 0.5}, r"unknown key 'warning\.caution'"),
    ],
)
def test_config_validation(table, message):
    with pytest.raises(ConfigError, match=message):
        WarningConfig.from_table(table)


def test_config_from_vehicle(vehicle):
    assert WarningConfig.from_vehicle(vehicle) == WarningConfig()  # no table: defaults
    v = dataclasses.replace(
        vehicle, sections={"warning": {"min_hold_s": 1.0, "ttr": {"horizon_s": 2.0}}}
    )
    assert WarningConfig.from_vehicle(v).min_hold_s == 1.0  # [warning.ttr] is ttr.py's
    bad = dataclasses.replace(vehicle, sections={"warning": {"caution_ltr": 2}})
    with pytest.raises(ConfigError, match=r"vehicle\.toml: key 'warning\.caution_ltr' must be in"):
        WarningStateMachine.from_vehicle(bad)


def test_packaged_tables_equal_the_defaults():
    """The [warning] and [warning.ttr] tables of service/vehicle.toml load and equal the
    code defaults (the file documents them; editing one side alone fails here)."""
    from service.estimation.ttr import TtrConfig

    v = load_vehicle(ROOT / "service" / "vehicle.toml")
    assert "warning" in v.sections and "ttr" in v.sections["warning"]
    assert WarningConfig.from_vehicle(v) == WarningConfig()
    assert TtrConfig.from_vehicle(v) == TtrConfig()


samples = st.tuples(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    st.one_of(st.none(), st.floats(0.0, 3.0)),
    st.integers(1, 30),  # repeat count: the sample is held for this many cycles
    st.booleans(),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(samples, min_size=1, max_size=40), st.sampled_from([0.0, 0.2, 0.5]), st.booleans())
def test_never_steps_down_before_the_hold(segments, hold, with_faults):
    """A level is never left sooner than min_hold_s after its last change (rise or
    step-down), except by a sensor fault; and never below what the inputs demand."""
    m = WarningStateMachine(dataclasses.replace(RAW, min_hold_s=hold, confirm_s=0.0))
    c = m.config
    t, last_change, prev = 0.0, -math.inf, N
    for ltr_axles, ttr, repeat, valid in segments:
        valid = valid or not with_faults
        for _ in range(repeat):
            s = m.update(t, ltr_axles, ttr, valid)
            if not valid:
                assert s.level == N and s.sensor_fault
            else:
                mag = max(abs(x) for x in ltr_axles)
                tt = math.inf if ttr is None else ttr
                demanded = max(
                    [
                        lv
                        for lv in (C, W, X)
                        if mag >= c.ltr_threshold(lv) or tt <= c.ttr_threshold(lv)
                    ],
                    default=N,
                )
                assert s.level >= demanded
                if s.level < prev:
                    assert t - last_change >= hold - 1e-9
            if s.level != prev:
                assert s.changed
                last_change = t if valid else -math.inf
            else:
                assert not s.changed
            prev = s.level
            t = round(t + DT, 9)


@pytest.mark.parametrize("cycles", [1, 2, 3, 4])
def test_a_demand_shorter_than_the_confirmation_raises_nothing(cycles):
    """One glitched frame moves the estimate for 1-3 cycles: |LTR| 0.95 (Critical) for
    less than confirm_s (0.05 s: five 10 ms cycles of credit) raises no level."""
    m = WarningStateMachine(RAW)
    assert m.config.confirm_s == 0.05
    states = run(m, [0.1] * 10 + [0.95] * cycles + [0.1] * 100)
    assert all(s.level == N for s in states)


def test_a_level_is_raised_once_demanded_for_the_confirmation_time():
    m = WarningStateMachine(RAW)
    states = run(m, [0.1] * 10 + [0.95] * 20)
    first = next(k for k, s in enumerate(states) if s.level != N)
    assert first == 10 + 4  # cycles 10..14 each earn the 10 ms since the one before
    assert states[first].level == X and states[first].changed


def test_a_higher_demand_counts_for_the_lower_levels_confirmation():
    """Caution demanded for 3 cycles, then Critical for 2: Caution (demanded for 0.05 s,
    part of it as Critical) is confirmed, Critical (0.02 s) is not."""
    m = WarningStateMachine(RAW)
    states = run(m, [0.1] * 10 + [0.6] * 3 + [0.9] * 2 + [0.1] * 60)
    assert [s.level for s in states[10:15]] == [N] * 4 + [C]
    assert max(s.level for s in states) == C


def test_a_flickering_demand_is_confirmed_once_it_holds_more_often_than_not():
    """Road ripple on a rising LTR: a demand every other cycle never earns credit; two
    cycles in three do, a cycle's worth every three cycles."""
    m = WarningStateMachine(RAW)
    assert all(s.level == N for s in run(m, [0.1] * 10 + [0.95, 0.1] * 100))
    m = WarningStateMachine(RAW)
    states = run(m, [0.1] * 10 + [0.95, 0.95, 0.1] * 10)
    first = next(k for k, s in enumerate(states) if s.level != N)
    assert states[first].level == X and 10 + 9 <= first <= 10 + 15


def test_an_invalid_cycle_restarts_the_confirmation():
    m = WarningStateMachine(RAW)
    valid = [True] * 13 + [False] + [True] * 20
    states = run(m, [0.95] * 34, valid=valid)
    levels = [s.level for s in states]
    assert levels[:20] == [N] * 5 + [X] * 8 + [N] * 6 + [X]  # 0.. -> cycle 5; 14.. -> 19
    assert states[13].sensor_fault


def test_a_gap_before_a_demand_is_no_credit():
    """Review: a Critical demand at 1.06 s after a cycle at 1.00 s was confirmed at once
    (the gap counted as credit); each cycle earns at most one sensor cycle."""
    m = WarningStateMachine(RAW)
    m.update(1.00, [0.1, 0.1, 0.1], None, True)
    assert m.update(1.06, [0.1, 0.1, 0.95], None, True).level == N
    levels = [m.update(1.06 + 0.01 * k, [0.1, 0.1, 0.95], None, True).level for k in range(1, 6)]
    assert levels == [N, N, N, X, X]  # five demanding cycles, 1.06 s to 1.10 s
