"""The pipeline over blocks of cycles (``RolloverPipeline.run``, what ``analyze`` runs)
against the same pipeline one cycle at a time (``step``, what the service runs), on
simulated drives and on their measurements edited: missing signals, stale inputs, a gap,
divergences, and any cut into blocks. Every column must be equal bit for bit (NaN
positions included): both call the same compiled rules on the same numbers in the same
order; what differs is the loop and the Python around it (the failure's reset and log,
the estimate's and the warning's objects)."""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import pytest

from service.analysis.readers import FrameSource
from service.chain.pipeline import (
    KIND_RESTART,
    KIND_SILENT,
    KIND_STEP,
    MISSING_CYCLES,
    CycleResult,
    PipelineArrays,
    RolloverPipeline,
)
from service.chain.replay import Replay
from service.errors import EstimationError
from service.estimation.estimator import Measurement
from service.estimation.inputs import fresh_speed
from service.estimation.observer.gains import ObserverGains
from service.estimation.ttr import TtrConfig, warning_horizon_s
from service.estimation.warning import WarningConfig
from service.onboard.runtime import ServiceConfig
from sim.offline import write_drive
from sim.scenarios import get_scenario

DRIVES = {
    "ramp-turn": 30.0,  # Caution, Warning, Critical, then a lift-off at 29.2 s
    "j-turn": 15.0,  # rolls over at 3.4 s: groups lifted together (ties of |LTR| = 1)
    "double-lane-change": 20.0,  # every level, and step-downs through hold and release
    "lane-change": 20.0,
    "pothole": 20.0,
}
"""Simulated drives [s]."""


@dataclass
class Cycles:
    """The measurement and dt of n cycles as arrays (RolloverPipeline.run's arguments)."""

    t: np.ndarray
    q: np.ndarray
    ay_meas: np.ndarray
    speed: np.ndarray
    fresh: np.ndarray
    dt: np.ndarray

    def args(self, a: int = 0, b: int | None = None) -> tuple[np.ndarray, ...]:
        """Rows a:b of every column, in run's order."""
        return tuple(getattr(self, f.name)[a:b] for f in fields(self))

    def copy(self) -> Cycles:
        """A deep copy (to edit)."""
        return Cycles(*(np.array(x) for x in self.args()))

    def measurements(self) -> list[tuple[Measurement, float]]:
        """(measurement, dt) per cycle, with Python floats as the cycle assembler gives."""
        t, am, sp, fr, dt = (
            x.tolist() for x in (self.t, self.ay_meas, self.speed, self.fresh, self.dt)
        )
        return [(Measurement(t[i], self.q[i], am[i], sp[i], fr[i]), dt[i]) for i in range(len(t))]


@pytest.fixture(scope="module")
def drives(vehicle, tmp_path_factory) -> dict[str, tuple[Cycles, list[CycleResult]]]:
    """Each drive's cycles and the live chain's results (Replay over its frames)."""
    out = {}
    folder = tmp_path_factory.mktemp("drives")
    for name, duration in DRIVES.items():
        path = folder / f"{name}.mcap"
        write_drive(get_scenario(name).build(0, duration), vehicle, path)
        replay = Replay(vehicle, "smo", deadline_s=ServiceConfig().deadline_s)
        pairs = list(replay.cycles(FrameSource(Path(path)).frames()))
        ms = [c.measurement for c, _ in pairs]
        cycles = Cycles(
            np.array([m.t for m in ms]),
            np.array([m.q for m in ms]),
            np.array([m.ay_meas for m in ms]),
            # as analyze's chain hands it over: none while CCVS1 is stale
            np.array([fresh_speed(m.speed, m.inputs_fresh) for m in ms]),
            np.array([m.fresh for m in ms]),
            np.array([c.dt for c, _ in pairs]),
        )
        out[name] = cycles, [r for _, r in pairs]
    return out


def reference(vehicle, cycles: Cycles) -> tuple[RolloverPipeline, list[CycleResult]]:
    """The live chain over the cycles."""
    pipe = RolloverPipeline(vehicle, "smo")
    return pipe, [pipe.step(m, dt) for m, dt in cycles.measurements()]


def expected(results: list[CycleResult]) -> PipelineArrays:
    """The CycleResults as PipelineArrays columns."""
    est = [r.estimate for r in results]
    return PipelineArrays(
        q=np.array([e.q for e in est]),
        qd=np.array([e.qd for e in est]),
        qdd=np.array([e.qdd for e in est]),
        fn=np.array([e.fn for e in est]),
        ltr_axles=np.array([e.ltr_axles for e in est]),
        ltr_vehicle=np.array([e.ltr_vehicle for e in est]),
        u=np.array([e.u for e in est]),
        valid=np.array([e.valid for e in est]),
        ttr=np.array([math.nan if r.ttr is None else r.ttr for r in results]),
        level=np.array([int(r.warning.level) for r in results], np.int8),
        axle=np.array([r.warning.axle for r in results], np.int8),
        diverged=np.array([r.diverged for r in results]),
    )


