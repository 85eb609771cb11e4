"""The sensor-rate study: how accurate the SMO's wheel loads get as the measurement
approaches the paper's continuous one.

``rollover eval`` scores the estimators through CAN.md's 10 ms frames, and there
the SMO stays far from the 2 % wheel-load goal on rough roads. This study asks
what limits it. It measures y = q and the IMU's specific force exactly (no noise,
bias, quantisation, latency or bus) every ``1/rate_hz`` seconds, for two plants:
the simulator's refined one (progressive springs, 2:1 dampers, bump stops, tyre
damping) and the nominal model the observer knows (the paper's setting: the
observer's model is the plant's). At 100 Hz this isolates the sampling: a road
change reaches the level signals only through the wheel's double integral, so a
causal estimate misses the tyre force of the road since the last sample.

The SMO's gains are those of the vehicle file, with the wheel rows' boundary-layer
observer made faster in proportion to the rate (see :func:`gains_for_rate`). These
are idealised sensors for a what-if, not the bus contract.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterable
from typing import Any

import numpy as np

from service.errors import ConfigError, SimulationError
from service.estimation.estimator import Measurement
from service.estimation.observer.cycle import RoadStateKalmanFilter, SlidingModeObserver
from service.estimation.observer.gains import ObserverGains
from service.vehicle.model import ITH, specific_force
from service.vehicle.params import Vehicle, load_vehicle
from sim.evaluation import AFTER_S
from sim.plant import Plant, PlantChunk
from sim.scenarios import get_scenario
from sim.sensed import EstimationData, fn_nrmse, run_estimator
from sim.sensors import level_offsets_m

log = logging.getLogger(__name__)

SPEED_UP_PER_HZ = 1.0 / 125.0
"""Speed-up of the wheel rows per Hz of sensor rate [1/Hz]: k = rate/125 Hz, clipped
to [1, MAX_SPEED_UP] (so 100 Hz keeps the vehicle file's gains, 1 kHz gets 8×)."""
MAX_SPEED_UP = 8.0
"""The wheel rows' bandwidth grows with the rate up to this factor (2 000 rad/s)."""
STUDY_SCENARIOS = ("straight-iso-c", "pothole", "measured-road", "lane-change")
"""The scenarios of the 2 % wheel-load goal, the study's default."""
MAX_DURATION_S = 60.0
"""Study runs are the scenario's own length capped at this [s] (eval's ``--quick``
cap: an hour at 2 kHz would not fit in memory as measurements)."""


IDEAL_NOISE = 1e-6
"""The road-state Kalman filter's design σ of ideal measurements [m, rad]."""
NOMINAL_ACCEL_SHARE = 0.1
"""The road-state Kalman filter's design unmodelled accelerations on the nominal plant, as a share
of the file's (a regularisation: nothing is unmodelled there)."""


def gains_for_rate(
    gains: ObserverGains, rate_hz: float, refined: bool = True, kalman: bool = False
) -> ObserverGains:
    """The observer gains for ideal measurements every ``1/rate_hz`` s (of the sliding mode
    observer, or of the road-state Kalman filter: ``kalman``).

    The wheel rows' linear observer inside the boundary layer has natural frequency
    ω = √(H1·H2/(ε1·ε2)) and damping ½·√(H1·ε2/(H2·ε1)); scaling H1 and H2 by
    k = clip(rate/125 Hz, 1, 8) scales ω by k at the same damping (the vehicle
    file's ω up to 125 Hz, then in proportion to the rate, 8× from 1 kHz); the
    equivalent-value filters shrink to τ/k. The sub-steps per sample are the
    file's (10), more below 100 Hz (the observer keeps a sub-step at most 1 ms):
    with its τ = 4 ms a sub-step is τ/5 from 125 Hz (τ/4 at 100 Hz).
    The road model's bandwidth stays the file's. A sweep of k = 1, 2, 4, 8 at 100,
    250, 500 and 1 000 Hz on straight-iso-c and pothole had its minimum there.

    The road-state Kalman filter instead designs its gains for the sample period 1/rate_hz
    and the ideal sensors (:data:`IDEAL_NOISE`: a micrometre, a microradian, no
    quantisation, standing for the exact y = q its Riccati design cannot take) and,
    on the nominal plant (not ``refined``: the observer's model is the plant's, so
    nothing is unmodelled), a tenth of the file's unmodelled accelerations
    (:data:`NOMINAL_ACCEL_SHARE`; with the file's, 3.6 % on straight-iso-c at 1 kHz,
    with a tenth 1.2 %).
    """
    if kalman:
        share = 1.0 if refined else NOMINAL_ACCEL_SHARE
        return dataclasses.replace(
            gains,
            accel_noise=tuple(share * a for a in gains.accel_noise),
            design_cycle_s=1.0 / rate_hz,
            level_noise_m=IDEAL_NOISE,
            heave_noise_m=IDEAL_NOISE,
            roll_noise_rad=IDEAL_NOISE,
            level_resolution_m=0.0,
        )
    k = float(np.clip(rate_hz * SPEED_UP_PER_HZ, 1.0, MAX_SPEED_UP))

    def wheel(values: tuple[float, float, float], factor: float) -> tuple[float, float, float]:
        return (values[0] * factor, values[1], values[2])

    return dataclasses.replace(
        gains,
        h1=wheel(gains.h1, k),
        h2=wheel(gains.h2, k),
        tau1=wheel(gains.tau1, 1.0 / k),
        tau2=wheel(gains.tau2, 1.0 / k),
    )


def ideal_measurements(
    chunk: PlantChunk, g: float, level_offset_m: np.ndarray
) -> list[Measurement]:
    """Exact measurements of the plant samples at the sample instants, all fresh: y = q
    with the level sensors' static offset (6,) [m] added (a payload off the nominal,
    :func:`sim.sensors.level_offsets_m`), the specific force a_y·cos θ + g·sin θ
    [m/s²] and the speed [m/s]."""
    am = specific_force(chunk.ay, chunk.q[:, ITH], g)
    q = chunk.q.copy()
    q[:, :6] += level_offset_m
    return [
        Measurement(float(t), y, float(a), float(v))
        for t, y, a, v in zip(chunk.t, q, am, chunk.speed, strict=True)
    ]


def ideally_sensed(
    nominal: Vehicle, name: str, rate_hz: float, *, refined: bool, seed: int
) -> EstimationData:
    """Scenario ``name`` on the plant (its true vehicle, refined or nominal model),
    measured ideally every ``1/rate_hz`` s (a divisor of the plant's 2 kHz), for the
    scenario's own duration capped at :data:`MAX_DURATION_S`."""
    scenario = get_scenario(name)
    run = scenario.build(seed, min(scenario.duration_s, MAX_DURATION_S))
    actual = run.actual_vehicle(nominal)
    chunk, run_log = Plant(actual, sample_hz=rate_hz, refinements=refined).simulate(
        run.inputs(nominal), run.duration_s
    )
    meas = ideal_measurements(chunk, actual.g, level_offsets_m(nominal, actual))
    return EstimationData(name, seed, nominal, actual, chunk, meas, run_log.rolled_over)


def smo_fn_nrmse(
    nominal: Vehicle, name: str, rate_hz: float, *, refined: bool, seed: int, kalman: bool = False
) -> np.ndarray:
    """One cell of the study: the SMO's Fn NRMSE per wheel (6,) [-] on scenario
    ``name`` measured ideally at ``rate_hz`` [Hz], on the refined or the nominal
    plant (``kalman``: the road-state Kalman filter's instead); scored as ``eval``
    scores (:func:`sim.sensed.fn_nrmse`)."""
    data = ideally_sensed(nominal, name, rate_hz, refined=refined, seed=seed)
    gains = ObserverGains.from_table(nominal.sections.get("observer", {}), nominal.source)
    cls = RoadStateKalmanFilter if kalman else SlidingModeObserver
    smo = cls(nominal, gains_for_rate(gains, rate_hz, refined, kalman))
    return fn_nrmse(run_estimator(smo, data, 1.0 / rate_hz), data, AFTER_S)


def check_rates(rates_hz: Iterable[float]) -> None:
    """Raise :class:`~service.errors.ConfigError` unless every rate [Hz] divides the
    plant's integration rate (2 kHz), before any study run starts."""
    vehicle = load_vehicle()
    for rate in rates_hz:
        try:
            Plant(vehicle, sample_hz=rate)
        except SimulationError as exc:
            raise ConfigError(f"sensor rate {rate:g} Hz: {exc}") from None


def sensor_rate_study(
    scenarios: Iterable[str] = STUDY_SCENARIOS,
    rates_hz: Iterable[float] = (100.0, 250.0, 500.0, 1000.0),
    *,
    seed: int = 1,
    vehicle: Vehicle | None = None,
) -> list[dict[str, Any]]:
    """Every scenario × rate × plant (refined, nominal): the SMO's worst-wheel Fn NRMSE
    (the observer of ``vehicle``, default the packaged one)."""
    vehicle = vehicle or load_vehicle()
    rows = []
    for name in scenarios:
        for rate in rates_hz:
            for refined in (True, False):
                log.info("sensor-rate study: %s at %g Hz, %s plant", name, rate, refined)
                e = smo_fn_nrmse(vehicle, name, rate, refined=refined, seed=seed)
                rows.append(
                    {
                        "name": name,
                        "rate_hz": rate,
                        "plant": "refined" if refined else "nominal",
                        "fn_nrmse": e.tolist(),
                        "fn_nrmse_max": float(e.max()),
                    }
                )
    return rows
