"""The codec (service.can): encode, live parse, batch decode, against cantools.

cantools decodes and encodes the same bytes as the reference; the live and
batch paths must agree frame by frame, faults included.
"""

from __future__ import annotations

import logging
import math
import random

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.can import (
    FrameEncoder,
    FrameParser,
    MessageLayout,
    SignalLayout,
    j1939,
    load_database,
)
from service.can import e2e as p01
from service.errors import ConfigError, DecodeError, EncodeError
from sim.can_batch import BatchDecoder
from sim.can_bench import bench_decode, make_recording, sample_values

DB = load_database()
NAMES = DB.names
INPUTS = DB.received_by("RolloverSvc")
ENCODER = FrameEncoder(DB)


def phys(s: SignalLayout, raw: int) -> float:
    return raw * s.scale + s.offset


def raw_strategy(s: SignalLayout) -> st.SearchStrategy[int | None]:
    """A valid raw value over the signal's whole range, or None (not available)."""
    valid = st.one_of(st.integers(s.raw_min, s.raw_max), st.sampled_from([s.raw_min, s.raw_max]))
    return st.one_of(valid, st.none()) if s.raw_sna is not None else valid


def message_raws(layout: MessageLayout) -> st.SearchStrategy[dict[str, int | None]]:
    return st.fixed_dictionaries({s.name: raw_strategy(s) for s in layout.signals})


def field(data: bytes, s: SignalLayout) -> int:
    return (int.from_bytes(data, "little") >> s.start) & s.mask


def fresh_parser(**kwargs) -> FrameParser:
    return FrameParser(DB, **kwargs)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_round_trip_over_full_ranges_and_cantools_agreement(name, data):
    layout = DB.message(name)
    raws = data.draw(message_raws(layout))
    values = {k: (None if r is None else phys(layout.signal(k), r)) for k, r in raws.items()}
    frame = ENCODER.encode(name, values)
    assert len(frame) == layout.length == 8
    bits = {s.name: field(frame, s) for s in layout.signals}
    for s in layout.signals:
        assert bits[s.name] == (s.raw_sna if raws[s.name] is None else raws[s.name]), s.name
    # unused bits are ones (J1939)
    assert int.from_bytes(frame, "little") | layout.used_mask == (1 << 64) - 1

    parser = fresh_parser()
    assert parser.update(1.0, layout.frame_id, frame) == name
    decoded = parser.values[name]
    reference = DB.dbc.get_message_by_name(name).decode(frame, decode_choices=False)
    for s in layout.signals:
        if raws[s.name] is None:
            assert math.isnan(decoded[s.name]), s.name
        else:
            assert decoded[s.name] == values[s.name] == reference[s.name], s.name

    batch = BatchDecoder(DB).decode(name, [frame], [1.0])
    assert batch.ok.tolist() == [True]
    for s in layout.signals:
        assert np.array_equal(batch.values[s.name], [decoded[s.name]], equal_nan=True), s.name

    # bit-exact against cantools' encoder (raw values, unused bits padded with ones)
    raw_in = dict(bits)
    if layout.e2e:
        raw_in["Crc"], raw_in["Counter"] = frame[0], frame[1] & 0x0F
        assert p01.p01_crc_ok(frame, layout.e2e.data_id)
    ref_frame = DB.dbc.get_message_by_name(name).encode(
        raw_in, scaling=False, padding=True, strict=False
    )
    assert ref_frame == frame


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_physical_values_round_trip_within_half_a_step(name, data):
    layout = DB.message(name)
    values = {
        s.name: data.draw(st.floats(s.minimum, s.maximum, allow_nan=False), label=s.name)
        for s in layout.signals
    }
    frame = FrameEncoder(DB).encode(name, values)
    parser = fresh_parser(messages=[name])
    assert parser.update(0.0, layout.frame_id, frame) == name
    reference = DB.dbc.get_message_by_name(name).decode(frame, decode_choices=False)
    for s in layout.signals:
        got = parser.values[name][s.name]
        # off-grid DBC limits (31.374 rad at 1/1024 rad) clamp to the last raw step
        expected = min(max(values[s.name], phys(s, s.raw_min)), phys(s, s.raw_max))
        assert abs(got - expected) <= s.scale / 2 * (1 + 1e-9) + 1e-12, s.name
        assert s.minimum - 1e-9 <= got <= s.maximum + 1e-9, s.name
        assert got == reference[s.name], s.name


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=100, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8))
def test_random_payloads_decode_like_cantools_or_missing(name, payload):
    layout = DB.message(name)
    frame = bytearray(payload)
    if layout.e2e:
        frame[1] = (frame[1] & 0xF0) | (frame[1] & 0x0F) % 15
        frame[0] = p01.p01_crc(frame, layout.e2e.data_id)
    parser = fresh_parser(messages=[name])
    assert parser.update(0.0, layout.frame_id, bytes(frame)) == name
    reference = DB.dbc.get_message_by_name(name).decode(bytes(frame), decode_choices=False)
    for s in layout.signals:
        raw = field(bytes(frame), s)
        got = parser.values[name][s.name]
        if s.raw_min <= raw <= s.raw_max:
            assert got == reference[s.name], s.name
        else:
            assert math.isnan(got), s.name