def assert_same(got: PipelineArrays, want: PipelineArrays) -> None:
    """Every column equal, NaN where NaN, dtypes as documented."""
    for f in fields(PipelineArrays):
        a, b = getattr(got, f.name), getattr(want, f.name)
        assert a.shape == b.shape, f.name
        np.testing.assert_array_equal(a, b, err_msg=f.name, strict=f.name in ("level", "axle"))


def run_fast(vehicle, cycles: Cycles, cuts: list[int] | None = None):
    """RolloverPipeline.run over the cycles, in blocks ending at cuts (one block by default)."""
    fast = RolloverPipeline(vehicle)
    bounds = [0, *(cuts or []), cycles.t.size]
    parts = [fast.run(*cycles.args(a, b)) for a, b in itertools.pairwise(bounds)]
    joined = PipelineArrays(
        *(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(PipelineArrays))
    )
    return fast, joined


@pytest.mark.parametrize("name", list(DRIVES))
def test_equal_to_the_live_chain_on_simulated_drives(vehicle, drives, name):
    cycles, results = drives[name]
    fast, got = run_fast(vehicle, cycles)
    want = expected(results)
    assert_same(got, want)
    assert fast.cycles == cycles.t.size and fast.divergences == 0 and fast.estimator.restarts == 0
    assert fast.cost_us()["block"] > 0.0 and fast.cost_us()["estimator"] == 0.0
    if name in ("ramp-turn", "double-lane-change"):  # the warning rules were exercised
        assert set(want.level.tolist()) == {0, 1, 2, 3}
        assert np.isfinite(want.ttr).any()
    if name == "double-lane-change":
        assert (np.diff(want.level) < 0).any()  # step-downs (hold and release)
    if name == "ramp-turn":
        assert (want.fn == 0.0).any()  # a lifted wheel
    if name == "j-turn":  # the critical axle is the first of equal |LTR|
        mags = np.abs(want.ltr_axles[want.valid])
        assert ((mags == mags.max(axis=1, keepdims=True)).sum(axis=1) > 1).any()


def edited(drives, edit) -> Cycles:
    """The double lane change's cycles, changed in place by edit."""
    cycles = drives["double-lane-change"][0].copy()
    edit(cycles)
    return cycles


def test_missing_signals_and_the_missing_cycles_rule(vehicle, drives):
    def edit(c: Cycles) -> None:
        c.q[:4, 2] = np.nan  # the observer starts from the first complete measurement
        c.q[300:302, 3] = np.nan  # two dropped entries: predicted through, still valid
        c.q[500 : 500 + MISSING_CYCLES + 3, :] = np.nan  # a run: invalid from its third cycle
        c.ay_meas[800:805] = np.nan
        c.q[900:910, 7] = np.nan  # the roll: a_y falls back on the specific force

    cycles = edited(drives, edit)
    pipe, results = reference(vehicle, cycles)
    want = expected(results)
    assert want.valid[301] and not want.valid[502] and not want.valid[803]
    assert want.q[3, 0] == 0.0 and want.q[4, 0] == cycles.q[4, 0]  # held zeros, then started
    fast, got = run_fast(vehicle, cycles)
    assert_same(got, want)
    assert fast.estimator.missing == pipe.estimator.missing > 0


def test_stale_inputs_make_the_estimate_invalid(vehicle, drives):
    def edit(c: Cycles) -> None:
        c.fresh[330:400] = False  # in the first Critical phase

    cycles = edited(drives, edit)
    _, results = reference(vehicle, cycles)
    want = expected(results)
    assert not want.valid[330:400].any() and (want.axle[330:400] == 3).all()
    assert_same(run_fast(vehicle, cycles)[1], want)


def test_a_drive_starting_in_a_manoeuvre(vehicle, drives):
    """The trend filters start at a high |LTR| with an uncertain rate; the inputs stale at
    first, so that the TTR is the trend's."""
    cycles = Cycles(*(x[340:] for x in drives["double-lane-change"][0].copy().args()))
    cycles.fresh[:60] = False
    _, results = reference(vehicle, cycles)
    want = expected(results)
    assert np.isfinite(want.ttr[:60]).any() and not want.valid[:60].any()
    assert_same(run_fast(vehicle, cycles)[1], want)


