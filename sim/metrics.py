"""Accuracy figures of ``eval`` beyond the NRMSE at the sample instant.

Each reads an estimator's run (:class:`sim.sensed.LoadSeries`) against the plant's
truth (:class:`sim.sensed.EstimationData`), over the cycles after ``after_s``:

* :func:`fn_rel_sigma`: RMS wheel-load error over the standard deviation of the
  true load, σ(Fn_i), per wheel [-]: the share of the dynamic load *not*
  explained (0: all of it, 1: no better than the load's mean; a static Fc error
  of b gives b / σ);
* :func:`fn_nrmse_output`: the NRMSE (over Fc_i) of the estimate published for the
  cycle sampled at t_k against the true load at t_k + the output latency
  (:func:`sim.sensed.output_latency_s`), i.e. when it reaches the bus;
* :func:`ltr_band`: LTR in the rollover band: truth and estimate through the same
  causal low-pass (:func:`band_filter`, Butterworth, 2 Hz, 2nd order), then the
  RMS error of the vehicle LTR, of each axle group's, and of each axle group's
  while the filtered true |LTR| ≥ :data:`BAND_HIGH_LTR` (None when never);
* :func:`oracle_leads`: the lead time a perfect estimate would have under the same
  LTR threshold — the true LTR itself, and the true LTR in the rollover band — the
  yardstick for an estimator's ``lead_time_s`` (a noisier estimate crosses a slowly
  rising threshold earlier than the truth does);
* warnings judged as a user does: :func:`level_lead` (a level's lead against the band
  oracle's at its threshold), :func:`nuisance_entries` (warning episodes the truth gives
  no cause for), :func:`band_levels` (the band oracle's own levels).

Cycles where the truth has no value (a group airborne has no LTR; the output
time past the run's end) are left out of the figure they would enter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from service.errors import SimulationError
from service.estimation.band import band_coefficients
from service.vehicle.model import ltr
from sim.sensed import CYCLE, EstimationData, LoadSeries

BAND_HIGH_LTR = 0.5
"""|LTR| of the filtered truth from which ``ltr_band_axle_rmse_high`` counts [-]
(the Caution threshold)."""


def rms_over(err: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """RMS of ``err`` (n, k) over the rows where it is finite, divided by ``scale``
    (k,) [-]; NaN for a column with no finite row."""
    ok = np.isfinite(err)
    count = ok.sum(axis=0)
    sq = np.where(ok, err, 0.0) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(sq.sum(axis=0) / count) / scale


def _kept(data: EstimationData, after_s: float) -> np.ndarray:
    return data.truth.t >= data.truth.t[0] + after_s


def fn_rel_sigma(est: LoadSeries, data: EstimationData, after_s: float = 1.0) -> np.ndarray:
    """RMS wheel-load error / σ of the true load over the cycles after ``after_s``
    [s], per wheel (6,) [-]; NaN for a wheel whose load does not vary (a flat road
    driven straight: there is no dynamic load to explain)."""
    keep = _kept(data, after_s)
    true = data.truth.fn[keep]
    sigma = true.std(axis=0)
    return rms_over(est.fn[keep] - true, np.where(sigma > 0.0, sigma, np.nan))


def fn_nrmse_output(est: LoadSeries, data: EstimationData, after_s: float = 1.0) -> np.ndarray:
    """RMS error of each wheel load against the truth at output time
    (:attr:`EstimationData.fn_output`) after ``after_s`` [s], over Fc_i (6,) [-]."""
    if data.fn_output is None:
        raise SimulationError(f"run {data.name!r} has no truth at output time")
    keep = _kept(data, after_s)
    return rms_over(est.fn[keep] - data.fn_output[keep], data.fc)


def band_filter(x: np.ndarray, fs: float = 1.0 / CYCLE) -> np.ndarray:
    """``x`` (n, ...) sampled at ``fs`` [Hz] through the causal rollover-band
    low-pass (Butterworth, :data:`~service.estimation.band.BAND_HZ`,
    :data:`~service.estimation.band.BAND_ORDER`; bilinear, corner
    pre-warped) along axis 0, started at rest at its first finite value; a NaN
    sample is replaced by the last finite one before it (the filter holds, as a
    receiver holds the last value)."""
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    rows = np.arange(len(x)).reshape((-1,) + (1,) * (x.ndim - 1))
    last = np.maximum.accumulate(np.where(ok, rows, 0), axis=0)
    held = np.take_along_axis(x, last, axis=0)
    first = _first_finite(x)
    held = np.where(np.isfinite(held), held, first)
    b, a, zi = band_coefficients(cycle_s=1.0 / fs)  # the band the warnings decide in
    zi = zi.reshape((-1,) + (1,) * (held.ndim - 1))
    y, _ = signal.lfilter(b, a, held, axis=0, zi=zi * first)
    return y


def _first_finite(x: np.ndarray) -> np.ndarray:
    """Per column, the first finite value of ``x`` along axis 0 (0 if none)."""
    ok = np.isfinite(x)
    idx = np.argmax(ok, axis=0)
    first = np.take_along_axis(x, np.expand_dims(idx, 0), axis=0)[0]
    return np.where(ok.any(axis=0), first, 0.0)


@dataclass(frozen=True)
class LtrBand:
    """LTR errors in the rollover band [-]: the vehicle's RMS, each axle group's
    (3,), and each group's while the filtered true |LTR| ≥ :data:`BAND_HIGH_LTR`
    (3,; None where it never is)."""

    vehicle_rmse: float
    axle_rmse: list[float]
    axle_rmse_high: list[float | None]


def ltr_band(est: LoadSeries, data: EstimationData, after_s: float = 1.0) -> LtrBand:
    """The rollover-band LTR errors of ``est`` after ``after_s`` [s]; both truth and
    estimate go through :func:`band_filter` from the run's start."""
    true_axles, true_veh = ltr(data.truth.fn)
    keep = _kept(data, after_s)
    ta, tv = band_filter(true_axles)[keep], band_filter(true_veh)[keep]
    ea, ev = band_filter(est.ltr_axles)[keep], band_filter(est.ltr_vehicle)[keep]
    one = np.ones(1)
    veh = float(rms_over((ev - tv)[:, None], one)[0])
    axles = rms_over(ea - ta, np.ones(3))
    high = rms_over(np.where(np.abs(ta) >= BAND_HIGH_LTR, ea - ta, np.nan), np.ones(3))
    return LtrBand(
        veh,
        [float(x) for x in axles],
        [None if math.isnan(x) else float(x) for x in high],
    )