def test_not_available_and_error_raw_values_decode_as_missing():
    checked = 0
    for layout in DB.messages:
        for s in layout.signals:
            for raw in (s.raw_sna, s.raw_err):
                if raw is None:
                    continue
                values = {o.name: phys(o, o.raw_min) for o in layout.signals}
                frame = bytearray(FrameEncoder(DB).encode(layout.name, values))
                word = int.from_bytes(frame, "little") & ~(s.mask << s.start) | raw << s.start
                frame = bytearray(word.to_bytes(8, "little"))
                if layout.e2e:
                    frame[0] = p01.p01_crc(frame, layout.e2e.data_id)
                parser = fresh_parser(messages=[layout.name])
                assert parser.update(0.0, layout.frame_id, bytes(frame)) == layout.name
                got = parser.values[layout.name]
                assert math.isnan(got[s.name]), (layout.name, s.name, raw)
                others = [o for o in layout.signals if o is not s]
                assert all(got[o.name] == phys(o, o.raw_min) for o in others)
                batch = BatchDecoder(DB).decode(layout.name, [bytes(frame)], [0.0])
                assert math.isnan(batch.values[s.name][0])
                checked += 1
    assert checked > 40


def test_encoder_sends_none_as_not_available_and_checks_ranges():
    enc = FrameEncoder(DB)
    body = {"RollAngle": 1.5, "RollRate": -2.0, "Heave": 3.0, "VerticalAccel": None}
    frame = enc.encode("BodyMotion", body)
    va = DB.message("BodyMotion").signal("VerticalAccel")
    assert field(frame, va) == 0xFF == va.raw_sna
    with pytest.raises(EncodeError, match="RollAngle"):
        enc.encode("BodyMotion", {**body, "RollAngle": 33.0})
    with pytest.raises(EncodeError, match="Heave"):
        enc.encode("BodyMotion", {**body, "Heave": -205.0})
    with pytest.raises(EncodeError, match="RollRate"):
        enc.encode("BodyMotion", {**body, "RollRate": math.inf})
    with pytest.raises(EncodeError, match="Heave is missing"):
        enc.encode("BodyMotion", {k: v for k, v in body.items() if k != "Heave"})
    with pytest.raises(EncodeError, match="Pitch"):
        enc.encode("BodyMotion", {**body, "Pitch": 0.0})
    with pytest.raises(EncodeError, match="Counter"):
        enc.encode("BodyMotion", {**body, "Counter": 3})
    with pytest.raises(EncodeError, match="WarningLevel"):
        enc.encode("RolloverWarning", {"WarningLevel": None}, fill_missing=True)
    with pytest.raises(EncodeError, match="no message"):
        enc.encode("Nope", {})
    with pytest.raises(EncodeError, match="counter 15"):
        enc.encode("BodyMotion", body, counter=15)
    # the maximum itself is accepted even where it is not on the raw grid
    swa = DB.message("VDC2").signal("SteerWheelAngle")
    raw = field(enc.encode("VDC2", {"SteerWheelAngle": 31.374}, fill_missing=True), swa)
    assert raw == swa.raw_max and phys(swa, raw) <= 31.374


