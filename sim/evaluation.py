"""The estimation accuracy suite behind ``rollover eval``.

Every scenario × every estimator, with sensor noise on, against the plant's truth:

* ``fn_nrmse``: RMS error of each wheel load over the run after ``after_s``,
  divided by its static load Fc_i; ``fn_nrmse_max`` the worst wheel;
* ``ltr_rmse``: RMS error of the vehicle LTR; ``ltr_axles_rmse`` of the three
  axle-group LTRs pooled;
* ``convergence_s``: from a wrong initial state (levels 10 mm, heave 5 mm, roll
  10 mrad off; velocities 0.1 m/s, 0.05 m/s, 0.02 rad/s off), the time after which
  the wheel loads stay within 1 % of Fc of a run started right (so the noise floor
  does not count as convergence error);
* ``lead_time_oracle_s``, ``lead_time_oracle_band_s``: the lead time of a perfect
  estimate under the Warning level's LTR threshold, the true LTR itself and in the
  rollover band (:func:`sim.metrics.oracle_leads`): what ``lead_time_s`` is to be read
  against;
* ``lead_time_s``: the first Warning (level ≥ 2) before the first |LTR_true| ≥ 0.99
  (positive = early; None when the run never reaches 0.99 or never warns);
* ``false_alarms``: Warnings entered in a run whose |LTR_true| never exceeds 0.6;
* ``step_us``: wall time of the estimator's 10 ms cycle [µs]; ``chain_us`` of the
  whole chain (estimator, TTR, warning);
* ``fn_rel_sigma`` / ``_max``: RMS wheel-load error over σ of the true load
  (:func:`sim.metrics.fn_rel_sigma`; None for a wheel whose load does not vary);
* ``fn_nrmse_output`` / ``_max``: the NRMSE against the truth at output time, the
  sample instant + the output latency (5 ms: :func:`sim.sensed.output_latency_s`);
* ``ltr_band_rmse``, ``ltr_band_axle_rmse`` (3,), ``ltr_band_axle_rmse_high`` (3,):
  LTR errors in the rollover band, truth and estimate through the same causal 2 Hz
  low-pass, the last while the filtered true |LTR| ≥ 0.5 (None when never;
  :func:`sim.metrics.ltr_band`);
* ``fn_floor`` / ``fn_floor_max``: on the rough-road scenarios
  (:data:`sim.floor.FLOOR_SCENARIOS`), the floor: the best linear causal estimate
  from each axle group's own bus samples, fitted on two other seeds, scored as
  ``fn_nrmse`` (:mod:`sim.floor`); ``floor_ratio``: ``fn_nrmse_max`` over
  ``fn_floor_max`` (None elsewhere).

* ``invalid_fraction``: the share of cycles after ``after_s`` whose estimate is not
  valid; ``last_invalid_s``: the time of the last invalid cycle from the run's start
  (None: never; what an estimator needs to settle);
* warnings judged as a user does, per level (``caution``, ``warning``, ``critical``):
  ``level_lead_s`` (its first entry before the first |LTR_true| ≥ 0.99),
  ``level_oracle_band_s`` (the band oracle's at the level's LTR threshold) and
  ``lead_vs_band_oracle_s`` = the first minus the second (0 ideal, negative = later
  than the oracle; None without a lift-off held two cycles or an entry);
  ``warning_entries``: every entry into Warning or above; ``nuisance_entries`` /
  ``nuisance_per_h``: entries into Warning or above whose episode sees the filtered
  true worst-group |LTR| stay below 0.6, per hour of the run; ``caution_nuisance_*``
  the same for Caution or above against 0.4; ``time_in_level_s`` per level; ``hours``
  (:func:`judge_warnings`).

The robustness table has two kinds of row. Parameter mismatches
(:data:`MISMATCHES`) rerun the estimators with their parameters off — sprung mass
±20 %, CoG height ±15 %, suspension stiffness and damping ±20 % (each alone, then both
together) — while the plant keeps the true values. Load cases (:data:`LOAD_CASES`)
run the *plant* empty (15 t gross), half, full and 10 % over, each with the CoG height
its load implies, and at full load with its CoG height ±15 %, while the estimators
keep the vehicle file's full-load truck (:func:`load_case`). Either way the level
sensors' zero is the ride height of the estimator's parameter file, so a wrong mass
shows up as a level offset, as it would on a vehicle.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from itertools import islice
from typing import Any

import numpy as np

from service.chain.pipeline import RolloverPipeline
from service.estimation.estimator import ESTIMATORS
from service.estimation.warning import WarningConfig, WarningLevel
from service.vehicle.model import ltr
from service.vehicle.params import Vehicle, load_vehicle
from sim.floor import FLOOR_SCENARIOS, floor_nrmse, floor_study, training_runs
from sim.metrics import (
    CAUTION_NUISANCE_LTR,
    NUISANCE_LTR,
    entries,
    fn_nrmse_output,
    fn_rel_sigma,
    level_lead,
    ltr_band,
    nuisance_entries,
    oracle_leads,
    true_band_magnitude,
)
from sim.scenarios import PAYLOAD_SHARE, SCENARIOS
from sim.sensed import CYCLE, EstimationData, fn_nrmse, ltr_axle_rmse, ltr_rmse, simulate

log = logging.getLogger(__name__)

AFTER_S = 1.0
"""Accuracy is scored after this much of each run [s] (initialisation)."""
LIFT_LTR = 0.99
FALSE_ALARM_LTR = 0.6
CONVERGED_FRACTION = 0.01
WRONG_START = np.array([0.01] * 6 + [0.005, 0.01] + [0.1] * 6 + [0.05, 0.02])
"""Offsets of the wrong initial state: q̂ [m, m, rad] then q̂̇ [m/s, m/s, rad/s]."""
CONVERGENCE_WINDOW_S = 10.0
"""The wrong-start run covers only the first seconds of a run [s]."""
QUICK_S = 60.0
"""``--quick`` caps every run at this length [s] (normal-mix included)."""


@dataclass
class Score:
    """The accuracy figures of one estimator on one run (see the module docstring)."""

    name: str
    estimator: str
    fn_nrmse: list[float]
    fn_nrmse_max: float
    ltr_rmse: float
    ltr_axles_rmse: float
    convergence_s: float | None
    lead_time_s: float | None
    false_alarms: int
    false_alarm_run: bool
    max_abs_ltr_true: float
    max_level: int
    step_us: float
    chain_us: float
    rolled_over: bool
    fn_rel_sigma: list[float | None]
    fn_rel_sigma_max: float | None
    fn_nrmse_output: list[float]
    fn_nrmse_output_max: float
    ltr_band_rmse: float
    ltr_band_axle_rmse: list[float]
    ltr_band_axle_rmse_high: list[float | None]
    fn_floor: list[float] | None = None
    fn_floor_max: float | None = None
    floor_ratio: float | None = None
    lead_time_oracle_s: float | None = None
    lead_time_oracle_band_s: float | None = None
    invalid_fraction: float = 0.0
    last_invalid_s: float | None = None
    level_lead_s: dict[str, float | None] = field(default_factory=dict)
    level_oracle_band_s: dict[str, float | None] = field(default_factory=dict)
    lead_vs_band_oracle_s: dict[str, float | None] = field(default_factory=dict)
    warning_entries: int = 0
    nuisance_entries: int = 0
    nuisance_per_h: float = 0.0
    caution_nuisance_entries: int = 0
    caution_nuisance_per_h: float = 0.0
    time_in_level_s: dict[str, float] = field(default_factory=dict)
    hours: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The row of ``eval --json``."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "extra"} | self.extra


@dataclass
class _Run:
    fn: np.ndarray
    ltr_axles: np.ndarray
    ltr_vehicle: np.ndarray
    levels: np.ndarray
    t: np.ndarray
    cost_us: dict[str, float]
    valid: np.ndarray


def _run_chain(
    vehicle: Vehicle,
    estimator: str,
    data: EstimationData,
    x0: np.ndarray | None = None,
    n: int | None = None,
) -> _Run:
    """Run the whole chain over the first n measurements (default: all)."""
    pipe = RolloverPipeline(vehicle, estimator)
    if x0 is not None:
        pipe.estimator.reset(x0)
    n = len(data.measurements) if n is None else min(n, len(data.measurements))
    fn = np.empty((n, 6))
    la = np.empty((n, 3))
    lv = np.empty(n)
    levels = np.empty(n, int)
    t = np.empty(n)
    valid = np.empty(n, bool)
    for k, (m, dt) in enumerate(islice(data.steps(), n)):
        r = pipe.step(m, dt)
        fn[k] = r.estimate.fn
        la[k] = r.estimate.ltr_axles
        lv[k] = r.estimate.ltr_vehicle
        levels[k] = int(r.warning.level)
        t[k] = m.t
        valid[k] = r.estimate.valid
    return _Run(fn, la, lv, levels, t, pipe.cost_us(), valid)


LEVELS = {
    "caution": WarningLevel.CAUTION,
    "warning": WarningLevel.WARNING,
    "critical": WarningLevel.CRITICAL,
}
"""The levels judged one by one (JSON keys of the per-level figures)."""


def level_thresholds(vehicle: Vehicle) -> dict[str, float]:
    """Each level's LTR entry threshold in the warning configuration of ``vehicle``:
    what the band oracle of that level crosses."""
    cfg = WarningConfig.from_vehicle(vehicle)
    return {name: float(getattr(cfg, f"{name}_ltr")) for name in LEVELS}


@dataclass(frozen=True)
class Warnings:
    """The warnings of one run judged as a user does (see :func:`judge_warnings`)."""

    level_lead_s: dict[str, float | None]
    level_oracle_band_s: dict[str, float | None]
    lead_vs_band_oracle_s: dict[str, float | None]
    warning_entries: int
    nuisance_entries: int
    nuisance_per_h: float
    caution_nuisance_entries: int
    caution_nuisance_per_h: float
    time_in_level_s: dict[str, float]
    hours: float


def judge_warnings(
    levels: np.ndarray, t: np.ndarray, data: EstimationData, thresholds: dict[str, float]
) -> Warnings:
    """Per level (Caution, Warning, Critical): its first entry's lead before the
    lift-off, the band oracle's lead at the level's threshold and their difference
    (:func:`sim.metrics.level_lead`: 0 ideal, negative later than the oracle); every
    entry into Warning or above; the nuisance entries into Warning or above (episodes
    whose filtered true worst-group |LTR| stays below :data:`sim.metrics.NUISANCE_LTR`,
    0.6) and, counted apart, into Caution or above (below
    :data:`sim.metrics.CAUTION_NUISANCE_LTR`, 0.4), each also per hour of the run;
    the time at each level [s]. With every bar at or below its level's threshold,
    the band oracle (:func:`sim.metrics.band_levels`) has none."""
    lead, oracle, versus = {}, {}, {}
    for name, level in LEVELS.items():
        lead[name], oracle[name], versus[name] = level_lead(
            levels, t, data, int(level), thresholds[name], LIFT_LTR
        )
    band = true_band_magnitude(data)
    hours = len(levels) * CYCLE / 3600.0
    nuisance = nuisance_entries(levels, band, int(WarningLevel.WARNING), NUISANCE_LTR)
    caution = nuisance_entries(levels, band, int(WarningLevel.CAUTION), CAUTION_NUISANCE_LTR)
    return Warnings(
        lead,
        oracle,
        versus,
        len(entries(levels, int(WarningLevel.WARNING))),
        nuisance,
        nuisance / hours if hours > 0 else 0.0,
        caution,
        caution / hours if hours > 0 else 0.0,
        {name: float(np.count_nonzero(levels == int(lv)) * CYCLE) for name, lv in LEVELS.items()},
        hours,
    )


def _convergence(right: np.ndarray, wrong: np.ndarray, t: np.ndarray, fc: np.ndarray) -> float:
    off = (np.abs(wrong - right) > CONVERGED_FRACTION * fc).any(axis=1)
    if not off.any():
        return 0.0
    last = int(np.nonzero(off)[0][-1])
    return math.inf if last == len(t) - 1 else float(t[last + 1] - t[0])


def score(
    vehicle: Vehicle,
    estimator: str,
    data: EstimationData,
    *,
    convergence: bool = True,
    floor: np.ndarray | None = None,
) -> Score:
    """Score one estimator (configured with ``vehicle``) on one sensed run; floor:
    the run's floor NRMSE per wheel (6,) [-], if it has one."""
    run = _run_chain(vehicle, estimator, data)
    truth = data.truth
    fc = data.fc
    nrmse = fn_nrmse(run, data, AFTER_S)
    rel = fn_rel_sigma(run, data, AFTER_S)
    at_output = fn_nrmse_output(run, data, AFTER_S)
    band = ltr_band(run, data, AFTER_S)
    la_true, _ = ltr(truth.fn)
    mag_true = np.nanmax(np.abs(la_true), axis=1)
    max_true = float(np.nanmax(mag_true)) if len(mag_true) else 0.0
    warned = run.levels >= int(WarningLevel.WARNING)
    lead = None
    lifted = np.nonzero(mag_true >= LIFT_LTR)[0]
    if len(lifted) and warned.any():
        lead = float(truth.t[lifted[0]] - run.t[np.argmax(warned)])
    oracle, oracle_band = oracle_leads(
        data, WarningConfig.from_vehicle(vehicle).warning_ltr, LIFT_LTR
    )
    entered = int(np.count_nonzero(warned[1:] & ~warned[:-1]) + int(warned[0]))
    judged = judge_warnings(run.levels, run.t, data, level_thresholds(vehicle))
    scored = run.t >= run.t[0] + AFTER_S if len(run.t) else run.valid
    invalid = ~run.valid
    last_invalid = np.nonzero(invalid)[0]
    false_run = max_true <= FALSE_ALARM_LTR
    conv = None
    if convergence:
        x0 = np.concatenate([data.measurements[0].q, np.zeros(8)]) + WRONG_START
        n = round(CONVERGENCE_WINDOW_S / 0.01)
        wrong = _run_chain(vehicle, estimator, data, x0=x0, n=n)
        k = len(wrong.t)
        conv = _convergence(run.fn[:k], wrong.fn, run.t[:k], fc)
    return Score(
        name=data.name,
        estimator=estimator,
        fn_nrmse=[float(x) for x in nrmse],
        fn_nrmse_max=float(nrmse.max()),
        ltr_rmse=ltr_rmse(run, data, AFTER_S),
        ltr_axles_rmse=float(np.sqrt(np.mean(ltr_axle_rmse(run, data, AFTER_S) ** 2))),
        convergence_s=conv,
        lead_time_s=lead,
        false_alarms=entered if false_run else 0,
        false_alarm_run=false_run,
        max_abs_ltr_true=max_true,
        max_level=int(run.levels.max(initial=0)),
        step_us=run.cost_us["estimator"],
        chain_us=sum(run.cost_us.values()),
        rolled_over=data.rolled_over,
        fn_rel_sigma=[_number(x) for x in rel],
        fn_rel_sigma_max=None if np.isnan(rel).all() else float(np.nanmax(rel)),
        fn_nrmse_output=[float(x) for x in at_output],
        fn_nrmse_output_max=float(at_output.max()),
        ltr_band_rmse=band.vehicle_rmse,
        ltr_band_axle_rmse=band.axle_rmse,
        ltr_band_axle_rmse_high=band.axle_rmse_high,
        fn_floor=None if floor is None else [float(x) for x in floor],
        fn_floor_max=None if floor is None else float(floor.max()),
        floor_ratio=None if floor is None else float(nrmse.max() / floor.max()),
        lead_time_oracle_s=oracle,
        lead_time_oracle_band_s=oracle_band,
        invalid_fraction=float(invalid[scored].mean()) if scored.any() else 0.0,
        last_invalid_s=float(run.t[last_invalid[-1]] - run.t[0]) if len(last_invalid) else None,
        **dataclasses.asdict(judged),
    )


