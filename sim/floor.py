"""The floor of ``eval``: the best linear causal estimate of each wheel load from
its own axle group's 100 Hz bus samples.

**Regressors** (:data:`FEATURES`) of axle group j (wheels 2j, 2j+1) at cycle k: the
decoded measurements that eval's estimators see (:class:`service.estimation.estimator.Measurement`:
bias, quantisation, latency and dropouts included) of cycles k, k−1, …, k−taps+1 —
the group's two levels q_2j, q_2j+1 [m], heave z [m], roll θ [rad] and the lateral
specific force a_y,meas [m/s²] — and a constant: a multi-input FIR of ``taps``
samples (:data:`TAPS`, 0.64 s), one per wheel (the group's two fitted together).
Missing values are held from the cycle before (as the parser holds them); cycles
before the first are the first.

**Fit**: ordinary least squares of the true wheel load at the sample instant t_k
on those regressors, over the cycles after ``after_s`` of runs of the same
scenario on other seeds (:func:`train_seeds`: the next two), columns scaled to
unit RMS for the conditioning. **Score**: as :func:`sim.sensed.fn_nrmse` on the
row's own seed. Least squares on the training runs is never worse there than any
constant (the zero-weight FIR), and the held-out seed shows how much of that is
fitted noise.

Why these regressors and this length: the level pair carries the wheel's
suspension force and (differenced) its inertial force, and the axle's roll; z and θ
the body side of the suspension; a_y the lateral load transfer. ``eval
--floor-study`` (:func:`floor_study`) fits every length of :data:`SWEEP_TAPS` and
leaves regressor groups out. Measured (seed 1, worst wheel, straight-iso-c /
lane-change / pothole / measured-road): 1 tap 12.7 / 6.4 / 6.5 / 8.4 %, 4 taps
8.9 / 5.0 / 4.8 / 6.1 %, 32 taps 8.7 / 5.0 / 4.8 / 6.0 %, 64 taps 8.2 / 4.8 / 4.6 /
5.8 %, 96 and 128 taps within ±0.3 points of 64 (the 20 s runs begin to overfit:
lane-change 4.9 and 5.0 %). The step from 32 to 48-64 taps is the drive and
trailer groups' (the steer group gains nothing), and only with z and θ (levels
only: 8.9 % at 32 and 64 taps on straight-iso-c): the body's motion of 0.3-0.6 s
ago, consistent with the body carrying the road that the steer axle met (3.8 m
ahead of the drive group, 11 m of the trailer group). No cache: the fits and their
training runs cost about 30 s of a full ``eval``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.errors import SimulationError
from service.vehicle.model import ITH
from service.vehicle.params import Vehicle
from sim.metrics import rms_over
from sim.sensed import EstimationData, simulate

log = logging.getLogger(__name__)

FEATURES = ("q_left", "q_right", "z", "theta", "ay")
"""Regressors of an axle group's FIR, per cycle (module docstring)."""
TAPS = 64
"""FIR length of the floor [cycles] (0.64 s at 100 Hz)."""
FLOOR_SCENARIOS = (
    "straight-iso-c",
    "lane-change",
    "double-lane-change",
    "pothole",
    "measured-road",
)
"""The rough-road scenarios whose eval rows carry the floor."""
SWEEP_TAPS = (1, 2, 4, 8, 16, 32, 48, 64, 96, 128)
"""FIR lengths of :func:`floor_study` [cycles]."""
ABLATIONS: dict[str, tuple[str, ...]] = {
    "all": FEATURES,
    "no a_y": ("q_left", "q_right", "z", "theta"),
    "no z, theta": ("q_left", "q_right", "ay"),
    "own level, z, theta, a_y": ("q_own", "z", "theta", "ay"),
    "levels only": ("q_left", "q_right"),
    "own level only": ("q_own",),
}
"""The regressor sets of :func:`floor_study` (``q_own``: the wheel's own level)."""


def train_seeds(seed: int) -> tuple[int, int]:
    """The two seeds the floor of a run on ``seed`` is fitted on (never ``seed``)."""
    return seed + 1, seed + 2


def group_signals(data: EstimationData, group: int) -> dict[str, np.ndarray]:
    """Axle group ``group``'s regressor signals per cycle (n,) [SI], missing values
    held from the cycle before (a leading gap takes the first value there is)."""
    q = np.array([m.q for m in data.measurements])
    ay = np.array([m.ay_meas for m in data.measurements])
    cols = {
        "q_left": q[:, 2 * group],
        "q_right": q[:, 2 * group + 1],
        "z": q[:, 6],
        "theta": q[:, ITH],
        "ay": ay,
    }
    return {k: _held(v) for k, v in cols.items()}


def _held(x: np.ndarray) -> np.ndarray:
    ok = np.isfinite(x)
    if not ok.any():
        raise SimulationError("a regressor of the floor has no value in the whole run")
    last = np.maximum.accumulate(np.where(ok, np.arange(len(x)), 0))
    held = x[last]
    return np.where(np.isfinite(held), held, x[np.argmax(ok)])