def test_encoder_running_counter_and_override():
    enc = FrameEncoder(DB)
    values = sample_values("BodyMotion", 0.0)
    counters = [enc.encode("BodyMotion", values)[1] & 0x0F for _ in range(32)]
    assert counters[:16] == [*range(15), 0]
    assert counters[16:] == [*range(1, 15), 0, 1]
    assert enc.next_counter("BodyMotion") == 2
    frame = enc.encode("BodyMotion", values, counter=9)
    assert frame[1] & 0x0F == 9 and p01.p01_crc_ok(frame, 0xFF12)
    assert enc.next_counter("BodyMotion") == 2  # the override does not advance it
    assert enc.next_counter("SuspensionLevelTractor") == 0  # one counter per message
    enc.reset()
    assert enc.next_counter("BodyMotion") == 0


def test_dm1_frame_with_a_manufacturer_spn():
    enc = FrameEncoder(DB)
    low, high = j1939.split_spn(520194)  # E2E failure
    frame = enc.encode(
        "DM1",
        {
            "AmberWarningLampStatus": 1,
            "SpnLow": low,
            "SpnHigh": high,
            "Fmi": 19,
            "OccurrenceCount": 1,
            "SpnConversionMethod": 0,
        },
        fill_missing=True,
    )
    assert frame[6:] == b"\xff\xff"  # unused bytes of the single-DTC form
    assert frame[2:4] == (520194 & 0xFFFF).to_bytes(2, "little")
    assert frame[4] == 19 | (520194 >> 16) << 5
    decoded = DB.dbc.get_message_by_name("DM1").decode(frame)
    assert str(decoded["SpnLow"]) == "E2eFailure"
    assert str(decoded["Fmi"]) == "ReceivedNetworkDataInError"
    parser = fresh_parser(messages=["DM1"])
    assert parser.update(0.0, enc.arbitration_id("DM1"), frame) == "DM1"
    v = parser.values["DM1"]
    assert (int(v["SpnHigh"]) << 16) | int(v["SpnLow"]) == 520194  # J1939-73: 19-bit SPN
    assert math.isnan(v["ProtectLampStatus"])  # sent as not available (raw 3)


# ---------------------------------------------------------------- health


def body(t: float) -> dict[str, float]:
    return sample_values("BodyMotion", t)


def feed_good(
    parser: FrameParser, enc: FrameEncoder, t0: float, n: int, name="BodyMotion", period=0.01
) -> float:
    layout = DB.message(name)
    t = t0
    for i in range(n):
        t = t0 + i * period
        assert parser.update(t, layout.frame_id, enc.encode(name, sample_values(name, t))) == name
    return t


