"""The drive log: round trips, schemas, crash safety, salvage of damaged files.

Every test writes and reads real files; mcap's own reader serves as the
independent reference for what a file holds.
"""

import io
import itertools
import json
import logging
import math
import os
import random
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Message, MessageIndex
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from service import __version__
from service.drivelog import (
    DriveLogReader,
    DriveLogWriter,
    encode_json,
    read_topic_arrays,
)
from service.drivelog.topics import (
    JSON_SCHEMA_DIALECT,
    TOPICS,
    frame_to_record,
    record_to_frame,
)
from service.errors import LogError
from service.estimation.warning import LEVEL_NAMES as WARNING_NAMES

REPO = Path(__file__).parent.parent
COMPRESSIONS = ["zstd", "lz4", "none"]
SCENARIO = {"name": "fishhook", "seed": "7", "vehicle": "tractor-semitrailer-40t"}


def sample_messages(cycles: int, seed: int = 7) -> list[tuple[str, int, dict[str, Any]]]:
    """A plausible drive: every topic in each 10 ms cycle, seeded."""
    rng = random.Random(seed)
    out: list[tuple[str, int, dict[str, Any]]] = []
    for i in range(cycles):
        t = i * 0.01
        ns = i * 10_000_000
        fn = [rng.uniform(0.0, 80e3) for _ in range(6)]
        out.append(
            (
                "/truth",
                ns,
                {
                    "t": t,
                    "q": [rng.gauss(0, 0.01) for _ in range(8)],
                    "qd": [rng.gauss(0, 0.1) for _ in range(8)],
                    "fn": fn,
                    "ltr_axles": [rng.uniform(-1, 1) for _ in range(3)],
                    "ltr_vehicle": rng.uniform(-1, 1),
                    "u": [rng.gauss(0, 0.005) for _ in range(6)],
                    "ay": rng.gauss(0, 2),
                    "speed": 22.2 + rng.random(),
                    "lifted": [f == 0.0 for f in fn],
                },
            )
        )
        out.append(
            (
                "/estimate",
                ns + 1,
                {
                    "t": t,
                    "qd": [rng.gauss(0, 0.1) for _ in range(8)],
                    "fn": [rng.uniform(0.0, 80e3) for _ in range(6)],
                    "ltr_axles": [rng.uniform(-1, 1) for _ in range(3)],
                    "ltr_vehicle": rng.uniform(-1, 1),
                    "ttr": None if i % 3 else rng.uniform(0, 3),
                    "valid": i % 5 != 0,
                    "u": [rng.gauss(0, 0.01) for _ in range(6)],
                },
            )
        )
        frame = bytes(rng.getrandbits(8) for _ in range(8))
        out.append(("/can/rx", ns + 2, frame_to_record(t, 0x0CFF102F, True, False, frame)))
        out.append(("/can/tx", ns + 3, frame_to_record(t, 0x08FF202A, True, False, frame[:4])))
        if i % 10 == 0:
            level = rng.randrange(4)
            out.append(
                (
                    "/warning",
                    ns + 4,
                    {
                        "t": t,
                        "level": level,
                        "name": WARNING_NAMES[level],
                        "ltr": rng.uniform(-1, 1),
                        "ttr": None if level == 0 else rng.uniform(0, 3),
                        "axle": rng.randrange(4),
                    },
                )
            )
            out.append(
                (
                    "/status",
                    ns + 5,
                    {"t": t, "state": "running", "inputs_fresh": True, "counters": {"rx": i}},
                )
            )
    return out


def write_log(path: Path, messages, **options: Any) -> None:
    with DriveLogWriter(path, **options) as log:
        log.write_metadata("scenario", SCENARIO)
        for topic, log_time, message in messages:
            log.write(topic, log_time, message)


