"""Sensor frames from the simulator: ``rollover sim --out/--candump`` as real subprocesses.

The frames in the MCAP decode (with the project's FrameParser) to the sensor
values, E2E counters run 0..14 and wrap, ``/can/tx`` and the candump log hold
the same frames, ``cantools decode`` (the CLI) prints what the codec decodes,
frames come at their cycle time, and noiseless sensors drop nothing.
"""

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from service.can import FrameEncoder, FrameParser, load_database
from service.drivelog import DriveLogReader
from service.drivelog.topics import record_to_frame
from service.errors import EncodeError
from service.vehicle.params import load_vehicle
from sim.frames import INPUT_MESSAGES, SensorFrameEncoder
from sim.offline import simulate_scenario, write_drive
from sim.scenarios import get_scenario
from sim.sensors import MessageSamples, SensorModel, SensorSpec, dbc_resolution

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "rollover.dbc"
ROLLOVER = [sys.executable, "-m", "service.cli"]
SCENARIO, SEED, DURATION = "straight-iso-c", 7, 20.0
LATENCY_S = SensorSpec().latency_s
CANDUMP_LINE = re.compile(r"^\(\d+\.\d{6}\) vcan0 [0-9A-F]{8}#[0-9A-F]{16} T$")


def rollover(*args: object, check: bool = True) -> subprocess.CompletedProcess[str]:
    r = subprocess.run([*ROLLOVER, *map(str, args)], capture_output=True, text=True, timeout=300)
    if check:
        assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def db():
    return load_database(DBC)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """One run with default (noisy) sensors, written to both an MCAP and a candump log."""
    d = tmp_path_factory.mktemp("noisy")
    out, dump = d / "drive.mcap", d / "drive.log"
    rollover(
        "sim",
        "--scenario",
        SCENARIO,
        "--duration",
        DURATION,
        "--seed",
        SEED,
        "--out",
        out,
        "--candump",
        dump,
        "--json",
    )
    return out, dump


@pytest.fixture(scope="module")
def noiseless(tmp_path_factory):
    d = tmp_path_factory.mktemp("noiseless")
    out = d / "drive.mcap"
    rollover(
        "sim", "--scenario", SCENARIO, "--duration", 10, "--seed", SEED, "--out", out, "--noiseless"
    )
    return out


def read_tx(path: Path):
    """The /can/tx frames and their log times [ns] of an MCAP, in file order."""
    with DriveLogReader(path) as r:
        pairs = [(t, record_to_frame(m)) for _, t, m in r.messages(["/can/tx"])]
    return [f for _, f in pairs], [t for t, _ in pairs]


def decode_all(db, frames):
    """Feed the live parser every frame; message -> (times [s], {signal: values}), parser."""
    parser = FrameParser(db, db.received_by("RolloverSvc"))
    out: dict[str, tuple[list[float], dict[str, list[float]]]] = {}
    for f in frames:
        name = parser.update(f.timestamp_s, f.arbitration_id, f.data, f.is_extended)
        assert name is not None, f"frame {f} was dropped"
        ts, vals = out.setdefault(name, ([], {}))
        ts.append(f.timestamp_s)
        for sig, v in parser.values[name].items():
            vals.setdefault(sig, []).append(v)
    return out, parser


def sensor_samples(seed: int, duration: float, resolution):
    """The sensor samples of the same run, made in this process by the same code path.

    resolution: the quantisation map (``{}``: the sensors' values before quantisation).
    """
    nominal = load_vehicle()
    run = get_scenario(SCENARIO).build(seed, duration)
    model = SensorModel(
        nominal, run.actual_vehicle(nominal), run.manoeuvre, SensorSpec(), resolution, run.seed
    )
    chunks: list[dict[str, MessageSamples]] = []
    simulate_scenario(run, nominal, [lambda c: chunks.append(model.sample(c))])
    return {
        m: MessageSamples(
            np.concatenate([c[m].t for c in chunks]),
            {s: np.concatenate([c[m].values[s] for c in chunks]) for s in chunks[0][m].values},
        )
        for m in chunks[0]
    }


def test_dbc_resolution_covers_every_input_signal(db):
    res = dbc_resolution(db)
    for m in INPUT_MESSAGES:
        for s in db.dbc.get_message_by_name(m).signals:
            if s.name in ("Crc", "Counter"):
                assert (m, s.name) not in res
            else:
                assert res[(m, s.name)] == (s.scale, s.offset)
    assert res[("BodyMotion", "RollAngle")] == (0.001, -32.768)
    assert res[("CCVS1", "WheelBasedVehicleSpeed")] == (1 / 256, 0.0)


