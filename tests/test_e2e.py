"""E2E Profile 1 of service.can.e2e against the autosar-e2e package (e2e.p01)."""

from __future__ import annotations

import random

import e2e.crc
import e2e.p01
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.can import e2e as p01
from service.can.e2e import P01Receiver, P01Status
from service.errors import CanError, ConfigError, DatabaseError, DecodeError, EncodeError
from sim.can_batch import check_batch

frames8 = st.binary(min_size=8, max_size=8)
data_ids = st.integers(0, 0xFFFF)


def protect(data: bytearray, data_id: int, counter: int) -> None:
    """Counter into the low nibble of byte 1, then our CRC into byte 0 (in place): what the
    encoder does to an E2E frame (its bytes are checked against autosar-e2e below)."""
    data[1] = (data[1] & 0xF0) | counter
    data[0] = p01.p01_crc(data, data_id)


def reference_crc(data: bytes, data_id: int) -> int:
    """autosar-e2e's CRC of ``data`` (counter left as it is)."""
    buf = bytearray(data)
    e2e.p01.e2e_p01_protect(buf, data_id, increment_counter=False)
    return buf[0]


def test_table_and_check_values():
    assert len(p01.CRC8_TABLE) == 256
    assert p01.CRC8_TABLE[1] == 0x1D
    # CRC-8 poly 0x1D, init 0, no xorout ("CRC-8/GSM-A") check value of "123456789"
    assert p01.crc8(b"123456789") == 0x37
    # AUTOSAR Crc_CalculateCRC8 (start 0xFF, xorout 0xFF, = CRC-8/SAE-J1850): 0x4B
    assert p01.crc8(b"123456789", 0xFF) ^ 0xFF == 0x4B == e2e.crc.calculate_crc8(b"123456789")


def test_table_entries_are_the_bitwise_crc():
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc << 1) ^ 0x1D if crc & 0x80 else crc << 1
            crc &= 0xFF
        assert p01.CRC8_TABLE[byte] == crc


@settings(max_examples=500, deadline=None)
@given(frames8, data_ids)
def test_crc_agrees_with_autosar_e2e(data, data_id):
    expected = reference_crc(data, data_id)
    assert p01.p01_crc(data, data_id) == expected
    assert p01.crc_function(data_id, 8)(data) == expected
    # the generic loop (other lengths) gives the same on 8 bytes
    assert p01.crc8(data[1:], p01.data_id_register(data_id)) == expected


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=2, max_size=8), data_ids)
def test_crc_other_lengths_agrees_with_autosar_e2e(data, data_id):
    assert p01.crc_function(data_id, len(data))(data) == reference_crc(data, data_id)


@settings(max_examples=500, deadline=None)
@given(frames8, data_ids, st.integers(0, 14))
def test_protect_agrees_with_autosar_e2e(data, data_id, counter):
    ours = bytearray(data)
    protect(ours, data_id, counter)
    ref = bytearray(data)
    ref[1] = (ref[1] & 0xF0) | ((counter - 1) % 15)  # autosar-e2e increments first
    e2e.p01.e2e_p01_protect(ref, data_id, increment_counter=True)
    assert ours == ref
    assert ours[1] & 0x0F == counter
    assert ours[1] >> 4 == data[1] >> 4
    assert e2e.p01.e2e_p01_check(ours, data_id)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 14), st.integers(0, 2**32 - 1))
def test_encoder_frames_are_what_autosar_e2e_protects(counter: int, seed: int) -> None:
    """Every E2E message of the DBC, encoded with random values and a given counter: the
    frame is autosar-e2e's protection of the same bytes (counter incremented to it)."""
    from service.can import FrameEncoder, load_database

    database = load_database()
    encoder = FrameEncoder(database)
    rng = random.Random(seed)
    checked = 0
    for message in database.messages:
        if not message.e2e:
            continue
        values = {
            s.name: rng.uniform(s.minimum, s.maximum)
            for s in message.signals
            if s.minimum is not None and s.maximum is not None
        }
        frame = encoder.encode(message.name, values, counter=counter, fill_missing=True)
        ref = bytearray(frame)
        ref[1] = (ref[1] & 0xF0) | ((counter - 1) % 15)
        e2e.p01.e2e_p01_protect(ref, message.e2e.data_id, increment_counter=True)
        assert bytes(frame) == bytes(ref), message.name
        checked += 1
    assert checked >= 4