def lagged(x: np.ndarray, taps: int) -> np.ndarray:
    """The FIR design matrix of signals ``x`` (n, f): per row k the values of rows
    k, k−1, …, k−taps+1 (rows before the first repeat it), then a constant 1;
    (n, taps·f + 1)."""
    n, f = x.shape
    out = np.ones((n, taps * f + 1))
    for lag in range(taps):
        shifted = np.vstack([np.repeat(x[:1], min(lag, n), axis=0), x[: n - lag]])
        out[:, lag * f : (lag + 1) * f] = shifted
    return out


@dataclass(frozen=True)
class FirFit:
    """A fitted multi-input FIR: taps [cycles], weights (taps·f + 1, outputs) in
    units of scaled regressors, scale (taps·f + 1,) the columns' RMS."""

    taps: int
    weights: np.ndarray
    scale: np.ndarray

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Outputs (n, outputs) for the signals ``x`` (n, f) of one run."""
        return (lagged(x, self.taps) / self.scale) @ self.weights


def fit_fir(
    xs: Sequence[np.ndarray], ys: Sequence[np.ndarray], keeps: Sequence[np.ndarray], taps: int
) -> FirFit:
    """Least-squares FIR from runs of signals ``xs`` (n_r, f) to targets ``ys``
    (n_r, outputs), over the rows each ``keeps`` (n_r,) marks."""
    design = np.vstack([lagged(x, taps)[k] for x, k in zip(xs, keeps, strict=True)])
    target = np.vstack([y[k] for y, k in zip(ys, keeps, strict=True)])
    scale = np.sqrt(np.mean(design**2, axis=0))
    scale[scale == 0.0] = 1.0
    weights, *_ = np.linalg.lstsq(design / scale, target, rcond=None)
    return FirFit(taps, weights, scale)


def _signals(data: EstimationData, group: int, wheel: int, names: Iterable[str]) -> np.ndarray:
    sig = group_signals(data, group)
    sig["q_own"] = sig["q_left" if wheel % 2 == 0 else "q_right"]
    return np.column_stack([sig[n] for n in names])


def _kept(data: EstimationData, after_s: float) -> np.ndarray:
    return data.truth.t >= data.truth.t[0] + after_s


def floor_estimate(
    train: Sequence[EstimationData],
    data: EstimationData,
    *,
    taps: int = TAPS,
    features: Sequence[str] = FEATURES,
    after_s: float = 1.0,
) -> np.ndarray:
    """The floor's wheel loads on ``data`` (n, 6) [N], each wheel's FIR fitted on
    the runs ``train``."""
    out = np.empty((len(data.truth.t), 6))
    # the two wheels of a group share their regressors unless one is the own level
    own = "q_own" in features
    for group in range(3):
        for wheels in ([2 * group], [2 * group + 1]) if own else ([2 * group, 2 * group + 1],):
            fit = fit_fir(
                [_signals(r, group, wheels[0], features) for r in train],
                [r.truth.fn[:, wheels] for r in train],
                [_kept(r, after_s) for r in train],
                taps,
            )
            out[:, wheels] = fit.predict(_signals(data, group, wheels[0], features))
    return out


def floor_nrmse(
    train: Sequence[EstimationData],
    data: EstimationData,
    *,
    taps: int = TAPS,
    features: Sequence[str] = FEATURES,
    after_s: float = 1.0,
) -> np.ndarray:
    """The floor's wheel-load NRMSE on ``data`` (6,) [-], scored as
    :func:`sim.sensed.fn_nrmse` (RMS error after ``after_s`` [s] over Fc_i)."""
    fn = floor_estimate(train, data, taps=taps, features=features, after_s=after_s)
    keep = _kept(data, after_s)
    return rms_over(fn[keep] - data.truth.fn[keep], data.fc)


def training_runs(
    name: str, seed: int, duration_s: float | None, vehicle: Vehicle
) -> list[EstimationData]:
    """The runs the floor of (``name``, ``seed``) is fitted on: the same scenario,
    length [s] and vehicle on :func:`train_seeds`."""
    return [simulate(name, s, duration_s, vehicle=vehicle) for s in train_seeds(seed)]


def floor_study(
    data: EstimationData, train: Sequence[EstimationData], after_s: float = 1.0
) -> list[dict[str, Any]]:
    """The floor of ``data`` for each FIR length of :data:`SWEEP_TAPS` (all
    regressors) and each regressor set of :data:`ABLATIONS` (at :data:`TAPS`):
    rows of ``name``, ``taps``, ``features`` and ``fn_floor`` (6,) /
    ``fn_floor_max`` [-]."""
    cases = [(t, "all") for t in SWEEP_TAPS] + [(TAPS, a) for a in ABLATIONS if a != "all"]
    rows = []
    for taps, case in cases:
        nrmse = floor_nrmse(train, data, taps=taps, features=ABLATIONS[case], after_s=after_s)
        log.info("floor study: %s, %d taps, %s: %.4f", data.name, taps, case, nrmse.max())
        rows.append(
            {
                "name": data.name,
                "taps": taps,
                "features": case,
                "fn_floor": [float(x) for x in nrmse],
                "fn_floor_max": float(nrmse.max()),
            }
        )
    return rows