def _number(x: float) -> float | None:
    """A figure for the JSON row: None where it is not defined (NaN)."""
    return None if math.isnan(x) else float(x)


def evaluate(
    scenarios: Iterable[str] | None = None,
    estimators: Iterable[str] | None = None,
    *,
    seed: int = 1,
    quick: bool = False,
    vehicle: Vehicle | None = None,
) -> list[Score]:
    """Every scenario × every estimator (default: all of both), with the floor on
    the rough-road scenarios; vehicle: the parameter file in force, the estimators'
    and the plant's (default: the packaged one)."""
    vehicle = vehicle or load_vehicle()
    rows = []
    for name in scenarios or SCENARIOS:
        duration = _duration(name, quick)
        data = simulate(name, seed, duration, vehicle=vehicle)
        floor = None
        if name in FLOOR_SCENARIOS:
            log.info("eval: %s / floor", name)
            floor = floor_nrmse(training_runs(name, seed, duration, vehicle), data, after_s=AFTER_S)
        for est in estimators or ESTIMATORS:
            log.info("eval: %s / %s", name, est)
            rows.append(score(vehicle, est, data, floor=floor))
    return rows


def _duration(name: str, quick: bool) -> float | None:
    """A run's length [s]: the scenario's own (None), capped at QUICK_S by --quick."""
    return min(SCENARIOS[name].duration_s, QUICK_S) if quick else None


