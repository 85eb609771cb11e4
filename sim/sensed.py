"""Sensed runs: a scenario run on the plant, seen through the sensor model.

Shared by `rollover eval` and the estimator tests (UKF, naive, sliding mode observer). A scenario is
simulated on the plant (its true vehicle, with the plant refinements), the sensor
model samples every input message from it (noise, bias, dropouts, latency of
:class:`sim.sensors.SensorSpec`), and each 10 ms cycle becomes one
:class:`service.estimator.Measurement` in SI units (level mm → m, roll deg → rad,
heave mm → m, speed km/h → m/s) paired with the plant's truth at the instant the
frames measured.

Alignment: the sensors of one cycle all sample the plant at t_k and send ``latency_s``
later; the measurement carries the send time t_k + latency [s], the truth t_k. A
dropped frame leaves its entries NaN (the level frames of the tractor and the trailer
and the body-motion frame cover q; VDC2 carries the lateral specific force); the
speed from CCVS1 (100 ms) is held between frames. ``fresh`` is False while any of
these messages is older than ``timeout_cycles`` of its own cycle (CAN health), so a
single dropped 10 ms frame gives NaN entries with ``fresh`` still True.

Typical use::

    data = simulate("lane-change", seed=3, duration_s=10.0)
    for m, truth in data.pairs():
        est = estimator.step(m, 0.01)

or :func:`run_estimator` for the whole run and :func:`fn_nrmse` / :func:`ltr_rmse`
for the accuracy figures of CLI.md (``eval``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from service.can import load_database
from service.estimator import Estimate, Estimator, Measurement
from service.model import ltr, model_arrays
from service.params import Vehicle, load_vehicle
from sim.plant import Plant, PlantChunk
from sim.scenarios import get_scenario
from sim.sensors import (
    CYCLE_S,
    LEVEL_SIGNALS,
    MessageSamples,
    SensorModel,
    SensorSpec,
    dbc_resolution,
)

CYCLE = 0.01
"""Sensor cycle of the level, body-motion and VDC2 frames [s]."""
_Q_SOURCES = (
    [("SuspensionLevelTractor", s, 1e-3) for s in LEVEL_SIGNALS["SuspensionLevelTractor"]]
    + [("SuspensionLevelTrailer", s, 1e-3) for s in LEVEL_SIGNALS["SuspensionLevelTrailer"]]
    + [("BodyMotion", "Heave", 1e-3), ("BodyMotion", "RollAngle", math.pi / 180.0)]
)
"""(message, signal, factor to SI) for q1..q6, z, θ, in the order of q."""
_HEALTH = ("SuspensionLevelTractor", "SuspensionLevelTrailer", "BodyMotion", "VDC2", "CCVS1")


@dataclass(frozen=True)
class Truth:
    """The plant at the instant one cycle's frames measured (SI units).

    t [s]; q, qd, qdd (8,) [m, m/s, m/s² / rad, rad/s, rad/s²]; fn (6,) [N];
    u (6,) road under each wheel [m]; ay: centripetal acceleration [m/s²];
    speed [m/s]; ltr_axles (3,), ltr_vehicle [-].
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    fn: np.ndarray
    u: np.ndarray
    ay: float
    speed: float
    ltr_axles: np.ndarray
    ltr_vehicle: float