def chunk_layout(path: Path) -> list[tuple[int, int, list[int]]]:
    """Per chunk, by mcap's own reader: (start, end offset [bytes], log times of its messages)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        layout = []
        for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
            f.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            times = [r.log_time for r in breakup_chunk(chunk) if isinstance(r, Message)]
            start = index.chunk_start_offset
            layout.append((start, start + index.chunk_length, times))
    return layout


def read_all(path: Path) -> list[tuple[str, int, dict[str, Any]]]:
    with DriveLogReader(path) as log:
        return list(log.messages())


# --- JSON Schema, checked by hand (no validator dependency) --------------------

_KEYWORDS = {
    "$schema",
    "title",
    "description",
    "type",
    "properties",
    "required",
    "items",
    "minItems",
    "maxItems",
    "minimum",
    "maximum",
    "enum",
    "contentEncoding",
    "default",
}
_JSON_TYPES = {"object", "array", "string", "number", "integer", "boolean", "null"}


def schema_problems(schema: dict[str, Any], where: str = "#") -> list[str]:
    """Keywords and types that are not JSON Schema, and inconsistent required lists."""
    problems = [f"{where}: unknown keyword {k!r}" for k in schema if k not in _KEYWORDS]
    types = schema.get("type")
    types = types if isinstance(types, list) else [types]
    problems += [f"{where}: bad type {t!r}" for t in types if t not in _JSON_TYPES]
    properties = schema.get("properties", {})
    problems += [
        f"{where}: required {r!r} undefined"
        for r in schema.get("required", [])
        if r not in properties
    ]
    for name, sub in properties.items():
        problems += schema_problems(sub, f"{where}/properties/{name}")
    if "items" in schema:
        problems += schema_problems(schema["items"], f"{where}/items")
    return problems


def _has_type(value: Any, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, int | float) and not isinstance(value, bool)
    kinds = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
    return isinstance(value, kinds[name])


def validation_errors(value: Any, schema: dict[str, Any], where: str = "$") -> list[str]:
    """The subset of JSON Schema validation that the drive-log schemas use, plus the
    project's one convention (service.drivelog.topics): ``"default": null`` admits null."""
    if value is None and "default" in schema and schema["default"] is None:
        return []
    types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
    if not any(_has_type(value, t) for t in types):
        return [f"{where}: {value!r} is not of type {types}"]
    errors = []
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{where}: {value!r} not in {schema['enum']}")
    low, high = schema.get("minimum", -math.inf), schema.get("maximum", math.inf)
    if _has_type(value, "number") and not low <= value <= high:
        errors.append(f"{where}: {value!r} out of range")
    if isinstance(value, dict):
        errors += [f"{where}: missing {r!r}" for r in schema.get("required", []) if r not in value]
        for name, sub in schema.get("properties", {}).items():
            if name in value:
                errors += validation_errors(value[name], sub, f"{where}.{name}")
    if isinstance(value, list):
        if not schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", math.inf):
            errors.append(f"{where}: {len(value)} items")
        for i, item in enumerate(value):
            errors += validation_errors(item, schema["items"], f"{where}[{i}]")
    return errors


def test_schemas_are_json_schema_objects() -> None:
    for topic in TOPICS.values():
        assert topic.schema["$schema"] == JSON_SCHEMA_DIALECT
        assert topic.schema["type"] == "object"
        assert topic.schema["title"] == topic.schema_name
        assert schema_problems(topic.schema) == [], topic.name
        assert set(topic.schema["required"]) == set(topic.schema["properties"])
    assert set(TOPICS) == {"/can/rx", "/can/tx", "/truth", "/estimate", "/warning", "/status"}


def foxglove_problems(schema: dict[str, Any], where: str = "#") -> list[str]:
    """What Foxglove's parseJsonSchema (studio util/parseJsonSchema.ts) rejects: an object
    without ``properties``; a field whose ``type`` is not one scalar it knows; a
    contentEncoding other than base64, or on an array item."""
    if schema.get("type") != "object" or not isinstance(schema.get("properties"), dict):
        return [f"{where}: not an object with properties"]
    problems = []
    for name, field in schema["properties"].items():
        at = f"{where}/{name}"
        kind = field.get("type")
        if kind == "object":
            problems += foxglove_problems(field, at)
        elif kind == "array":
            item = field["items"]
            if item.get("type") == "object":
                problems += foxglove_problems(item, at)
            elif item.get("type") not in ("boolean", "string", "number", "integer"):
                problems.append(f"{at}: array item type {item.get('type')!r}")
            elif "contentEncoding" in item:
                problems.append(f"{at}: contentEncoding on an array item")
        elif kind not in ("boolean", "string", "number", "integer"):
            problems.append(f"{at}: type {kind!r}")
        elif field.get("contentEncoding", "base64") != "base64":
            problems.append(f"{at}: contentEncoding {field['contentEncoding']!r}")
    return problems


def test_schemas_are_readable_by_foxglove() -> None:
    for topic in TOPICS.values():
        assert foxglove_problems(topic.schema) == [], topic.name
    assert foxglove_problems({"type": "object", "properties": {"x": {"type": ["number", "null"]}}})
    assert foxglove_problems({"type": "object", "properties": {"c": {"type": "object"}}})


def test_sample_messages_validate_and_broken_ones_do_not() -> None:
    samples = sample_messages(30)
    assert {topic for topic, _, _ in samples} == set(TOPICS)
    for topic, _, message in samples:
        assert validation_errors(message, TOPICS[topic].schema) == [], (topic, message)
    truth = next(m for t, _, m in samples if t == "/truth")
    schema = TOPICS["/truth"].schema
    assert validation_errors({**truth, "q": truth["q"][:7]}, schema)
    assert validation_errors({**truth, "speed": "fast"}, schema)
    assert validation_errors({**truth, "lifted": [0] * 6}, schema)
    assert validation_errors({k: v for k, v in truth.items() if k != "ay"}, schema)
    assert validation_errors({**truth, "ay": None}, schema)  # only marked fields may be null
    assert validation_errors({**truth, "ltr_axles": [None, 0.1, 0.2]}, schema) == []
    warning = next(m for t, _, m in samples if t == "/warning")
    assert validation_errors({**warning, "level": 4}, TOPICS["/warning"].schema)
    assert validation_errors({**warning, "name": "Danger"}, TOPICS["/warning"].schema)