def floor_studies(
    scenarios: Iterable[str] | None = None,
    *,
    seed: int = 1,
    quick: bool = False,
    vehicle: Vehicle | None = None,
) -> list[dict[str, Any]]:
    """:func:`sim.floor.floor_study` (FIR lengths, regressor sets) on each of the
    rough-road scenarios among ``scenarios`` (default: all of them)."""
    vehicle = vehicle or load_vehicle()
    rows = []
    for name in scenarios or FLOOR_SCENARIOS:
        if name not in FLOOR_SCENARIOS:
            continue
        duration = _duration(name, quick)
        data = simulate(name, seed, duration, vehicle=vehicle)
        rows += floor_study(data, training_runs(name, seed, duration, vehicle), AFTER_S)
    return rows


MISMATCHES: dict[str, dict[str, float]] = {
    "Ms +20%": {"sprung": 1.2},
    "Ms -20%": {"sprung": 0.8},
    "h_cg +15%": {"h_cg": 1.15},
    "h_cg -15%": {"h_cg": 0.85},
    "ks +20%": {"ks": 1.2},
    "ks -20%": {"ks": 0.8},
    "cs +20%": {"cs": 1.2},
    "cs -20%": {"cs": 0.8},
    "ks,cs +20%": {"ks": 1.2, "cs": 1.2},
    "ks,cs -20%": {"ks": 0.8, "cs": 0.8},
}
"""The robustness table: how the estimator's parameters are off from the plant's."""