@dataclass
class EstimationData:
    """One simulated, sensed scenario run.

    name, seed: the scenario; nominal: the parameter file's vehicle (what the
    estimators get); actual: the plant's true vehicle; truth: the plant samples
    (100 Hz); measurements: one per cycle, same length as ``truth.t``;
    rolled_over: the plant run ended early by a rollover.
    """

    name: str
    seed: int
    nominal: Vehicle
    actual: Vehicle
    truth: PlantChunk
    measurements: list[Measurement]
    rolled_over: bool

    @property
    def fc(self) -> np.ndarray:
        """Static wheel loads of the plant's true vehicle, Fc_i [N] (6,), the NRMSE
        denominator (the nominal ones unless the scenario changes the payload)."""
        return model_arrays(self.actual).fc

    def truth_at(self, k: int) -> Truth:
        """The truth of cycle k."""
        c = self.truth
        axles, veh = ltr(c.fn[k])
        return Truth(
            float(c.t[k]),
            c.q[k],
            c.qd[k],
            c.qdd[k],
            c.fn[k],
            c.u[k],
            float(c.ay[k]),
            float(c.speed[k]),
            axles,
            float(veh),
        )

    def pairs(self) -> Iterator[tuple[Measurement, Truth]]:
        """(measurement, truth) for every cycle, in time order."""
        for k, m in enumerate(self.measurements):
            yield m, self.truth_at(k)


def measurements_from_samples(
    chunk: PlantChunk,
    msgs: Mapping[str, MessageSamples],
    latency_s: float,
    *,
    timeout_cycles: float = 3.0,
) -> list[Measurement]:
    """Turn the sensor model's frames (CAN units) into one SI Measurement per plant sample.

    chunk: the plant samples the frames were taken from (100 Hz); msgs: the output of
    :meth:`SensorModel.sample` for that chunk; latency_s: the transport latency of the
    spec [s]; timeout_cycles: a message older than this many of its cycles is stale.
    """
    n = len(chunk.t)
    t0 = float(chunk.t[0])

    def index(msg: str) -> np.ndarray:
        return np.round((msgs[msg].t - latency_s - t0) / CYCLE).astype(np.int64)

    q = np.full((n, 8), np.nan)
    for col, (msg, sig, factor) in enumerate(_Q_SOURCES):
        q[index(msg), col] = msgs[msg].values[sig] * factor
    ay = np.full(n, np.nan)
    ay[index("VDC2")] = msgs["VDC2"].values["LateralAcceleration"]
    speed_at = np.full(n, np.nan)
    speed_at[index("CCVS1")] = msgs["CCVS1"].values["WheelBasedVehicleSpeed"] / 3.6
    # hold the 100 ms speed between frames
    have = np.isfinite(speed_at)
    last = np.where(have, np.arange(n), -1)
    np.maximum.accumulate(last, out=last)
    speed = np.where(last >= 0, speed_at[np.maximum(last, 0)], np.nan)

    fresh = np.ones(n, bool)
    for msg in _HEALTH:
        got = np.zeros(n, bool)
        got[index(msg)] = True
        seen = np.where(got, np.arange(n), -1)
        np.maximum.accumulate(seen, out=seen)
        age = (np.arange(n) - seen) * CYCLE
        fresh &= (seen >= 0) & (age <= timeout_cycles * CYCLE_S[msg] + 1e-9)

    ts = chunk.t + latency_s
    return [
        Measurement(float(ts[k]), q[k].copy(), float(ay[k]), float(speed[k]), bool(fresh[k]))
        for k in range(n)
    ]


def simulate(
    name: str,
    seed: int = 0,
    duration_s: float | None = None,
    *,
    spec: SensorSpec | None = None,
    vehicle: Vehicle | None = None,
    resolution: Mapping[tuple[str, str], tuple[float, float]] | None = None,
    sensor_seed: int | None = None,
    estimator_vehicle: Vehicle | None = None,
) -> EstimationData:
    """Simulate scenario ``name`` for ``seed`` and sense it.

    duration_s: run length [s] (default: the scenario's own); spec: sensor noise
    figures (default :class:`SensorSpec` defaults, noise on; ``SensorSpec.noiseless()``
    for perfect sensors); vehicle: the nominal vehicle (default: the packaged one);
    resolution: quantisation, (message, signal) → (scale, offset) (default: the
    DBC's); sensor_seed: seed of the sensor noise (default ``seed``);
    estimator_vehicle: the parameter set the estimators will be given, whose load
    defines the level sensors' zero (default: ``vehicle``; the robustness table
    passes a mismatched one while the plant keeps ``vehicle``).
    """
    nominal = vehicle if vehicle is not None else load_vehicle()
    spec = spec if spec is not None else SensorSpec()
    run = get_scenario(name).build(seed, duration_s)
    actual = run.actual_vehicle(nominal)
    chunk, run_log = Plant(actual).simulate(run.inputs(nominal), run.duration_s)
    if resolution is None:
        resolution = dbc_resolution(load_database())
    sensors = SensorModel(
        estimator_vehicle if estimator_vehicle is not None else nominal,
        actual,
        run.manoeuvre,
        spec,
        dict(resolution),
        seed if sensor_seed is None else sensor_seed,
    )
    msgs = sensors.sample(chunk)
    meas = measurements_from_samples(chunk, msgs, spec.latency_s)
    return EstimationData(name, seed, nominal, actual, chunk, meas, run_log.rolled_over)