def test_mcap_frames_decode_to_the_sensor_values(db, noisy):
    frames, _ = read_tx(noisy[0])
    decoded, parser = decode_all(db, frames)
    stats = parser.stats
    assert stats.frames == len(frames) == stats.decoded
    assert (stats.crc_errors, stats.counter_errors, stats.wrong_dlc, stats.unknown_id) == (0,) * 4
    assert set(decoded) == set(INPUT_MESSAGES)
    exact = sensor_samples(SEED, DURATION, {})  # same noise draws, not quantised
    quantised = sensor_samples(SEED, DURATION, dbc_resolution(db))
    for m, (ts, vals) in decoded.items():
        ms = exact[m]
        np.testing.assert_array_equal(np.array(ts), ms.t)  # bit-exact send times
        for sig, x in ms.values.items():
            half = db.message(m).signal(sig).scale / 2
            got = np.array(vals[sig])
            assert np.all(np.isfinite(got)), f"{m}.{sig} decoded as missing"
            err = np.abs(got - x)
            assert err.max() <= half * (1 + 1e-9), f"{m}.{sig}"
            if np.ptp(x) > 10 * half:  # a varying signal: rounding errors fill ±half a step
                assert err.max() > 0.9 * half, f"{m}.{sig}"
            # the sensors' own quantisation to the DBC resolution is what the frames carry
            np.testing.assert_allclose(
                got, quantised[m].values[sig], rtol=0, atol=1e-6 * half, err_msg=f"{m}.{sig}"
            )
        # signals the sensors do not produce go out as "not available"
        for sig in set(vals) - set(ms.values):
            assert np.all(np.isnan(vals[sig])), f"{m}.{sig}"


def test_e2e_counters_run_0_to_14_and_wrap(db, noisy):
    frames, _ = read_tx(noisy[0])
    for m in INPUT_MESSAGES:
        layout = db.message(m)
        counters = np.array(
            [f.data[1] & 0x0F for f in frames if f.arbitration_id == layout.frame_id]
        )
        if layout.e2e is None:
            continue
        assert len(counters) > 1000
        np.testing.assert_array_equal(counters, np.arange(len(counters)) % 15)
        wraps = np.flatnonzero(counters[:-1] == 14)
        assert len(wraps) > 50 and np.all(counters[wraps + 1] == 0)


def test_truth_and_frames_interleaved_by_log_time(noisy):
    with DriveLogReader(noisy[0]) as r:
        msgs = list(r.messages())
        assert r.metadata()["sensors"]["dropout_prob"] == "0.001"
    times = np.array([t for _, t, _ in msgs])
    assert np.all(np.diff(times) >= 0), "messages not in log-time order"
    topics = [topic for topic, _, _ in msgs]
    assert topics.count("/truth") == round(DURATION * 100)
    for topic, t, m in msgs:
        if topic == "/can/tx":
            assert t == round(m["timestamp"] * 1e9)
            assert m["is_extended"] and not m["is_error"] and m["dlc"] == 8
    # frames are sent latency_s (5 ms) after the sample they carry: truth comes first
    assert topics[0] == "/truth" and topics[1] == "/can/tx"


def test_candump_log_holds_the_can_tx_frames(noisy):
    frames, _ = read_tx(noisy[0])
    lines = noisy[1].read_text().splitlines()
    assert all(CANDUMP_LINE.match(line) for line in lines), lines[:3]
    with can.io.CanutilsLogReader(noisy[1]) as reader:
        logged = list(reader)
    assert len(logged) == len(frames)
    for f, msg in zip(frames, logged, strict=True):
        assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) == (
            f.arbitration_id,
            f.is_extended,
            f.data,
        )
        assert msg.timestamp == pytest.approx(f.timestamp_s, abs=5e-7)  # µs in the text


def _cantools_value(token: str, choices: dict[int, str]) -> int | float:
    """A number of ``cantools decode`` output, or the raw value of a choice name."""
    try:
        return float(token)
    except ValueError:
        by_name = {v: k for k, v in choices.items()}
        return by_name[token]


