"""Shared fixtures: the default vehicle (test data is anchored per test file on
``Path(__file__).parent``)."""

import functools
from collections.abc import Callable
from dataclasses import fields

import numpy as np
import pytest

from service.vehicle.params import Vehicle, load_vehicle
from sim.sensed import EstimationData, SensorSpec, simulate


@pytest.fixture(scope="session")
def vehicle() -> Vehicle:
    """The packaged default 40 t tractor-semitrailer."""
    return load_vehicle()


@functools.cache
def _sensed(name: str, seed: int, duration_s: float | None, noiseless: bool) -> EstimationData:
    data = simulate(name, seed, duration_s, spec=SensorSpec.noiseless() if noiseless else None)
    for m in data.measurements:
        m.q.setflags(write=False)
    for f in fields(data.truth):
        value = getattr(data.truth, f.name)
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    if data.fn_output is not None:
        data.fn_output.setflags(write=False)
    return data


@pytest.fixture(scope="session")
def sensed() -> Callable[..., EstimationData]:
    """``sim.sensed.simulate`` of the default vehicle, cached for the session: each
    (name, seed, duration_s [s], noiseless) is simulated and sensed once, however many
    test files use it. Its arrays are read-only, so that a test that edits a run must
    copy it first (an edit in place raises instead of changing another test's data).
    Called as ``sensed(name, seed, duration_s=None, noiseless=False)``."""

    def make(
        name: str, seed: int, duration_s: float | None = None, *, noiseless: bool = False
    ) -> EstimationData:
        return _sensed(name, seed, duration_s, noiseless)

    return make