@pytest.mark.parametrize("sigmas", [None, 0.1])
def test_the_trend_answers_while_the_estimate_is_invalid(vehicle, drives, sigmas):
    """Stale inputs through the slow end of the ramp turn (rates between trend_min_rate
    and trend_sigmas σ) and through the j-turn's lift-off (the trend TTR 0)."""
    if sigmas is not None:
        sections = dict(vehicle.sections)
        ttr = {**sections["warning"]["ttr"], "trend_sigmas": sigmas}
        sections["warning"] = {**sections["warning"], "ttr": ttr}
        vehicle = replace(vehicle, sections=sections)
    for name, stale in (("ramp-turn", slice(2500, 2950)), ("j-turn", slice(230, None))):
        cycles = drives[name][0].copy()
        cycles.fresh[stale] = False
        _, results = reference(vehicle, cycles)
        want = expected(results)
        assert not want.valid[stale].any() and np.isfinite(want.ttr[stale]).any()
        if name == "j-turn":
            assert (want.ttr[stale] == 0.0).any()
        assert_same(run_fast(vehicle, cycles)[1], want)


@pytest.mark.parametrize("gap", [ObserverGains().max_gap_s + 0.15, 3600.0])
def test_a_gap_restarts_the_observer(vehicle, drives, gap):
    """A gap restarts the observer in blocks as in steps; a clock step of an hour is a
    restart and one nominal cycle, never 360 000 cycles of integration."""

    def edit(c: Cycles) -> None:
        c.t[600:] += gap - c.dt[600]
        c.dt[600] = gap

    cycles = edited(drives, edit)
    pipe, results = reference(vehicle, cycles)
    want = expected(results)
    assert pipe.estimator.restarts == 1 and not want.valid[600:640].any()
    fast, got = run_fast(vehicle, cycles)
    assert_same(got, want)
    assert fast.estimator.restarts == 1


def test_divergences_reset_and_are_logged_like_the_live_chain(vehicle, drives, caplog):
    def edit(c: Cycles) -> None:
        c.q[400, 7] = 2.0  # a roll beyond Q_BOUNDS: the state is insane
        c.q[1200:1203, 0] = 1e9
        c.dt[1500] = 0.0  # not a cycle: EstimationError too

    cycles = edited(drives, edit)
    with caplog.at_level(logging.WARNING):
        pipe, results = reference(vehicle, cycles)
        want_logs = [(r.levelno, r.getMessage()) for r in caplog.records]
        caplog.clear()
        fast, got = run_fast(vehicle, cycles, cuts=[1000, 1300])
        got_logs = [(r.levelno, r.getMessage()) for r in caplog.records]
    want = expected(results)
    assert pipe.divergences == 5 and want.diverged[[400, 1200, 1201, 1202, 1500]].all()
    assert_same(got, want)
    assert fast.divergences == pipe.divergences
    assert got_logs == want_logs and len(want_logs) == 2  # 1200 is within 10 s of 400


OTHER_SETTINGS = {
    "lax": (
        {"substeps": 4, "road_bw": 0.0, "max_gap_s": 0.1},
        {"min_hold_s": 0.2, "release_s": 0.0, "ltr_hysteresis": 0.1},
        {"model_every": 3, "screen_overshoot": 0.5},
    ),
    "screen": ({}, {}, {"screen_overshoot": 0.65}),  # the screen hides some model TTRs
    "hold": (
        {"converge_s": 0.2},
        {"critical_ttr_s": 1.0, "ttr_hysteresis": 0.3},
        {
            "model_every": 2,
            "ay_rate_hold": False,
            "horizon_s": 2.0,
            "trend_min_ltr": 0.2,
        },
    ),
}
"""[observer], [warning] and [warning.ttr] keys other than the vehicle file's: no road
model, fewer sub-steps, a shorter gap, a decimated (aged) model TTR, a lax screen, no
a_y rate, other thresholds, hold and release."""


@pytest.mark.parametrize("name", list(OTHER_SETTINGS))
def test_equal_under_other_settings_of_the_vehicle_file(vehicle, drives, name):
    observer, warning, ttr = OTHER_SETTINGS[name]
    sections = dict(vehicle.sections)
    sections["observer"] = {**sections["observer"], **observer}
    sections["warning"] = {
        **sections["warning"],
        **warning,
        "ttr": {**sections["warning"]["ttr"], **ttr},
    }
    other = replace(vehicle, sections=sections)

    def edit(c: Cycles) -> None:
        c.fresh[340:365] = False  # invalid while the TTR falls: the model TTR is forgotten
        c.t[600:] += 0.15 - c.dt[600]
        c.dt[600] = 0.15

    cycles = edited(drives, edit)
    _, results = reference(other, cycles)
    want = expected(results)
    assert (np.diff(want.level) < 0).any()
    default = expected(reference(vehicle, cycles)[1])
    assert not np.array_equal(want.ttr, default.ttr, equal_nan=True)  # the settings matter
    assert_same(run_fast(other, cycles)[1], want)