def mismatched(
    v: Vehicle, sprung: float = 1.0, h_cg: float = 1.0, ks: float = 1.0, cs: float = 1.0
) -> Vehicle:
    """A copy of ``v`` with its sprung mass, CoG height, spring or damper rates scaled.

    The CoG height keeps the roll axis (h_rc) below it; Ix scales with the mass.
    """
    axles = tuple(
        dataclasses.replace(a, load_kg=a.mu_kg + sprung * a.sprung_kg, ks=a.ks * ks, cs=a.cs * cs)
        for a in v.axles
    )
    return dataclasses.replace(
        v, axles=axles, Ix=v.Ix * sprung, h_cg=max(v.h_rc + 0.1, v.h_cg * h_cg)
    )


EMPTY_GROSS_KG = 15_000.0
"""Gross mass of the combination with the semitrailer empty [kg] (about 15 t:
a tractor of about 8 t and an empty box semitrailer of about 7 t)."""
EMPTY_H_CG_M = 1.2
"""Sprung CoG height of the empty combination [m]: the tractor's 1.175 m of MODEL.md §6's
reference and an empty trailer's body at about deck height."""

LOAD_CASES: dict[str, dict[str, float]] = {
    "load empty": {"payload": 0.0},
    "load half": {"payload": 0.5},
    "load full": {"payload": 1.0},
    "load +10%": {"gross": 1.1},
    "full, h_cg +15%": {"payload": 1.0, "h_cg": 1.15},
    "full, h_cg -15%": {"payload": 1.0, "h_cg": 0.85},
}
"""The load rows of the robustness table: the *plant* at another load (or CoG height),
the estimator keeping the vehicle file's full-load truck (:func:`load_case`): payload as
a fraction of the file's (its gross less :data:`EMPTY_GROSS_KG`), or gross as a
multiple of the file's (+10 %: 44 t for the 40 t file), h_cg a scale on the plant's."""