def test_file_carries_schemas_and_channels_for_foxglove(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    write_log(path, sample_messages(20))
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "rollover"
        summary = reader.get_summary()
        assert summary is not None
        channels = {ch.topic: ch for ch in summary.channels.values()}
        assert set(channels) == set(TOPICS)
        for topic, channel in channels.items():
            schema = summary.schemas[channel.schema_id]
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            assert schema.name == TOPICS[topic].schema_name
            assert json.loads(schema.data) == TOPICS[topic].schema
        assert channels["/can/rx"].schema_id == channels["/can/tx"].schema_id
        assert len(summary.schemas) == 5
        f.seek(0)
        count = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
    assert count == len(sample_messages(20))


# --- round trips ------------------------------------------------------------------


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_round_trip_every_topic(
    tmp_path: Path, compression: str, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "drive.mcap"
    messages = sample_messages(200)
    write_log(path, messages, compression=compression, chunk_size=16 * 1024)
    with caplog.at_level(logging.WARNING), DriveLogReader(path) as log:
        assert log.finished
        assert list(log.messages()) == messages
        assert list(log.messages(["/warning"])) == [m for m in messages if m[0] == "/warning"]
        expected_counts = {t: sum(1 for m in messages if m[0] == t) for t in TOPICS}
        assert log.topics() == expected_counts
        assert log.metadata() == {"scenario": SCENARIO}
    assert caplog.records == []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 5
    expected = "" if compression == "none" else compression
    assert {index.compression for index in summary.chunk_indexes} == {expected}


def mcap_writer_copy(path: Path, messages, compression: str) -> bytes:
    """What mcap's own Writer writes for ``write_log(path, messages)``: the same message
    bytes, registrations on first use and each chunk ended where the drive log ended it."""
    ends = set(itertools.accumulate(len(times) for _, _, times in chunk_layout(path)))
    out = io.BytesIO()
    kinds = {"lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    writer = Writer(out, chunk_size=2**62, compression=kinds[compression], enable_data_crcs=True)
    writer.start("rollover", f"rollover-warning/{__version__} {LIBRARY_IDENTIFIER}")
    writer.add_metadata("scenario", SCENARIO)
    schemas: dict[str, int] = {}
    channels: dict[str, int] = {}
    for i, (topic, log_time, message) in enumerate(messages, 1):
        if topic not in channels:
            spec = TOPICS[topic]
            if spec.schema_name not in schemas:
                schema = json.dumps(spec.schema, separators=(",", ":")).encode()
                schemas[spec.schema_name] = writer.register_schema(
                    spec.schema_name, "jsonschema", schema
                )
            channels[topic] = writer.register_channel(topic, "json", schemas[spec.schema_name])
        writer.add_message(channels[topic], log_time, encode_json(message), log_time)
        if i in ends:
            writer.flush()
    writer.finish()
    return out.getvalue()


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_file_is_byte_for_byte_what_mcaps_writer_writes(tmp_path: Path, compression: str) -> None:
    """The drive log packs message records and indexes itself (mcap's add_message is slow);
    the file must still be exactly mcap's. (zstd: another level than mcap's, same layout.)"""
    path = tmp_path / "drive.mcap"
    messages = sample_messages(300)
    write_log(path, messages, compression=compression, chunk_size=8 * 1024)
    assert len(chunk_layout(path)) > 10
    assert path.read_bytes() == mcap_writer_copy(path, messages, compression)


def test_zstd_file_passes_mcaps_crc_checks_with_the_message_indexes(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    messages = sample_messages(300)
    write_log(path, messages, chunk_size=8 * 1024)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        got = [(c.topic, m.log_time, json.loads(m.data)) for _, c, m in reader.iter_messages()]
        assert summary.statistics.message_count == len(messages)
        for index in summary.chunk_indexes:
            for channel_id, offset in index.message_index_offsets.items():
                f.seek(offset + 9)
                entries = MessageIndex.read(ReadDataStream(f)).records
                f.seek(index.chunk_start_offset + 9)
                records = breakup_chunk(Chunk.read(ReadDataStream(f)))
                at = {r.log_time for r in records if getattr(r, "channel_id", 0) == channel_id}
                assert {t for t, _ in entries} == at
    assert got == [(t, ns, json.loads(json.dumps(m))) for t, ns, m in messages]


def test_write_many_and_write_encoded_write_what_write_does(tmp_path: Path) -> None:
    messages = sample_messages(200)
    with DriveLogWriter(tmp_path / "many.mcap", chunk_size=8 * 1024) as log:
        log.write_metadata("scenario", SCENARIO)
        log.write_many(messages[:150])
        log.write_many(iter(messages[150:]))
    with DriveLogWriter(tmp_path / "encoded.mcap", chunk_size=8 * 1024) as log:
        log.write_metadata("scenario", SCENARIO)
        log.write_encoded(
            [t for t, _, _ in messages],
            [ns for _, ns, _ in messages],
            [encode_json(m) for _, _, m in messages],
        )
        log.write_encoded("/status", [10**12], [encode_json({"t": 1.0, "state": "x"})])
    assert read_all(tmp_path / "many.mcap") == messages
    assert read_all(tmp_path / "encoded.mcap")[:-1] == messages
    assert len(chunk_layout(tmp_path / "many.mcap")) > 10


def test_a_bad_item_in_a_batch_stops_it_after_the_good_ones(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    good = [m for m in sample_messages(5) if m[0] == "/truth"]
    data = encode_json(good[0][2])
    with DriveLogWriter(path) as log:
        with pytest.raises(LogError, match="/status"):
            log.write_many([*good[:2], ("/status", 9, {"t": object()}), good[2]])
        with pytest.raises(LogError, match="/nope"):
            log.write_encoded(["/truth", "/nope", "/truth"], [10, 11, 12], [data] * 3)
        with pytest.raises(LogError, match="out of range"):
            log.write_encoded("/truth", [13, -1, 14], [data] * 3)
        with pytest.raises(LogError, match="3 topics, 2 times"):
            log.write_encoded(["/truth"] * 3, [15, 16], [data] * 3)
    assert [ns for _, ns, _ in read_all(path)] == [good[0][1], good[1][1], 10, 13]


def test_compression_shrinks_the_file(tmp_path: Path) -> None:
    sizes = {}
    for compression in COMPRESSIONS:
        path = tmp_path / f"{compression}.mcap"
        write_log(path, sample_messages(300), compression=compression)
        sizes[compression] = path.stat().st_size
    assert sizes["zstd"] < sizes["lz4"] < sizes["none"]


def test_numpy_values_are_written_as_json(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    q = np.linspace(-0.01, 0.01, 8)
    with DriveLogWriter(path) as log:
        counters = {"rx": np.int64(3), "q": q}
        log.write(
            "/status", 5, {"t": np.float64(0.5), "inputs_fresh": np.bool_(1), "counters": counters}
        )
    [(_, _, message)] = read_all(path)
    assert message == {"t": 0.5, "inputs_fresh": True, "counters": {"rx": 3, "q": q.tolist()}}


@settings(max_examples=300, deadline=None)
@given(
    timestamp=st.floats(allow_nan=False, allow_infinity=False),
    arbitration_id=st.integers(0, 0x1FFFFFFF),
    is_extended=st.booleans(),
    is_error=st.booleans(),
    data=st.binary(max_size=64),
)
def test_frame_record_round_trip_is_bit_exact(
    timestamp: float, arbitration_id: int, is_extended: bool, is_error: bool, data: bytes
) -> None:
    record = frame_to_record(timestamp, arbitration_id, is_extended, is_error, data)
    record = json.loads(json.dumps(record))
    assert record["dlc"] == len(data)
    assert validation_errors(record, TOPICS["/can/rx"].schema) == []
    frame = record_to_frame(record)
    assert frame == (timestamp, arbitration_id, is_extended, is_error, data)
    assert math.copysign(1, frame.timestamp_s) == math.copysign(1, timestamp)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0, 1e9), st.integers(0, 0x1FFFFFFF), st.booleans(), st.binary(max_size=64)
        ),
        max_size=50,
    )
)
def test_frames_survive_the_file(frames: list[tuple[float, int, bool, bytes]]) -> None:
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "frames.mcap"
        with DriveLogWriter(path, compression="lz4") as log:
            for i, (t, can_id, extended, data) in enumerate(frames):
                log.write("/can/rx", i, frame_to_record(t, can_id, extended, False, data))
        back = [record_to_frame(message) for _, _, message in read_all(path)]
    assert back == [(t, can_id, extended, False, data) for t, can_id, extended, data in frames]


def test_record_to_frame_rejects_bad_records() -> None:
    record = frame_to_record(1.0, 0x123, False, False, b"\x01\x02")
    with pytest.raises(LogError, match="dlc 3"):
        record_to_frame({**record, "dlc": 3})
    with pytest.raises(LogError, match="not a CAN frame"):
        record_to_frame({**record, "data": "AQ!="})
    with pytest.raises(LogError, match="not a CAN frame"):
        record_to_frame({k: v for k, v in record.items() if k != "id"})


# --- bulk arrays ------------------------------------------------------------------


def test_topic_arrays_match_messages(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    messages = sample_messages(150)
    write_log(path, messages, chunk_size=8 * 1024)
    truth = [(ns, m) for topic, ns, m in messages if topic == "/truth"]
    fields = ["t", "q", "fn", "ltr_vehicle", "lifted"]
    arrays = read_topic_arrays(path, "/truth", fields)
    np.testing.assert_array_equal(arrays["log_time_ns"], [ns for ns, _ in truth])
    for field in fields:
        np.testing.assert_array_equal(arrays[field], [m[field] for _, m in truth])
    assert arrays["q"].shape == (150, 8) and arrays["q"].dtype == np.float64
    assert arrays["lifted"].dtype == np.bool_
    estimate = read_topic_arrays(path, "/estimate", ["ttr", "valid"])
    ttr = [m["ttr"] for topic, _, m in messages if topic == "/estimate"]
    assert np.isnan(estimate["ttr"]).tolist() == [v is None for v in ttr]
    warning = read_topic_arrays(path, "/warning", ["level", "name"])
    assert warning["level"].dtype == np.int64
    assert set(warning["name"].tolist()) <= set(WARNING_NAMES)


def test_topic_arrays_survive_a_damaged_message_index(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """One topic is read through the message indexes, which no CRC covers: an index
    that does not match its chunk is noticed and the chunk walked instead."""
    path = tmp_path / "drive.mcap"
    messages = sample_messages(150)
    write_log(path, messages, chunk_size=8 * 1024)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    truth_id = next(c.id for c in summary.channels.values() if c.topic == "/truth")
    index = sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset)[2]
    data = bytearray(path.read_bytes())
    data[index.message_index_offsets[truth_id] + 15 + 8] ^= 0x10  # the first entry's offset
    path.write_bytes(bytes(data))
    truth = [(ns, m) for topic, ns, m in messages if topic == "/truth"]
    with caplog.at_level(logging.WARNING):
        arrays = read_topic_arrays(path, "/truth", ["t", "q"])
    np.testing.assert_array_equal(arrays["log_time_ns"], [ns for ns, _ in truth])
    np.testing.assert_array_equal(arrays["q"], [m["q"] for _, m in truth])
    assert "message index of the chunk" in caplog.text


def test_topic_arrays_reject_unknown_and_object_fields(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    write_log(path, sample_messages(10))
    with pytest.raises(LogError, match="no field 'x'"):
        read_topic_arrays(path, "/truth", ["x"])
    with pytest.raises(LogError, match="counters"):
        read_topic_arrays(path, "/status", ["counters"])
    with pytest.raises(LogError, match="/nope"):
        read_topic_arrays(path, "/nope", ["t"])


def test_topic_arrays_of_an_absent_topic_are_empty_with_their_shape(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    write_log(path, [m for m in sample_messages(10) if m[0] == "/status"])
    empty = read_topic_arrays(path, "/truth", ["q", "lifted"])
    assert empty["q"].shape == (0, 8) and empty["q"].dtype == np.float64
    assert empty["lifted"].shape == (0, 6) and empty["log_time_ns"].shape == (0,)


# --- errors -----------------------------------------------------------------------


def test_unknown_topic_is_a_log_error(tmp_path: Path) -> None:
    with DriveLogWriter(tmp_path / "drive.mcap") as log, pytest.raises(LogError, match="/can/rxx"):
        log.write("/can/rxx", 0, {})


def test_nan_and_infinity_are_written_as_null(tmp_path: Path) -> None:
    """JSON has no NaN; the warning state machine reports NaN LTRs in a sensor fault."""
    path = tmp_path / "drive.mcap"
    warning = {"t": 1.0, "level": 0, "name": "None", "ltr": math.nan, "ttr": math.inf, "axle": 3}
    with DriveLogWriter(path) as log:
        log.write("/warning", 7, warning)
        log.write("/warning", 8, {**warning, "ltr": 0.25, "ttr": None})
        log.write(
            "/truth", 9, {**sample_messages(1)[0][2], "ltr_axles": np.array([0.1, np.nan, 0.2])}
        )
    first, _, truth = read_all(path)
    assert first[2] == {**warning, "ltr": None, "ttr": None}
    assert validation_errors(first[2], TOPICS["/warning"].schema) == []
    assert truth[2]["ltr_axles"] == [0.1, None, 0.2]
    arrays = read_topic_arrays(path, "/warning", ["ltr", "ttr"])
    np.testing.assert_array_equal(arrays["ltr"], [math.nan, 0.25])
    np.testing.assert_array_equal(arrays["ttr"], [math.nan, math.nan])
    np.testing.assert_array_equal(
        read_topic_arrays(path, "/truth", ["ltr_axles"])["ltr_axles"], [[0.1, math.nan, 0.2]]
    )


def test_values_json_cannot_hold_are_log_errors(tmp_path: Path) -> None:
    with DriveLogWriter(tmp_path / "drive.mcap") as log:
        with pytest.raises(LogError, match="/status"):
            log.write("/status", 0, {"t": object()})
        with pytest.raises(LogError, match="out of range"):
            log.write("/status", -1, {"t": 0.0})
        with pytest.raises(LogError, match="str to str"):
            log.write_metadata("vehicle", {"mass_kg": 40000})  # type: ignore[dict-item]
    with pytest.raises(LogError, match="finished"):
        log.write("/status", 0, {"t": 0.0})


def test_bad_magic_is_a_log_error(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_bytes(b"candump -L is not MCAP\n" * 10)
    with pytest.raises(LogError, match=r"notes\.mcap.*bad magic"):
        DriveLogReader(path)


def test_missing_file_is_a_log_error(tmp_path: Path) -> None:
    with pytest.raises(LogError, match=r"absent\.mcap"):
        DriveLogReader(tmp_path / "absent.mcap")
    with pytest.raises(LogError, match=r"absent\.mcap"):
        read_topic_arrays(tmp_path / "absent.mcap", "/truth", ["t"])


def test_unwritable_path_is_a_log_error(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no_such_dir"):
        DriveLogWriter(tmp_path / "no_such_dir" / "drive.mcap")


# --- salvage ----------------------------------------------------------------------


def test_truncated_file_is_salvaged_to_its_last_complete_chunk(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "drive.mcap"
    messages = sample_messages(200)
    write_log(path, messages, chunk_size=4 * 1024)
    data = path.read_bytes()
    layout = chunk_layout(path)
    assert len(layout) > 20
    rng = random.Random(1906)
    offsets = [rng.randrange(len(data)) for _ in range(150)]
    offsets += [end + d for _, end, _ in layout[:5] for d in (-1, 0, 1)]
    offsets += [0, 3, 8, len(data) - 1]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    [metadata_index] = summary.metadata_indexes
    metadata_end = metadata_index.offset + metadata_index.length
    cut = tmp_path / "cut.mcap"
    for offset in offsets:
        cut.write_bytes(data[:offset])
        caplog.clear()
        with caplog.at_level(logging.WARNING), DriveLogReader(cut) as log:
            assert not log.finished
            salvaged = list(log.messages())
            metadata = log.metadata()
        expected = sum(len(times) for _, end, times in layout if end <= offset)
        assert salvaged == messages[:expected], offset
        assert metadata == ({"scenario": SCENARIO} if offset >= metadata_end else {}), offset
        assert "salvaged" in caplog.text and "0 corrupt chunks skipped" in caplog.text, offset


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_corrupt_chunk_is_skipped_with_a_warning(
    tmp_path: Path, compression: str, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "drive.mcap"
    messages = sample_messages(100)
    write_log(path, messages, compression=compression, chunk_size=4 * 1024)
    layout = chunk_layout(path)
    bad = len(layout) // 2
    data = bytearray(path.read_bytes())
    start, end, lost_times = layout[bad]
    for i in range((start + end) // 2, (start + end) // 2 + 4):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))
    with open(path, "rb") as f, pytest.raises(CRCValidationError):
        list(make_reader(f, validate_crcs=True).iter_messages())  # mcap sees it too

    lost = set(lost_times)
    kept = [m for m in messages if m[1] not in lost]
    with caplog.at_level(logging.WARNING), DriveLogReader(path) as log:
        assert log.finished
        assert list(log.messages()) == kept
    assert any("corrupt" in r.getMessage() for r in caplog.records)

    # The same damage in a file that was never finished: the sequential scan skips it too.
    cut_at = layout[bad + 3][1]
    path.write_bytes(bytes(data[:cut_at]))
    caplog.clear()
    with caplog.at_level(logging.WARNING), DriveLogReader(path) as log:
        assert not log.finished
        until = {t for _, _, times in layout[: bad + 4] for t in times} - lost
        assert list(log.messages()) == [m for m in messages if m[1] in until]
    text = " ".join(r.getMessage() for r in caplog.records)
    assert "corrupt" in text and "1 corrupt chunks skipped" in text


def test_corrupt_summary_falls_back_to_the_sequential_scan(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "drive.mcap"
    messages = sample_messages(50)
    write_log(path, messages, chunk_size=4 * 1024)
    data = bytearray(path.read_bytes())
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 20)
    pos = summary_start
    while data[pos] != Opcode.CHUNK_INDEX:  # walk the summary records to the first chunk index
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    data[pos + 9 + 16] ^= 0x01  # its chunk_start_offset field
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING), DriveLogReader(path) as log:
        assert not log.finished
        assert list(log.messages()) == messages
        assert log.metadata() == {"scenario": SCENARIO}
    assert "summary fails its CRC" in caplog.text


def test_unfinished_file_with_its_first_chunk_corrupt_reports_the_loss(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The channel records live in the first chunk: without a summary, later messages
    cannot be attributed to a topic. They are dropped and counted, never guessed."""
    path = tmp_path / "drive.mcap"
    write_log(path, sample_messages(60), chunk_size=4 * 1024)
    layout = chunk_layout(path)
    data = bytearray(path.read_bytes()[: layout[5][1]])
    data[layout[0][1] - 100] ^= 0xFF
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING), DriveLogReader(path) as log:
        assert list(log.messages()) == []
    dropped = sum(len(times) for _, _, times in layout[1:6])
    assert f"{dropped} messages of lost channels dropped" in caplog.text


def test_empty_and_header_only_files_are_salvaged_empty(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "drive.mcap"
    path.write_bytes(b"")
    with caplog.at_level(logging.WARNING), DriveLogReader(path) as log:
        assert list(log.messages()) == [] and log.topics() == {} and log.metadata() == {}
    assert "salvaged 0 messages" in caplog.text
    log_writer = DriveLogWriter(tmp_path / "started.mcap")  # header written, never finished
    with DriveLogReader(tmp_path / "started.mcap") as log:
        assert not log.finished and list(log.messages()) == []
    log_writer.finish()
    with DriveLogReader(tmp_path / "started.mcap") as log:
        assert log.finished and list(log.messages()) == []


# --- crash safety: a writer killed with SIGKILL ------------------------------------

_CHILD = """
import sys, time
from service.drivelog import DriveLogWriter

path, interval, chunk_size, count = sys.argv[1], float(sys.argv[2]), *map(int, sys.argv[3:])
log = DriveLogWriter(path, flush_interval_s=interval, chunk_size=chunk_size)
log.write_metadata("scenario", {"name": "kill-test"})
for i in range(count):
    status = {"t": i * 1e-3, "state": "run", "inputs_fresh": True, "counters": {"i": i}}
    log.write("/status", i, status)
    if (i + 1) % 10 == 0:
        print(i + 1, time.monotonic(), flush=True)
    time.sleep(0.001)
print("idle", count, time.monotonic(), flush=True)
time.sleep(3600)
"""


def _run_and_kill(path: Path, interval: float, chunk_size: int, count: int, run_s: float):
    """Start the writer child, SIGKILL it after ``run_s``; return its lines and the kill time."""
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), str(interval), str(chunk_size), str(count)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None
    lines = [child.stdout.readline().split()]
    started = time.monotonic()
    while time.monotonic() - started < run_s and lines[-1][:1] != ["idle"]:
        lines.append(child.stdout.readline().split())
    if lines[-1][:1] == ["idle"]:
        time.sleep(run_s)  # the child is idle now: only the sync thread can save its data
    killed_at = time.monotonic()
    os.kill(child.pid, signal.SIGKILL)
    rest, _ = child.communicate(timeout=10)
    lines += [line.split() for line in rest.splitlines()]
    assert child.returncode == -signal.SIGKILL
    return [line for line in lines if line], killed_at


def _salvaged_counters(path: Path) -> list[int]:
    with DriveLogReader(path) as log:
        assert not log.finished
        assert log.metadata() == {"scenario": {"name": "kill-test"}}
        return [message["counters"]["i"] for _, _, message in log.messages()]


def test_killed_writer_loses_at_most_the_flush_interval(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    interval = 0.2
    lines, killed_at = _run_and_kill(path, interval, 1024 * 1024, 10**9, run_s=2.5)
    written = [(int(n), float(t)) for n, t in lines]
    salvaged = _salvaged_counters(path)
    assert salvaged == list(range(len(salvaged)))  # a prefix, in order, no gaps
    # the contract's bound (CLI.md / DEPLOY.md: at most the last second lost), with the
    # flush every 0.2 s: 0.8 s of margin for a loaded machine's scheduling, no tighter
    # wall-clock bound (it would flake)
    required = max(n for n, t in written if t <= killed_at - 1.0)
    assert required > 100
    assert required <= len(salvaged) <= written[-1][0] + 10


def test_killed_writer_loses_at_most_one_chunk_when_chunks_fill_fast(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    lines, _ = _run_and_kill(path, 3600.0, 2048, 10**9, run_s=1.5)
    salvaged = _salvaged_counters(path)
    last_printed = int(lines[-1][0])
    per_chunk = 2048 // 90 + 1  # a /status message here is about 90 B
    assert salvaged == list(range(len(salvaged)))
    assert last_printed - per_chunk - 10 <= len(salvaged) <= last_printed + 10


def test_killed_idle_writer_has_synced_everything(tmp_path: Path) -> None:
    path = tmp_path / "idle.mcap"
    lines, _ = _run_and_kill(path, 0.2, 1024 * 1024, 50, run_s=0.8)
    assert lines[-1][:2] == ["idle", "50"]
    assert _salvaged_counters(path) == list(range(50))


# --- damage outside the chunks, odd files, failed runs ----------------------------


def test_data_section_crc_is_what_mcaps_stream_reader_checks(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    write_log(path, sample_messages(50), chunk_size=4 * 1024)
    with open(path, "rb") as f:  # validates the data-section CRC of the data end record
        records = list(StreamReader(f, validate_crcs=True).records)
    [data_end] = [r for r in records if isinstance(r, DataEnd)]
    assert data_end.data_section_crc != 0
    data = bytearray(path.read_bytes())
    [metadata_index] = make_reader(io.BytesIO(bytes(data))).get_summary().metadata_indexes
    data[metadata_index.offset + metadata_index.length - 2] ^= 0x01  # inside a value
    with pytest.raises(CRCValidationError):
        list(StreamReader(io.BytesIO(bytes(data)), validate_crcs=True).records)


def test_damaged_metadata_of_a_finished_file_never_raises_nor_passes_silently(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Every byte of the metadata record flipped in turn (no CRC of its own): the reader
    returns the metadata it can parse, and warns whenever they may be damaged."""
    path = tmp_path / "drive.mcap"
    write_log(path, sample_messages(20))
    data = path.read_bytes()
    [index] = make_reader(io.BytesIO(data)).get_summary().metadata_indexes
    damaged = tmp_path / "damaged.mcap"
    for at in range(index.offset, index.offset + index.length):
        for flip in (0x01, 0x80, 0xFF):
            copy = bytearray(data)
            copy[at] ^= flip
            damaged.write_bytes(bytes(copy))
            caplog.clear()
            with caplog.at_level(logging.WARNING), DriveLogReader(damaged) as log:
                metadata = log.metadata()
            assert "damaged" in caplog.text or "unreadable" in caplog.text, (at, flip)
            assert all(
                isinstance(k, str) and isinstance(v, str)
                for record in metadata.values()
                for k, v in record.items()
            )
    caplog.clear()
    with caplog.at_level(logging.WARNING), DriveLogReader(path) as log:
        assert log.metadata() == {"scenario": SCENARIO}
    assert caplog.records == []


def test_a_fifo_is_refused_not_read_forever(tmp_path: Path) -> None:
    fifo = tmp_path / "drive.mcap"
    os.mkfifo(fifo)
    with pytest.raises(LogError, match="not a regular file"):
        DriveLogReader(fifo)


def test_a_failed_run_leaves_an_unfinished_log_with_its_messages(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "drive.mcap"
    messages = sample_messages(30)
    with pytest.raises(RuntimeError, match="simulated failure"), DriveLogWriter(path) as log:
        log.write_metadata("scenario", SCENARIO)
        for topic, log_time, message in messages:
            log.write(topic, log_time, message)
        raise RuntimeError("simulated failure")
    with caplog.at_level(logging.WARNING), DriveLogReader(path) as reader:
        assert not reader.finished
        assert list(reader.messages()) == messages
    assert "salvaged" in caplog.text


def test_binary_topics_get_chunks_of_their_own(tmp_path: Path) -> None:
    """Raw-frame and column blocks never share a chunk with JSON messages (analyze reads
    only them), and every message still comes back in the order written."""
    from service.drivelog.topics import encode_columns, encode_frame_block

    path = tmp_path / "mixed.mcap"
    json_messages = sample_messages(40)
    written = []
    with DriveLogWriter(path, chunk_size=64 * 1024, binary_chunks=True) as log:
        for k in range(0, 40, 10):
            t = np.arange(k, k + 10) * 0.01
            frames = encode_frame_block(
                t, [0x18FF1000] * 10, [True] * 10, [False] * 10, [b"\0" * 8] * 10
            )
            truth = encode_columns({"log_time_ns": (t * 1e9).astype(np.int64), "t": t})
            log.write_encoded(["/can/tx_raw", "/truth_raw"], [k, k], [frames, truth])
            batch = json_messages[k : k + 10]
            log.write_many(batch)
            written += [("/can/tx_raw", k), ("/truth_raw", k)] + [(m[0], m[1]) for m in batch]
    binary = {"/can/tx_raw", "/truth_raw"}
    kinds = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        topic_of = {c.id: c.topic for c in summary.channels.values()}
        for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
            f.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            topics = {
                topic_of[r.channel_id] for r in breakup_chunk(chunk) if isinstance(r, Message)
            }
            assert topics <= binary or not topics & binary, topics
            kinds.append(bool(topics & binary))
        f.seek(0)
        order = [
            (ch.topic, m.log_time)
            for _, ch, m in make_reader(f).iter_messages(log_time_order=False)
        ]
    assert order == written
    assert kinds.count(True) == 4 and kinds.count(False) >= 4


def test_interleaved_binary_blocks_end_no_chunk_by_default(tmp_path: Path) -> None:
    """The service's recorder pattern (JSON frames with a raw block every few hundred):
    without ``binary_chunks`` the chunks are ended by size and sync only."""
    from service.drivelog.topics import encode_frame_block

    path = tmp_path / "recorder.mcap"
    with DriveLogWriter(path, flush_interval_s=3600.0) as log:
        for k in range(50):
            t = np.arange(k * 10, k * 10 + 10) * 0.01
            ids, flags, zeros = [0x18FF1000] * 10, [True] * 10, [b"\0" * 8] * 10
            block = encode_frame_block(t, ids, flags, [False] * 10, zeros)
            record = frame_to_record(float(t[0]), 0x18FF1000, True, False, b"\0" * 8)
            log.write_many([("/can/rx", int(t[0] * 1e9), record)] * 5)
            log.write_encoded("/can/rx_raw", [int(t[0] * 1e9)], [block])
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.chunk_indexes) == 1
