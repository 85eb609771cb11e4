"""The service's cycle loop (service.chain.cycle): how cycles close, and the clock policy."""

from __future__ import annotations

import numpy as np
import pytest

from service.can import FrameEncoder, FrameParser, load_database
from service.chain.cycle import CycleAssembler, estimator_step, replay
from service.errors import ConfigError
from service.estimation.estimator import MOTION_INPUTS
from service.estimation.inputs import INPUT_MESSAGES

DB = load_database()
FAST = ("SuspensionLevelTractor", "SuspensionLevelTrailer", "BodyMotion", "VDC2")


def frames(times, skip=lambda k, name: False, jitter=None, seed=0):
    """Contract frames of every input message at ``times`` [s] (CCVS1 every 10th)."""
    enc = FrameEncoder(DB)
    rng = np.random.default_rng(seed)
    out = []
    for k, t in enumerate(times):
        for name in INPUT_MESSAGES:
            if (name == "CCVS1" and k % 10) or skip(k, name):
                continue
            can_id, data = enc.encode_frame(name, {}, fill_missing=True)
            dt = 0.0 if jitter is None else float(rng.uniform(-jitter, jitter))
            out.append((t + dt, can_id, data, True))
    out.sort(key=lambda f: f[0])
    return out


def assembler(**kwargs):
    return CycleAssembler(FrameParser(DB, INPUT_MESSAGES), needs=MOTION_INPUTS, **kwargs)


def test_complete_cycles_and_the_members_from_the_dbc():
    a = assembler()
    assert a.members == frozenset(FAST)
    cycles = list(replay(frames(np.arange(50) * 0.01), a))
    assert len(cycles) == 50 and {c.closed_by for c in cycles} == {"complete"}
    assert [c.dt for c in cycles] == [0.01] * 50
    assert cycles[-1].measurement.t == pytest.approx(0.49) and cycles[-1].measurement.fresh


def test_a_lost_frame_closes_by_the_deadline_at_a_deterministic_time():
    lost = frames(np.arange(20) * 0.01, skip=lambda k, n: k == 10 and n == "BodyMotion")
    cycles = list(replay(lost, assembler()))
    assert len(cycles) == 20
    c = cycles[10]
    assert c.closed_by == "deadline" and c.measurement.t == pytest.approx(0.108)
    assert c.measurement.fresh and cycles[11].dt == 0.01  # held values, one lost frame


def test_a_second_frame_before_the_others_closes_the_cycle_first():
    a = assembler()
    enc = FrameEncoder(DB)
    ids = {n: enc.encode_frame(n, {}, fill_missing=True) for n in FAST}
    a.feed(0.0, *ids["BodyMotion"])
    a.feed(0.001, *ids["VDC2"])
    enc2 = enc.encode_frame("BodyMotion", {}, fill_missing=True)
    c = a.feed(0.004, *enc2)
    assert c is not None and c.closed_by == "next" and c.measurement.t == 0.004
    assert a.opened_s == 0.004  # the frame opened the next cycle
    # closed by its deadline, but opened 4 ms after the first: merged, no step
    assert a.expire(0.012) is None and a.expire(0.0121) is None
    assert a.closed == {"complete": 0, "next": 1, "deadline": 1} and a.merged == 1
    a.feed(0.02, *ids["BodyMotion"])
    c = a.expire(0.0281)
    assert c is not None and c.dt == 0.02  # the estimator's time follows the frames'


def test_dt_comes_from_the_sensor_cycle():
    step = estimator_step
    assert step(0.0113, 0.0, 0.01) == pytest.approx((0.01, 0.01013))  # jitter: a tenth
    assert step(0.0204, 0.0, 0.01) == pytest.approx((0.02, 0.02004))  # a lost cycle
    assert step(1.003, 0.0, 0.01) == pytest.approx((1.0, 1.0003))  # a gap: its length
    assert step(0.0001, 0.0, 0.01) == (0.0, 0.0)  # no time: merged
    assert step(0.005, 0.0, 0.01) == (0.0, 0.0)  # half a cycle: merged
    assert step(0.0051, 0.0, 0.01) == pytest.approx((0.01, 0.00951))
    clock = 0.0  # a sender 4 ms out of phase after a gap: followed within 30 cycles
    for k in range(1, 31):
        dt, clock = step(k * 0.01 + 0.004, clock, 0.01)
        assert dt == 0.01
    assert abs(clock - 0.304) < 2e-4
    assert estimator_step(5.0, np.nan, 0.01) == (0.01, 5.0)  # the first cycle
    assert step(-0.004, 0.0, 0.01) == (0.0, 0.0)  # jittered back: merged
    assert step(-0.011, 0.0, 0.01) == (0.01, -0.011)  # the clock went back: anew
    assert step(-5.0, 0.0, 0.01) == (0.01, -5.0)  # after a confirmed step back: anew
    jittery = frames(np.arange(100) * 0.01, jitter=0.003)
    assert {c.dt for c in replay(jittery, assembler())} == {0.01}


