"""``rollover analyze``: real simulated drives, real files in every format, the real chain."""

from __future__ import annotations

import dataclasses
import gzip
import json
import logging
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from service.analysis.drive import analyze_drive
from service.analysis.readers import FrameSource, find_logs, read_candump
from service.analysis.summary import fleet_summary
from service.drivelog import DriveLogReader, DriveLogWriter
from service.drivelog.topics import decode_frame_block, encode_frame_block
from service.errors import ConfigError, LogError
from service.vehicle.params import Vehicle
from sim.offline import write_drive
from sim.scenarios import get_scenario

VOLATILE = {"input", "elapsed_s", "realtime_factor", "format", "topic", "chain_us_per_cycle"}
"""Summary keys that depend on the file or the run, not on the frames."""


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory, vehicle: Vehicle) -> dict[str, Path]:
    """A 12 s lane change as MCAP and candump, and its ASC, BLF and gzip exports."""
    tmp = tmp_path_factory.mktemp("drive")
    run = get_scenario("lane-change").build(3, 12.0)
    write_drive(run, vehicle, tmp / "d.mcap", candump=tmp / "d.log")
    messages = list(can.LogReader(tmp / "d.log"))
    for suffix in (".asc", ".blf"):
        with can.Logger(tmp / f"d{suffix}") as writer:
            for m in messages:
                writer.on_message_received(m)
    with open(tmp / "d.log", "rb") as src, gzip.open(tmp / "d.log.gz", "wb") as dst:
        shutil.copyfileobj(src, dst)
    return {s: tmp / f"d{s}" for s in (".mcap", ".log", ".asc", ".blf", ".log.gz")}


