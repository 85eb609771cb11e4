"""The batch encoder (FrameEncoder.encode_many) against the frame-at-a-time one.

Two paths over the same compiled layouts: for the same values, options and
running counters, every row of ``encode_many`` must be the bytes ``encode``
gives, frame after frame, faults (range, "not available", counters) included.
"""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.can import FrameEncoder, MessageLayout, SignalLayout, load_database
from service.can.database import compile_database
from service.can.encoder import payload_bytes
from service.errors import EncodeError

DB = load_database(Path(__file__).resolve().parents[1] / "dbc" / "rollover.dbc")
NAMES = DB.names

# A second database with what the contract lacks: signed signals, a short DLC, a
# signal of odd length across bytes, no "not available" value, no unused bits.
SIGNED_DBC = """VERSION ""
BS_:
BU_: A B
BO_ 2566914048 Signed: 5 A
 SG_ Accel : 0|12@1- (0.01,0) [-20.47|20.47] "m/s2" B
 SG_ Temp : 12|9@1- (0.5,-10) [-138|117.5] "degC" B
 SG_ Mode : 21|3@1+ (1,0) [0|7] "" B
 SG_ Big : 24|16@1- (1,0) [-32768|32767] "" B
"""
SIGNED = compile_database(cantools.database.load_string(SIGNED_DBC, strict=True))


def value_strategy(s: SignalLayout) -> st.SearchStrategy[float]:
    """Any value the single-frame encoder takes: the whole DBC range, its ends, the
    edges of the 1e-6 LSB tolerance, raw steps and half steps, NaN when there is an SNA."""
    tol = 0.9e-6 * s.scale
    edges = [s.minimum, s.maximum, s.minimum - tol, s.maximum + tol, s.offset]
    steps = st.integers(s.raw_min, s.raw_max).map(lambda r: r * s.scale + s.offset)
    halves = st.integers(s.raw_min, s.raw_max - 1).map(lambda r: (r + 0.5) * s.scale + s.offset)
    values = st.one_of(
        st.floats(s.minimum, s.maximum, allow_nan=False), st.sampled_from(edges), steps, halves
    )
    return st.one_of(values, st.just(math.nan)) if s.raw_sna is not None else values


@st.composite
def frames_of(draw: st.DrawFn, layout: MessageLayout) -> tuple[int, dict[str, list[float]]]:
    """(n, signal → n values), some signals left out (sent as "not available")."""
    n = draw(st.integers(0, 12))
    out: dict[str, list[float]] = {}
    for s in layout.signals:
        if s.raw_sna is None or draw(st.integers(0, 5)):
            out[s.name] = draw(st.lists(value_strategy(s), min_size=n, max_size=n))
    return n, out


def sequential(
    enc: FrameEncoder, name: str, n: int, values: dict[str, list[float]], **options: object
) -> list[bytes]:
    return [
        enc.encode(name, {k: v[i] for k, v in values.items()}, fill_missing=True, **options)
        for i in range(n)
    ]


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=120, deadline=None)
@given(data=st.data(), skip=st.integers(0, 40))
def test_rows_are_the_frames_of_encode(name: str, data: st.DataObject, skip: int) -> None:
    layout = DB.message(name)
    n, values = data.draw(frames_of(layout))
    one, many = FrameEncoder(DB), FrameEncoder(DB)
    required = {s.name: s.minimum for s in layout.signals if s.raw_sna is None}
    for enc in (one, many):  # counters anywhere in 0..14 before the batch
        for _ in range(skip):
            enc.encode(name, required, fill_missing=True)
    expected = sequential(one, name, n, values)
    got = many.encode_many(name, {k: np.array(v) for k, v in values.items()}, n, fill_missing=True)
    assert got.dtype == np.uint8 and got.shape == (n, layout.length)
    assert payload_bytes(got) == expected
    assert many.next_counter(name) == one.next_counter(name)


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_signed_fields_and_a_short_frame(data: st.DataObject) -> None:
    layout = SIGNED.message("Signed")
    n, values = data.draw(frames_of(layout))
    values = {s.name: values.get(s.name, [s.offset] * n) for s in layout.signals}  # no SNA
    expected = sequential(FrameEncoder(SIGNED), "Signed", n, values)
    got = FrameEncoder(SIGNED).encode_many("Signed", values, n)
    assert got.shape == (n, 5)
    assert payload_bytes(got) == expected