def _copies(base, name, rate_hz, start_s, stop_s):
    """``base`` with copies of the latest frame of ``name`` at ``rate_hz`` in [start_s,
    stop_s) [s]."""
    can_id = DB.message(name).frame_id
    stamps = list(start_s + np.arange(int(rate_hz * (stop_s - start_s))) / rate_hz)
    out, latest = [], None
    for t, i, d, e in base:
        while latest is not None and stamps and stamps[0] < t:
            out.append((float(stamps.pop(0)), can_id, latest, True))
        if i == can_id:
            latest = d
        out.append((t, i, d, e))
    return out


def test_no_input_makes_the_estimators_time_run_ahead_of_the_frames():
    """Issue 18 item 13: copies of VDC2 at 7 600 frames/s closed a cycle per frame, each
    stepped 10 ms (the estimator's time ran 76 times too fast: 52 resets). Now the
    cycles that open within half a cycle of the estimator's time are merged: the steps
    add up to the frames' time span; so after a sender's burst (five cycles' frames at
    one stamp after a 50 ms stall: four merged)."""
    base = frames(np.arange(200) * 0.01)
    flood = _copies(base, "VDC2", 7600.0, 0.5, 1.0)
    a = assembler()
    cycles = list(replay(flood, a))
    assert a.merged > 3000 and a.closed["next"] > 3000  # a cycle closed per copy
    # 2 s of frames; in the 0.5 s flood the steps gain 5.3 % (FOLLOW_GAIN), and a cycle
    assert 2.0 <= sum(c.dt for c in cycles) <= 2.0 + 0.053 * 0.5 + 0.01
    assert {c.dt for c in cycles} == {0.01}
    burst = [f for f in frames(np.arange(100) * 0.01) if not 0.3 < f[0] < 0.355]
    burst += [(0.35 + 1e-5 * k, i, d, e) for k, (_, i, d, e) in enumerate(frames([0.0] * 5))]
    burst.sort(key=lambda f: f[0])
    a = assembler()
    cycles = list(replay(burst, a))
    assert sum(c.dt for c in cycles) == pytest.approx(1.0) and a.merged == 4
    steps = [c.dt for c in cycles if 0.3 <= c.opened_s <= 0.37]
    assert steps == pytest.approx([0.01, 0.05, 0.01, 0.01])


@pytest.mark.parametrize("back_s", [0.3, 0.9, 1.012, 1.5])
def test_a_step_of_the_stamps_back_keeps_the_estimator_stepping(back_s):
    """Review finding: stamps stepped back by less than the time gate (an NTP step of
    the wall clock that stamps SocketCAN frames), or by just more, merged every cycle
    until the frames caught up with the estimator's time: no step for up to a second.
    The estimator's time starts anew at the first cycle a cycle or more behind it."""
    times = np.arange(300) * 0.01
    stepped = frames(times[:100]) + frames(times[100:] - back_s)  # in bus order
    a = assembler()
    cycles = list(replay(stepped, a))
    assert a.merged == 0 and len(cycles) == 300
    assert {c.dt for c in cycles} == {0.01}


def test_replay_at_another_wall_time_gives_identical_cycles():
    base = frames(np.arange(60) * 0.01, skip=lambda k, n: k % 7 == 3 and n == "VDC2", jitter=0.002)
    shifted = [(t + 1000.0, i, d, e) for t, i, d, e in base]
    a = list(replay(base, assembler()))
    b = list(replay(shifted, assembler()))
    assert [c.dt for c in a] == [c.dt for c in b]
    assert [c.closed_by for c in a] == [c.closed_by for c in b]
    assert [c.measurement.fresh for c in a] == [c.measurement.fresh for c in b]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.measurement.q, y.measurement.q)
        assert y.measurement.t - x.measurement.t == pytest.approx(1000.0)


def test_timeouts_run_on_frame_time():
    # BodyMotion stops at cycle 20: stale 3.5 cycles later by the frame timestamps only
    stop = frames(np.arange(40) * 0.01, skip=lambda k, n: k >= 20 and n == "BodyMotion")
    cycles = list(replay(stop, assembler()))
    fresh = [c.measurement.fresh for c in cycles]
    bm = [c.measurement.inputs_fresh[2] for c in cycles]
    # last frame at 0.19 s; the cycle of 0.22 s closes at 0.228 s, 0.038 s > 0.035 s later
    assert all(fresh[2:22]) and not any(fresh[22:]) and bm == fresh
    assert all(c.measurement.inputs_fresh[4] for c in cycles[3:])  # VDC2 unaffected


def test_a_ccvs1_timeout_leaves_the_measurement_fresh():
    no_speed = frames(np.arange(60) * 0.01, skip=lambda k, n: k >= 10 and n == "CCVS1")
    cycles = list(replay(no_speed, assembler()))
    assert not cycles[-1].measurement.inputs_fresh[3] and cycles[-1].measurement.fresh


def test_bad_configuration():
    with pytest.raises(ConfigError):
        assembler(deadline_s=0.02)
    with pytest.raises(ConfigError):
        CycleAssembler(FrameParser(DB, ["BodyMotion"]), needs=MOTION_INPUTS)