def load_case(
    v: Vehicle, payload: float | None = None, gross: float | None = None, h_cg: float = 1.0
) -> Vehicle:
    """The full-load vehicle file ``v`` carrying another payload: the plant of a load row.

    The file's payload is its gross mass less :data:`EMPTY_GROSS_KG` (25 t for the
    40 t file); ``payload`` is a fraction of it, or ``gross`` sets the gross mass as a
    multiple of the file's. A payload change goes onto the axle groups as
    :data:`sim.scenarios.PAYLOAD_SHARE` splits it (steer 0, drive 0.25 via the
    kingpin, trailer 0.75: the tractor's own load unchanged) and onto the sprung mass
    only. CoG height: the payload's own CoG height is fixed, found from the file (its
    Ms·h_cg less the empty body's at :data:`EMPTY_H_CG_M`: 2.64 m for the 40 t file),
    and the combined h_cg is the mass-weighted mean of the empty body's and the
    payload's, then scaled by ``h_cg`` (kept at least 0.1 m above the roll axis). Ix
    scales with the sprung mass (the file's radius of gyration kept)."""
    full = v.total_mass_kg - EMPTY_GROSS_KG
    ms_empty = v.Ms - full
    if full <= 0.0 or ms_empty <= 0.0:
        raise ValueError(
            f"vehicle {v.name!r}: gross {v.total_mass_kg:.0f} kg leaves no payload above "
            f"the empty {EMPTY_GROSS_KG:.0f} kg"
        )
    if (payload is None) == (gross is None):
        raise ValueError("give one of payload (fraction of the file's) or gross (scale)")
    load = payload * full if payload is not None else gross * v.total_mass_kg - EMPTY_GROSS_KG
    h_payload = (v.Ms * v.h_cg - ms_empty * EMPTY_H_CG_M) / full
    axles = tuple(
        dataclasses.replace(a, load_kg=a.load_kg + share * (load - full))
        for a, share in zip(v.axles, PAYLOAD_SHARE, strict=True)
    )
    if any(a.sprung_kg <= 0.0 for a in axles):
        raise ValueError(f"vehicle {v.name!r}: a payload of {load:.0f} kg empties an axle group")
    ms = ms_empty + load
    h = (ms_empty * EMPTY_H_CG_M + load * h_payload) / ms * h_cg
    return dataclasses.replace(v, axles=axles, Ix=v.Ix * ms / v.Ms, h_cg=max(v.h_rc + 0.1, h))