def test_cantools_decode_cli_prints_what_the_codec_decodes(db, noisy):
    """``python -m cantools decode`` on the candump log agrees with the FrameParser."""
    env = {**os.environ, "PYTHONIOENCODING": "utf-8"}
    r = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC)],
        stdin=noisy[1].open("rb"),
        capture_output=True,
        timeout=300,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    out = r.stdout.decode("utf-8").splitlines()
    with can.io.CanutilsLogReader(noisy[1]) as reader:
        logged = list(reader)
    assert len(out) == len(logged)
    parser = FrameParser(db, db.received_by("RolloverSvc"))
    seen: set[str] = set()
    for line, msg in zip(out, logged, strict=True):
        head, sep, body = line.partition(" :: ")
        assert sep, f"cantools did not decode: {line}"
        assert head.split()[2] == f"{msg.arbitration_id:08X}#{bytes(msg.data).hex().upper()}"
        match = re.fullmatch(r"(\w+)\((.*)\)", body)
        assert match, line
        name = parser.update_message(msg)
        assert name == match[1]
        seen.add(name)
        layout = db.message(name)
        printed = dict(item.split(": ", 1) for item in match[2].split(", "))
        if layout.e2e is not None:
            assert int(printed.pop("Crc")) == msg.data[0]
            assert int(printed.pop("Counter")) == msg.data[1] & 0x0F
        assert set(printed) == set(layout.signal_names)
        for sig, text in printed.items():
            s = layout.signal(sig)
            token = text.split(" ")[0]
            ours = parser.values[name][sig]
            theirs = _cantools_value(token, dict(s.choices))
            if math.isnan(ours):  # the codec's missing value is the raw "not available"
                raw = (
                    theirs if token in s.choices.values() else round((theirs - s.offset) / s.scale)
                )
                assert raw == s.raw_sna, f"{line}: {sig}"
            else:
                assert theirs == pytest.approx(ours, rel=1e-12, abs=1e-12), f"{line}: {sig}"
                assert text.endswith(f" {s.unit}") or not s.unit
    assert seen == set(INPUT_MESSAGES)


def test_frames_come_at_the_cycle_time_apart_from_dropouts(db, noisy):
    frames, _ = read_tx(noisy[0])
    dropped = 0
    for m in INPUT_MESSAGES:
        layout = db.message(m)
        cycle = layout.cycle_time_s
        assert cycle == (0.1 if m == "CCVS1" else 0.01)
        t = np.array([f.timestamp_s for f in frames if f.arbitration_id == layout.frame_id])
        steps = np.diff(t) / cycle
        k = np.round(steps)
        np.testing.assert_allclose(steps, k, atol=1e-6, err_msg=m)
        assert k.min() == 1
        expected = round(DURATION / cycle)
        first, last = LATENCY_S, LATENCY_S + DURATION - cycle  # send times of the grid's ends
        lost = int((k - 1).sum()) + round((t[0] - first) / cycle) + round((last - t[-1]) / cycle)
        assert len(t) + lost == expected, m
        dropped += lost
    assert 0 < dropped < 40  # 0.1 % of about 8 200 frames (and rarely none at all)


def test_noiseless_sensors_drop_nothing_and_send_the_truth(db, noiseless):
    frames, _ = read_tx(noiseless)
    with DriveLogReader(noiseless) as r:
        q = np.array([m["q"] for _, _, m in r.messages(["/truth"])])
    decoded, parser = decode_all(db, frames)
    assert parser.stats.crc_errors == parser.stats.counter_errors == 0
    for m in INPUT_MESSAGES:
        cycle = db.message(m).cycle_time_s
        t = np.array(decoded[m][0])
        assert len(t) == round(10 / cycle), m
        np.testing.assert_allclose(np.diff(t), cycle, atol=1e-9, err_msg=m)
        assert t[0] == 0.0  # no latency
    body = decoded["BodyMotion"][1]
    np.testing.assert_allclose(body["RollAngle"], np.degrees(q[:, 7]), atol=0.0005 + 1e-9)
    np.testing.assert_allclose(body["Heave"], 1000 * q[:, 6], atol=0.05 + 1e-9)
    levels = decoded["SuspensionLevelTractor"][1]
    np.testing.assert_allclose(levels["LevelFrontLeft"], 1000 * q[:, 0], atol=0.025 + 1e-9)
    trailer = decoded["SuspensionLevelTrailer"][1]
    np.testing.assert_allclose(trailer["LevelTrailerRight"], 1000 * q[:, 5], atol=0.025 + 1e-9)


