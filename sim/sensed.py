"""Sensed runs: a scenario run on the plant, seen through the sensors and the bus.

Shared by ``rollover eval`` and the estimator tests (UKF, naive, sliding mode
observer). A scenario is simulated on the plant (its true vehicle, with the plant
refinements); the sensor model samples every input message from it (noise, bias,
DBC quantisation, dropouts, latency of :class:`sim.sensors.SensorSpec`); the samples
are encoded into CAN frames and decoded by the service's own live parser (E2E,
counters, timeouts) and grouped into sensor cycles by the service's own cycle
loop (:func:`service.chain.cycle.replay`), each cycle one
:class:`service.estimation.estimator.Measurement` with its dt (SI units), paired with the
plant's truth at the instant the frames measured.

Alignment: the sensors of one cycle all sample the plant at t_k and send ``latency_s``
later; the cycle opens with those frames at t_k + latency [s] and its measurement is
read when the last of them arrives (or by the cycle deadline when one was dropped);
the truth is at t_k. The truth at *output time* (:attr:`EstimationData.fn_output`)
is the plant at t_k + :func:`output_latency_s`, when that cycle's estimate leaves.
A dropped frame leaves its message's last values in place (the parser never
invents values); ``fresh`` is False while a needed message is stale (three cycles
missed) or invalid (E2E window), as in the service.

Typical use::

    data = simulate("lane-change", seed=3, duration_s=10.0)
    for m, dt in data.steps():
        est = estimator.step(m, dt)

or :func:`run_estimator` for the whole run and :func:`fn_nrmse` / :func:`ltr_rmse`
for the accuracy figures of CLI.md (``eval``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, fields
from itertools import repeat
from typing import Protocol

import numpy as np

from service.can import CanDatabase, FrameParser, load_database
from service.chain.cycle import CYCLE_S, CycleAssembler, replay
from service.errors import SimulationError
from service.estimation.estimator import MOTION_INPUTS, Estimate, Estimator, Measurement
from service.estimation.inputs import INPUT_MESSAGES
from service.vehicle.model import ltr, model_arrays
from service.vehicle.params import Vehicle, load_vehicle
from sim.frames import FrameBatch, SensorFrameEncoder
from sim.plant import InputSource, Plant, PlantChunk, RunLog, concat_chunks
from sim.scenarios import get_scenario
from sim.sensors import (
    MessageSamples,
    SensorModel,
    SensorSpec,
    dbc_resolution,
)

CYCLE = CYCLE_S
"""Sensor cycle of the level, body-motion and VDC2 frames [s]."""
PLANT_STEPS_PER_CYCLE = 20
"""Integration steps of the plant per sensor cycle (2 kHz, :class:`sim.plant.Plant`)."""


def output_latency_s(spec: SensorSpec) -> float:
    """When a cycle's estimate leaves, after the instant its sensors sampled [s].

    The sensors send ``spec.latency_s`` after sampling (CAN.md's inputs, 5 ms by
    default), and the cycle loop closes a complete cycle with its last frame, which
    is stamped at the same instant (:mod:`service.chain.cycle`), so no further wait: the
    output latency is ``spec.latency_s``. Not included: a cycle with a dropped frame,
    closed by the 8 ms deadline (0.1 % of frames, scored at the same latency), the
    chain's compute time (below 1 ms) and the output frames' 20 ms schedule (a
    receiver's sampling of the published value, 0-10 ms more depending on phase).
    """
    return spec.latency_s


def _output_grid(latency_s: float) -> tuple[int, int]:
    """(plant samples per cycle, samples from t_k to t_k + latency) so that the
    output time lies on the plant's sample grid; SimulationError when no divisor
    of the integration rate does."""
    for sub in (1, 2, 4, 5, 10, 20):
        if PLANT_STEPS_PER_CYCLE % sub == 0:
            offset = latency_s * sub / CYCLE
            if abs(offset - round(offset)) < 1e-9:
                return sub, round(offset)
    raise SimulationError(
        f"output latency {latency_s!r} s is not a multiple of the plant step "
        f"{CYCLE / PLANT_STEPS_PER_CYCLE} s"
    )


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
    rolled_over: the plant run ended early by a rollover; dts: the estimator's dt
    of each cycle [s] from the cycle loop (None: every cycle :data:`CYCLE`);
    fn_output: the true wheel loads at output time, t_k + ``output_latency_s``
    (n, 6) [N], NaN where the run ended before (None: not simulated);
    output_latency_s: that latency [s].
    """

    name: str
    seed: int
    nominal: Vehicle
    actual: Vehicle
    truth: PlantChunk
    measurements: list[Measurement]
    rolled_over: bool
    dts: list[float] | None = None
    fn_output: np.ndarray | None = None
    output_latency_s: float = 0.0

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

    def steps(self, dt: float | None = None) -> Iterator[tuple[Measurement, float]]:
        """(measurement, dt [s]) of every cycle: dt if given, else the cycle loop's."""
        if dt is not None or self.dts is None:
            return zip(self.measurements, repeat(CYCLE if dt is None else dt))
        return zip(self.measurements, self.dts, strict=True)

    def pairs(self) -> Iterator[tuple[Measurement, Truth]]:
        """(measurement, truth) for every cycle, in time order."""
        for k, m in enumerate(self.measurements):
            yield m, self.truth_at(k)


def measurements_via_can(
    chunk: PlantChunk,
    msgs: Mapping[str, MessageSamples],
    latency_s: float,
    db: CanDatabase,
    needs: Iterable[str] = MOTION_INPUTS,
    tamper: Callable[[FrameBatch], FrameBatch] | None = None,
) -> tuple[list[Measurement], list[float]]:
    """The sensor samples of ``chunk`` as the service sees them: encoded into frames
    (E2E counters running), decoded and supervised by the live
    :class:`~service.can.parser.FrameParser`, grouped into cycles by
    :func:`service.chain.cycle.replay` (``needs``: the estimator's needed inputs) —
    through exactly the code the onboard service runs. Returns one measurement and
    one dt [s] per plant sample; ``tamper`` may change the frames on their way to
    the parser (fault injection in tests); a plant sample whose cycle has no frame at all
    (every input frame dropped) raises :class:`~service.errors.SimulationError`."""
    frames = SensorFrameEncoder(db).encode_batch(msgs)
    if tamper is not None:
        frames = tamper(frames)
    assembler = CycleAssembler(FrameParser(db, INPUT_MESSAGES), needs=needs)
    stream = zip(
        frames.timestamps_s.tolist(), frames.arbitration_ids.tolist(), frames.data, repeat(True)
    )
    t0 = float(chunk.t[0]) + latency_s if len(chunk.t) else 0.0
    by_index = {}
    for cycle in replay(stream, assembler):
        by_index[round((cycle.opened_s - t0) / CYCLE)] = cycle
    n = len(chunk.t)
    missing = [k for k in range(n) if k not in by_index]
    if missing:
        raise SimulationError(
            f"{len(missing)} plant samples without any input frame (first at "
            f"t = {float(chunk.t[missing[0]]):.3f} s): no cycle to pair with the truth"
        )
    cycles = [by_index[k] for k in range(n)]
    return [c.measurement for c in cycles], [c.dt for c in cycles]


def simulate(
    name: str,
    seed: int = 0,
    duration_s: float | None = None,
    *,
    spec: SensorSpec | None = None,
    vehicle: Vehicle | None = None,
    sensor_seed: int | None = None,
    estimator_vehicle: Vehicle | None = None,
    tamper: Callable[[FrameBatch], FrameBatch] | None = None,
) -> EstimationData:
    """Simulate scenario ``name`` for ``seed`` and sense it.

    duration_s: run length [s] (default: the scenario's own); spec: sensor noise
    figures (default :class:`SensorSpec` defaults, noise on; ``SensorSpec.noiseless()``
    for perfect sensors); vehicle: the nominal vehicle (default: the packaged one);
    sensor_seed: seed of the sensor noise (default ``seed``);
    estimator_vehicle: the parameter set the estimators will be given, whose load
    defines the level sensors' zero (default: ``vehicle``; the robustness table
    passes a mismatched one while the plant keeps ``vehicle``); tamper: changes the
    frames before the parser sees them (fault injection, :func:`measurements_via_can`).
    """
    nominal = vehicle if vehicle is not None else load_vehicle()
    spec = spec if spec is not None else SensorSpec()
    run = get_scenario(name).build(seed, duration_s)
    actual = run.actual_vehicle(nominal)
    latency = output_latency_s(spec)
    chunk, fn_output, run_log = _simulate_plant(
        actual, run.inputs(nominal), run.duration_s, latency
    )
    db = load_database()
    sensors = SensorModel(
        estimator_vehicle if estimator_vehicle is not None else nominal,
        actual,
        run.manoeuvre,
        spec,
        dbc_resolution(db),
        seed if sensor_seed is None else sensor_seed,
    )
    msgs = sensors.sample(chunk)
    meas, dts = measurements_via_can(chunk, msgs, spec.latency_s, db, tamper=tamper)
    return EstimationData(
        name, seed, nominal, actual, chunk, meas, run_log.rolled_over, dts, fn_output, latency
    )


def _simulate_plant(
    actual: Vehicle, inputs: InputSource, duration_s: float, latency_s: float
) -> tuple[PlantChunk, np.ndarray, RunLog]:
    """The plant of vehicle ``actual`` sampled at the sensor cycle, and its wheel
    loads ``latency_s`` [s] later (n, 6) [N], NaN past the end. The plant is sampled
    ``sub`` times a cycle (:func:`_output_grid`) and decimated chunk by chunk, so
    that nothing is kept at the finer rate."""
    sub, offset = _output_grid(latency_s)
    plant = Plant(actual, sample_hz=sub / CYCLE)
    run_log = RunLog()
    chunks, picked = [], []
    start = 0  # index of the chunk's first fine sample in the run
    for fine in plant.run(inputs, duration_s, log_out=run_log):
        # copies: views would keep every fine chunk alive until the end
        chunks.append(PlantChunk(*(getattr(fine, f.name)[::sub].copy() for f in fields(fine))))
        # the cycles k whose output time, fine sample k·sub + offset, is in this chunk
        first = max(0, -(-(start - offset) // sub))
        ks = np.arange(first, (start + len(fine.t) - offset - 1) // sub + 1)
        picked.append((ks, fine.fn[ks * sub + offset - start].copy()))
        start += len(fine.t)
    chunk = concat_chunks(chunks)
    fn_output = np.full((len(chunk.t), 6), np.nan)
    for ks, fn in picked:
        inside = ks < len(chunk.t)
        fn_output[ks[inside]] = fn[inside]
    return chunk, fn_output, run_log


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


def run_estimator(est: Estimator, data: EstimationData, dt: float | None = None) -> EstimateSeries:
    """Feed every measurement of ``data`` to ``est`` (after its current state) and stack;
    dt [s]: a fixed step, or None for each cycle's own (:meth:`EstimationData.steps`)."""
    return stack([est.step(m, step) for m, step in data.steps(dt)])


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
