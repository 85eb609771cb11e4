"""The accuracy block of ``analyze``: the estimate against the simulator's ``/truth``.

The definitions of ``rollover eval`` (sim/evaluation.py), here in service/ so
that ``analyze`` needs no simulator (service/ never imports sim/):

* ``fn_nrmse``: RMS error of each wheel load over the cycles after the
  convergence time, divided by its static load Fc_i (the parameter file's) [-];
* ``convergence_s``: when the scoring starts [s from the drive's start]: the
  first valid estimate, and not before :data:`AFTER_S` (eval's initialisation);
* ``ltr_rmse``: RMS error of the vehicle LTR over the same cycles (airborne
  cycles, with no LTR, left out) [-];
* ``lead_time_s``: the truth's first lift-off (a wheel with Fn = 0) minus the
  first Critical warning before it [s] (None: no lift-off, or no Critical before);
* ``false_alarms``: Warnings (level ≥ 2) entered in a drive whose |LTR_true| never
  exceeds :data:`FALSE_ALARM_LTR` (eval's rule), else 0.

Each cycle is paired with the truth sample the sensors took for it: the latest
sample at or before the cycle's opening time (the sensors send one latency after
sampling, less than a cycle).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator

import numpy as np

from service.estimation.warning import WarningLevel
from service.vehicle.model import ltr

log = logging.getLogger(__name__)

AFTER_S = 1.0
"""Accuracy is scored from this long after the drive's start at the earliest [s] (eval's)."""
FALSE_ALARM_LTR = 0.6
"""A drive whose true |LTR| stays at or below this should never warn [-] (eval's)."""

TRUTH_FIELDS = ("t", "fn", "lifted")
MAX_TRUTH_AGE_S = 0.02
"""A cycle is paired with the last truth sample at or before its opening, if that sample
is at most this old [s] (two 100 Hz samples; the sensors' latency is 5 ms): truth on
another clock than the frames pairs with nothing instead of with a stale sample."""


class TruthCursor:
    """Streams ``/truth`` blocks (``DriveLogReader.array_blocks``) and pairs cycles with them."""

    def __init__(self, blocks: Iterator[dict[str, np.ndarray]]) -> None:
        self._blocks = blocks
        self._t = np.empty(0)
        self._fn = np.empty((0, 6))
        self._lifted = np.empty((0, 6), bool)
        self._done = False
        self._trimmed_to: float | None = None
        """The oldest sample kept after a trim [s] (None: nothing dropped yet)."""
        self._warned = False

    def at(self, opened_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Truth wheel loads (n, 6) [N] and lift-off flags (n, 6) of the cycles opened at
        ``opened_s`` (n,) [s] (increasing); NaN / False where no sample precedes."""
        last = float(opened_s[-1]) if opened_s.size else -math.inf
        parts = []
        newest = self._t[-1] if self._t.size else -math.inf
        while not self._done and newest <= last:
            block = next(self._blocks, None)
            if block is None:
                self._done = True
                break
            parts.append(block)
            if block["t"].size:
                newest = float(block["t"][-1])
        if parts:  # one concatenation per call, not one per truth block
            self._t = np.concatenate([self._t, *(b["t"] for b in parts)])
            self._fn = np.concatenate([self._fn, *(b["fn"] for b in parts)])
            self._lifted = np.concatenate([self._lifted, *(b["lifted"] for b in parts)])
        back = self._trimmed_to is not None and opened_s.size and opened_s.min() < self._trimmed_to
        if back and not self._warned:  # frame time went back beyond what is kept
            log.warning(
                "truth: cycles at %.3f s after cycles at %.3f s (frame time went back): "
                "the truth before %.3f s is no longer kept, those cycles are not scored",
                float(opened_s.min()),
                self._trimmed_to,
                self._trimmed_to,
            )
            self._warned = True
        k = np.searchsorted(self._t, opened_s + 1e-9, side="right") - 1
        kk = np.maximum(k, 0)
        ok = k >= 0
        if self._t.size:
            ok &= opened_s - self._t[kk] <= MAX_TRUTH_AGE_S
        fn = np.where(ok[:, None], self._fn[kk] if self._t.size else np.nan, np.nan)
        lifted = ok[:, None] & (self._lifted[kk] if self._t.size else False)
        keep = max(int(k.min()), 0) if k.size else 0  # drop what no later cycle can use
        if keep > 0:
            self._trimmed_to = float(self._t[keep])
        self._t, self._fn, self._lifted = self._t[keep:], self._fn[keep:], self._lifted[keep:]
        return fn, lifted


class AccuracySums:
    """Running sums of the accuracy figures, block by block (O(1) memory)."""

    def __init__(self, fc: np.ndarray) -> None:
        self.fc = fc
        self.start_s: float | None = None
        self._sq = np.zeros(6)
        self._sq_smoothed = np.zeros(6)
        self._n = 0
        self._ltr_sq = 0.0
        self._ltr_n = 0
        self.max_abs_ltr_true = 0.0
        self.first_lift_s: float | None = None
        self.first_critical_s: float | None = None
        self.warnings_entered = 0
        self.paired = 0
        """Cycles that found a truth sample [-] (0: the truth is on another clock)."""

    def add(
        self,
        t: np.ndarray,
        valid: np.ndarray,
        fn: np.ndarray,
        fn_smoothed: np.ndarray | None,
        ltr_vehicle: np.ndarray,
        level: np.ndarray,
        previous_level: int,
        truth_fn: np.ndarray,
        lifted: np.ndarray,
    ) -> None:
        """One block of cycles: t (n,) [s from start], the estimate and the paired truth."""
        if self.start_s is None:
            ok = np.flatnonzero(valid & (t >= AFTER_S))
            if ok.size:
                self.start_s = float(t[ok[0]])
        scored = (
            (t >= self.start_s) & np.isfinite(truth_fn).all(axis=1)
            if self.start_s is not None
            else np.zeros(t.size, bool)
        )
        self.paired += int(np.count_nonzero(np.isfinite(truth_fn).all(axis=1)))
        err = fn[scored] - truth_fn[scored]
        self._sq += np.nansum(err**2, axis=0)
        self._n += int(scored.sum())
        if fn_smoothed is not None:
            self._sq_smoothed += np.nansum((fn_smoothed[scored] - truth_fn[scored]) ** 2, axis=0)
        axles_true, veh_true = ltr(truth_fn)
        d = ltr_vehicle[scored] - veh_true[scored]
        d = d[np.isfinite(d)]
        self._ltr_sq += float(np.sum(d**2))
        self._ltr_n += d.size
        mag = np.abs(axles_true)
        if np.isfinite(mag).any():
            self.max_abs_ltr_true = max(self.max_abs_ltr_true, float(np.nanmax(mag)))
        lift = np.flatnonzero(lifted.any(axis=1))
        if self.first_lift_s is None and lift.size:
            self.first_lift_s = float(t[lift[0]])
        crit = np.flatnonzero(level >= int(WarningLevel.CRITICAL))
        if self.first_critical_s is None and crit.size:
            self.first_critical_s = float(t[crit[0]])
        warned = level >= int(WarningLevel.WARNING)
        before = np.concatenate([[previous_level >= int(WarningLevel.WARNING)], warned[:-1]])
        self.warnings_entered += int(np.count_nonzero(warned & ~before))

    def figures(self, smoothed: bool) -> dict[str, object]:
        """The ``accuracy`` object of CLI.md (plus ``convergence_s``)."""
        n = max(self._n, 1)
        nrmse = np.sqrt(self._sq / n) / self.fc if self._n else np.full(6, np.nan)
        lead = None
        if (
            self.first_lift_s is not None
            and self.first_critical_s is not None
            and self.first_critical_s <= self.first_lift_s
        ):
            lead = self.first_lift_s - self.first_critical_s
        smoothed_max = None
        if smoothed and self._n:
            smoothed_max = float((np.sqrt(self._sq_smoothed / n) / self.fc).max())
        return {
            "fn_nrmse": [float(x) for x in nrmse],
            "fn_nrmse_max": float(np.max(nrmse)),
            "smoothed_fn_nrmse_max": smoothed_max,
            "ltr_rmse": math.sqrt(self._ltr_sq / self._ltr_n) if self._ltr_n else math.nan,
            "lead_time_s": lead,
            "false_alarms": self.warnings_entered
            if self.max_abs_ltr_true <= FALSE_ALARM_LTR
            else 0,
            "convergence_s": self.start_s,
            "max_abs_ltr_true": self.max_abs_ltr_true,
            "first_lift_off_s": self.first_lift_s,
            "scored_cycles": self._n,
        }
