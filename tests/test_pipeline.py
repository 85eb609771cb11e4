"""The real-time chain under faults: corrupted frames, stale unneeded inputs,
irregular cycles, gaps and a diverging observer (issue 8)."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from service.chain.pipeline import RolloverPipeline
from service.errors import EstimationError
from service.estimation.estimator import Measurement
from service.estimation.observer.cycle import SlidingModeObserver
from service.estimation.observer.gains import ObserverGains
from service.estimation.warning import WarningLevel
from sim.frames import FrameBatch
from sim.sensed import simulate

ROOT = Path(__file__).resolve().parent.parent
BODY_MOTION = 0x0CFF122F


def levels(data, vehicle) -> np.ndarray:
    pipe = RolloverPipeline(vehicle, "smo")
    return np.array([int(pipe.step(m, dt).warning.level) for m, dt in data.steps()])


@pytest.fixture(scope="module")
def ramp(vehicle):
    data = simulate("ramp-turn", seed=0)
    return data, levels(data, vehicle)


def test_one_corrupted_frame_in_the_critical_phase_changes_no_level(vehicle, ramp):
    data, clean = ramp
    critical = np.flatnonzero(clean == int(WarningLevel.CRITICAL))
    assert critical.size > 100
    t_mid = data.measurements[critical[critical.size // 2]].t
    hit = []

    def corrupt_crc(frames: FrameBatch) -> FrameBatch:
        ids, ts = frames.arbitration_ids, frames.timestamps_s
        k = int(np.flatnonzero((ids == BODY_MOTION) & (ts >= t_mid - 1e-9))[0])
        payload = bytearray(frames.data[k])
        payload[0] ^= 0x5A
        hit.append(k)
        return FrameBatch(ts, ids, [*frames.data[:k], bytes(payload), *frames.data[k + 1 :]])

    faulty = simulate("ramp-turn", seed=0, tamper=corrupt_crc)
    assert hit
    np.testing.assert_array_equal(levels(faulty, vehicle), clean)
    k = int(np.searchsorted([m.t for m in faulty.measurements], t_mid))
    assert all(m.fresh for m in faulty.measurements[k - 5 : k + 5])


def test_a_ccvs1_dropout_does_not_suppress_warnings(vehicle, ramp):
    _, clean = ramp

    def drop_ccvs1(frames: FrameBatch) -> FrameBatch:
        keep = (frames.arbitration_ids & 0x03FFFF00) != 0x00FEF100
        return FrameBatch(
            frames.timestamps_s[keep],
            frames.arbitration_ids[keep],
            [d for d, k in zip(frames.data, keep.tolist(), strict=True) if k],
        )

    silent = simulate("ramp-turn", seed=0, tamper=drop_ccvs1)
    assert not any(m.inputs_fresh[3] for m in silent.measurements)  # CCVS1 never fresh
    assert all(m.inputs_fresh[4] for m in silent.measurements[10:])  # VDC2 is
    got = levels(silent, vehicle)
    assert got.max() == int(WarningLevel.CRITICAL)
    np.testing.assert_array_equal(got, clean)


def _measurements(data, dts):
    """The run's measurements re-stamped so that measurement k comes dts[k] [s] after
    measurement k - 1."""
    t = data.measurements[0].t + np.cumsum(dts) - dts[0]
    return [
        Measurement(float(tk), m.q, m.ay_meas, m.speed, m.fresh, m.inputs_fresh)
        for tk, m in zip(t, data.measurements, strict=False)
    ]


@pytest.fixture(scope="module")
def lane_change(sensed):
    return sensed("lane-change", 1, 4.0)


def test_jittered_cycles_keep_the_observer_finite_and_valid(vehicle, lane_change):
    rng = np.random.default_rng(5)
    dts = rng.uniform(0.005, 0.015, len(lane_change.measurements))
    obs = SlidingModeObserver(vehicle)
    for m, dt in zip(_measurements(lane_change, dts), dts, strict=True):
        est = obs.step(m, float(dt))
        assert np.isfinite(est.fn).all() and np.isfinite(est.q).all()
    assert est.valid


def test_a_45_ms_cycle_is_sub_stepped():
    gains = ObserverGains()
    assert gains.substeps_for(0.01) == 10 and gains.substeps_for(0.005) == 10
    assert gains.substeps_for(0.045) == 45 and gains.substeps_for(0.02) == 20


@pytest.mark.parametrize("gap_s", [0.1, 1.0])
def test_after_a_gap_the_estimate_is_finite_and_valid_again(vehicle, lane_change, gap_s):
    n = len(lane_change.measurements)
    dts = np.full(n, 0.01)
    dts[100] = gap_s  # one cycle of gap_s: nothing heard for that long
    obs = SlidingModeObserver(vehicle)
    out = [
        obs.step(m, float(dt)) for m, dt in zip(_measurements(lane_change, dts), dts, strict=True)
    ]
    assert all(np.isfinite(e.fn).all() for e in out)
    assert out[99].valid and out[-1].valid
    assert obs.restarts == (1 if gap_s > obs.gains.max_gap_s else 0)
    if obs.restarts:
        assert not out[100].valid  # restarted: converging again


def test_a_diverged_observer_raises_and_the_pipeline_resets_it(vehicle, lane_change):
    m = lane_change.measurements
    obs = SlidingModeObserver(vehicle)
    for k in range(60):
        obs.step(m[k], 0.01)
    wild = Measurement(m[60].t, m[60].q + np.r_[np.zeros(7), 3.0], m[60].ay_meas, m[60].speed)
    with pytest.raises(EstimationError, match="diverged"):
        obs.step(wild, 0.01)

    pipe = RolloverPipeline(vehicle, "smo")
    results = [pipe.step(x, 0.01) for x in m[:60]]
    r = pipe.step(wild, 0.01)
    assert r.diverged and pipe.divergences == 1
    assert not r.estimate.valid and np.isnan(r.estimate.fn).all()
    results = [pipe.step(x, 0.01) for x in m[61:]]
    assert not any(x.diverged for x in results) and results[-1].estimate.valid


def test_nan_loads_stay_nan_and_invalid(vehicle, lane_change):
    obs = SlidingModeObserver(vehicle)
    m = lane_change.measurements[0]
    nan_start = Measurement(m.t, np.full(8, math.nan), math.nan)
    est = obs.step(nan_start, 0.01)  # nothing measured yet: no wheel load is a number
    assert not est.valid


def test_service_does_not_import_sim():
    """service/ stays importable without the simulator: no module-level ``sim``
    import (the CLI imports sim lazily, inside its simulator commands)."""
    allowed: set[str] = set()
    offenders = []
    for path in sorted((ROOT / "service").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in tree.body:
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            if any(n == "sim" or n.startswith("sim.") for n in names) and rel not in allowed:
                offenders.append(f"{rel}:{node.lineno}")
    assert not offenders, f"service/ imports sim at module level: {offenders}"