def test_one_bad_crc_is_a_lost_frame_and_persistent_failures_invalidate():
    enc = FrameEncoder(DB)
    parser = fresh_parser(messages=["BodyMotion"])
    t = feed_good(parser, enc, 0.0, 3)
    h = parser.health["BodyMotion"]
    assert h.valid and parser.valid
    before = dict(parser.values["BodyMotion"])

    def corrupt(t: float) -> bytes:
        frame = bytearray(enc.encode("BodyMotion", {**body(t), "RollAngle": 9.0}))
        frame[3] ^= 0x10
        return bytes(frame)

    assert parser.update(t + 0.01, 0x0CFF122F, corrupt(t)) is None
    assert parser.values["BodyMotion"] == before
    assert parser.values["BodyMotion"]["RollAngle"] != 9.0
    assert h.crc_errors == parser.stats.crc_errors == 1
    assert h.valid and parser.valid  # one corrupted frame = one lost frame
    t = feed_good(parser, enc, t + 0.02, 3)
    assert h.valid and parser.values["BodyMotion"] != before
    # a third failure within the window of 10 makes the message invalid
    assert parser.update(t + 0.01, 0x0CFF122F, corrupt(t)) is None
    t = feed_good(parser, enc, t + 0.02, 1)
    assert h.valid
    assert parser.update(t + 0.01, 0x0CFF122F, corrupt(t)) is None
    assert not h.valid and not parser.valid and h.window.error_count == 3
    # valid again once at most one failure is left in the window (and 3 good frames came):
    # the failure 3 frames before the last leaves it 8 good frames later
    t = feed_good(parser, enc, t + 0.02, 7)
    assert not h.valid
    feed_good(parser, enc, t + 0.01, 1)
    assert h.valid and parser.valid and h.window.error_count == 1


def test_e2e_state_machine_window():
    sm = p01.E2EStateMachine(p01.E2EWindowConfig(window_size=4, max_error_valid=1))
    assert sm.state is p01.E2EState.NODATA
    assert [sm.ok(), sm.error(), sm.ok(), sm.ok()] == [False, False, False, True]
    assert sm.ok() and sm.error()  # 1 error in the last 4
    assert not sm.error()  # 2 errors in the last 4 > 1
    assert sm.state is p01.E2EState.INVALID
    assert not sm.ok() and not sm.ok()  # 2 errors still in the window
    assert sm.ok() and sm.error_count == 1 and sm.ok_count == 3
    sm.reset()
    assert sm.state is p01.E2EState.NODATA and not sm.valid
    with pytest.raises(ConfigError):
        p01.E2EWindowConfig(window_size=3, min_ok_init=4)
    with pytest.raises(ConfigError, match=r"key 'e2e.max_error_valid' must be in \[0, 9\]"):
        p01.E2EWindowConfig(max_error_valid=10)
    with pytest.raises(ConfigError, match=r"key 'e2e.window_size' must be an integer"):
        p01.E2EWindowConfig(window_size=2.0)
    assert p01.E2EWindowConfig(max_error_valid=0, max_error_init=0).max_error_valid == 0


def test_non_finite_and_backwards_timestamps():
    enc = FrameEncoder(DB)
    parser = fresh_parser(messages=["BodyMotion"])
    t = feed_good(parser, enc, 0.0, 5)
    h = parser.health["BodyMotion"]
    before = parser.values["BodyMotion"]
    for bad in (math.nan, math.inf, -math.inf):
        assert parser.update(bad, 0x0CFF122F, enc.encode("BodyMotion", body(t))) is None
    assert parser.values["BodyMotion"] is before and h.timestamp_s == t
    assert h.bad_timestamp == parser.stats.bad_timestamp == 3 == parser.stats.dropped
    assert not h.valid  # three failures in the window
    # the last good frame keeps its finite time: the message still times out
    assert parser.check_timeouts(t + 0.036) == ["BodyMotion"]
    with pytest.raises(DecodeError):
        parser.check_timeouts(math.nan)
    foreign = fresh_parser(messages=["BodyMotion"])
    assert foreign.update(math.nan, 0x18FEEE00, b"\x01" * 8) is None
    assert foreign.stats.unknown_id == 1 and foreign.stats.dropped == 0
    # backwards: counted, and otherwise judged like any frame (the counter still advances)
    back = fresh_parser(messages=["BodyMotion"])
    t = feed_good(back, enc, 1.0, 3)
    assert back.update(t - 0.5, 0x0CFF122F, enc.encode("BodyMotion", body(t))) == "BodyMotion"
    assert back.stats.time_backwards == 1 and back.health["BodyMotion"].timestamp_s == t - 0.5