def test_counters_run_on_across_batches_and_single_frames() -> None:
    enc, ref = FrameEncoder(DB), FrameEncoder(DB)
    body = {"RollAngle": 1.0, "RollRate": 0.0, "Heave": 0.0, "VerticalAccel": 0.0}
    rows = []
    for n in (7, 1, 0, 13, 9):  # 30 frames: wraps 14 -> 0 twice
        rows += payload_bytes(enc.encode_many("BodyMotion", {k: [v] * n for k, v in body.items()}))
        rows.append(enc.encode("BodyMotion", body))
    assert rows == [ref.encode("BodyMotion", body) for _ in range(len(rows))]
    assert [r[1] & 0x0F for r in rows] == [i % 15 for i in range(35)]


def test_given_counters_are_sent_and_leave_the_running_one_alone() -> None:
    enc, ref = FrameEncoder(DB), FrameEncoder(DB)
    enc.encode("BodyMotion", {}, fill_missing=True)
    counters = np.array([14, 0, 0, 7, 3], dtype=np.int64)
    got = enc.encode_many("BodyMotion", {}, 5, counters=counters, fill_missing=True)
    expected = [ref.encode("BodyMotion", {}, counter=int(c), fill_missing=True) for c in counters]
    assert payload_bytes(got) == expected
    assert enc.next_counter("BodyMotion") == 1
    for bad in ([15, 0, 0, 0, 0], [0, 0, 0, -1, 0], [0.0] * 5, [0, 1]):
        with pytest.raises(EncodeError, match=r"BodyMotion: E2E counters"):
            enc.encode_many("BodyMotion", {}, 5, counters=bad, fill_missing=True)
    assert enc.next_counter("BodyMotion") == 1


def test_bad_values_fail_as_encode_fails_and_encode_nothing() -> None:
    enc = FrameEncoder(DB)
    n = 4
    body = {"RollAngle": [0.0] * n, "RollRate": [0.0] * n, "Heave": [0.0] * n}
    body["VerticalAccel"] = [0.0, 0.0, 12.6, -99.0]  # frame 2 is the first bad one
    with pytest.raises(EncodeError) as many:
        enc.encode_many("BodyMotion", body)
    with pytest.raises(EncodeError) as one:
        enc.encode("BodyMotion", {k: v[2] for k, v in body.items()})
    assert "frame 2" in str(many.value) and str(one.value).split(": ", 1)[1] in str(many.value)
    assert enc.next_counter("BodyMotion") == 0  # neither failed call advanced it
    cases = [
        ({**body, "VerticalAccel": [0.0, math.inf, 0.0, 0.0]}, "VerticalAccel"),
        ({**body, "VerticalAccel": [0.0] * n, "Heave": [np.nan, 0, 0, -204.81]}, "Heave"),
        ({**body, "Pitch": [0.0] * n}, "no signal"),
        ({k: v for k, v in body.items() if k != "Heave"}, "Heave is missing"),
        ({**body, "Heave": [0.0] * (n + 1)}, r"Heave has \(5,\) values"),
        ({**body, "Heave": ["up"] * n}, "not numbers"),
    ]
    for values, match in cases:
        with pytest.raises(EncodeError, match=match):
            enc.encode_many("BodyMotion", values)
    with pytest.raises(EncodeError, match="not available"):
        enc.encode_many("RolloverWarning", {"WarningLevel": [np.nan]}, fill_missing=True)
    with pytest.raises(EncodeError, match="number of frames"):
        enc.encode_many("BodyMotion", {}, fill_missing=True)
    with pytest.raises(EncodeError, match="Nope"):
        enc.encode_many("Nope", {}, 1)
    assert enc.next_counter("BodyMotion") == 0


def test_missing_signals_may_be_absent_when_there_are_no_frames() -> None:
    enc = FrameEncoder(DB)
    assert enc.encode_many("BodyMotion", {}, 0).shape == (0, 8)
    assert enc.next_counter("BodyMotion") == 0
