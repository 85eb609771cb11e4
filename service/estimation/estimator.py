"""The one estimator protocol: the sliding mode observer, the road-state Kalman filter,
the UKF baseline and the naive estimate are interchangeable behind it (in the service,
``eval`` and ``analyze``).

Like filterpy's filters, an estimator keeps its state on the object; one call of
:meth:`Estimator.step` consumes one sensor cycle (10 ms) and returns the estimate.
A measurement with missing entries (NaN) is accepted: the estimator predicts
through it (a dropped 10 ms frame changes nothing a warning depends on), and the
estimate stays valid while the inputs it needs are fresh. ``valid = False`` means
the estimate cannot be trusted: a needed input is stale (``Measurement.fresh``
False: a message of :attr:`Estimator.needs` missed for three cycles, or failing
its checks persistently), the estimator has not converged yet (after a start or
a restart), or its state is no longer a number (the estimator raises
:class:`~service.errors.EstimationError`, the pipeline resets it). The warning
state machine suppresses warnings exactly then.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numba import njit

from service.errors import ConfigError
from service.vehicle.model import ITH, centripetal_ay
from service.vehicle.params import Vehicle


@dataclass
class Measurement:
    """One sensor cycle in SI units.

    t: time [s] (frame time); q: (8,) measured coordinates [m, m, rad] —
    suspension extensions q1..q6 from the level sensors, heave z, roll θ — NaN
    where missing; ay_meas: lateral specific force of the body IMU,
    a_y·cos θ + g·sin θ [m/s²]; speed: vehicle speed [m/s]; fresh: every input
    message the estimator :attr:`~Estimator.needs` is valid (CAN health; computed
    by the cycle loop from those needs); inputs_fresh: the validity of each input
    message, in CAN.md's table order (:data:`service.estimation.inputs.INPUT_MESSAGES`:
    SuspensionLevelTractor, SuspensionLevelTrailer, BodyMotion, CCVS1, VDC2),
    whether needed or not (for ``InputsFresh`` and the DM1 codes).
    """

    t: float
    q: np.ndarray
    ay_meas: float
    speed: float = math.nan
    fresh: bool = True
    inputs_fresh: tuple[bool, ...] = (True, True, True, True, True)

    def lateral_acceleration(self, g: float) -> float:
        """The centripetal acceleration a_y [m/s²] recovered from the specific force."""
        th = self.q[ITH]
        if not math.isfinite(th):
            return self.ay_meas
        return float(centripetal_ay(self.ay_meas, th, g))


@dataclass(slots=True)
class Estimate:
    """What an estimator returns each cycle.

    t [s]; q, qd, qdd (8,) [m, m/s, m/s² / rad, rad/s, rad/s²]; fn (6,) wheel loads
    [N]; ltr_axles (3,), ltr_vehicle [-]; u (6,) road elevation under each wheel [m]
    (NaN where the estimator has none); valid: the estimate can be trusted.
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    fn: np.ndarray
    ltr_axles: np.ndarray
    ltr_vehicle: float
    u: np.ndarray
    valid: bool

    @classmethod
    def invalid(cls, m: Measurement) -> Estimate:
        """The estimate of a cycle with none: every figure NaN, ``valid`` False."""
        nan8, nan6 = np.full(8, np.nan), np.full(6, np.nan)
        return cls(
            m.t,
            np.array(m.q, float),
            nan8,
            nan8.copy(),
            nan6,
            np.full(3, np.nan),
            math.nan,
            nan6.copy(),
            False,
        )


NOMINAL_CYCLE_S = 0.01
"""The sensor cycle of CAN.md's 10 ms input messages [s]: the step the estimators'
sub-step counts refer to and the cycle loop's ``cycle_s``."""
MOTION_INPUTS: frozenset[str] = frozenset(
    {"SuspensionLevelTractor", "SuspensionLevelTrailer", "BodyMotion", "VDC2"}
)
"""The input messages of q (levels, heave, roll) and of the IMU's a_y: what every
registered estimator needs (the speed of CCVS1 is only a refinement)."""


@njit(cache=True)
def gap_rule(dt: float, max_gap_s: float) -> tuple[bool, float]:
    """Every estimator's rule for a cycle of dt [s]: (restart, span). A cycle longer
    than ``max_gap_s`` [s] (``[observer] max_gap_s``: the bus or the service
    stalled, the frames' clock stepped) is a gap: the estimator restarts from the
    measurement and integrates one nominal cycle, never the gap itself, so a gap of
    any length costs one cycle; otherwise it integrates span = dt [s]."""
    if dt > max_gap_s:
        return True, NOMINAL_CYCLE_S
    return False, dt


@njit(cache=True)
def substeps_for(dt: float, per_cycle: int) -> int:
    """Integration sub-steps over dt [s]: ``per_cycle`` per nominal cycle, at least
    ``per_cycle`` (a sub-step is never longer than NOMINAL_CYCLE_S / per_cycle)."""
    return max(per_cycle, math.ceil(dt / NOMINAL_CYCLE_S * per_cycle - 1e-9))


class Estimator(Protocol):
    """An estimator of the vertical tyre forces (see the module docstring).

    ``needs``: the input messages (CAN.md names) whose validity the estimate
    depends on; the cycle loop sets ``Measurement.fresh`` from exactly these, so
    a message outside them (say CCVS1) going stale never invalidates the estimate.
    """

    name: str
    needs: frozenset[str]

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Forget the state; start from x0 = [q, q̇] (16,) or from static equilibrium."""

    def step(self, m: Measurement, dt: float) -> Estimate:
        """Consume one sensor cycle of length dt [s] and return the estimate."""


ESTIMATORS: dict[str, tuple[str, str]] = {
    "smo": ("service.estimation.observer.cycle", "SlidingModeObserver"),
    "kf": ("service.estimation.observer.cycle", "RoadStateKalmanFilter"),
    "ukf": ("service.estimation.ukf", "UkfEstimator"),
    "naive": ("service.estimation.naive", "NaiveEstimator"),
}
"""Registry name → (module, class), as python-can finds its interfaces."""


def make_estimator(kind: str, vehicle: Vehicle) -> Estimator:
    """The estimator registered as ``kind`` (smo, kf, ukf, naive), built for ``vehicle``."""
    try:
        module, cls = ESTIMATORS[kind]
    except KeyError:
        known = ", ".join(ESTIMATORS)
        raise ConfigError(f"unknown estimator '{kind}' (known: {known})") from None
    return getattr(importlib.import_module(module), cls)(vehicle)