def test_candump_alone_and_usage_errors(tmp_path):
    dump = tmp_path / "only.log"
    rollover("sim", "--scenario", "pothole", "--duration", 1, "--candump", dump)
    assert not list(tmp_path.glob("*.mcap"))
    n = len(dump.read_text().splitlines())
    assert 400 <= n <= 4 * 100 + 10  # 1 s of the five messages, less rare dropouts
    r = rollover("sim", "--scenario", "pothole", "--duration", 1, check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--candump" in r.stderr


def test_encoder_not_available_saturation_and_running_counters(db):
    enc = SensorFrameEncoder(db)
    t = np.array([0.0, 0.01, 0.02])
    body = MessageSamples(
        t,
        {
            "RollAngle": np.array([1.5, np.nan, 99.0]),
            "RollRate": np.zeros(3),
            "Heave": np.zeros(3),
            "VerticalAccel": np.array([-50.0, 0.0, 0.0]),
        },
    )
    speed = MessageSamples(t[:1], {"WheelBasedVehicleSpeed": np.array([-0.2])})
    frames = enc.encode({"BodyMotion": body, "CCVS1": speed})
    assert [f.arbitration_id for f in frames] == [0x0CFF122F, 0x18FEF100, 0x0CFF122F, 0x0CFF122F]
    assert [f.timestamp_s for f in frames] == [0.0, 0.0, 0.01, 0.02]
    decoded, _ = decode_all(db, frames)
    roll = decoded["BodyMotion"][1]["RollAngle"]
    assert roll[0] == pytest.approx(1.5) and math.isnan(roll[1])
    assert roll[2] == pytest.approx(32.765)  # saturated at the largest valid value
    assert decoded["BodyMotion"][1]["VerticalAccel"][0] == pytest.approx(-12.8)
    assert decoded["CCVS1"][1]["WheelBasedVehicleSpeed"] == [0.0]
    raw = int.from_bytes(frames[2].data, "little")
    assert (raw >> 12) & 0xFFFF == 0xFFFF  # NaN went out as "not available"
    assert enc.saturated == {
        ("BodyMotion", "RollAngle"): 1,
        ("BodyMotion", "VerticalAccel"): 1,
        ("CCVS1", "WheelBasedVehicleSpeed"): 1,
    }
    more = enc.encode({"BodyMotion": MessageSamples(t[:1] + 0.03, {})})
    assert more[0].data[1] & 0x0F == 3  # counters run on across chunks
    assert enc.frames_sent == {**dict.fromkeys(INPUT_MESSAGES, 0), "BodyMotion": 4, "CCVS1": 1}
    with pytest.raises(EncodeError, match="RolloverWarning"):
        enc.encode({"RolloverWarning": body})
    with pytest.raises(EncodeError, match="Bogus"):
        enc.encode({"CCVS1": MessageSamples(t[:1], {"Bogus": np.zeros(1)})})


def test_frames_held_back_past_the_chunk_end_keep_log_time_order(tmp_path):
    """A latency of 3.5 samples carries frames into the next chunk; all stay in order."""
    run = get_scenario("lane-change").build(2, 12.0)
    spec = SensorSpec(latency_s=0.035, dropout_prob=0.0)
    summary = write_drive(run, load_vehicle(), tmp_path / "late.mcap", sensors=spec)
    with DriveLogReader(tmp_path / "late.mcap") as r:
        msgs = list(r.messages())
    times = [t for _, t, _ in msgs]
    assert times == sorted(times)
    frames = [m for topic, _, m in msgs if topic == "/can/tx"]
    assert len(frames) == summary.frames == 4 * 1200 + 120
    assert frames[-1]["timestamp"] == pytest.approx(11.99 + 0.035)
    assert summary.frames_by_message["CCVS1"] == 120 and summary.saturated == {}


def reference_frames(enc: FrameEncoder, chunk: dict[str, MessageSamples]) -> list[tuple]:
    """One chunk's frames one at a time through FrameEncoder.encode, sorted by (time, ID)."""
    keyed = []
    for name, ms in chunk.items():
        layout = enc.database.message(name)
        limits = {
            s.name: (s.raw_min * s.scale + s.offset, s.raw_max * s.scale + s.offset)
            for s in layout.signals
        }
        for i, t in enumerate(ms.t.tolist()):
            values = {
                sig: float(np.clip(x[i], *limits[sig])) if not np.isnan(x[i]) else None
                for sig, x in ms.values.items()
            }
            data = enc.encode(name, values, fill_missing=True)
            keyed.append((t, enc.arbitration_id(name), i, data))
    keyed.sort()
    return [(t, can_id, True, False, data) for t, can_id, _, data in keyed]


def test_batch_frames_are_the_frames_of_the_single_frame_encoder(db):
    """Real sensor samples, chunk after chunk (counters across chunks), a value pushed out
    of range (saturated) and dropped samples (NaN): bit-exact, same order."""
    nominal = load_vehicle()
    run = get_scenario("lane-change").build(3, 25.0)
    model = SensorModel(
        nominal, run.actual_vehicle(nominal), run.manoeuvre, SensorSpec(), dbc_resolution(db), 3
    )
    chunks: list[dict[str, MessageSamples]] = []
    simulate_scenario(run, nominal, [lambda c: chunks.append(model.sample(c))], chunk_s=4.0)
    assert len(chunks) > 5
    roll = chunks[1]["BodyMotion"].values["RollAngle"]
    roll[::7] = np.nan
    roll[3] = 99.0
    batch, ref = SensorFrameEncoder(db), FrameEncoder(db)
    for chunk in chunks:
        columns = batch.encode_batch(chunk)
        assert columns.frames() == reference_frames(ref, chunk)
        assert np.all(np.diff(columns.timestamps_s) >= 0)
    assert batch.saturated == {("BodyMotion", "RollAngle"): 1}
    assert batch.encoder.next_counter("BodyMotion") == ref.next_counter("BodyMotion") != 0
