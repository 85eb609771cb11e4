"""The eval suite and the per-cycle chain: metrics on real runs, the CLI contract."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.chain.pipeline import RolloverPipeline
from service.estimation.estimator import ESTIMATORS, make_estimator
from service.estimation.warning import WarningConfig, WarningLevel
from sim.evaluation import (
    AFTER_S,
    EMPTY_GROSS_KG,
    EMPTY_H_CG_M,
    LEVELS,
    LOAD_CASES,
    MISMATCHES,
    ROBUSTNESS_SCENARIOS,
    _convergence,
    _run_chain,
    judge_warnings,
    level_thresholds,
    load_case,
    mismatched,
    robustness,
    score,
    summary,
)
from sim.metrics import band_levels, entries, nuisance_entries, true_band_magnitude
from sim.scenarios import PAYLOAD_SHARE
from sim.sensed import CYCLE, run_estimator, simulate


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
    cases = len(MISMATCHES) + len(LOAD_CASES)
    assert len(robust) == cases * len(ROBUSTNESS_SCENARIOS)
    assert all("ltr_band_axle_rmse_high_max" in r and "invalid_fraction" in r for r in robust)
    assert any(r["ltr_band_axle_rmse_high_max"] is not None for r in robust)
    # the mismatch table's true vehicle is the file's too: its rows are not the default's
    default = robustness(
        scenarios=("lane-change",), estimators=("kf",), quick=True, cases=MISMATCHES
    )
    rows = [r for r in robust if r["name"] == "lane-change" and r["case"] in MISMATCHES]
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
    row = score(vehicle, "naive", j_turn, convergence=False)  # at the file's threshold
    warning_ltr = WarningConfig.from_vehicle(vehicle).warning_ltr
    expected = oracle_leads(j_turn, warning_ltr, 0.99)
    assert (row.lead_time_oracle_s, row.lead_time_oracle_band_s) == expected


def test_load_cases_are_the_stated_plants(vehicle):
    """The load rows' plants: empty at EMPTY_GROSS_KG with about a third of the file's
    sprung mass, full = the file, +10 % = 1.1 x its gross; the payload split as
    PAYLOAD_SHARE says (steer unchanged); the CoG height the mass-weighted mean of the
    empty body's and a payload whose own CoG height is the same in every case."""
    plants = {case: load_case(vehicle, **kw) for case, kw in LOAD_CASES.items()}
    empty, full = plants["load empty"], plants["load full"]
    assert empty.total_mass_kg == pytest.approx(EMPTY_GROSS_KG)
    assert 0.25 < empty.Ms / vehicle.Ms < 0.4
    assert empty.h_cg == pytest.approx(EMPTY_H_CG_M)
    assert (full.axles, full.h_cg, full.Ix) == (vehicle.axles, vehicle.h_cg, vehicle.Ix)
    assert plants["load +10%"].total_mass_kg == pytest.approx(1.1 * vehicle.total_mass_kg)
    ms_empty = empty.Ms
    own = set()
    for case in ("load half", "load full", "load +10%"):
        p = plants[case]
        payload = p.total_mass_kg - EMPTY_GROSS_KG
        assert p.Ms == pytest.approx(ms_empty + payload)
        own.add(round((p.Ms * p.h_cg - ms_empty * EMPTY_H_CG_M) / payload, 9))
        for a, a0, share in zip(p.axles, vehicle.axles, PAYLOAD_SHARE, strict=True):
            gone = vehicle.total_mass_kg - p.total_mass_kg
            assert a.load_kg == pytest.approx(a0.load_kg - share * gone)
            assert a.mu_kg == a0.mu_kg and a.ks == a0.ks
        assert p.Ix / p.Ms == pytest.approx(vehicle.Ix / vehicle.Ms)
    assert len(own) == 1 and EMPTY_H_CG_M < own.pop() < 4.0
    assert plants["load half"].h_cg < full.h_cg < plants["load +10%"].h_cg
    assert plants["full, h_cg +15%"].h_cg == pytest.approx(1.15 * vehicle.h_cg)
    assert plants["full, h_cg -15%"].h_cg == pytest.approx(0.85 * vehicle.h_cg)
    assert plants["full, h_cg +15%"].Ms == vehicle.Ms
    with pytest.raises(ValueError, match="one of payload"):
        load_case(vehicle)