def test_timeout_after_three_missed_cycles_and_recovery():
    enc = FrameEncoder(DB)
    parser = fresh_parser(messages=["BodyMotion", "CCVS1"])
    feed_good(parser, enc, -0.2, 3, name="CCVS1", period=0.1)  # last one at 0.0
    t = feed_good(parser, enc, 0.0, 10)
    h = parser.health["BodyMotion"]
    assert h.valid and not h.timed_out
    assert parser.check_timeouts(t + 0.034) == []  # 3.4 cycles: the 3rd may still be late
    assert h.valid
    assert parser.check_timeouts(t + 0.036) == ["BodyMotion"]
    assert h.timed_out and not h.valid and not parser.valid
    assert h.timeouts == parser.stats.timeouts == 1
    assert parser.check_timeouts(t + 0.05) == []  # counted once
    # the sender kept counting: the counter jump after the silence is no error
    enc.encode("BodyMotion", body(0.0))
    enc.encode("BodyMotion", body(0.0))
    t2 = feed_good(parser, enc, t + 0.2, 2)
    assert h.counter_errors == 0 and not h.valid and not h.timed_out
    feed_good(parser, enc, t2 + 0.01, 1)
    assert h.valid
    # CCVS1 at 100 ms is stale only after 350 ms
    assert "CCVS1" not in parser.check_timeouts(0.349)
    assert not parser.health["CCVS1"].timed_out
    assert "CCVS1" in parser.check_timeouts(0.351)


def test_timeouts_are_also_checked_inside_update():
    enc = FrameEncoder(DB)
    parser = fresh_parser(messages=["BodyMotion", "VDC2"])
    feed_good(parser, enc, 0.0, 5)
    feed_good(parser, enc, 0.0, 20, name="VDC2")  # BodyMotion stopped at 0.04 s
    assert parser.health["BodyMotion"].timed_out
    assert not parser.health["VDC2"].timed_out
    never = fresh_parser(messages=["BodyMotion"])
    assert never.check_timeouts(100.0) == [] and not never.valid  # never received


def test_unknown_id_wrong_dlc_and_source_address_matching():
    enc = FrameEncoder(DB)
    parser = fresh_parser(messages=INPUTS)
    frame = enc.encode("BodyMotion", body(0.0))
    assert parser.update(0.0, 0x18FEEE00, b"\x01" * 8) is None  # engine temperature
    assert parser.update(0.0, 0x123, frame, is_extended=False) is None
    assert parser.update(0.0, 0x0CFF1230, frame) is None  # BodyMotion from another SA
    assert parser.update(0.0, 0x0CFF202A, frame) is None  # PGN 0xFF20: not an input
    assert parser.stats.unknown_id == 4 and parser.stats.decoded == 0
    short = enc.encode("BodyMotion", body(0.01))[:7]
    assert parser.update(0.01, 0x0CFF122F, short) is None
    assert parser.stats.wrong_dlc == parser.health["BodyMotion"].wrong_dlc == 1
    assert all(math.isnan(v) for v in parser.values["BodyMotion"].values())
    # priority is not part of the match
    assert parser.update(0.02, 0x18FF122F, enc.encode("BodyMotion", body(0.02))) == "BodyMotion"
    assert parser.stats.dropped == 1 and parser.stats.frames == 6  # foreign frames: not dropped

    moved = fresh_parser(messages=["BodyMotion"], source_addresses={"BodyMotion": 0x30})
    wider = fresh_parser(messages=INPUTS)
    for bits in (1 << 29, 1 << 31, 1 << 40):  # BodyMotion's ID with a bit above the 29
        assert wider.update(0.0, bits | 0x0CFF122F, frame) is None
        assert wider.message_of(bits | 0x0CFF122F) is None
    assert wider.stats.unknown_id == 3 and wider.stats.decoded == 0
    assert wider.update(0.0, 0x0CFF122F, frame) == "BodyMotion"
    assert moved.update(0.0, 0x0CFF1230, frame) == "BodyMotion"
    assert moved.update(0.01, 0x0CFF122F, frame) is None
    anyone = fresh_parser(messages=["BodyMotion"], source_addresses={"BodyMotion": None})
    assert anyone.update(0.0, 0x0CFF1233, frame) == "BodyMotion"