ROBUSTNESS_SCENARIOS = ("straight-iso-c", "lane-change", "double-lane-change", "ramp-turn")
"""The scenarios of the mismatch table."""


def robustness(
    scenarios: Iterable[str] = ROBUSTNESS_SCENARIOS,
    estimators: Iterable[str] = ("smo",),
    *,
    seed: int = 1,
    quick: bool = False,
    vehicle: Vehicle | None = None,
    cases: Iterable[str] | None = None,
) -> list[dict[str, Any]]:
    """The mismatch table: each case × scenario × estimator; ``vehicle`` (default the
    packaged one) is the file. :data:`MISMATCHES` rows run the plant at the file's
    values and give the estimator a copy with its parameters off
    (:func:`mismatched`); :data:`LOAD_CASES` rows run the plant at another load
    (:func:`load_case`) and give the estimator the file; either way the level
    sensors' zero is the estimator's ride height. ``cases``: a subset of the case
    names (default: all). Per row the worst-wheel Fn NRMSE (over the plant's static
    loads), the LTR RMSE, the worst axle group's rollover-band error while |LTR| ≥ 0.5
    (None where the run never gets there), the share of cycles with an invalid
    estimate after the first second and the time of the last one, and the plant's
    gross mass and CoG height."""
    file = vehicle or load_vehicle()
    known = {**{c: "estimator" for c in MISMATCHES}, **{c: "plant" for c in LOAD_CASES}}
    chosen = list(known) if cases is None else list(cases)
    for case in chosen:
        if case not in known:
            raise ValueError(f"unknown mismatch case {case!r} (known: {', '.join(known)})")
    scenarios = tuple(scenarios)
    estimators = tuple(estimators)
    rows = []
    for case in chosen:
        if known[case] == "estimator":
            plant, given = file, mismatched(file, **MISMATCHES[case])
        else:
            plant, given = load_case(file, **LOAD_CASES[case]), file
        for name in scenarios:
            duration = _duration(name, quick)
            log.info("eval: mismatch %s / %s", case, name)
            data = simulate(name, seed, duration, vehicle=plant, estimator_vehicle=given)
            for est in estimators:
                s = score(given, est, data, convergence=False)
                rows.append(
                    {
                        "case": case,
                        "off": known[case],
                        "name": name,
                        "estimator": est,
                        "plant_gross_kg": data.actual.total_mass_kg,
                        "plant_h_cg_m": data.actual.h_cg,
                        "fn_nrmse_max": s.fn_nrmse_max,
                        "ltr_rmse": s.ltr_rmse,
                        "ltr_band_axle_rmse_high_max": _worst(s.ltr_band_axle_rmse_high),
                        "invalid_fraction": s.invalid_fraction,
                        "last_invalid_s": s.last_invalid_s,
                        "max_abs_ltr_true": s.max_abs_ltr_true,
                        "lead_vs_band_oracle_s": s.lead_vs_band_oracle_s,
                        "warning_entries": s.warning_entries,
                        "nuisance_entries": s.nuisance_entries,
                    }
                )
    return rows


