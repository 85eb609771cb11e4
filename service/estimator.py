"""The one estimator protocol: the sliding mode observer, the UKF baseline and the
naive estimate are interchangeable behind it (in the service, ``eval`` and ``analyze``).

Like filterpy's filters, an estimator keeps its state on the object; one call of
:meth:`Estimator.step` consumes one sensor cycle (10 ms) and returns the estimate.
A measurement with missing entries (NaN) is accepted: the estimator predicts
through it (a dropped 10 ms frame changes nothing a warning depends on), and the
estimate stays valid while the inputs are fresh. ``valid = False`` means the
estimate cannot be trusted: an input is stale (``Measurement.fresh`` False: a
message missed for three cycles, or failing its checks) or the estimator has not
converged yet. The warning state machine suppresses warnings exactly then.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from service.errors import ConfigError
from service.model import centripetal_ay
from service.params import Vehicle


@dataclass
class Measurement:
    """One sensor cycle in SI units.

    t: time [s]; q: (8,) measured coordinates [m, m, rad] — suspension extensions
    q1..q6 from the level sensors, heave z, roll θ — NaN where missing;
    ay_meas: lateral specific force of the body IMU, a_y·cos θ + g·sin θ [m/s²];
    speed: vehicle speed [m/s]; fresh: every input message is fresh (CAN health).
    """

    t: float
    q: np.ndarray
    ay_meas: float
    speed: float = math.nan
    fresh: bool = True

    def lateral_acceleration(self, g: float) -> float:
        """The centripetal acceleration a_y [m/s²] recovered from the specific force."""
        th = self.q[7]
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


class Estimator(Protocol):
    """An estimator of the vertical tyre forces (see the module docstring)."""

    name: str

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Forget the state; start from x0 = [q, q̇] (16,) or from static equilibrium."""

    def step(self, m: Measurement, dt: float) -> Estimate:
        """Consume one sensor cycle of length dt [s] and return the estimate."""


ESTIMATORS: dict[str, tuple[str, str]] = {
    "smo": ("service.observer", "SlidingModeObserver"),
    "ukf": ("service.ukf", "UkfEstimator"),
    "naive": ("service.naive", "NaiveEstimator"),
}
"""Registry name → (module, class), as python-can finds its interfaces."""


def make_estimator(kind: str, vehicle: Vehicle) -> Estimator:
    """The estimator registered as ``kind`` (smo, ukf, naive), built for ``vehicle``."""
    try:
        module, cls = ESTIMATORS[kind]
    except KeyError:
        known = ", ".join(ESTIMATORS)
        raise ConfigError(f"unknown estimator '{kind}' (known: {known})") from None
    return getattr(importlib.import_module(module), cls)(vehicle)