def test_can_filters_pass_exactly_the_tracked_frames():
    parser = fresh_parser(messages=INPUTS, source_addresses={"VDC2": None})
    filters = parser.can_filters()

    def passes(can_id: int) -> bool:
        return any((can_id & f["can_mask"]) == (f["can_id"] & f["can_mask"]) for f in filters)

    for name in INPUTS:
        layout = DB.message(name)
        assert passes(layout.frame_id)
        assert passes(layout.arbitration_id(priority=7))
    assert passes(0x18F00977)  # VDC2 from any source address
    # the source address is checked in software, where another sender is counted
    assert passes(0x0CFF1230)
    assert parser.update(1.0, 0x0CFF1230, bytes(8)) is None
    h = parser.health["BodyMotion"]
    assert (h.other_sender, h.other_sender_sa, h.other_sender_s) == (1, 0x30, 1.0)
    assert parser.stats.unknown_id == 1 and h.frames == 0
    assert not passes(0x18FEEE00)
    assert not passes(0x0CFF202A)


def test_python_can_messages():
    enc = FrameEncoder(DB)
    parser = fresh_parser(messages=["CCVS1"])
    can_id, data = enc.encode_frame("CCVS1", {"WheelBasedVehicleSpeed": 80.0})
    msg = can.Message(timestamp=1.0, arbitration_id=can_id, data=data, is_extended_id=True)
    assert parser.update_message(msg) == "CCVS1"
    assert parser.values["CCVS1"]["WheelBasedVehicleSpeed"] == 80.0
    err = can.Message(timestamp=1.1, arbitration_id=can_id, is_error_frame=True)
    assert parser.update_message(err) is None and parser.stats.ignored == 1


def test_repeated_failures_are_logged_rate_limited(caplog):
    enc = FrameEncoder(DB)
    parser = fresh_parser(messages=["BodyMotion"])
    bad = bytearray(enc.encode("BodyMotion", body(0.0)))
    bad[0] ^= 0xFF
    with caplog.at_level(logging.WARNING, logger="service.can.parser"):
        for i in range(200):
            parser.update(i * 0.01, 0x0CFF122F, bytes(bad))
    crc_logs = [r for r in caplog.records if "CRC" in r.getMessage()]
    assert parser.stats.crc_errors == 200
    assert 1 <= len(crc_logs) <= 2


def test_valid_needs_every_tracked_message():
    enc = FrameEncoder(DB)
    parser = fresh_parser(messages=INPUTS)
    for name in INPUTS:
        assert not parser.valid
        feed_good(parser, enc, 0.0, 3, name=name)
    assert parser.valid


# ------------------------------------------------------------ batch == live


def faulty_recording(seed: int = 7) -> list[tuple[float, int, bytes]]:
    """Contract-rate input frames with every kind of fault mixed in."""
    rng = random.Random(seed)
    frames = make_recording(DB, 4000)
    enc = FrameEncoder(DB)
    out = []
    for t, can_id, data in frames:
        name = DB.match(can_id).name
        if name == "BodyMotion" and 10.0 <= t < 10.06:
            continue  # 60 ms of silence: timeout, counter restart
        u = rng.random()
        if u < 0.02 and DB.match(can_id).e2e:
            bad = bytearray(data)
            bad[rng.randrange(1, 8)] ^= 1 << rng.randrange(8)
            out.append((t, can_id, bytes(bad)))
        elif u < 0.03:
            out.append((t, can_id, data))
            out.append((t + 0.0005, can_id, data))  # repeat
        elif u < 0.04:
            out.append((t, can_id, data[: rng.randrange(0, 8)]))  # wrong DLC
        elif u < 0.05:
            values = {
                k: None if rng.random() < 0.5 else v for k, v in sample_values(name, t).items()
            }
            values = {
                k: v
                for k, v in values.items()
                if v is not None or DB.message(name).signal(k).raw_sna is not None
            }
            out.append(
                (t, can_id, enc.encode(name, values, fill_missing=True, counter=rng.randrange(15)))
            )
        elif u < 0.06:
            out.append((t, 0x18FEEE00, bytes(8)))  # unknown
            out.append((t, can_id, data))
        else:
            out.append((t, can_id, data))
    return out