def test_a_load_row_runs_the_plant_loaded_and_the_sensors_zeroed_on_the_file(vehicle):
    """A load row: the plant carries the case's load (its static wheel loads sum to the
    gross weight), the estimator the file, the level sensors read from the file's ride
    height (the empty trailer group stands higher by its lost load over its springs)."""
    plant = load_case(vehicle, **LOAD_CASES["load empty"])
    data = simulate("crossfall", seed=1, duration_s=3.0, vehicle=plant, estimator_vehicle=vehicle)
    assert data.actual.total_mass_kg == pytest.approx(EMPTY_GROSS_KG)
    assert data.fc.sum() == pytest.approx(EMPTY_GROSS_KG * vehicle.g, rel=1e-9)
    level = np.nanmean([m.q[:6] for m in data.measurements[150:]], axis=0)
    for j, (a, a0) in enumerate(zip(plant.axles, vehicle.axles, strict=True)):
        rise = (a0.sprung_kg - a.sprung_kg) * vehicle.g / (2 * a0.ks)
        np.testing.assert_allclose(level[2 * j : 2 * j + 2], rise, atol=2e-3)
    assert level[4] > 0.1  # the trailer group: 18.75 t off 0.75 MN/m springs per side
    row = robustness(("j-turn",), ("naive",), quick=True, cases=["load empty"])
    assert len(row) == 1 and row[0]["plant_gross_kg"] == pytest.approx(EMPTY_GROSS_KG)
    assert 0.0 <= row[0]["invalid_fraction"] <= 1.0


def test_nuisance_entries_on_a_known_level_sequence():
    """Entries into Warning (2) or above, each judged over its whole episode: the
    first two episodes see the truth stay below 0.6 (nuisances), the third reaches 0.6
    while it lasts (a warning with cause, though it began below), a step from Warning
    to Critical is not a new entry; Caution (1) or above counted with the same rule."""
    levels = np.array([0, 2, 2, 0, 1, 3, 3, 1, 0, 2, 2, 2, 0, 1, 0])
    truth = np.array([0, 5, 5, 5, 5, 5, 5, 5, 0, 5, 6, 5, 0, 5, 0]) / 10.0
    assert entries(levels, 2).tolist() == [1, 5, 9]
    assert entries(levels, 1).tolist() == [1, 4, 9, 13]
    assert nuisance_entries(levels, truth, 2) == 2
    assert nuisance_entries(levels, truth, 1) == 3  # [1, 4..7, 13]; 9..11 reaches 0.6
    assert nuisance_entries(levels, truth, 3) == 1
    assert nuisance_entries(np.full(5, 2), np.full(5, np.nan), 2) == 0
    assert nuisance_entries(np.array([2, 2, 0]), np.zeros(3), 2) == 1  # starts warned


def test_the_band_oracle_judged_as_an_estimate_has_zero_lead_against_itself(vehicle):
    """Levels that follow the filtered truth exactly (the band oracle) have
    lead_vs_band_oracle_s 0 at every level the ramp turn reaches, no nuisance, and
    shifted 0.2 s later, -0.2 s; the per-hour figures are the counts over the run's
    hours."""
    data = simulate("ramp-turn", seed=1)
    thresholds = level_thresholds(vehicle)
    oracle = band_levels(data, [thresholds[n] for n in LEVELS])
    t = data.truth.t
    judged = judge_warnings(oracle, t, data, thresholds)
    assert judged.lead_vs_band_oracle_s == {n: 0.0 for n in LEVELS}
    assert all(judged.level_lead_s[n] == judged.level_oracle_band_s[n] for n in LEVELS)
    assert judged.level_lead_s["caution"] > judged.level_lead_s["critical"] > 0
    assert judged.nuisance_entries == judged.caution_nuisance_entries == 0
    late = np.concatenate([np.zeros(20, int), oracle[:-20]])
    versus = judge_warnings(late, t, data, thresholds).lead_vs_band_oracle_s
    for n in LEVELS:
        assert versus[n] == pytest.approx(-20 * CYCLE, abs=1e-9)
    assert judged.hours == pytest.approx(len(t) * CYCLE / 3600)
    spent = judged.time_in_level_s
    assert sum(spent.values()) == pytest.approx(np.count_nonzero(oracle) * CYCLE)
    band = true_band_magnitude(data)
    assert spent["critical"] == pytest.approx(
        np.count_nonzero(band >= thresholds["critical"]) * CYCLE
    )