def lift_off(data: EstimationData, lift_ltr: float, hold: int = 1) -> int | None:
    """The first cycle from which the true max |LTR| of the axle groups stays at or above
    ``lift_ltr`` for ``hold`` cycles in a row (None: never)."""
    true_axles, _ = ltr(data.truth.fn)
    with np.errstate(invalid="ignore"):
        up = np.nanmax(np.abs(true_axles), axis=1) >= lift_ltr
    if hold > 1 and len(up) >= hold:
        run = np.lib.stride_tricks.sliding_window_view(up, hold).all(axis=1)
        up = np.concatenate([run, np.zeros(hold - 1, bool)])
    elif hold > 1:
        up = np.zeros(len(up), bool)
    hits = np.nonzero(up)[0]
    return int(hits[0]) if len(hits) else None


LIFT_HOLD_CYCLES = 2
"""The per-level leads count a lift-off only when the true |LTR| stays at 1 for this
many cycles (the warning's rule too: a one-cycle unload of a wheel on a bump
of a class C road is not the lift-off a lead is measured to)."""


def oracle_leads(
    data: EstimationData, threshold: float, lift_ltr: float, hold: int = 1
) -> tuple[float | None, float | None]:
    """The time [s] from the first cycle at which the true max |LTR| of the axle groups
    reaches ``threshold`` (the Warning level's LTR threshold) to the first at which it
    reaches ``lift_ltr`` (the lift-off), for the true LTR and for the true LTR through
    :func:`band_filter` (negative when the filtered truth gets there only after the
    lift-off, as on a j-turn's fast rise); None where the run has no lift-off or the
    series never crosses. ``hold``: the lift-off must last this many cycles
    (:func:`lift_off`)."""
    true_axles, _ = ltr(data.truth.fn)
    t = data.truth.t
    lifted = lift_off(data, lift_ltr, hold)
    leads: list[float | None] = []
    for series in (true_axles, band_filter(true_axles)):
        crossed = np.nonzero(np.nanmax(np.abs(series), axis=1) >= threshold)[0]
        if lifted is None or not len(crossed):
            leads.append(None)
        else:
            leads.append(float(t[lifted] - t[crossed[0]]))
    return leads[0], leads[1]


