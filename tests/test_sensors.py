"""Sensor models: exact when noiseless, noise and bias of the stated size, latency,
dropouts, cycle times, quantisation, and the payload's level offset."""

import numpy as np
import pytest

from sim.plant import Plant
from sim.scenarios import get_scenario
from sim.sensors import SensorModel, SensorSpec, level_offsets_m

RES = {
    ("SuspensionLevelTractor", "LevelFrontLeft"): (0.05, -204.8),
    ("BodyMotion", "RollAngle"): (0.001, -32.768),
}


def _run(vehicle, name, spec, seed=1, duration=None):
    run = get_scenario(name).build(seed, duration)
    actual = run.actual_vehicle(vehicle)
    chunk, _ = Plant(actual).simulate(run.inputs(vehicle), run.duration_s)
    model = SensorModel(vehicle, actual, run.manoeuvre, spec, RES, seed)
    return chunk, model.sample(chunk), run


def test_noiseless_sensors_report_the_plant(vehicle):
    chunk, frames, _ = _run(vehicle, "lane-change", SensorSpec.noiseless())
    lv = frames["SuspensionLevelTractor"]
    np.testing.assert_array_equal(lv.t, chunk.t)
    np.testing.assert_allclose(lv.values["LevelFrontLeft"], 1000 * chunk.q[:, 0], atol=0.025 + 1e-9)
    np.testing.assert_allclose(lv.values["LevelRearRight"], 1000 * chunk.q[:, 3], atol=1e-9)
    np.testing.assert_allclose(
        frames["BodyMotion"].values["RollAngle"], np.degrees(chunk.q[:, 7]), atol=0.0005 + 1e-9
    )
    ay = frames["VDC2"].values["LateralAcceleration"]
    th = chunk.q[:, 7]
    np.testing.assert_allclose(ay, chunk.ay * np.cos(th) + vehicle.g * np.sin(th), atol=1e-9)
    np.testing.assert_allclose(frames["CCVS1"].values["WheelBasedVehicleSpeed"], 80.0, atol=1e-9)


def test_quantisation_to_the_dbc_resolution(vehicle):
    _, frames, _ = _run(vehicle, "lane-change", SensorSpec())
    x = frames["SuspensionLevelTractor"].values["LevelFrontLeft"]
    raw = (x + 204.8) / 0.05
    np.testing.assert_allclose(raw, np.round(raw), atol=1e-6)
    y = frames["SuspensionLevelTractor"].values["LevelFrontRight"]  # not in RES: unquantised
    assert np.abs((y + 204.8) / 0.05 - np.round((y + 204.8) / 0.05)).max() > 0.1


def test_noise_bias_latency_dropouts(vehicle):
    spec = SensorSpec(dropout_prob=0.02, latency_s=0.007)
    chunk, frames, _ = _run(vehicle, "straight-iso-c", spec, duration=60.0)
    roll = frames["BodyMotion"]
    np.testing.assert_allclose(roll.t - 0.007, np.round((roll.t - 0.007) * 100) / 100, atol=1e-9)
    idx = np.round((roll.t - 0.007) * 100).astype(int)
    err = roll.values["RollRate"] - np.degrees(chunk.qd[idx, 7])
    assert err.std() == pytest.approx(spec.roll_rate_noise_dps, rel=0.05)
    n = len(chunk.t)
    dropped = 1 - len(roll.t) / n
    sigma = np.sqrt(0.02 * 0.98 / n)
    assert abs(dropped - 0.02) < 4 * sigma
    lvl = frames["SuspensionLevelTrailer"]
    idx = np.round((lvl.t - 0.007) * 100).astype(int)
    bias = (lvl.values["LevelTrailerLeft"] - 1000 * chunk.q[idx, 4]).mean()
    assert abs(bias) < 4 * spec.level_bias_mm  # one draw of N(0, σ_bias), plus tiny noise mean
    assert len(frames["CCVS1"].t) == pytest.approx(n / 10 * 0.98, rel=0.05)


def test_payload_shows_as_level_offset(vehicle):
    chunk, frames, run = _run(vehicle, "payload-offset", SensorSpec.noiseless())
    offsets = level_offsets_m(vehicle, run.actual_vehicle(vehicle))
    # 3 t more, 75 % on the trailer group's 2 x 0.75 MN/m: 14.7 mm lower
    assert offsets[4] == pytest.approx(-0.75 * 3000 * 9.81 / (2 * 0.75e6))
    assert offsets[0] == 0.0 and offsets[2] < 0
    assert np.abs(chunk.q).max() < 1e-9, "the plant itself sits at its own equilibrium"
    lvl = frames["SuspensionLevelTrailer"].values["LevelTrailerRight"]
    np.testing.assert_allclose(lvl, 1000 * offsets[5], atol=1e-9)
    fn_trailer = chunk.fn[0, 4:].sum()
    assert fn_trailer == pytest.approx((22000 + 2250) * 9.81)
