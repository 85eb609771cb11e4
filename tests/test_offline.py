"""Offline simulation: the summary, /truth messages and the candump log agree."""

import numpy as np
import pytest

from service.errors import LogError
from sim.offline import CANDUMP_CHANNEL, _times_ns, simulate_scenario, truth_messages, write_drive
from sim.plant import Plant
from sim.scenarios import get_scenario


def test_times_are_rounded_nanoseconds():
    t = np.array([0.0, 0.01, 1.23456789012, 3600.0])
    ns = _times_ns(t)
    assert ns.dtype == np.int64
    assert ns.tolist() == [0, 10_000_000, 1_234_567_890, 3_600_000_000_000]


def test_truth_messages_follow_the_plant_samples(vehicle):
    run = get_scenario("steady-turn").build(0, 3.0)
    chunk, _ = Plant(run.actual_vehicle(vehicle)).simulate(run.inputs(vehicle), run.duration_s)
    msgs = list(truth_messages(chunk))
    assert len(msgs) == len(chunk.t) == 300
    times = [ns for ns, _ in msgs]
    assert times == sorted(times) and len(set(times)) == len(times)
    ns, last = msgs[-1]
    assert ns == round(chunk.t[-1] * 1e9) and last["t"] == chunk.t[-1]
    np.testing.assert_array_equal(last["fn"], chunk.fn[-1])
    left, right = chunk.fn[-1, 0::2], chunk.fn[-1, 1::2]
    np.testing.assert_allclose(last["ltr_axles"], (right - left) / (right + left))


def test_summary_counts_the_simulated_time(vehicle):
    seen = []
    summary = simulate_scenario(get_scenario("lane-change").build(0, 4.0), vehicle, [seen.append])
    assert summary.simulated_s == pytest.approx(4.0)
    assert sum(len(c.t) for c in seen) == 400
    assert not summary.rolled_over and 0.0 <= summary.max_abs_ltr < 1.0


def test_rollover_run_stops_early_and_says_so(vehicle):
    summary = simulate_scenario(get_scenario("j-turn").build(0), vehicle, [])
    assert summary.rolled_over and summary.max_abs_ltr == 1.0
    assert summary.simulated_s < summary.duration_s
    kinds = [e["kind"] for e in summary.events]
    assert "lift_off" in kinds and kinds[-1] == "rolled_over", "lift-off first, then the roll"


def test_candump_log_holds_every_frame_once(vehicle, tmp_path):
    out = tmp_path / "run.log"
    summary = write_drive(get_scenario("straight-iso-c").build(1, 2.0), vehicle, candump=out)
    lines = out.read_text(encoding="ascii").splitlines()
    assert len(lines) == summary.frames == sum(summary.frames_by_message.values())
    assert all(f" {CANDUMP_CHANNEL} " in line for line in lines)
    stamps = [float(line.split(")")[0].lstrip("(")) for line in lines]
    assert stamps == sorted(stamps) and stamps[-1] < 2.0
    # the five input messages at their cycle: 10 ms ones about 200 frames in 2 s
    assert summary.frames_by_message["BodyMotion"] == pytest.approx(200, abs=2)
    assert summary.to_json()["candump"] == str(out) and summary.out is None


def test_no_output_is_an_error(vehicle):
    with pytest.raises(LogError, match="needs an MCAP file"):
        write_drive(get_scenario("straight-iso-c").build(1, 1.0), vehicle)


def test_the_truth_twin_holds_the_json_truth(tmp_path) -> None:
    """/truth_raw (one column block a chunk) gives every /truth field and log time exactly;
    the reader uses it for /truth arrays, and a log without it still reads the JSON."""
    from service.drivelog import DriveLogReader, DriveLogWriter
    from service.vehicle.params import load_vehicle

    path = tmp_path / "d.mcap"
    write_drive(get_scenario("pothole").build(1, 3.0), load_vehicle(), path)
    fields = ["t", "q", "qd", "fn", "ltr_axles", "ltr_vehicle", "u", "ay", "speed", "lifted"]
    with DriveLogReader(path) as r:
        assert r.topics()["/truth_raw"] >= 1
        twin = r.arrays("/truth", fields)
        messages = list(r.messages(["/truth"]))
    json_only = tmp_path / "json.mcap"
    with DriveLogWriter(json_only) as w:
        for _, ns, m in messages:
            w.write("/truth", ns, m)
    with DriveLogReader(json_only) as r:
        assert "/truth_raw" not in r.topics()
        ref = r.arrays("/truth", fields)
    assert len(ref["t"]) == len(messages) == 300
    for key in ["log_time_ns", *fields]:
        np.testing.assert_array_equal(twin[key], ref[key], err_msg=key)
        assert twin[key].dtype == ref[key].dtype, key
