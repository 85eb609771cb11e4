"""Sensor models: what the suspension-level, body-motion, speed and VDC sensors send.

Each input message of CAN.md is sampled from the plant at its cycle (10 ms, CCVS1
100 ms) with, per signal: white noise, a constant bias drawn once per run,
quantisation to the signal's resolution in the DBC, a transport latency (the
frame leaves ``latency_s`` after the instant it measured) and random frame
dropouts (a dropped frame is not sent at all).

Values are in the contract units of CAN.md (mm, deg, deg/s, km/h, rad, m/s²).
The level sensors report the suspension extension relative to the nominal design
ride height, so a payload different from the parameter file shows up as a static
offset −ΔMs_j·g/(2·ks_j) on the wheels of group j (linear spring).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

import numpy as np

from service.can.database import load_database
from service.estimation.inputs import INPUT_MESSAGES, LEVEL_SIGNALS
from service.vehicle.model import ITH, specific_force
from service.vehicle.params import Vehicle
from sim.manoeuvre import Manoeuvre
from sim.plant import PlantChunk

if TYPE_CHECKING:  # pragma: no cover
    from service.can import CanDatabase

SENSOR_STREAM = 1
"""Spawn key of the sensors' random stream, so that it is independent of the road's
and the manoeuvre's, which use the run's seed directly."""
CYCLE_S: dict[str, float] = {
    name: float(load_database().message(name).cycle_time_s or math.nan) for name in INPUT_MESSAGES
}
"""Cycle times of the input messages [s], from the DBC (CAN.md's table order)."""


def dbc_resolution(
    database: CanDatabase,
    messages: Iterable[str] = tuple(CYCLE_S),
) -> dict[tuple[str, str], tuple[float, float]]:
    """The ``resolution`` map of :class:`SensorModel` from the DBC.

    (message, signal) → (scale, offset) [signal unit per LSB, signal unit] of
    every data signal of ``messages`` (default: the input messages of CAN.md),
    so that the sensors quantise to exactly the values their frames can carry.
    """
    return {(m, s.name): (s.scale, s.offset) for m in messages for s in database.message(m).signals}


@dataclass(frozen=True)
class SensorSpec:
    """Noise (σ), bias (σ of the per-run constant), dropouts and latency.

    Units: level [mm], roll angle [deg], roll rate [deg/s], heave [mm], vertical
    acceleration [m/s²], lateral acceleration [m/s²], yaw rate [rad/s], steer
    angle [rad], speed [km/h], latency [s], dropout probability per frame [-].
    Defaults are those of automotive-grade parts, a few LSB of the CAN
    resolution: contactless (Hall/inductive) ride-height sensors (σ 0.2 mm at
    0.05 mm resolution), a MEMS IMU with roll from a fused tilt estimate (σ 0.02°)
    and heave from integrated vertical acceleration (σ 0.5 mm, no static part).
    """

    level_noise_mm: float = 0.2
    level_bias_mm: float = 0.3
    roll_noise_deg: float = 0.02
    roll_bias_deg: float = 0.03
    roll_rate_noise_dps: float = 0.2
    heave_noise_mm: float = 0.5
    vert_accel_noise: float = 0.05
    ay_noise: float = 0.05
    ay_bias: float = 0.02
    yaw_noise: float = 0.002
    steer_noise: float = 0.005
    speed_noise_kmh: float = 0.1
    dropout_prob: float = 0.001
    latency_s: float = 0.005

    @classmethod
    def noiseless(cls) -> SensorSpec:
        """Perfect sensors: no noise, bias, dropouts or latency (quantisation stays)."""
        return cls(**{f.name: 0.0 for f in fields(cls)})

    def scaled(self, factor: float) -> SensorSpec:
        """All noise and bias figures multiplied by ``factor``."""
        return replace(
            self,
            **{
                f.name: getattr(self, f.name) * factor
                for f in fields(self)
                if f.name not in ("dropout_prob", "latency_s")
            },
        )


@dataclass
class MessageSamples:
    """The frames of one message in one chunk: send times [s] and signal values."""

    t: np.ndarray
    values: dict[str, np.ndarray]


def level_offsets_m(nominal: Vehicle, actual: Vehicle) -> np.ndarray:
    """Static level reading of each wheel at the actual load, relative to nominal [m] (6,)."""
    out = []
    for a_nom, a_act in zip(nominal.axles, actual.axles, strict=True):
        d = -(a_act.sprung_kg - a_nom.sprung_kg) * actual.g / (2 * a_act.ks)
        out += [d, d]
    return np.array(out)


class SensorModel:
    """Stateful sampler of the input messages over successive plant chunks.

    nominal / actual: the parameter file's vehicle and the plant's true one;
    manoeuvre: for steer angle and yaw rate; spec: noise figures;
    resolution: (message, signal) → resolution in contract units, from the DBC
    (omitted entries are not quantised); seed: the run's seed.
    """

    def __init__(
        self,
        nominal: Vehicle,
        actual: Vehicle,
        manoeuvre: Manoeuvre,
        spec: SensorSpec,
        resolution: Mapping[tuple[str, str], tuple[float, float]],
        seed: int,
    ) -> None:
        self.spec = spec
        self.manoeuvre = manoeuvre
        self.g = actual.g
        self.resolution = resolution
        self.rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(SENSOR_STREAM,)))
        self.level_offset_mm = 1000.0 * level_offsets_m(nominal, actual)
        self.level_bias_mm = self.rng.normal(0.0, 1.0, 6) * spec.level_bias_mm
        self.roll_bias_deg = self.rng.normal() * spec.roll_bias_deg
        self.ay_bias = self.rng.normal() * spec.ay_bias

    def _noise(self, sigma: float, n: int) -> np.ndarray:
        return self.rng.normal(0.0, sigma, n) if sigma > 0 else np.zeros(n)

    def _quantise(self, msg: str, sig: str, x: np.ndarray) -> np.ndarray:
        res = self.resolution.get((msg, sig))
        if res is None:
            return x
        scale, offset = res
        return np.round((x - offset) / scale) * scale + offset

    def sample(self, chunk: PlantChunk) -> dict[str, MessageSamples]:
        """The frames that the sensors send for the plant samples of ``chunk``."""
        sp, n = self.spec, len(chunk.t)
        q, qd, qdd = chunk.q, chunk.qd, chunk.qdd
        level = 1000.0 * q[:, :6] + self.level_offset_mm + self.level_bias_mm
        level += self.rng.normal(0.0, 1.0, (n, 6)) * sp.level_noise_mm
        steer, yaw = self.manoeuvre.steer_and_yaw(chunk.t)
        th = q[:, ITH]
        ay_meas = specific_force(chunk.ay, th, self.g)
        dv = np.gradient(chunk.speed, chunk.t) if n > 1 else np.zeros(n)
        raw: dict[str, dict[str, np.ndarray]] = {
            "SuspensionLevelTractor": dict(
                zip(LEVEL_SIGNALS["SuspensionLevelTractor"], level[:, :4].T, strict=True)
            ),
            "SuspensionLevelTrailer": dict(
                zip(LEVEL_SIGNALS["SuspensionLevelTrailer"], level[:, 4:].T, strict=True)
            ),
            "BodyMotion": {
                "RollAngle": (
                    np.degrees(th) + self.roll_bias_deg + self._noise(sp.roll_noise_deg, n)
                ),
                "RollRate": np.degrees(qd[:, ITH]) + self._noise(sp.roll_rate_noise_dps, n),
                "Heave": 1000.0 * q[:, 6] + self._noise(sp.heave_noise_mm, n),
                "VerticalAccel": qdd[:, 6] + self._noise(sp.vert_accel_noise, n),
            },
            "VDC2": {
                "SteerWheelAngle": steer + self._noise(sp.steer_noise, n),
                "YawRate": yaw + self._noise(sp.yaw_noise, n),
                "LateralAcceleration": ay_meas + self.ay_bias + self._noise(sp.ay_noise, n),
                "LongitudinalAcceleration": dv,
            },
            "CCVS1": {
                "WheelBasedVehicleSpeed": 3.6 * chunk.speed + self._noise(sp.speed_noise_kmh, n)
            },
        }
        out = {}
        for msg, sigs in raw.items():
            keep = self._cycle_mask(chunk.t, CYCLE_S[msg])
            keep &= self.rng.random(n) >= sp.dropout_prob
            out[msg] = MessageSamples(
                chunk.t[keep] + sp.latency_s,
                {s: self._quantise(msg, s, v[keep]) for s, v in sigs.items()},
            )
        return out

    @staticmethod
    def _cycle_mask(t: np.ndarray, cycle_s: float) -> np.ndarray:
        phase = np.round(t / 0.01).astype(np.int64)
        return phase % max(1, math.floor(cycle_s / 0.01 + 0.5)) == 0
