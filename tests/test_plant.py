"""The plant simulator against invariants and the analytic solutions of MODEL.md."""

import math

import numpy as np
import pytest

from service.vehicle.derived import bounce_and_hop, derived_figures, modes, quasi_static
from service.vehicle.model import (
    ARB,
    BUMP,
    CS_BOUND,
    CS_REBOUND,
    CT,
    FC,
    K3,
    KS,
    KSTOP,
    KT,
    MU,
    REBOUND,
    Y,
    ltr,
    model_arrays,
    wheel_positions,
)
from sim.plant import DriveInputs, Plant, plant_arrays


def flat(ay_fn=lambda t: 0.0 * t, speed=20.0, road=None):
    def inputs(t):
        n = len(t)
        u = np.zeros((n, 6)) if road is None else road(t)
        return DriveInputs(u, np.zeros((n, 6)), ay_fn(t), np.full(n, speed))

    return inputs


def test_static_equilibrium_stays_put(vehicle):
    run, log = Plant(vehicle).simulate(flat(), 5.0)
    assert np.abs(run.q).max() < 1e-12
    np.testing.assert_allclose(run.fn, np.broadcast_to(run.fn[0], run.fn.shape))
    assert run.fn[-1].sum() == pytest.approx(vehicle.total_mass_kg * vehicle.g, rel=1e-12)
    assert not log.events


@pytest.mark.parametrize("ay_g", [0.1, 0.3])
def test_steady_turn_converges_to_quasi_static(vehicle, ay_g):
    ay = ay_g * vehicle.g
    run, _ = Plant(vehicle, refinements=False).simulate(
        flat(lambda t: ay * np.clip(t / 3.0, 0, 1)), 25.0
    )
    theta_ss, ltr_ss = quasi_static(vehicle, ay)
    axles, _ = ltr(run.fn[-1])
    assert run.q[-1, 7] == pytest.approx(theta_ss, rel=0.01)
    np.testing.assert_allclose(axles, ltr_ss, rtol=0.01)
    assert theta_ss > 0 and (axles > 0).all(), "a left turn (a_y > 0) loads the right wheels"


def _undamped(vehicle, plant=True):
    m = plant_arrays(vehicle) if plant else model_arrays(vehicle)
    m.wheel[:, [CS_BOUND, CS_REBOUND, CT]] = 0.0
    return m


def _zero_crossing_hz(x, dt):
    s = np.signbit(x - x.mean())
    idx = np.nonzero(s[1:] != s[:-1])[0]
    return (len(idx) - 1) / 2 / ((idx[-1] - idx[0]) * dt)


def test_free_response_frequencies_agree_with_params(vehicle):
    """Released from a mode shape, the undamped nominal plant oscillates at the
    frequency `params` reports (eigen-analysis vs time integration)."""
    freq, vec = modes(vehicle)
    bounce, hop = bounce_and_hop(vehicle)
    plant = Plant(vehicle, arrays=_undamped(vehicle, plant=False), dt=1e-4, sample_hz=2000)
    for f_expected in (bounce, freq[1], hop[2]):
        k = int(np.argmin(np.abs(freq - f_expected)))
        x0 = np.zeros(16)
        x0[:8] = vec[:, k] / np.abs(vec[:, k]).max() * 0.01
        run, _ = plant.simulate(flat(), 4.0, x0=x0)
        dominant = int(np.argmax(np.abs(vec[:, k])))
        f_sim = _zero_crossing_hz(run.q[:, dominant], plant.sample_dt)
        assert f_sim == pytest.approx(f_expected, rel=0.005)
    # and the eigenfigures agree with the quarter-car estimates of MODEL.md §6
    figs = derived_figures(vehicle)
    ks = sum(2 * a.ks * a.kt / (a.ks + a.kt) for a in vehicle.axles)
    assert figs["bounce_hz"] == pytest.approx(math.sqrt(ks / vehicle.Ms) / (2 * math.pi), rel=0.03)
    for a, f in zip(vehicle.axles, figs["hop_hz"], strict=True):
        assert f == pytest.approx(
            math.sqrt((a.ks + a.kt) / (a.mu_kg / 2)) / (2 * math.pi), rel=0.03
        )