def _same(a: Any, b: Any, where: str = "") -> None:
    """Equal summaries: numbers to 1e-9, everything else exactly."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            if k not in VOLATILE:
                _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{k}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9), (where, a, b)
    else:
        assert a == b, (where, a, b)


def test_mcap_candump_asc_blf_give_identical_results(drive: dict, vehicle: Vehicle) -> None:
    ref = analyze_drive(drive[".mcap"], vehicle=vehicle)
    assert ref.summary["topic"] == "/can/tx_raw" and ref.summary["cycles"] == 1200
    assert ref.summary["bad_frames"] == 0 and ref.summary["frames"] > 4 * 1200
    for suffix in (".log", ".asc", ".blf", ".log.gz"):
        other = analyze_drive(drive[suffix], vehicle=vehicle)
        assert other.summary["accuracy"] is None  # no /truth outside MCAP
        ref_summary = {**ref.summary, "accuracy": None}
        _same(ref_summary, other.summary, suffix)
        np.testing.assert_allclose(other.series.fn, ref.series.fn, rtol=0, atol=1e-9)


def test_the_json_frames_give_what_the_raw_channel_gives(drive: dict, vehicle: Vehicle) -> None:
    with DriveLogReader(drive[".mcap"]) as r:
        raw = [b for b in r.frame_blocks("/can/tx_raw")]
        js = [b for b in r.frame_blocks("/can/tx")]
    key = lambda bs: sorted(  # noqa: E731
        (t, i, p)
        for b in bs
        for t, i, p in zip(b.t.tolist(), b.ids.tolist(), b.payloads(), strict=True)
    )
    assert key(raw) == key(js)
    block = raw[0]
    again = decode_frame_block(
        encode_frame_block(block.t, block.ids, block.extended, block.error, block.payloads())
    )
    assert again.payloads() == block.payloads() and np.array_equal(again.t, block.t)


def test_fast_candump_reader_equals_python_can(drive: dict, tmp_path: Path) -> None:
    odd = tmp_path / "odd.log"  # standard id, FD, remote, direction suffix, error frame
    odd.write_text(
        "(1.000001) can0 123#DEADBEEF\n\n"
        "(1.000002) can0 0CFF102F##1112233 R\n"
        "(1.000003) can0 18FEF100#R\n"
        "(1.000004) can0 200000800#0000000000000000\n"
        "(1.000005) can0 18F0090B# T\n"
    )
    for path in (drive[".log"], drive[".log.gz"], odd):
        ours = [
            (t, i, p, e, x)
            for b in read_candump(path)
            for t, i, p, e, x in zip(
                b.t.tolist(),
                b.ids.tolist(),
                b.payloads(),
                b.extended.tolist(),
                b.error.tolist(),
                strict=True,
            )
        ]
        theirs = [
            (m.timestamp, m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_error_frame)
            for m in can.LogReader(path)
            if not m.is_remote_frame
        ]
        assert ours == theirs, path


def test_accuracy_block_with_truth(drive: dict, vehicle: Vehicle) -> None:
    acc = analyze_drive(drive[".mcap"], vehicle=vehicle).summary["accuracy"]
    assert acc is not None
    assert 0 < acc["fn_nrmse_max"] < 0.15 and len(acc["fn_nrmse"]) == 6
    assert acc["fn_nrmse_max"] == max(acc["fn_nrmse"])
    assert 1.0 <= acc["convergence_s"] < 2.0
    assert 0 < acc["ltr_rmse"] < 0.05
    assert acc["lead_time_s"] is None and acc["false_alarms"] == 0  # a lane change: no lift-off


def test_truncated_mcap_warns_and_gives_what_it_could_read(
    drive: dict, vehicle: Vehicle, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    data = drive[".mcap"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with caplog.at_level(logging.WARNING):
        part = analyze_drive(cut, vehicle=vehicle).summary
    assert any("salvaged" in r.getMessage() for r in caplog.records)
    full = analyze_drive(drive[".mcap"], vehicle=vehicle).summary
    assert 0 < part["cycles"] < full["cycles"]
    with open(drive[".mcap"], "rb") as f:  # a chunk of the raw frames that analyze reads
        summary = make_reader(f).get_summary()
    [raw] = [c.id for c in summary.channels.values() if c.topic == "/can/tx_raw"]
    chunks = [i for i in summary.chunk_indexes if raw in i.message_index_offsets]
    middle = chunks[len(chunks) // 2]
    at = middle.chunk_start_offset + middle.chunk_length // 2
    corrupt = bytearray(data)
    corrupt[at : at + 64] = bytes(64)  # a chunk's bytes zeroed
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(corrupt))
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        damaged = analyze_drive(bad, vehicle=vehicle).summary
    assert any("corrupt" in r.getMessage() for r in caplog.records)
    assert 0 < damaged["cycles"] < full["cycles"]


def test_weighing_sees_three_tonnes_more_payload(vehicle: Vehicle, tmp_path: Path) -> None:
    gross = {}
    flags = {}
    for payload in (0.0, 3000.0):
        run = dataclasses.replace(get_scenario("payload-offset").build(1, 12.0), payload_kg=payload)
        path = tmp_path / f"p{payload:.0f}.log"
        write_drive(run, vehicle, None, candump=path)
        summary = analyze_drive(path, vehicle=vehicle).summary
        gross[payload] = summary["gross_kg"]
        flags[payload] = summary["overload"]
        assert sum(summary["axle_load_static_kg"]) == pytest.approx(summary["gross_kg"])
    assert gross[0.0] == pytest.approx(vehicle.total_mass_kg, rel=0.03)
    assert gross[3000.0] - gross[0.0] == pytest.approx(3000.0, abs=450.0)
    # the 40 t vehicle is at its gross limit: within the weighing tolerance, no flag;
    # 3 t over it (7.5 %) is flagged
    assert "gross" not in flags[0.0] and "gross" in flags[3000.0]


def test_a_log_without_contract_frames_is_bad_input(tmp_path: Path, vehicle: Vehicle) -> None:
    foreign = tmp_path / "foreign.log"
    foreign.write_text("(0.5) can0 18FEEE00#0102030405060708\n(0.6) can0 123#00\n")
    with pytest.raises(LogError, match="no frames of the bus contract"):
        analyze_drive(foreign, vehicle=vehicle)
    empty = tmp_path / "empty.mcap"
    with DriveLogWriter(empty) as w:
        w.write("/status", 0, {"t": 0.0, "state": "Init", "inputs_fresh": False, "counters": {}})
    with pytest.raises(LogError, match="no CAN frames"):
        FrameSource(empty)
    (tmp_path / "x.txt").touch()
    with pytest.raises(ConfigError, match="unknown log format"):
        find_logs([tmp_path / "x.txt"])
    os.mkfifo(tmp_path / "fifo.mcap")
    with pytest.raises(ConfigError, match=r"fifo\.mcap: not a regular file"):
        find_logs([tmp_path / "fifo.mcap"])
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "analyze", str(foreign), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.strip().count("\n") == 0 and str(foreign) in out.stderr


def test_a_drive_without_cycles_says_null_and_raises_no_numpy_warning(
    drive: dict, tmp_path: Path
) -> None:
    """Only the speed frames (CCVS1): contract frames but not one cycle. The figures
    that need a cycle are null, not a made-up 0, and no RuntimeWarning ("All-NaN slice",
    "Mean of empty slice") escapes numpy: warnings are errors in this subprocess."""
    speed_only = tmp_path / "speed-only.log"
    lines = drive[".log"].read_text().splitlines(keepends=True)
    speed_only.write_text("".join(line for line in lines if " 18FEF100#" in line))
    strict = [sys.executable, "-W", "error::RuntimeWarning", "-m", "service.cli", "analyze"]
    outputs = []
    for extra in (["--json"], []):
        out = subprocess.run(
            [*strict, str(speed_only), *extra],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr
        assert "RuntimeWarning" not in out.stderr
        outputs.append(out.stdout)
    summary = json.loads(outputs[0])
    assert summary["cycles"] == 0 and summary["frames_decoded"] > 0
    assert summary["max_abs_ltr"] is None and summary["ltr_axle_max"] == [None] * 3
    assert summary["valid_fraction"] is None and summary["gross_kg"] is None


def _analyze_cli(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """``rollover analyze ARGS`` in a subprocess of its own."""
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "analyze", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def test_a_corrupt_blf_is_bad_input_or_salvaged_never_a_zlib_error(
    drive: dict, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """python-can's BLF writer, then damage: BLF compresses its frames in containers
    (zlib), and a damaged container raised zlib.error (a traceback, exit 1). Damage in
    the first container: nothing to analyse, bad input naming the file (exit 2, one
    line); in a later one: the frames before it, with a warning (as a cut MCAP)."""
    data = drive[".blf"].read_bytes()
    containers = [m.start() for m in re.finditer(b"LOBJ", data)]
    assert len(containers) >= 2
    first, later = bytearray(data), bytearray(data)
    first[containers[0] + 64 : containers[0] + 96] = bytes(32)
    later[containers[1] + 64 : containers[1] + 96] = bytes(32)
    (tmp_path / "first.blf").write_bytes(bytes(first))
    (tmp_path / "later.blf").write_bytes(bytes(later))
    (tmp_path / "junk.blf").write_bytes(np.random.default_rng(5).bytes(20_000))
    (tmp_path / "junk.db").write_bytes(np.random.default_rng(6).bytes(20_000))
    for name in ("first.blf", "junk.blf", "junk.db"):
        with pytest.raises(LogError, match=re.escape(str(tmp_path / name))):
            list(FrameSource(tmp_path / name).frames())
    full = sum(1 for _ in FrameSource(drive[".blf"]).frames())
    with caplog.at_level(logging.WARNING):
        salvaged = sum(1 for _ in FrameSource(tmp_path / "later.blf").frames())
    assert 0 < salvaged < full
    assert any("later.blf: read stopped" in r.getMessage() for r in caplog.records)
    out = _analyze_cli(str(tmp_path / "first.blf"), "--json")
    assert out.returncode == 2 and out.stdout == "", out.stderr
    assert out.stderr.strip().count("\n") == 0 and "first.blf" in out.stderr


def test_several_inputs_give_the_fleet_json(drive: dict, tmp_path: Path) -> None:
    fleet_dir = tmp_path / "fleet"
    fleet_dir.mkdir()
    shutil.copy(drive[".log"], fleet_dir / "a.log")
    shutil.copy(drive[".blf"], fleet_dir / "b.blf")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "analyze",
            str(fleet_dir),
            str(drive[".mcap"]),
            "--json",
            "--workers",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    drives, fleet = result["drives"], result["fleet"]
    assert [Path(d["input"]).name for d in drives] == ["a.log", "b.blf", "d.mcap"]
    assert fleet["drives"] == 3 and fleet["distance_km"] > 0
    assert fleet["duration_h"] == pytest.approx(sum(d["duration_s"] for d in drives) / 3600)
    assert [r["max_abs_ltr"] for r in fleet["ranking"]] == sorted(
        (d["max_abs_ltr"] for d in drives), reverse=True
    )
    fleet.pop("elapsed_s"), fleet.pop("realtime_factor")
    assert fleet == fleet_summary(drives)


def test_fleet_ranks_events_and_rates() -> None:
    def d(name: str, ltr: float, warnings: list[dict], km: float, s: float) -> dict:
        return {
            "input": name,
            "max_abs_ltr": ltr,
            "max_level": max((w["level"] for w in warnings), default=0),
            "warnings": warnings,
            "distance_km": km,
            "duration_s": s,
            "overload": [],
            "frames": 1,
            "bad_frames": 0,
        }

    w = lambda t, lv, ltr: {"t_start": t, "t_end": t + 1, "level": lv, "axle": 2, "ltr": ltr}  # noqa: E731
    f = fleet_summary(
        [
            d("a", 0.5, [w(3.0, 1, 0.5)], 10.0, 1800.0),
            d("b", 0.9, [w(1.0, 2, 0.7), w(2.0, 3, -0.9)], 10.0, 1800.0),
        ]
    )
    assert [r["input"] for r in f["ranking"]] == ["b", "a"]
    assert f["warnings_per_1000_km"] == pytest.approx(150.0) and f["warnings_per_hour"] == 3.0
    assert [(e["input"], e["level"]) for e in f["worst_events"]] == [("b", 3), ("b", 2), ("a", 1)]


def test_analysis_of_a_service_recording_equals_what_the_service_did(
    tmp_path: Path, vehicle: Vehicle
) -> None:
    """Live equals offline: the j-turn through the service (recorded), then analyze."""
    from service_harness import Harness, scenario_frames

    frames = scenario_frames("j-turn", 8.0)
    h = Harness(record=tmp_path / "service.mcap")
    h.play(frames)
    h.advance(frames[-1][0] + 0.2)
    h.close()
    with DriveLogReader(tmp_path / "service.mcap") as r:
        assert r.topics()["/can/rx_raw"] > 0
        live = [m for _, _, m in r.messages(["/estimate"])]
        events = [m for _, _, m in r.messages(["/warning"])]
    analysis = analyze_drive(tmp_path / "service.mcap", vehicle=vehicle)
    s, series = analysis.summary, analysis.series
    assert s["topic"] == "/can/rx_raw" and s["accuracy"] is None
    assert len(series.t) == len(live)
    got = np.array([[math.nan if v is None else v for v in m["fn"]] for m in live])
    np.testing.assert_allclose(series.fn, got, rtol=0, atol=1e-9)
    assert series.valid.tolist() == [m["valid"] for m in live]
    t0 = min(f[0] for f in frames)
    assert [(w["level"], w["axle"]) for w in s["warnings"]] == [
        (e["level"], e["axle"]) for e in events if e["level"] > 0
    ]
    starts = [e["t"] - t0 for e in events if e["level"] > 0]
    np.testing.assert_allclose([w["t_start"] for w in s["warnings"]], starts, atol=1e-9)
    assert s["max_level"] == 3 and s["time_in_level_s"]["3"] > 0


def _damaged_candump(src: Path, dst: Path, seed: int = 11) -> None:
    """A copy of a candump log with bus trouble: flipped payload bytes (bad CRC), lost
    and repeated frames, and 1.5 s of silence (timeouts, a restart of the observer)."""
    rng = np.random.default_rng(seed)
    lines = src.read_text().splitlines()
    out = []
    t_cut = None
    for line in lines:
        stamp = float(line[1 : line.index(")")])
        if t_cut is None:
            t_cut = stamp + 5.0
        if t_cut <= stamp < t_cut + 1.5:
            continue  # the bus is silent
        u = rng.random()
        if u < 0.01:
            continue  # lost
        if u < 0.02:
            head, data = line.rsplit("#", 1)
            flipped = f"{int(data[4:6], 16) ^ 0x10:02X}"
            line = f"{head}#{data[:4]}{flipped}{data[6:]}"
        out.append(line)
        if u > 0.995:
            out.append(line)  # repeated
    dst.write_text("\n".join(out) + "\n")


def _without_ccvs1(src: Path, dst: Path, after_s: float, for_s: float) -> None:
    """A copy of a candump log without its CCVS1 frames (the speed) for for_s [s] from
    after_s [s] into the log: the parser holds the last speed, stale."""
    lines = src.read_text().splitlines()
    t0 = float(lines[0][1 : lines[0].index(")")])
    out = []
    for line in lines:
        stamp = float(line[1 : line.index(")")]) - t0
        can_id = int(line.split()[2].split("#")[0], 16)
        if (can_id & 0x03FFFF00) == 0x00FEF100 and after_s <= stamp < after_s + for_s:
            continue
        out.append(line)
    dst.write_text("\n".join(out) + "\n")


@pytest.mark.parametrize("name", [".mcap", "damaged", "j-turn", "damaged, kf", "no CCVS1, kf"])
def test_the_compiled_chain_gives_what_the_service_objects_give(
    name: str, drive: dict, vehicle: Vehicle, tmp_path: Path
) -> None:
    """analyze's compiled chain against the live service's Python objects: every summary
    figure and every per-cycle column the same, on a clean drive, on one with bus
    trouble, through a lift-off with every warning level, and with the road-state Kalman
    filter (its wheelbase preview reads the speed, none while CCVS1 is stale)."""
    if name.startswith("damaged"):
        path = tmp_path / "damaged.log"
        _damaged_candump(drive[".log"], path)
    elif name.startswith("no CCVS1"):  # the preview must stop in both chains
        path = tmp_path / "no-ccvs1.log"
        _without_ccvs1(drive[".log"], path, 6.0, 1.5)
    elif name == "j-turn":
        path = tmp_path / "j.mcap"
        write_drive(get_scenario("j-turn").build(2, 8.0), vehicle, path)
    else:
        path = drive[name]
    estimator = "kf" if name.endswith("kf") else "smo"
    fast = analyze_drive(path, vehicle=vehicle, estimator=estimator)
    slow = analyze_drive(path, vehicle=vehicle, estimator=estimator, compiled=False)
    assert set(fast.summary["chain_us_per_cycle"]) == {"parse", "pipeline"}
    assert set(slow.summary["chain_us_per_cycle"]) == {"estimator", "decision"}
    _same(fast.summary, slow.summary, name)
    for f in dataclasses.fields(fast.series):
        a, b = getattr(fast.series, f.name), getattr(slow.series, f.name)
        if a is None or b is None:
            assert a is None and b is None, f.name
        else:
            np.testing.assert_array_equal(a, b, err_msg=f.name)
    s = fast.summary
    if name.startswith("damaged"):
        assert s["bad_frames"] > 0
    if name == "j-turn":
        assert s["max_level"] == 3


def test_the_truth_cursor_keeps_only_what_later_cycles_can_use() -> None:
    """Streaming: the truth held stays about one block long, whatever the drive's length
    (it once kept every sample: an hour's analysis grew by 40 MB)."""
    from service.analysis.accuracy import TruthCursor

    t = np.arange(0.0, 600.0, 0.01)
    blocks = (
        {"t": t[a : a + 1000], "fn": np.ones((1000, 6)) * a, "lifted": np.zeros((1000, 6), bool)}
        for a in range(0, t.size, 1000)
    )
    cursor = TruthCursor(blocks)
    opened = t + 0.003
    held = []
    for a in range(0, opened.size, 4096):
        fn, _ = cursor.at(opened[a : a + 4096])
        np.testing.assert_array_equal(fn[:, 0], (np.arange(a, a + fn.shape[0]) // 1000) * 1000)
        held.append(cursor._t.size)
    assert max(held) <= 4096 + 2 * 1000


def test_the_truth_cursor_warns_when_time_goes_back_past_what_it_kept(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from service.analysis.accuracy import TruthCursor

    t = np.arange(0.0, 200.0, 0.01)
    blocks = (
        {"t": t[a : a + 1000], "fn": np.ones((1000, 6)), "lifted": np.zeros((1000, 6), bool)}
        for a in range(0, t.size, 1000)
    )
    cursor = TruthCursor(blocks)
    cursor.at(np.arange(100.0, 140.0, 0.01))
    with caplog.at_level(logging.WARNING):
        fn, _ = cursor.at(np.arange(10.0, 20.0, 0.01))  # the clock stepped back 130 s
    assert np.isnan(fn).all()  # not scored, and said so
    assert "frame time went back" in caplog.text


def test_a_live_simulator_log_is_read_from_the_frames_it_sent(drive: dict, tmp_path: Path) -> None:
    """`sim --live` records the service's output frames it received on /can/rx: in a log
    with /truth the sensor frames it sent (/can/tx) are the inputs."""
    path = tmp_path / "live-sim.mcap"
    with DriveLogReader(drive[".mcap"]) as r:
        messages = list(r.messages(["/truth", "/can/tx"]))
    with DriveLogWriter(path) as w:
        for topic, ns, m in messages:
            w.write(topic, ns, m)
        w.write(
            "/can/rx",
            1,
            {
                "timestamp": 0.0,
                "id": 0x18EEFF2A,
                "is_extended": True,
                "is_error": False,
                "dlc": 8,
                "data": "AAAAAAAAAAA=",
            },
        )
    source = FrameSource(path)
    assert source.has_truth and source.topic == "/can/tx"


def test_truth_on_another_clock_gives_no_accuracy_block(
    drive: dict, vehicle: Vehicle, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A `sim --live` log stamps its frames with bus time and its /truth with simulation
    time: nothing pairs, so no accuracy block (and a warning), never figures against a
    stale sample."""
    path = tmp_path / "other-clock.mcap"
    with DriveLogReader(drive[".mcap"]) as r:
        messages = list(r.messages(["/truth", "/can/tx"]))
    with DriveLogWriter(path) as w:
        for topic, ns, m in messages:
            if topic == "/can/tx":
                m = {**m, "timestamp": m["timestamp"] + 1.8e9}
            w.write(topic, ns, m)
    with caplog.at_level(logging.WARNING):
        s = analyze_drive(path, vehicle=vehicle).summary
    assert s["accuracy"] is None and s["cycles"] > 1000
    assert "another clock" in caplog.text
    assert (
        analyze_drive(drive[".mcap"], vehicle=vehicle).summary["accuracy"]["scored_cycles"] > 1000
    )


@pytest.mark.parametrize("compiled", [True, False])
def test_a_shuffled_log_has_the_duration_of_its_frames(
    drive: dict, tmp_path: Path, vehicle: Vehicle, compiled: bool
) -> None:
    """Issue 18 item 13: the lines of a candump in random order (a careless merge or
    sort) gave ``duration_s`` −12 (the last cycle's time minus the first frame's); the
    duration is the span of the finite frame times, and the frames stamped earlier
    than one before them are counted."""
    lines = drive[".log"].read_text().splitlines(keepends=True)
    np.random.default_rng(18).shuffle(lines)
    shuffled = tmp_path / "shuffled.log"
    shuffled.write_text("".join(lines))
    stamps = [m.timestamp for m in can.LogReader(drive[".log"])]
    got = analyze_drive(shuffled, vehicle=vehicle, compiled=compiled).summary
    assert got["duration_s"] == pytest.approx(max(stamps) - min(stamps), abs=1e-6)
    assert got["frames_out_of_order"] > len(stamps) // 4
    ordered = analyze_drive(drive[".log"], vehicle=vehicle, compiled=compiled).summary
    assert ordered["duration_s"] == pytest.approx(max(stamps) - min(stamps), abs=1e-6)
    assert ordered["frames_out_of_order"] == 0