NUISANCE_LTR = 0.6
"""A Warning (or Critical) episode during which the filtered true |LTR| stays below
this is a nuisance [-] (the hard-but-safe drives must not warn)."""
CAUTION_NUISANCE_LTR = 0.4
"""The same for a Caution (or higher) episode [-]: the Caution threshold (0.5) less the
0.1 that :data:`NUISANCE_LTR` leaves below the raw rule's Warning threshold (0.7; the
band rule's 0.65 leaves 0.05). Each bar at or below its level's threshold, the band
oracle never has a nuisance. Not 0.6: a
Caution while the truth is at 0.5-0.6 is what Caution means (judged against 0.6, the
band oracle itself has 3 "nuisance" Cautions on the ramp turn, entering at 0.5 and
leaving before 0.6)."""


def true_band_magnitude(data: EstimationData) -> np.ndarray:
    """The worst axle group's true |LTR| through :func:`band_filter`, per cycle (n,) [-]
    (the series the band oracle reads)."""
    true_axles, _ = ltr(data.truth.fn)
    with np.errstate(invalid="ignore"):
        return np.nanmax(np.abs(band_filter(true_axles)), axis=1)


def band_levels(data: EstimationData, thresholds: list[float]) -> np.ndarray:
    """The levels a perfect estimate in the rollover band would show: per cycle the
    number of ``thresholds`` (increasing, one per level above None) that the filtered
    true worst-group |LTR| has reached (n,) int; no hysteresis or hold, so each level's
    first entry is the band oracle's crossing of its threshold."""
    mag = true_band_magnitude(data)
    return np.sum(mag[:, None] >= np.asarray(thresholds)[None, :], axis=1)


def entries(levels: np.ndarray, at_least: int) -> np.ndarray:
    """Indices of the cycles at which ``levels`` (n,) enters ``at_least`` or above from
    below (the first cycle counts when it starts there)."""
    on = np.asarray(levels) >= at_least
    return np.nonzero(on & ~np.concatenate([[False], on[:-1]]))[0]


def nuisance_entries(
    levels: np.ndarray, true_band: np.ndarray, at_least: int, below: float = NUISANCE_LTR
) -> int:
    """Entries into ``at_least`` or above whose episode (from the entry to the first
    cycle back below it, or the run's end) sees the filtered true worst-group |LTR|
    (``true_band`` (n,)) stay below ``below``: a warning a driver finds no cause for.
    An episode whose truth is undefined throughout (every group airborne) is not one."""
    on = np.asarray(levels) >= at_least
    count = 0
    for k in entries(levels, at_least):
        off = np.nonzero(~on[k:])[0]
        end = k + int(off[0]) if len(off) else len(on)
        seen = true_band[k:end]
        seen = seen[np.isfinite(seen)]
        if len(seen) and float(seen.max()) < below:
            count += 1
    return count


def level_lead(
    levels: np.ndarray,
    t: np.ndarray,
    data: EstimationData,
    level: int,
    threshold: float,
    lift_ltr: float,
) -> tuple[float | None, float | None, float | None]:
    """(lead, band oracle's lead, lead − oracle's) [s] of ``level``: the lead is the time
    from the first cycle at ``level`` or above (``levels`` (n,) at times ``t``) to the
    lift-off, the first true |LTR| ≥ ``lift_ltr`` held :data:`LIFT_HOLD_CYCLES`; the
    oracle's is :func:`oracle_leads`'s band variant at ``threshold``, the level's LTR
    threshold, to the same lift-off. The difference is 0 for an estimate that decides
    exactly as the filtered truth, negative when later than it. None where the run has
    no lift-off, or the level or the oracle is never reached."""
    _, oracle = oracle_leads(data, threshold, lift_ltr, LIFT_HOLD_CYCLES)
    lifted = lift_off(data, lift_ltr, LIFT_HOLD_CYCLES)
    reached = np.nonzero(np.asarray(levels) >= level)[0]
    if lifted is None or not len(reached):
        return None, oracle, None
    lead = float(data.truth.t[lifted] - t[reached[0]])
    return lead, oracle, None if oracle is None else lead - oracle
