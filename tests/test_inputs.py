"""Decoded frames to the estimators' measurement: units, held values, staleness."""

import math

import numpy as np
import pytest

from service.can import FrameEncoder, FrameParser, load_database
from service.chain.cycle import measurement
from service.estimation.inputs import INPUT_MESSAGES

VALUES = {
    "SuspensionLevelTractor": {
        "LevelFrontLeft": 1.0,
        "LevelFrontRight": -2.0,
        "LevelRearLeft": 3.0,
        "LevelRearRight": -4.0,
    },
    "SuspensionLevelTrailer": {"LevelTrailerLeft": 5.0, "LevelTrailerRight": -6.0},
    "BodyMotion": {"RollAngle": 1.5, "RollRate": 0.0, "Heave": 7.0, "VerticalAccel": 0.0},
    "VDC2": {
        "SteerWheelAngle": 0.0,
        "YawRate": 0.0,
        "LateralAcceleration": 2.5,
        "LongitudinalAcceleration": 0.0,
    },
    "CCVS1": {"WheelBasedVehicleSpeed": 72.0},
}


def feed(parser, enc, t, skip=()):
    for name in INPUT_MESSAGES:
        if name not in skip and (name != "CCVS1" or round(t * 100) % 10 == 0):
            can_id, data = enc.encode_frame(name, VALUES[name], fill_missing=True)
            parser.update(t, can_id, data)


def test_units_hold_and_staleness():
    db = load_database()
    enc, parser = FrameEncoder(db), FrameParser(db, INPUT_MESSAGES)
    for k in range(40):
        feed(parser, enc, k * 0.01)
    m = measurement(parser, 0.39)
    assert m.fresh
    np.testing.assert_allclose(
        m.q, [1e-3, -2e-3, 3e-3, -4e-3, 5e-3, -6e-3, 7e-3, math.radians(1.5)], atol=1e-9
    )
    assert m.ay_meas == pytest.approx(2.5, abs=1e-3) and m.speed == pytest.approx(20.0)
    feed(parser, enc, 0.40, skip=("BodyMotion",))  # one dropped frame: held, still fresh
    m = measurement(parser, 0.40)
    assert m.fresh and m.q[7] == pytest.approx(math.radians(1.5))
    for k in range(41, 46):  # BodyMotion silent for 60 ms: stale
        feed(parser, enc, k * 0.01, skip=("BodyMotion",))
    assert not measurement(parser, 0.45).fresh