def test_results_do_not_depend_on_the_block_cuts(vehicle, drives):
    rng = np.random.default_rng(9)

    def edit(c: Cycles) -> None:
        c.q[700:706, :] = np.nan
        c.dt[1100] = 0.4
        c.t[1100:] += 0.39
        c.q[1400, 7] = 2.0

    cycles = edited(drives, edit)
    _, results = reference(vehicle, cycles)
    want = expected(results)
    n = cycles.t.size
    for _ in range(3):
        cuts = sorted([*rng.integers(0, n, size=12).tolist(), 5, 5, 6])  # and empty blocks
        fast, got = run_fast(vehicle, cycles, cuts)
        assert_same(got, want)
        assert (fast.cycles, fast.divergences, fast.estimator.restarts) == (n, 1, 1)


def test_arrays_of_the_wrong_shape_are_refused(vehicle, drives):
    cycles = drives["pothole"][0]
    fast = RolloverPipeline(vehicle)
    bad = replace(cycles, q=cycles.q[:, :7])
    with pytest.raises(EstimationError, match="q must have shape"):
        fast.run(*bad.args())
    with pytest.raises(EstimationError, match="dt must have shape"):
        fast.run(*replace(cycles, dt=cycles.dt[1:]).args())
    assert fast.cycles == 0


@pytest.mark.parametrize("name", ["ramp-turn", "double-lane-change", "j-turn"])
def test_the_warning_horizon_keeps_every_level(vehicle, drives, name):
    """Predicting only as far as the levels need: the same levels and axles, the same TTR
    wherever it is inside that horizon, none beyond."""
    cycles, results = drives[name]
    ttr_cfg, warning_cfg = TtrConfig.from_vehicle(vehicle), WarningConfig.from_vehicle(vehicle)
    horizon = warning_horizon_s(ttr_cfg, warning_cfg)
    fast = RolloverPipeline(vehicle, ttr_horizon_s=horizon)
    got = fast.run(*cycles.args(0, cycles.t.size))
    want = expected(results)
    np.testing.assert_array_equal(got.level, want.level)
    np.testing.assert_array_equal(got.axle, want.axle)
    assert horizon < ttr_cfg.horizon_s
    assert horizon > warning_cfg.warning_ttr_s * (1 + warning_cfg.ttr_hysteresis)
    inside = want.ttr < horizon
    np.testing.assert_array_equal(got.ttr[inside], want.ttr[inside])
    assert np.isnan(got.ttr[~inside & np.isfinite(want.ttr)]).all()
    for f in ("fn", "ltr_axles", "valid", "q"):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)


def test_an_aged_ttr_keeps_the_full_horizon(vehicle):
    """With the model decimated, an aged TTR can fall into the warning range from beyond
    it: the horizon stays the configured one."""
    cfg = replace(TtrConfig.from_vehicle(vehicle), model_every=2)
    assert warning_horizon_s(cfg, WarningConfig.from_vehicle(vehicle)) == cfg.horizon_s


def test_silent_and_restart_rows_are_the_pipelines_silent_cycles_and_resets(vehicle, drives):
    """A block with silent rows (no cycle for the silence time) and restart rows (the
    frames' clock stepped back) equals silent(), reset() and step() one at a time; the
    warning's drop at a reset is reported by the next cycle, as after a silence."""
    cycles = drives["double-lane-change"][0]
    n = cycles.t.size
    kind = np.full(n, KIND_STEP, np.int8)
    kind[[400, 401, 700]] = KIND_SILENT  # in the first Critical phase, and later
    kind[[820, 1200]] = KIND_RESTART  # in the second
    pipe = RolloverPipeline(vehicle)
    results = []
    for (m, dt), k in zip(cycles.measurements(), kind.tolist(), strict=True):
        if k == KIND_SILENT:
            results.append(pipe.silent(m.t))
            continue
        if k == KIND_RESTART:
            pipe.reset()
        results.append(pipe.step(m, dt))
    want = expected(results)
    assert want.level[399] == 3 and want.level[400] == 0 and results[400].warning.changed
    assert not results[401].warning.changed  # one event for the silence
    # the reset drops the level; the next cycle (invalid: the observer starts over)
    # reports it
    assert want.level[819] == 3 and want.level[820] == 0 and results[820].warning.changed
    assert not want.valid[820:830].any()
    fast = RolloverPipeline(vehicle)
    got = fast.run(*cycles.args(), kind=kind)
    assert_same(got, want)
    assert fast.cycles == pipe.cycles == n - 3
