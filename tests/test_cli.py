"""The ``rollover`` console script as a real subprocess: exit codes, JSON, errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from service.drivelog import DriveLogReader

ROLLOVER = [sys.executable, "-m", "service.cli"]


def rollover(*args, check=True):
    r = subprocess.run([*ROLLOVER, *map(str, args)], capture_output=True, text=True, timeout=300)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def test_params_json_has_the_contract_keys():
    out = json.loads(rollover("params", "--json").stdout)
    assert [a["name"] for a in out["axles"]] == ["steer", "drive", "trailer"]
    for key in ("name", "load_kg", "mu_kg", "track_m", "kt", "ks", "cs", "karb"):
        assert key in out["axles"][0]
    for key in ("Ix", "h_cg", "h_rc", "r_w"):
        assert key in out
    for key in ("Ms", "bounce_hz", "hop_hz", "roll_gain_deg_per_g", "srt_g"):
        assert key in out["derived"]
    assert len(out["derived"]["hop_hz"]) == 3


@pytest.mark.slow
def test_bench_json_reports_the_figures_with_their_baselines():
    """Figures are reported, not held to a speed: each is there and a real number, and
    they satisfy what must hold on any machine (orders of percentiles, sums of stages,
    ratios of figures of the same run, shares within 0..1)."""
    out = json.loads(rollover("bench", "--quick", "--json").stdout)
    keys = (
        "observer_step_us",
        "kf_step_us",
        "ukf_step_us",
        "naive_step_us",
        "decision_us",
        "pipeline_us",
        "chain_cycle_us",
        "ttr_model_cycle_us",
        "decode_frames_per_s",
        "batch_decode_frames_per_s",
        "cantools_decode_frames_per_s",
        "sim_realtime_factor",
        "latency_ms_p50",
        "latency_ms_p99",
        "latency_ms_p99_contended_normal",
        "service_rss_mb",
        "analyze_realtime_factor",
    )
    for key in keys:
        assert isinstance(out[key], float) and 0 < out[key] < float("inf"), key
    assert out["ukf_vs_observer"] == pytest.approx(out["ukf_step_us"] / out["observer_step_us"])
    assert isinstance(out["machine"], str)
    assert out["latency_ms_p50"] <= out["latency_ms_p99"]
    assert out["processing_ms_p50"] <= out["processing_ms_p99"]
    assert 0.0 < out["ttr_model_share"] < 1.0  # the ramp turn runs the TTR model, not always
    # each contended run ran under its policy, or says it was refused (and has no figure)
    policies = dict(p.split(": ", 1) for p in out["contended_scheduling"].split("; "))
    assert set(policies) == {"normal", "nice", "fifo"}
    assert policies["normal"].startswith("SCHED_OTHER nice 0")
    for name, started in (("nice", "SCHED_OTHER nice -10"), ("fifo", "SCHED_FIFO 20")):
        key = "latency_ms_p99_contended" + ("" if name == "nice" else "_fifo")
        refused = policies[name].startswith(f"{name} refused")
        assert policies[name].startswith(started) or refused, policies
        assert (out[key] is None) == refused and (refused or out[key] > 0.0), key


def test_bad_vehicle_file_gives_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        (Path(__file__).parents[1] / "service" / "vehicle.toml")
        .read_text()
        .replace("ks = 0.40e6", "ks = -0.40e6")
    )
    r = rollover("params", "--vehicle", bad, check=False)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "axles[1].ks" in lines[0] and str(bad) in lines[0]


def test_bad_scenario_gives_one_line_and_exit_2(tmp_path):
    r = rollover("sim", "--scenario", "no-such-road", "--out", tmp_path / "x.mcap", check=False)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown scenario 'no-such-road'" in lines[0]
    assert not (tmp_path / "x.mcap").exists()


def test_bad_option_exit_2():
    r = rollover("params", "--frobnicate", check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_scenarios_lists_the_required_names():
    names = {s["name"] for s in json.loads(rollover("scenarios", "--json").stdout)["scenarios"]}
    assert {
        "straight-iso-c",
        "steady-turn",
        "ramp-turn",
        "j-turn",
        "lane-change",
        "double-lane-change",
        "fishhook",
        "crossfall",
        "pothole",
        "measured-road",
        "normal-mix",
    } <= names


def test_sim_writes_truth(tmp_path):
    out = tmp_path / "lc.mcap"
    summary = json.loads(
        rollover(
            "sim",
            "--scenario",
            "lane-change",
            "--duration",
            "5",
            "--seed",
            "3",
            "--out",
            out,
            "--json",
        ).stdout
    )
    assert summary["simulated_s"] == pytest.approx(5.0)
    with DriveLogReader(out) as r:
        msgs = [m for topic, _, m in r.messages(["/truth"])]
        assert r.metadata()["scenario"]["seed"] == "3"
    assert len(msgs) == 500
    m = msgs[-1]
    assert len(m["q"]) == 8 and len(m["fn"]) == 6 and len(m["lifted"]) == 6
    assert m["t"] == pytest.approx(4.99)
    assert sum(m["fn"]) == pytest.approx(40000 * 9.81, rel=0.05)


@pytest.mark.slow
def test_config_file_supplies_options_and_cli_wins(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text(f'scenario = "pothole"\nduration = 2.0\nout = "{tmp_path / "a.mcap"}"\n')
    s = json.loads(rollover("sim", "--config", cfg, "--json").stdout)
    assert s["scenario"] == "pothole" and s["duration_s"] == 2.0
    s = json.loads(rollover("sim", "--config", cfg, "--duration", "1", "--json").stdout)
    assert s["duration_s"] == 1.0
    cfg.write_text('scenarioo = "pothole"\n')
    r = rollover("sim", "--config", cfg, check=False)
    assert r.returncode == 2 and "unknown option 'scenarioo'" in r.stderr


@pytest.mark.parametrize(
    "args",
    [
        ("sim", "--scenario", "j-turn", "--seed", "-1", "--out", "x.mcap"),
        ("sim", "--scenario", "j-turn", "--duration", "inf", "--out", "x.mcap"),
        ("sim", "--scenario", "j-turn", "--duration", "soon", "--out", "x.mcap"),
        ("eval", "--scenarios", ","),
        ("eval", "--seed", "x"),
        ("eval", "--sensor-rates", "300"),
        ("eval", "--sensor-rates", "100,-5"),
        ("eval", "--vehicle", "missing.toml"),
    ],
)
def test_bad_values_exit_2_with_one_line(args, tmp_path):
    r = subprocess.run(
        [*ROLLOVER, *args], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("line", "says"),
    [
        ("seed = -1", "seed must be an integer >= 0"),
        ("seed = 1.5", "seed must be an integer >= 0"),
        ("seed = true", "must be a number or a string"),
        ("seed = [1]", "must be a number or a string"),
        ("duration = true", "must be a number or a string"),
        ("duration = 0", "duration must be finite and > 0"),
        ("out = 5", "must be a string"),
        ("vehicle = 5", "must be a string"),
        ('noiseless = "false"', "must be true or false"),
        ('json = "no"', "must be true or false"),
    ],
)
def test_config_values_are_checked_like_the_command_line(tmp_path, capsys, line, says):
    """A bad TOML value exits 2 with one line naming the file and the key (before,
    booleans and non-strings skipped the option's checks or raised)."""
    from service.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text(line + "\n")
    code = main(["sim", "--config", str(cfg), "--scenario", "j-turn", "--out", "x.mcap"])
    err = capsys.readouterr().err.strip().splitlines()
    key = line.split(" =")[0]
    assert code == 2 and len(err) == 1, err
    assert str(cfg) in err[0] and f"'{key}'" in err[0] and says in err[0]


def test_a_config_file_that_is_not_utf8_exits_2(tmp_path, capsys):
    from service.cli import main

    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes(b"seed = 1\n# caf\xe9\n")
    assert main(["sim", "--config", str(cfg), "--scenario", "j-turn", "--out", "x.mcap"]) == 2
    assert "not UTF-8" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_runs_simulator_and_service_and_reports(tmp_path):
    """`rollover demo` on the virtual bus: the j-turn warns Critical before the
    simulated lift-off; the JSON has CLI.md's keys; both drive logs are finished."""
    r = rollover(
        "demo",
        "--scenario",
        "j-turn",
        "--duration",
        "4",
        "--bus",
        "virtual",
        "--out",
        tmp_path,
        "--json",
    )
    out = json.loads(r.stdout)
    for key in (
        "duration_s",
        "frames_rx",
        "frames_tx",
        "dropped",
        "bus",
        "latency_ms_p99",
        "max_abs_ltr",
        "warnings",
        "log",
    ):
        assert key in out
    assert out["bus"] == "virtual" and out["frames_rx"] > 1000 and out["frames_tx"] > 300
    assert 3 in [w["level"] for w in out["warnings"]]
    assert out["lead_time_s"] is not None and out["lead_time_s"] > 0
    for path in (out["log"], out["sim_log"]):
        with DriveLogReader(path) as reader:
            assert reader.finished


@pytest.mark.parametrize("option", ["--out", "--candump"])
def test_an_output_under_a_file_exits_2_naming_it(tmp_path, option):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    target = blocker / "x.mcap"
    r = rollover("sim", "--scenario", "j-turn", "--duration", "1", option, target, check=False)
    assert r.returncode == 2 and str(target) in r.stderr and "Traceback" not in r.stderr


def test_warm_up_leaves_no_kernel_for_the_drive_to_compile():
    """`rollover run --warm-up` (the unit's ExecStartPre) must leave no kernel for the
    drive to compile: after it, a j-turn through the service (the TTR's propagation near
    rollover, the road statistics' Sayers loop, every output) and the pipeline's rare
    cycles (silent, reset, diverged, of no length) compile nothing more.
    Found twice by the HIL guest, where a kernel compiled mid-drive cost the warning."""
    code = """
import sys
from numba.core.registry import CPUDispatcher
from service.onboard.warmup import warm_up
from service_harness import Harness, scenario_frames
frames = scenario_frames("j-turn", 4.0)  # the simulator's own kernels (not the service's)
warm_up()
def compiled():
    return {
        f"{m.__name__}.{k}": len(v.signatures)
        for m in list(sys.modules.values())
        if getattr(m, "__name__", "").startswith("service")
        for k, v in vars(m).items()
        if isinstance(v, CPUDispatcher)
    }
before = compiled()
h = Harness()
h.play(frames)
h.advance(frames[-1][0] + 0.2)
h.close()
assert h.service.stats.max_abs_ltr > 0.9, h.service.stats.max_abs_ltr
# the rare cycles the loop can reach: silent, reset, diverged, of no length
import numpy as np
from service.estimation.estimator import Measurement
pipe = h.service.pipeline
pipe.silent(10.0)
pipe.reset()
q = np.zeros(8)
q[7] = 2.0
for t, y, dt in ((10.01, np.zeros(8), 0.01), (10.02, q, 0.01), (10.03, np.zeros(8), 0.0)):
    pipe.step(Measurement(t, y, 0.0, 20.0), dt)
assert pipe.divergences == 2, pipe.divergences
new = {k: n for k, n in compiled().items() if n > before.get(k, 0)}
print(new)
sys.exit(1 if new else 0)
"""
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=Path(__file__).parent,
    )
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