def summary(rows: list[Score]) -> dict[str, Any]:
    """Per estimator: worst NRMSE (at the sample instant, over σ, at output time),
    worst LTR RMSE (and in the rollover band: vehicle, axle group, axle group at
    |LTR| ≥ 0.5), worst ratio to the floor, false alarms, median step cost, the worst
    invalid share and the warnings (:func:`_warning_summary`)."""
    out: dict[str, Any] = {}
    for est in sorted({r.estimator for r in rows}):
        mine = [r for r in rows if r.estimator == est]
        conv = [r.convergence_s for r in mine if r.convergence_s is not None]
        out[est] = {
            "fn_nrmse_max": max(r.fn_nrmse_max for r in mine),
            "fn_rel_sigma_max": _worst(r.fn_rel_sigma_max for r in mine),
            "fn_nrmse_output_max": max(r.fn_nrmse_output_max for r in mine),
            "floor_ratio_max": _worst(r.floor_ratio for r in mine),
            "ltr_rmse_max": max(r.ltr_rmse for r in mine),
            "ltr_band_rmse_max": max(r.ltr_band_rmse for r in mine),
            "ltr_band_axle_rmse_max": max(max(r.ltr_band_axle_rmse) for r in mine),
            "ltr_band_axle_rmse_high_max": _worst(
                x for r in mine for x in r.ltr_band_axle_rmse_high
            ),
            "false_alarms": sum(r.false_alarms for r in mine),
            "convergence_s_max": max(conv) if conv else None,
            "step_us_median": float(np.median([r.step_us for r in mine])),
            "invalid_fraction_max": max(r.invalid_fraction for r in mine),
            **_warning_summary(mine),
        }
    return out


def _warning_summary(mine: list[Score]) -> dict[str, Any]:
    """The warnings over a set of rows: nuisance entries pooled over their hours, the
    earliest and latest lead against the band oracle per level (None where no row has
    one), the time at each level."""
    hours = sum(r.hours for r in mine)
    nuisance = sum(r.nuisance_entries for r in mine)
    caution = sum(r.caution_nuisance_entries for r in mine)
    versus: dict[str, dict[str, float | None]] = {}
    for name in LEVELS:
        got = [x for r in mine if (x := r.lead_vs_band_oracle_s.get(name)) is not None]
        versus[name] = {"min": min(got), "max": max(got)} if got else {"min": None, "max": None}
    return {
        "nuisance_entries": nuisance,
        "nuisance_per_h": nuisance / hours if hours > 0 else 0.0,
        "caution_nuisance_entries": caution,
        "caution_nuisance_per_h": caution / hours if hours > 0 else 0.0,
        "lead_vs_band_oracle_s": versus,
        "time_in_level_s": {n: sum(r.time_in_level_s.get(n, 0.0) for r in mine) for n in LEVELS},
        "hours": hours,
    }


def _worst(values: Iterable[float | None]) -> float | None:
    """The largest of the defined values (None if none is)."""
    defined = [v for v in values if v is not None]
    return max(defined) if defined else None