@dataclass
class EstimateSeries:
    """An estimator's outputs over a run, stacked: fn (n, 6) [N], q, qd, qdd (n, 8),
    u (n, 6) [m], ltr_axles (n, 3), ltr_vehicle (n,), valid (n,), t (n,) [s]."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    fn: np.ndarray
    u: np.ndarray
    ltr_axles: np.ndarray
    ltr_vehicle: np.ndarray
    valid: np.ndarray


def stack(estimates: list[Estimate]) -> EstimateSeries:
    """Stack a list of estimates into arrays."""
    return EstimateSeries(
        np.array([e.t for e in estimates]),
        *(
            np.array([getattr(e, f) for e in estimates])
            for f in ("q", "qd", "qdd", "fn", "u", "ltr_axles")
        ),
        np.array([e.ltr_vehicle for e in estimates]),
        np.array([e.valid for e in estimates]),
    )


def run_estimator(est: Estimator, data: EstimationData, dt: float = CYCLE) -> EstimateSeries:
    """Feed every measurement of ``data`` to ``est`` (after its current state) and stack."""
    return stack([est.step(m, dt) for m in data.measurements])


class LoadSeries(Protocol):
    """What the accuracy figures read of a run: fn (n, 6) [N], ltr_axles (n, 3),
    ltr_vehicle (n,) [-] (an :class:`EstimateSeries`, or eval's own record)."""

    fn: np.ndarray
    ltr_axles: np.ndarray
    ltr_vehicle: np.ndarray


def fn_nrmse(est: LoadSeries, data: EstimationData, after_s: float = 1.0) -> np.ndarray:
    """RMS wheel-load error over the cycles after ``after_s`` [s], divided by the
    static load Fc_i, per wheel (6,) [-] (CLI.md ``fn_nrmse``)."""
    keep = data.truth.t >= data.truth.t[0] + after_s
    err = est.fn[keep] - data.truth.fn[keep]
    return np.sqrt(np.mean(err**2, axis=0)) / data.fc


def ltr_rmse(est: LoadSeries, data: EstimationData, after_s: float = 1.0) -> float:
    """RMS error of the vehicle LTR after ``after_s`` [s] [-] (airborne cycles, with no
    LTR, left out)."""
    keep = data.truth.t >= data.truth.t[0] + after_s
    _, veh = ltr(data.truth.fn[keep])
    return float(np.sqrt(np.nanmean((est.ltr_vehicle[keep] - veh) ** 2)))


def ltr_axle_rmse(est: LoadSeries, data: EstimationData, after_s: float = 1.0) -> np.ndarray:
    """RMS error of each axle group's LTR after ``after_s`` [s] (3,) [-]; cycles where
    either side has no LTR (a group airborne) are left out."""
    keep = data.truth.t >= data.truth.t[0] + after_s
    axles, _ = ltr(data.truth.fn[keep])
    return np.sqrt(np.nanmean((est.ltr_axles[keep] - axles) ** 2, axis=0))