def test_score_rows_and_summary_carry_the_warnings_and_the_invalid_share(vehicle, j_turn):
    """eval's rows: per level the lead, the oracle's and their difference (consistent
    with each other), nuisance per hour, time in level, the invalid share after the
    first second; the summary pools the nuisances over the hours and spans the leads."""

    class FailsOnce:
        name = "fails-once"

        def __init__(self):
            self.inner = RolloverPipeline(vehicle, "naive").estimator
            self.calls = 0

        def reset(self, x0=None):
            self.inner.reset(x0)

        def step(self, m, dt):
            self.calls += 1
            if self.calls == 201:
                from service.errors import EstimationError

                raise EstimationError("non-finite state")
            return self.inner.step(m, dt)

    s = score(vehicle, FailsOnce(), j_turn, convergence=False)
    run = _run_chain(vehicle, FailsOnce(), j_turn)
    after = run.t >= run.t[0] + AFTER_S
    bad = ~run.valid[after]
    assert 1 <= bad.sum() < 20 and not run.valid[200]  # the failed cycle, then the restart
    assert s.invalid_fraction == pytest.approx(bad.mean())
    assert 2.0 <= s.last_invalid_s < 2.2
    row = score(vehicle, "naive", j_turn, convergence=False)
    assert row.invalid_fraction == 0.0
    assert set(row.lead_vs_band_oracle_s) == set(LEVELS) == set(row.time_in_level_s)
    for n in LEVELS:
        lead, oracle, versus = (
            row.level_lead_s[n],
            row.level_oracle_band_s[n],
            row.lead_vs_band_oracle_s[n],
        )
        assert versus is None or versus == pytest.approx(lead - oracle)
    assert row.level_lead_s["warning"] == pytest.approx(row.lead_time_s)
    assert row.nuisance_per_h == pytest.approx(row.nuisance_entries / row.hours)
    assert row.warning_entries >= 1 and row.nuisance_entries <= row.warning_entries
    out = row.to_json()
    for key in (
        "lead_vs_band_oracle_s",
        "nuisance_per_h",
        "caution_nuisance_per_h",
        "time_in_level_s",
        "invalid_fraction",
    ):
        assert key in out
    pooled = summary([row])["naive"]
    assert pooled["nuisance_per_h"] == pytest.approx(row.nuisance_per_h)
    span = pooled["lead_vs_band_oracle_s"]["warning"]
    assert span["min"] == span["max"] == row.lead_vs_band_oracle_s["warning"]


def test_a_one_cycle_unload_is_no_lift_off_for_the_level_leads(j_turn):
    """The per-level leads count a lift-off held two cycles: a wheel unloaded for one
    cycle on a bump (true |LTR| 1 once) moves the raw first-crossing but not it."""
    import dataclasses

    from sim.metrics import LIFT_HOLD_CYCLES, lift_off

    real = lift_off(j_turn, 0.99)
    assert real is not None and lift_off(j_turn, 0.99, LIFT_HOLD_CYCLES) == real
    fn = j_turn.truth.fn.copy()
    fn[50, 0] = 0.0  # the steer axle's left wheel off the ground for one cycle
    bumped = dataclasses.replace(j_turn, truth=dataclasses.replace(j_turn.truth, fn=fn))
    assert lift_off(bumped, 0.99) == 50
    assert lift_off(bumped, 0.99, LIFT_HOLD_CYCLES) == real
    fn[51, 0] = 0.0
    assert lift_off(bumped, 0.99, LIFT_HOLD_CYCLES) == 50
    assert lift_off(bumped, 0.99, len(fn) + 1) is None
