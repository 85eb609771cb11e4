"""The eval suite and the per-cycle chain: metrics on real runs, the CLI contract."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.chain.pipeline import RolloverPipeline
from service.estimation.estimator import ESTIMATORS, make_estimator
from service.estimation.warning import WarningLevel
from sim.evaluation import AFTER_S, MISMATCHES, _convergence, mismatched, robustness, score
from sim.sensed import run_estimator, simulate


@pytest.fixture(scope="module")
def j_turn():
    return simulate("j-turn", seed=1)


def test_every_estimator_runs_in_the_chain(vehicle, j_turn):
    """The estimators are interchangeable behind the protocol: same chain, same outputs."""
    for name in ESTIMATORS:
        pipe = RolloverPipeline(vehicle, name)
        levels = [pipe.step(m, 0.01).warning.level for m in j_turn.measurements]
        assert max(levels) >= WarningLevel.WARNING, name
        assert pipe.cycles == len(j_turn.measurements)
        cost = pipe.cost_us()  # mean per cycle of the stage's accumulated busy time
        assert cost == {k: v / pipe.cycles * 1e6 for k, v in pipe.busy_s.items()}
        assert cost["estimator"] > 0.0, "the estimator stage is timed (the clock advances)"


@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimators_are_deterministic_and_reset_cleanly(vehicle, j_turn, name):
    """Same inputs, same outputs: a second instance, and the first after reset()."""
    first = make_estimator(name, vehicle)
    a = run_estimator(first, j_turn)
    b = run_estimator(make_estimator(name, vehicle), j_turn)
    first.reset()
    c = run_estimator(first, j_turn)
    for other in (b, c):
        np.testing.assert_array_equal(a.fn, other.fn)
        np.testing.assert_array_equal(a.qd, other.qd)
        np.testing.assert_array_equal(a.valid, other.valid)


def test_j_turn_warns_before_lift_off(vehicle, j_turn):
    s = score(vehicle, "smo", j_turn)
    assert j_turn.rolled_over and s.max_abs_ltr_true == 1.0
    assert s.lead_time_s is not None and s.lead_time_s > 0.2
    assert not s.false_alarm_run and s.false_alarms == 0
    assert s.convergence_s is not None and s.convergence_s < 0.5
    # the same RMS error over σ(Fn) and over Fc
    keep = j_turn.truth.t >= j_turn.truth.t[0] + AFTER_S
    sigma = j_turn.truth.fn[keep].std(axis=0)
    np.testing.assert_allclose(
        np.array(s.fn_rel_sigma) * sigma, np.array(s.fn_nrmse) * j_turn.fc, rtol=1e-9
    )
    assert s.fn_rel_sigma_max == max(s.fn_rel_sigma)
    # a lift-off: the axle groups pass |LTR| 0.5 in the band; no floor off rough roads
    assert all(x is not None and x > 0 for x in s.ltr_band_axle_rmse_high)
    assert s.fn_floor is None and s.fn_floor_max is None and s.floor_ratio is None


def test_ordinary_driving_gives_no_false_alarm(vehicle, sensed):
    data = sensed("lane-change", 2)
    s = score(vehicle, "smo", data, convergence=False)
    assert s.false_alarm_run and s.false_alarms == 0 and s.max_level < WarningLevel.WARNING
    assert s.lead_time_s is None
    assert s.ltr_band_axle_rmse_high == [None] * 3  # never |LTR| >= 0.5
    # regression bounds (measured ~0.056 / ~0.02 plus margin); the contractual one is
    # the warning itself: no false alarm above
    assert s.fn_nrmse_max < 0.1 and s.ltr_rmse < 0.05


def test_convergence_is_the_last_excursion():
    t = np.arange(100) * 0.01
    right = np.zeros((100, 6))
    wrong = right.copy()
    wrong[:30] = 10.0  # off until 0.29 s
    wrong[50] = 0.5  # inside 1 % of Fc = 1 N: not an excursion
    assert _convergence(right, wrong, t, np.full(6, 100.0)) == pytest.approx(0.30)
    wrong[-1] = 10.0
    assert _convergence(right, wrong, t, np.full(6, 100.0)) == np.inf


def test_mismatched_parameters(vehicle):
    heavy = mismatched(vehicle, sprung=1.2)
    assert heavy.Ms == pytest.approx(1.2 * vehicle.Ms)
    assert [a.mu_kg for a in heavy.axles] == [a.mu_kg for a in vehicle.axles]
    soft = mismatched(vehicle, ks=0.8)
    assert soft.axles[2].ks == pytest.approx(0.8 * vehicle.axles[2].ks)
    assert soft.axles[2].cs == vehicle.axles[2].cs
    damped = mismatched(vehicle, cs=1.2)
    assert damped.axles[0].cs == pytest.approx(1.2 * vehicle.axles[0].cs)
    assert damped.axles[0].ks == vehicle.axles[0].ks
    assert mismatched(vehicle, h_cg=0.85).h_cg == pytest.approx(0.85 * vehicle.h_cg)


@pytest.mark.slow
def test_eval_cli_json_contract():
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "eval",
            "--scenarios",
            "pothole",
            "--estimators",
            "smo,naive",
            "--quick",
            "--no-robustness",
            "--sensor-rates",
            "1000",
            "--floor-study",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    rows = out["scenarios"]
    assert [(x["name"], x["estimator"]) for x in rows] == [("pothole", "smo"), ("pothole", "naive")]
    for key in ("fn_nrmse_max", "ltr_rmse", "lead_time_s", "false_alarms", "step_us"):
        assert key in rows[0]
    for r in rows:  # issue 11's figures; pothole is a rough-road scenario: it has the floor
        assert len(r["fn_rel_sigma"]) == 6 and r["fn_rel_sigma_max"] == max(r["fn_rel_sigma"])
        assert r["fn_nrmse_output_max"] > 0 and len(r["ltr_band_axle_rmse"]) == 3
        assert r["ltr_band_rmse"] > 0 and r["ltr_band_axle_rmse_high"] == [None] * 3
        assert r["fn_floor_max"] == max(r["fn_floor"]) and r["fn_floor"] == rows[0]["fn_floor"]
        assert r["floor_ratio"] == pytest.approx(r["fn_nrmse_max"] / r["fn_floor_max"])
    assert 0 < rows[1]["fn_floor_max"] < rows[1]["fn_nrmse_max"]  # below the naive estimate
    assert set(out["summary"]) == {"smo", "naive"}
    assert out["summary"]["naive"]["floor_ratio_max"] == rows[1]["floor_ratio"]
    study = out["floor_study"]
    assert {(r["name"], r["features"]) for r in study if r["taps"] == 64} >= {("pothole", "all")}
    assert len({r["taps"] for r in study}) > 5
    study = {r["plant"]: r for r in out["sensor_rates"]}
    assert set(study) == {"refined", "nominal"}
    assert all(r["name"] == "pothole" and r["rate_hz"] == 1000 for r in study.values())
    assert study["nominal"]["fn_nrmse_max"] < study["refined"]["fn_nrmse_max"]
    bad = subprocess.run(
        [sys.executable, "-m", "service.cli", "eval", "--estimators", "kalman"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "unknown estimator 'kalman'" in bad.stderr


@pytest.mark.slow
def test_eval_runs_the_vehicle_file_it_is_given(tmp_path):
    """``--vehicle``: the parameter file in force (the road-state Kalman filter without
    its wheelbase preview on straight-iso-c: 9.3 % against 7.7 % with it), for the suite
    and for the mismatch table, whose rows carry the rollover-band figure; a file that
    still has the former ``[observer] form`` key exits 2 naming it and ``kf``."""
    text = (Path(__file__).parents[1] / "service" / "vehicle.toml").read_text()
    assert "\npreview = true\n" in text
    plain = tmp_path / "no-preview.toml"
    plain.write_text(text.replace("\npreview = true\n", "\npreview = false\n"))

    def eval_(*extra: str) -> subprocess.CompletedProcess:
        args = ["eval", "--scenarios", "straight-iso-c", "--estimators", "kf", "--quick"]
        return subprocess.run(
            [sys.executable, "-m", "service.cli", *args, "--json", *extra],
            capture_output=True,
            text=True,
            timeout=900,
        )

    def worst(*extra: str) -> tuple[float, list]:
        r = eval_(*extra)
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        return out["scenarios"][0]["fn_nrmse_max"], out["robustness"]

    preview, _ = worst("--no-robustness")
    without, robust = worst("--vehicle", str(plain))
    assert preview < 0.9 * without, (preview, without)
    assert len(robust) == 3 * len(MISMATCHES)
    assert all("ltr_band_axle_rmse_high_max" in r for r in robust)
    assert any(r["ltr_band_axle_rmse_high_max"] is not None for r in robust)
    # the mismatch table's true vehicle is the file's too: its rows are not the default's
    default = robustness(scenarios=("lane-change",), estimators=("kf",), quick=True)
    rows = [r for r in robust if r["name"] == "lane-change"]
    assert [r["case"] for r in rows] == [r["case"] for r in default]
    assert all(a["fn_nrmse_max"] != d["fn_nrmse_max"] for a, d in zip(rows, default, strict=True))
    old = tmp_path / "old.toml"
    old.write_text(text.replace("\n[observer]\n", '\n[observer]\nform = "noise-aware"\n'))
    r = eval_("--no-robustness", "--vehicle", str(old))
    assert r.returncode == 2 and "'observer.form' is gone" in r.stderr, r.stderr
    assert "--estimator kf" in r.stderr and str(old) in r.stderr


def test_a_dropped_frame_does_not_flicker_the_warning(vehicle, j_turn):
    """One missing 10 ms frame (NaN entries and a missing a_y, inputs still fresh) in the
    middle of a warning changes neither the level nor the TTR source's input much."""
    import dataclasses

    clean = [dataclasses.replace(m, q=m.q.copy()) for m in j_turn.measurements]
    dropped = [dataclasses.replace(m, q=m.q.copy()) for m in j_turn.measurements]
    pipe = RolloverPipeline(vehicle, "smo")
    levels_clean = [pipe.step(m, 0.01).warning.level for m in clean]
    warned = [k for k, lv in enumerate(levels_clean) if lv >= WarningLevel.WARNING]
    assert warned
    for k in warned[2:-2:3]:
        dropped[k].q[:] = np.nan
        dropped[k] = dataclasses.replace(dropped[k], ay_meas=np.nan)
    pipe = RolloverPipeline(vehicle, "smo")
    levels_dropped = [pipe.step(m, 0.01).warning.level for m in dropped]
    assert levels_dropped == levels_clean


