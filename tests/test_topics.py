"""Drive-log topics: schemas that describe the messages written, bit-exact frames."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.drivelog.topics import (
    JSON_SCHEMA_DIALECT,
    TOPICS,
    FrameBlock,
    decode_columns,
    decode_frame_block,
    encode_columns,
    encode_frame_block,
    estimate_message,
    frame_to_record,
    record_to_frame,
)
from service.errors import LogError
from service.estimation.estimator import Estimate


def _properties(name: str) -> set[str]:
    return set(TOPICS[name].schema["properties"])


def test_every_schema_is_a_json_schema_object_named_as_its_topic_says():
    for name, topic in TOPICS.items():
        assert topic.name == name
        schema = topic.schema
        assert schema["$schema"] == JSON_SCHEMA_DIALECT
        assert schema["type"] == "object" and schema["properties"]
        assert set(schema.get("required", [])) <= set(schema["properties"])


def test_frame_records_have_the_schema_fields():
    record = frame_to_record(1.5, 0x0CFF122F, True, False, b"\x01\x02")
    assert set(record) == _properties("/can/rx") == _properties("/can/tx")
    assert record["dlc"] == 2


def test_estimate_message_has_the_schema_fields_and_keeps_nan():
    nan6 = np.full(6, np.nan)
    e = Estimate(
        0.5, np.zeros(8), np.zeros(8), np.zeros(8), nan6, np.zeros(3), math.nan, nan6, False
    )
    msg = estimate_message(e, None)
    assert set(msg) == _properties("/estimate")
    assert math.isnan(msg["ltr_vehicle"]) and all(math.isnan(x) for x in msg["fn"])
    assert msg["ttr"] is None and msg["valid"] is False


payloads = st.binary(min_size=0, max_size=8)
frames = st.tuples(
    st.floats(0.0, 1e6, allow_nan=False),
    st.integers(0, 0x1FFFFFFF),
    st.booleans(),
    st.booleans(),
    payloads,
)


@settings(max_examples=200, deadline=None)
@given(frames)
def test_frame_record_round_trip_is_bit_exact(frame):
    assert tuple(record_to_frame(frame_to_record(*frame))) == frame


@settings(max_examples=100, deadline=None)
@given(st.lists(frames, max_size=20))
def test_frame_block_round_trip_is_bit_exact(rows):
    cols = list(zip(*rows, strict=True)) if rows else [[], [], [], [], []]
    block = decode_frame_block(encode_frame_block(*cols))
    assert len(block) == len(rows)
    np.testing.assert_array_equal(block.t, np.asarray(cols[0], float))
    np.testing.assert_array_equal(block.ids, np.asarray(cols[1], np.int64))
    assert block.payloads() == list(cols[4])
    expected = FrameBlock.from_columns(*cols)
    np.testing.assert_array_equal(block.extended, expected.extended)
    np.testing.assert_array_equal(block.error, expected.error)


@pytest.mark.parametrize(
    "record",
    [
        {
            "timestamp": 0.0,
            "id": 1,
            "is_extended": True,
            "is_error": False,
            "dlc": 3,
            "data": "AQI=",
        },
        {"timestamp": 0.0, "id": 1, "is_extended": True, "is_error": False, "dlc": 2, "data": "**"},
        {"timestamp": 0.0, "id": 1, "is_extended": True, "dlc": 2, "data": "AQI="},
    ],
    ids=["dlc-mismatch", "bad-base64", "missing-field"],
)
def test_bad_frame_records_raise_the_log_error(record):
    with pytest.raises(LogError):
        record_to_frame(record)


@pytest.mark.parametrize("junk", [b"", b"RFB0" + bytes(8), b"RFB1" + bytes(3)])
def test_a_message_that_is_no_frame_block_raises_the_log_error(junk):
    with pytest.raises(LogError):
        decode_frame_block(junk)


def test_column_blocks_round_trip_and_reject_damage() -> None:
    rng = np.random.default_rng(2)
    columns = {
        "log_time_ns": np.arange(5, dtype=np.int64) * 10_000_000,
        "t": rng.normal(size=5),
        "fn": rng.normal(size=(5, 6)),
        "lifted": rng.random((5, 6)) > 0.5,
    }
    columns["t"][2] = np.nan
    block = encode_columns(columns)
    back = decode_columns(block)
    assert list(back) == list(columns)
    for key, value in columns.items():
        np.testing.assert_array_equal(back[key], value)
        assert back[key].dtype == value.dtype and back[key].shape == value.shape
    for bad in (block[:-1], block + b"x", b"RFB1" + block[4:], block[:3]):
        with pytest.raises(LogError):
            decode_columns(bad)
    with pytest.raises(LogError, match="row count"):
        encode_columns({"a": np.zeros(3), "b": np.zeros(4)})
    with pytest.raises(LogError, match="cannot be stored"):
        encode_columns({"a": np.array(["x"])})