def energy(m, vehicle, q, qd):
    """Total energy [J] of the undamped plant, written from the potentials (independent of
    the force code): T + V_susp + V_stops + V_arb + V_tyre + gravity in roll."""
    w = m.wheel
    zw = wheel_positions(q, m)
    th, thd = q[..., 7], qd[..., 7]
    zwd = qd[..., 6, None] + w[:, Y] * np.cos(th)[..., None] * thd[..., None] - qd[..., :6]
    kin = (
        0.5 * vehicle.Ms * qd[..., 6] ** 2
        + 0.5 * vehicle.Ix * thd**2
        + 0.5 * (w[:, MU] * zwd**2).sum(-1)
    )
    qs = q[..., :6]
    v_s = 0.5 * w[:, KS] * qs**2 + 0.25 * w[:, K3] * qs**4
    v_s += (
        0.5
        * w[:, KSTOP]
        * (np.minimum(qs + w[:, BUMP], 0) ** 2 + np.maximum(qs - w[:, REBOUND], 0) ** 2)
    )
    v_arb = 0.5 * w[0::2, ARB] * (qs[..., 0::2] - qs[..., 1::2]) ** 2
    lim = w[:, FC] / w[:, KT]  # beyond this the tyre has lifted: only gravity (Fc) acts
    v_t = np.where(zw <= lim, 0.5 * w[:, KT] * zw**2, w[:, FC] * zw - 0.5 * w[:, FC] * lim)
    v_g = vehicle.Ms * vehicle.g * vehicle.h_r * (np.cos(th) - 1.0)
    return kin + v_s.sum(-1) + v_arb.sum(-1) + v_t.sum(-1) + v_g


def test_energy_conserved_without_damping(vehicle):
    """Damping off, no road: total energy stays within 0.1 % over 10 s (stops and
    progressive springs included: they are conservative)."""
    m = _undamped(vehicle)
    x0 = np.zeros(16)
    x0[:8] = [0.04, -0.03, 0.02, 0.09, -0.05, 0.02, 0.02, 0.03]  # rebound stop engaged on q4
    run, _ = Plant(vehicle, arrays=m).simulate(flat(), 10.0, x0=x0)
    e = energy(m, vehicle, run.q, run.qd)
    assert np.abs(e / e[0] - 1).max() < 1e-3
    assert (run.q[:, 3] > m.wheel[3, REBOUND]).any(), "the test must reach the nonlinear range"


def test_damping_dissipates(vehicle):
    m = plant_arrays(vehicle)
    x0 = np.zeros(16)
    x0[6] = 0.03
    run, _ = Plant(vehicle).simulate(flat(), 6.0, x0=x0)
    e = energy(m, vehicle, run.q, run.qd)
    assert e[-1] < 0.01 * e[0]
    assert (np.diff(e[::10]) <= 1e-6 * e[0]).all()


def test_tyre_loads_never_negative_on_violent_input(vehicle):
    rng = np.random.default_rng(3)

    def road(t):
        return 0.04 * np.sin(2 * np.pi * 9.5 * t[:, None] + rng.uniform(0, 6, 6))

    run, log = Plant(vehicle).simulate(flat(lambda t: 3.0 * np.sin(t), road=road), 10.0)
    assert (run.fn >= 0).all()
    assert run.lifted.any(), "the input must be violent enough to lift wheels"
    assert any(e.kind == "lift_off" for e in log.events)


def test_ramp_turn_lifts_off_then_rolls_over(vehicle):
    rate = 0.02 * vehicle.g  # 0.02 g/s: quasi-static
    plant = Plant(vehicle, refinements=False)
    run, log = plant.simulate(flat(lambda t: rate * t), 60.0)
    kinds = [e.kind for e in log.events]
    assert "lift_off" in kinds and kinds[-1] == "rolled_over" and log.rolled_over
    first = next(e for e in log.events if e.kind == "lift_off")
    srt = derived_figures(vehicle)["srt_g"]
    assert first.t * 0.02 == pytest.approx(srt, rel=0.03)
    assert first.wheel % 2 == 0, "a left turn lifts a left wheel"
    assert abs(run.q[-1, 7]) > math.radians(10)
    assert log.end_t < 60.0