def test_an_estimator_failure_is_reported_invalid_and_recovered(vehicle, j_turn):
    class Failing:
        name = "failing"

        def __init__(self):
            self.inner = RolloverPipeline(vehicle, "naive").estimator
            self.calls = 0

        def reset(self, x0=None):
            self.inner.reset(x0)

        def step(self, m, dt):
            self.calls += 1
            if self.calls == 50:
                from service.errors import EstimationError

                raise EstimationError("non-finite state")
            return self.inner.step(m, dt)

    pipe = RolloverPipeline(vehicle, Failing())
    out = [pipe.step(m, 0.01) for m in j_turn.measurements[:120]]
    assert not out[49].estimate.valid and np.isnan(out[49].estimate.fn).all()
    assert out[49].warning.sensor_fault and pipe.divergences == 1
    assert out[-1].estimate.valid


def test_the_oracle_lead_is_a_perfect_estimate_under_the_same_threshold(vehicle, j_turn):
    """The lead a perfect estimate would have: the true LTR's crossing of the Warning
    threshold before the lift-off, raw and in the rollover band (the band lags the raw
    truth, so its lead is shorter: on the j-turn's fast rise it comes after the
    lift-off); at the lift-off threshold itself it is zero; a run without a lift-off
    has none (measured: ramp-turn seed 1 8.37 s raw, 7.92 s band; j-turn 0.12 s raw)."""
    from sim.metrics import oracle_leads

    raw, band = oracle_leads(j_turn, 0.7, 0.99)
    assert raw is not None and band is not None and band < 0 < raw < 1.0
    assert oracle_leads(j_turn, 0.99, 0.99)[0] == 0.0
    assert oracle_leads(simulate("lane-change", seed=1, duration_s=5.0), 0.7, 0.99) == (None, None)
    row = score(vehicle, "naive", j_turn, convergence=False)
    assert (row.lead_time_oracle_s, row.lead_time_oracle_band_s) == (raw, band)