def test_batch_equals_live_on_the_same_frames():
    frames = faulty_recording()
    parser = fresh_parser(messages=INPUTS)
    live: dict[str, list[dict[str, float]]] = {n: [] for n in INPUTS}
    live_ok: dict[str, list[bool]] = {n: [] for n in INPUTS}
    for t, can_id, data in frames:
        got = parser.update(t, can_id, data)
        layout = DB.match(can_id)
        if layout is None or layout.name not in live or (can_id & 0xFF) != layout.source_address:
            continue
        live[layout.name].append(dict(parser.values[layout.name]))
        live_ok[layout.name].append(got == layout.name)
    stats = parser.stats
    assert stats.crc_errors > 10 and stats.counter_errors > 10 and stats.wrong_dlc > 10
    assert stats.timeouts >= 1 and stats.unknown_id > 10

    n = len(frames)
    ts = np.array([f[0] for f in frames])
    ids = np.array([f[1] for f in frames], dtype=np.uint32)
    dlc = np.array([len(f[2]) for f in frames])
    payloads = np.full((n, 8), 0xFF, dtype=np.uint8)
    for i, (_, _, data) in enumerate(frames):
        payloads[i, : len(data)] = np.frombuffer(data, dtype=np.uint8)
    results = BatchDecoder(DB).decode_frames(ts, ids, payloads, dlc=dlc, messages=INPUTS)
    for name in INPUTS:
        result = results[name]
        assert len(result) == len(live[name])
        assert result.ok.tolist() == live_ok[name], name
        held = result.held()
        for s in DB.message(name).signal_names:
            expected = np.array([row[s] for row in live[name]])
            assert np.array_equal(held[s], expected, equal_nan=True), (name, s)
    assert sum(int(r.ok.sum()) for r in results.values()) == stats.decoded


def test_batch_accepts_uint64_payloads():
    frames = [ENCODER.encode("VDC2", sample_values("VDC2", 0.01 * i)) for i in range(50)]
    words = np.array([int.from_bytes(f, "little") for f in frames], dtype=np.uint64)
    a = BatchDecoder(DB).decode("VDC2", words)
    b = BatchDecoder(DB).decode("VDC2", frames)
    for k in a.values:
        assert np.array_equal(a.values[k], b.values[k], equal_nan=True)
    assert a.ok.all()


# ------------------------------------------------------------------- speed


def test_bench_reports_the_three_rates():
    """The bench decodes every frame (it raises otherwise) and its ratios are those of
    its rates; speed itself is measured by `rollover bench`, not asserted."""
    result = bench_decode(n_frames=2_000, repeat=1)
    assert result["n_frames"] == 2_000
    cantools_rate = result["cantools_decode_frames_per_s"]
    assert result["decode_vs_cantools"] == result["decode_frames_per_s"] / cantools_rate
    assert result["batch_vs_cantools"] == result["batch_decode_frames_per_s"] / cantools_rate


def test_batch_path_treats_ids_wider_than_29_bits_as_unknown():
    """The batch decoder matches as the live parser does: a bit above the 29 is no
    J1939 frame, however its low bits read."""
    enc = FrameEncoder(DB)
    frame = np.frombuffer(enc.encode("BodyMotion", body(0.0)), np.uint8)
    ids = [0x0CFF122F, (1 << 29) | 0x0CFF122F, (1 << 31) | 0x0CFF122F]
    result = BatchDecoder(DB).decode_frames(
        [0.0, 0.01, 0.02], ids, np.tile(frame, (3, 1)), messages=["BodyMotion"]
    )
    assert len(result["BodyMotion"].ok) == 1
