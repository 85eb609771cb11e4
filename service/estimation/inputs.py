"""The service's inputs: which messages and signals of the bus contract feed the
estimators, in which order, in which units, within which limits of change.

Definitions only (no parser, no estimator): the CAN side
(:class:`~service.can.parser.FrameParser`, :mod:`service.chain.cycle`) and the estimation
side (the observer's speed preview, the smoother) both read them. The measurement
of a cycle is read from the parser by :func:`service.chain.cycle.measurement`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

DEG = math.pi / 180.0
LEVEL_SIGNALS = {
    "SuspensionLevelTractor": (
        "LevelFrontLeft",
        "LevelFrontRight",
        "LevelRearLeft",
        "LevelRearRight",
    ),
    "SuspensionLevelTrailer": ("LevelTrailerLeft", "LevelTrailerRight"),
}
"""The level signals of q1..q6, per message, left before right, front to rear."""
Q_SIGNALS: tuple[tuple[str, str, float], ...] = (
    *(("SuspensionLevelTractor", s, 1e-3) for s in LEVEL_SIGNALS["SuspensionLevelTractor"]),
    *(("SuspensionLevelTrailer", s, 1e-3) for s in LEVEL_SIGNALS["SuspensionLevelTrailer"]),
    ("BodyMotion", "Heave", 1e-3),
    ("BodyMotion", "RollAngle", DEG),
)
"""(message, signal, factor to SI) of q1..q6, z, θ in the order of q: level mm → m,
heave mm → m, roll deg → rad."""
INPUT_MESSAGES: tuple[str, ...] = (
    "SuspensionLevelTractor",
    "SuspensionLevelTrailer",
    "BodyMotion",
    "CCVS1",
    "VDC2",
)
"""The input messages of CAN.md, in its table order (the order of
``Measurement.inputs_fresh`` and of the ``InputsFresh`` bits): the one list."""


MAX_STEPS: dict[str, dict[str, float]] = {
    "SuspensionLevelTractor": dict.fromkeys(LEVEL_SIGNALS["SuspensionLevelTractor"], 20.0),
    "SuspensionLevelTrailer": dict.fromkeys(LEVEL_SIGNALS["SuspensionLevelTrailer"], 20.0),
    "BodyMotion": {"Heave": 20.0, "RollAngle": 1.0},
    "VDC2": {"LateralAcceleration": 2.0},
    "CCVS1": {"WheelBasedVehicleSpeed": 5.0},
}
"""The largest change in one cycle of each signal the estimators use [DBC unit]
(:mod:`service.can.plausibility`): levels and heave 20 mm per 10 ms (2 m/s, beyond a
truck damper's working range; a 25 mm pothole at 60 km/h moves a level 11 mm in one
cycle), roll 1° per 10 ms (a roll rate of 100 °/s), a_y 2 m/s² per 10 ms (a jerk of
200 m/s³, beyond what steering and the IMU's bandwidth make; the sensor's noise moves
it up to 0.33 m/s²), speed 5 km/h per 100 ms (14 m/s², beyond any tyre's grip)."""


AY_SIGNAL: tuple[str, str] = ("VDC2", "LateralAcceleration")
"""(message, signal) of the IMU's lateral specific force [m/s²]."""
SPEED_SIGNAL: tuple[str, str] = ("CCVS1", "WheelBasedVehicleSpeed")
"""(message, signal) of the vehicle speed [km/h]."""
KMH_PER_MS = 3.6
"""km/h per m/s."""
SPEED_INPUT = INPUT_MESSAGES.index(SPEED_SIGNAL[0])
"""Position of the speed's message in :data:`INPUT_MESSAGES` (and ``inputs_fresh``)."""


def fresh_speed(speed: Any, inputs_fresh: Any) -> Any:
    """The speed [m/s] where its message is valid, NaN where it is stale (the parser
    holds the last value): a cycle's (inputs_fresh (5,)) or a block's (speed (n,),
    inputs_fresh (n, 5)); what the wheelbase preview integrates. A cycle's stays a
    float without numpy's machinery (the real-time loop)."""
    if np.ndim(speed) == 0:
        return float(speed) if inputs_fresh[SPEED_INPUT] else math.nan
    return np.where(np.asarray(inputs_fresh, bool)[:, SPEED_INPUT], speed, np.nan)
