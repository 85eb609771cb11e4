"""Named scenarios: each runs, the dangerous ones roll over and the ordinary ones don't."""

import numpy as np
import pytest

from service.errors import ScenarioError
from service.vehicle.model import ltr
from sim.metrics import band_filter
from sim.plant import Plant
from sim.scenarios import (
    HARD_BUT_SAFE,
    HARD_TURN_S,
    MAX_DURATION_S,
    MIN_DURATION_S,
    SCENARIOS,
    get_scenario,
)


def simulate(vehicle, name, seed=0, duration=None):
    run = get_scenario(name).build(seed, duration)
    return Plant(run.actual_vehicle(vehicle)).simulate(run.inputs(vehicle), run.duration_s), run


@pytest.mark.parametrize("name", [n for n in SCENARIOS if n != "normal-mix"])
def test_scenario_runs_and_rolls_over_only_when_it_should(vehicle, name):
    (chunk, log), _ = simulate(vehicle, name)
    assert log.rolled_over == get_scenario(name).rolls_over
    assert np.isfinite(chunk.fn).all() and np.isfinite(chunk.q).all()
    axles, _ = ltr(chunk.fn)
    if log.rolled_over:
        assert np.nanmax(np.abs(axles)) == 1.0
    elif name != "pothole" and get_scenario(name).family != HARD_BUT_SAFE:
        assert np.nanmax(np.abs(axles)) < 0.9


@pytest.mark.parametrize("name", [n for n, s in SCENARIOS.items() if s.family == HARD_BUT_SAFE])
def test_hard_but_safe_turns_are_hard_and_safe(vehicle, name):
    """Five minutes in a 0.18-0.22 g turn (class C: to 0.20 g): the filtered true |LTR|
    gets past the 0.6 that a nuisance warning is judged against, stays below 0.8, and
    the vehicle never rolls; the a_y stays in the stated range once eased in."""
    for seed in (1, 2):
        (chunk, log), run = simulate(vehicle, name, seed)
        assert run.duration_s == HARD_TURN_S and not log.rolled_over
        axles, _ = ltr(chunk.fn)
        band = np.nanmax(np.abs(band_filter(axles)), axis=1)
        assert 0.6 < band.max() < 0.8, (seed, band.max())
        ay = run.manoeuvre.ay[run.manoeuvre.t > 10.0] / 9.81
        assert ay.min() > 0.179 and ay.max() < 0.221


def test_normal_mix_hour_stays_far_from_rollover(vehicle):
    (chunk, log), _ = simulate(vehicle, "normal-mix", seed=5)
    axles, _ = ltr(chunk.fn)
    assert chunk.t[-1] == pytest.approx(3600 - 0.01)
    assert not log.rolled_over and not chunk.lifted.any()
    assert np.abs(axles).max() < 0.6


def test_rear_axles_see_the_front_profile_delayed(vehicle):
    (chunk, _), run = simulate(vehicle, "straight-iso-c", duration=20.0)
    speed = run.manoeuvre.speed[0]
    steady = chunk.t > 2.0  # after the fade-in
    front = chunk.u[steady, 0] - chunk.u[steady, 0].mean()
    for j in (1, 2):
        rear = chunk.u[steady, 2 * j] - chunk.u[steady, 2 * j].mean()
        lags = np.arange(0, 120)
        corr = [np.dot(front[: len(front) - k], rear[k:]) for k in lags]
        assert lags[int(np.argmax(corr))] * 0.01 == pytest.approx(
            vehicle.axles[j].x_m / speed, abs=0.006
        )


def test_same_seed_same_run_other_seed_other_road(vehicle):
    a = get_scenario("straight-iso-c").build(1, 5.0).road.elevation(np.arange(100.0))
    b = get_scenario("straight-iso-c").build(1, 5.0).road.elevation(np.arange(100.0))
    c = get_scenario("straight-iso-c").build(2, 5.0).road.elevation(np.arange(100.0))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_unknown_scenario_and_bad_duration():
    with pytest.raises(ScenarioError, match=r"unknown scenario 'x'.*known: straight-iso-c"):
        get_scenario("x")
    with pytest.raises(ScenarioError, match="duration"):
        get_scenario("j-turn").build(0, -1.0)


@pytest.mark.parametrize("duration", [1e9, 1e308, float("inf"), float("nan"), 0.0, 0.005])
def test_durations_it_cannot_hold_or_shorter_than_a_cycle_are_refused(duration):
    """``sim --duration 1e9`` would allocate hundreds of GiB (1e308 overflow): refused
    with one line naming the scenario, before anything is built; so is less than one
    10 ms sensor cycle."""
    with pytest.raises(
        ScenarioError, match=r"scenario j-turn: duration must be 0.01 \.\. 14400 s"
    ) as e:
        get_scenario("j-turn").build(0, duration)
    assert "\n" not in str(e.value)


def test_the_limits_themselves_are_accepted():
    assert get_scenario("j-turn").build(0, MIN_DURATION_S).duration_s == MIN_DURATION_S
    assert MAX_DURATION_S >= 3600.0  # the bench's hour of normal-mix
