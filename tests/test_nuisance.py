"""Issue 20's property: frame losses on hard but safe drives raise no Warning or
Critical while the true band LTR stays below 0.6 (eval's nuisance count)."""

import dataclasses

import pytest

from service.vehicle.params import load_vehicle
from sim.evaluation import score
from sim.metrics import true_band_magnitude
from sim.sensed import simulate
from sim.sensors import SensorSpec

LOSS = 0.01
"""Per-frame loss probability: ten times the simulator's default (0.001)."""


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["steady-turn-hard-b", "steady-turn-hard-c"])
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_frame_losses_on_a_hard_safe_turn_raise_no_nuisance_warning(scenario, seed):
    vehicle = load_vehicle()
    spec = dataclasses.replace(SensorSpec(), dropout_prob=LOSS)
    data = simulate(scenario, seed, 60.0, spec=spec, vehicle=vehicle, sensor_seed=100 + seed)
    s = score(vehicle, "smo", data, convergence=False)
    assert s.nuisance_entries == 0, (scenario, seed, s.warning_entries, s.max_level)
    assert true_band_magnitude(data).max() > 0.6  # a hard drive: near the Warning level