@settings(max_examples=500, deadline=None)
@given(frames8, data_ids)
def test_stateless_check_agrees_with_autosar_e2e_on_random_frames(data, data_id):
    # random frames mostly fail; autosar-e2e also rejects counter 15
    buf = bytearray(data)
    expected = e2e.p01.e2e_p01_check(buf, data_id)
    assert expected == (p01.p01_crc_ok(data, data_id) and data[1] & 0x0F != 15)


@settings(max_examples=300, deadline=None)
@given(frames8, data_ids, st.integers(1, 63))
def test_any_bit_flip_is_detected(data, data_id, bit):
    buf = bytearray(data)
    protect(buf, data_id, 3)
    buf[bit // 8] ^= 1 << (bit % 8)
    assert not p01.p01_crc_ok(bytes(buf), data_id)
    assert not e2e.p01.e2e_p01_check(buf, data_id)


def test_wrong_data_id_is_detected():
    buf = bytearray(8)
    protect(buf, 0xFF10, 0)
    assert p01.p01_crc_ok(bytes(buf), 0xFF10)
    assert not p01.p01_crc_ok(bytes(buf), 0xFF11)
    assert not p01.p01_crc_ok(bytes(buf), 0x10FF)  # byte order of the data ID matters


def test_textbook_sae_j1850_differs():
    """CAN.md: a textbook CRC-8/SAE-J1850 gives other values than Profile 1."""
    data = bytes([0, 0x31, 2, 3, 4, 5, 6, 7])
    textbook = p01.crc8(bytes([0x10, 0xFF]) + data[1:], 0xFF) ^ 0xFF
    assert p01.p01_crc(data, 0xFF10) == reference_crc(data, 0xFF10) != textbook


def autosar_stream(data_id: int, n: int, start: int = 14, seed: int = 1) -> list[bytes]:
    """``n`` frames protected by autosar-e2e with its own counter increment."""
    rng = random.Random(seed)
    buf = bytearray(rng.randbytes(8))
    buf[1] = (buf[1] & 0xF0) | start
    frames = []
    for _ in range(n):
        buf[2:] = rng.randbytes(6)
        e2e.p01.e2e_p01_protect(buf, data_id, increment_counter=True)
        frames.append(bytes(buf))
    return frames


def test_receiver_accepts_autosar_stream_across_the_wrap():
    frames = autosar_stream(0xFF12, 40)
    counters = [f[1] & 0x0F for f in frames]
    assert counters[:3] == [0, 1, 2] and 14 in counters and counters.count(0) == 3
    rx = P01Receiver(0xFF12)
    status = [rx.check(f) for f in frames]
    assert status[0] == P01Status.INITIAL
    assert set(status[1:]) == {P01Status.OK}
    wraps = [i for i in range(1, 40) if counters[i - 1] == 14]
    assert wraps and all(status[i] == P01Status.OK and counters[i] == 0 for i in wraps)


def test_receiver_repeats_and_jumps_against_autosar_frames():
    data_id = 0xFF10
    buf = bytearray(8)
    buf[1] = 12
    rx = P01Receiver(data_id, max_delta=2)

    def send(increment: bool = True, steps: int = 1) -> P01Status:
        for _ in range(steps):
            e2e.p01.e2e_p01_protect(buf, data_id, increment_counter=increment)
        return rx.check(bytes(buf))

    assert send() == P01Status.INITIAL  # counter 13
    assert send() == P01Status.OK  # 14
    assert send(increment=False) == P01Status.REPEATED  # 14 again (frozen sender)
    assert rx.last_counter == 14
    assert send() == P01Status.OK  # 0: wrap 14 -> 0
    assert send(steps=2) == P01Status.OK_SOME_LOST  # 2: one lost
    assert send(steps=3) == P01Status.WRONG_SEQUENCE  # 5: two lost, rejected
    assert rx.last_counter == 5  # resynchronised
    assert send() == P01Status.OK  # 6
    buf[3] ^= 0x40
    assert rx.check(bytes(buf)) == P01Status.WRONG_CRC
    assert rx.last_counter == 6
    buf[3] ^= 0x40
    assert send(increment=False) == P01Status.REPEATED  # the good copy of 6: a repeat
    assert send(steps=14) == P01Status.WRONG_SEQUENCE  # 6 + 14 = 5 (mod 15): backwards
    assert send() == P01Status.OK  # 6 again, one step after the resynchronised 5
    assert not P01Status.REPEATED.accepted and P01Status.OK_SOME_LOST.accepted


def test_receiver_counter_15_and_silence_reset():
    data_id = 0xFF20
    rx = P01Receiver(data_id, reset_gap_s=0.035)
    buf = bytearray(8)
    protect(buf, data_id, 4)
    assert rx.check(bytes(buf), 0.0) == P01Status.INITIAL
    bad = bytearray(buf)
    bad[1] |= 0x0F
    bad[0] = p01.p01_crc(bad, data_id)  # a good CRC over counter 15
    assert rx.check(bytes(bad), 0.01) == P01Status.BAD_COUNTER
    assert rx.last_counter == 4
    protect(buf, data_id, 10)
    assert rx.check(bytes(buf), 0.02) == P01Status.WRONG_SEQUENCE
    protect(buf, data_id, 2)
    assert rx.check(bytes(buf), 0.06) == P01Status.INITIAL  # 40 ms of silence
    from service.can import FrameEncoder, load_database

    database = load_database()
    name = next(m.name for m in database.messages if m.e2e)
    with pytest.raises(EncodeError, match="counter 15"):  # the encoder never sends one
        FrameEncoder(database).encode(name, {}, counter=15, fill_missing=True)


def test_next_counter_wraps():
    seq = [0]
    for _ in range(30):
        seq.append(p01.next_counter(seq[-1]))
    assert seq[14:17] == [14, 0, 1]
    assert max(seq) == 14


events = st.lists(
    st.tuples(
        st.sampled_from(
            ["next", "next", "next", "repeat", "skip1", "skip2", "skip5", "crc", "c15", "gap"]
        ),
        st.binary(min_size=6, max_size=6),
    ),
    min_size=1,
    max_size=80,
)


@settings(max_examples=300, deadline=None)
@given(events, data_ids, st.integers(0, 14))
def test_batch_check_equals_receiver(evs, data_id, start):
    counter = start
    t = 0.0
    frames, times = [], []
    for kind, payload in evs:
        t += 0.05 if kind == "gap" else 0.01
        step = {"next": 1, "repeat": 0, "skip1": 2, "skip2": 3, "skip5": 6}.get(kind, 1)
        counter = (counter + step) % 15
        buf = bytearray(b"\0\0" + payload)
        protect(buf, data_id, counter)
        if kind == "crc":
            buf[5] ^= 0x01
        elif kind == "c15":
            buf[1] |= 0x0F
            buf[0] = p01.p01_crc(buf, data_id)
        frames.append(bytes(buf))
        times.append(t)
    rx = P01Receiver(data_id, reset_gap_s=0.035)
    expected = [rx.check(f, ts) for f, ts in zip(frames, times, strict=True)]
    array = np.frombuffer(b"".join(frames), dtype=np.uint8).reshape(-1, 8)
    got = check_batch(data_id, array, np.array(times), reset_gap_s=0.035)
    assert [P01Status(s) for s in got] == expected
    assert np.array_equal(
        p01.crc_batch(data_id, array), [reference_crc(f, data_id) for f in frames]
    )


def test_bad_arguments_raise_the_projects_errors():
    """The CAN layer raises its own tree (CanError, ConfigError), never a bare ValueError."""
    good = np.zeros((3, 8), np.uint8)
    for k, row in enumerate(good):
        buf = bytearray(8)
        protect(buf, 0x1234, k)
        row[:] = np.frombuffer(bytes(buf), np.uint8)
    cases = [
        (DatabaseError, lambda: p01.data_id_register(0x1_0000)),
        (ConfigError, lambda: p01.sequence_table(0)),
        (ConfigError, lambda: p01.sequence_table(15)),
        (DecodeError, lambda: p01.crc_batch(0x1234, np.zeros((3, 1), np.uint8))),
        (DecodeError, lambda: check_batch(0x1234, good, reset_gap_s=1.0)),
    ]
    for error, call in cases:
        with pytest.raises(error) as e:
            call()
        assert isinstance(e.value, CanError | ConfigError)
