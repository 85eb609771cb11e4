"""The drive-log reader: finished files through their summary and index, damaged ones
salvaged by a sequential scan (:mod:`service.drivelog`)."""

import base64
import binascii
import io
import logging
import os
import stat
import struct
import zlib
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import orjson
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Metadata,
)
from mcap.summary import Summary

from service.drivelog.chunks import (
    MAX_CHUNK_BYTES,
    CorruptChunk,
    chunk_messages,
    decompress,
    indexed_messages,
)
from service.drivelog.records import DATA_END, FOOTER, KNOWN_OPCODES, MAGIC, RECORD
from service.drivelog.topics import (
    BINARY_ENCODINGS,
    COLUMN_TOPICS,
    RAW_TOPICS,
    TOPICS,
    FrameBlock,
    decode_columns,
    decode_frame_block,
)
from service.errors import LogError

logger = logging.getLogger(__name__)


def column_layout(topic: str, field: str, schema: dict[str, Any]) -> tuple[type, tuple[int, ...]]:
    """NumPy dtype and per-message shape of a field, from its JSON Schema."""
    shape: tuple[int, ...] = ()
    if schema["type"] == "array":
        shape, schema = (schema["maxItems"],), schema["items"]
    kinds = {"number": np.float64, "integer": np.int64, "boolean": np.bool_, "string": np.str_}
    if schema["type"] not in kinds:
        raise LogError(f"{topic} field {field!r} is an {schema['type']}; read it with messages()")
    return kinds[schema["type"]], shape  # NumPy turns a null number into NaN


class DriveLogReader:
    """Reads a drive log, finished or not; use as a context manager.

    :param path: the ``.mcap`` file.
    :param max_chunk_bytes: the cap on a chunk's uncompressed size [bytes], declared
        and actual (:data:`~service.drivelog.chunks.MAX_CHUNK_BYTES` by default); a
        larger chunk is skipped with a warning, as a corrupt one is.
    :raises LogError: the file does not exist, cannot be read or is not MCAP
        (its first bytes are not the MCAP magic). A file that stops anywhere
        (even inside the magic) is salvaged instead.

    ``finished`` tells whether the summary and index were found intact.
    Messages come in file order (the order they were written).
    """

    def __init__(
        self, path: str | os.PathLike[str], *, max_chunk_bytes: int = MAX_CHUNK_BYTES
    ) -> None:
        self.path = Path(path)
        self.max_chunk_bytes = max_chunk_bytes
        try:
            if not stat.S_ISREG(os.stat(self.path).st_mode):  # a FIFO would block the open
                raise LogError(f"{self.path}: not a regular file")
            self._file = open(self.path, "rb")  # noqa: SIM115 -- closed by close()
        except OSError as exc:
            raise LogError(f"{self.path}: cannot open drive log: {exc.strerror}") from exc
        try:
            head = self._file.read(len(MAGIC))
            if not MAGIC.startswith(head):
                raise LogError(f"{self.path}: not an MCAP file (bad magic {head!r})")
            self._size = os.fstat(self._file.fileno()).st_size
            self._summary = self._read_summary()
        except BaseException:
            self._file.close()
            raise
        self.finished = self._summary is not None
        self._scanned_topics: dict[str, int] | None = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def messages(
        self, topics: Iterable[str] | None = None
    ) -> Iterator[tuple[str, int, dict[str, Any]]]:
        """Yield ``(topic, log_time_ns, message)`` for every JSON message (on ``topics``, if
        given); the binary raw-frame topics are read with :meth:`frame_blocks`."""
        binary = BINARY_ENCODINGS
        wanted = [t for t in topics if t not in binary] if topics is not None else None
        for batch in self._chunks(wanted):
            for topic, log_time, data in batch:
                if topic not in binary:
                    yield topic, log_time, orjson.loads(data)

    def frame_blocks(self, topic: str) -> Iterator[FrameBlock]:
        """The CAN frames of ``topic`` as blocks of arrays, in file order, streaming.

        A raw-frame topic (:data:`service.drivelog.topics.RAW_TOPICS`) gives one block per
        message; a JSON frame topic (``/can/rx``, ``/can/tx``) one block per chunk
        (its records decoded in one orjson call). The bulk path of ``analyze``.

        :raises LogError: a message that is not a frame (record or block).
        """
        if topic in RAW_TOPICS:
            for batch in self._chunks([topic]):
                for _, _, data in batch:
                    yield decode_frame_block(data)
            return
        if topic not in ("/can/rx", "/can/tx"):
            raise LogError(f"{self.path}: {topic} is not a CAN frame topic")
        for batch in self._chunks([topic]):
            if not batch:
                continue
            records = orjson.loads(b"[" + b",".join(data for _, _, data in batch) + b"]")
            try:
                block = FrameBlock.from_columns(
                    [r["timestamp"] for r in records],
                    [r["id"] for r in records],
                    [r["is_extended"] for r in records],
                    [r["is_error"] for r in records],
                    [base64.b64decode(r["data"], validate=True) for r in records],
                )
            except (KeyError, TypeError, ValueError, binascii.Error) as exc:
                raise LogError(f"{self.path}: a {topic} message is not a CAN frame: {exc}") from exc
            yield block

    def topics(self) -> dict[str, int]:
        """Topic → number of messages (a salvaged file is scanned, without JSON decoding)."""
        if self._summary is None:
            if self._scanned_topics is None:  # one scan (and one salvage warning) per reader
                counts: dict[str, int] = {}
                for batch in self._chunks(None):
                    for topic, _, _ in batch:
                        counts[topic] = counts.get(topic, 0) + 1
                self._scanned_topics = counts
            return dict(self._scanned_topics)
        stats = self._summary.statistics
        per_channel = stats.channel_message_counts if stats else {}
        return {ch.topic: per_channel.get(ch.id, 0) for ch in self._summary.channels.values()}

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata record name → its key/value pairs (a later record of a name wins).

        Metadata records have no CRC of their own: in a finished file they are
        read through the index when the data section passes its CRC (files
        written before it was recorded: always), else record by record with a
        warning that their values may be damaged; a record that cannot be
        parsed is skipped with a warning, never raised.
        """
        if self._summary is not None:
            if self._data_section_intact():
                self._file.seek(0)
                try:
                    return {m.name: m.metadata for m in make_reader(self._file).iter_metadata()}
                except (McapError, UnicodeDecodeError, struct.error, ValueError) as exc:
                    logger.warning(
                        "%s: metadata index unreadable (%s); reading record by record",
                        self.path,
                        exc,
                    )
            else:
                logger.warning(
                    "%s: the data section fails its CRC (damage: chunks are checked on their "
                    "own, metadata records are not); metadata values may be damaged",
                    self.path,
                )
        found: dict[str, dict[str, str]] = {}
        for _, offset, body in self._scan(frozenset({Opcode.METADATA})):
            try:
                record = Metadata.read(ReadDataStream(io.BytesIO(body)))
            except (McapError, UnicodeDecodeError, struct.error) as exc:
                logger.warning(
                    "%s: metadata record at byte %d unreadable: %s", self.path, offset, exc
                )
                continue
            found[record.name] = record.metadata
        return found

    def arrays(self, topic: str, fields: Sequence[str]) -> dict[str, np.ndarray]:
        """Columns of one topic: ``log_time_ns`` (int64 [ns]) and each field in ``fields``.

        Dtypes follow the schema: number → float64 (null → NaN), integer →
        int64, boolean → bool, string → str; a fixed-length array field gives
        shape (n, length).

        :raises LogError: unknown topic or field, an object field, or messages
            that do not fit the schema.
        """
        layout = self._layout(topic, fields)
        parts: dict[str, list[np.ndarray]] = {"log_time_ns": [], **{f: [] for f in fields}}
        for block in self.array_blocks(topic, fields):
            for key, column in block.items():
                parts[key].append(column)
        out = {"log_time_ns": np.concatenate([np.empty(0, np.int64), *parts["log_time_ns"]])}
        for field, (dtype, shape) in layout.items():
            out[field] = np.concatenate([np.empty((0, *shape), dtype), *parts[field]])
        return out

    def array_blocks(self, topic: str, fields: Sequence[str]) -> Iterator[dict[str, np.ndarray]]:
        """:meth:`arrays`, one chunk at a time (streaming: memory bounded by a chunk); from
        the topic's column-block twin (:data:`service.drivelog.topics.COLUMN_TOPICS`) when the file
        has one, one block per twin message."""
        layout = self._layout(topic, fields)
        twin = next((raw for raw, json_topic in COLUMN_TOPICS.items() if json_topic == topic), None)
        if twin is not None and self.topics().get(twin, 0) > 0:
            yield from self._column_blocks(twin, layout)
            return
        for batch in self._chunks([topic]):
            times = np.array([log_time for _, log_time, _ in batch], dtype=np.int64)
            decoded = orjson.loads(b"[" + b",".join(data for _, _, data in batch) + b"]")
            block = {"log_time_ns": times}
            for field, (dtype, shape) in layout.items():
                # one array per chunk: keeps few Python objects alive (the GC stays cheap)
                try:
                    column = np.array([message[field] for message in decoded], dtype=dtype)
                    block[field] = column.reshape(len(decoded), *shape)
                except KeyError as exc:
                    raise LogError(f"{self.path}: a {topic} message lacks field {exc}") from exc
                except (ValueError, TypeError) as exc:
                    raise LogError(f"{self.path}: {topic} field {field!r}: {exc}") from exc
            yield block

    def _column_blocks(
        self, twin: str, layout: dict[str, tuple[type, tuple[int, ...]]]
    ) -> Iterator[dict[str, np.ndarray]]:
        """The fields of ``layout`` from the column blocks of ``twin``."""
        for batch in self._chunks([twin]):
            for _, _, data in batch:
                columns = decode_columns(data)
                try:
                    block = {"log_time_ns": columns["log_time_ns"].astype(np.int64)}
                    n = block["log_time_ns"].shape[0]
                    for field, (dtype, shape) in layout.items():
                        block[field] = columns[field].astype(dtype).reshape(n, *shape)
                except KeyError as exc:
                    raise LogError(f"{self.path}: a {twin} block lacks column {exc}") from exc
                except ValueError as exc:
                    raise LogError(f"{self.path}: {twin} block: {exc}") from exc
                yield block

    def _layout(self, topic: str, fields: Sequence[str]) -> dict[str, tuple[type, tuple[int, ...]]]:
        """dtype and per-message shape of each field of ``topic`` (from its schema)."""
        spec = TOPICS.get(topic)
        if spec is None:
            raise LogError(f"{self.path}: unknown drive log topic {topic!r}")
        properties = spec.schema["properties"]
        layout: dict[str, tuple[type, tuple[int, ...]]] = {}
        for field in fields:
            if field not in properties:
                raise LogError(f"{self.path}: topic {topic} has no field {field!r}")
            layout[field] = column_layout(topic, field, properties[field])
        return layout

    def _data_section_intact(self) -> bool:
        """The data section of a finished file matches the CRC of its data end record
        (True when the writer recorded none: a CRC of 0)."""
        assert self._summary is not None
        self._file.seek(self._size - len(MAGIC) - FOOTER.size)
        _, _, summary_start, _, _ = FOOTER.unpack(self._file.read(FOOTER.size))
        data_end = summary_start - DATA_END.size
        if data_end < len(MAGIC):
            return False
        self._file.seek(data_end)
        opcode, length, expected = DATA_END.unpack(self._file.read(DATA_END.size))
        if opcode != Opcode.DATA_END or length != DATA_END.size - RECORD.size:
            return False
        if expected == 0:
            return True
        self._file.seek(0)
        crc, left = 0, data_end
        while left > 0:
            block = self._file.read(min(left, 1 << 20))
            if not block:
                return False
            crc, left = zlib.crc32(block, crc), left - len(block)
        return crc == expected

    def _read_summary(self) -> Summary | None:
        """The summary of a finished file whose footer and summary CRC check out, else None."""
        footer_at = self._size - len(MAGIC) - FOOTER.size
        if footer_at < len(MAGIC):
            return None
        self._file.seek(footer_at)
        tail = self._file.read(FOOTER.size + len(MAGIC))
        opcode, length, start, _, crc = FOOTER.unpack_from(tail)
        if tail[FOOTER.size :] != MAGIC or opcode != Opcode.FOOTER or length != FOOTER.size - 9:
            return None
        if not len(MAGIC) <= start < footer_at:
            return None  # no summary section: read sequentially (this is not damage)
        self._file.seek(start)
        summary = self._file.read(footer_at - start)
        if crc and zlib.crc32(tail[: FOOTER.size - 4], zlib.crc32(summary)) != crc:
            logger.warning("%s: summary fails its CRC; reading the file sequentially", self.path)
            return None
        self._file.seek(0)
        try:
            parsed = make_reader(self._file).get_summary()
        except (McapError, struct.error, UnicodeDecodeError) as exc:
            logger.warning("%s: summary unreadable (%s); reading sequentially", self.path, exc)
            return None
        stats = parsed.statistics if parsed else None
        if stats and stats.message_count and not parsed.chunk_indexes:
            raise LogError(f"{self.path}: messages outside chunks; not a drive log")
        return parsed

    def _chunks(self, topics: Iterable[str] | None) -> Iterator[list[tuple[str, int, bytes]]]:
        """Per chunk, the (topic, log time [ns], JSON bytes) of its messages on ``topics``.

        Corrupt chunks are skipped with a warning; after the last chunk of a
        salvaged file, a warning says how much was recovered.
        """
        wanted = None if topics is None else frozenset(topics)
        if self._summary is not None:
            yield from self._indexed_chunks(self._summary, wanted)
            return
        channels: dict[int, str] = {}
        chunks = messages = orphans = corrupt = 0
        for opcode, offset, body in self._scan(frozenset({Opcode.CHUNK, Opcode.MESSAGE})):
            if opcode == Opcode.MESSAGE:
                raise LogError(f"{self.path}: message outside a chunk; not a drive log")
            try:
                batch, lost = chunk_messages(
                    decompress(body, self.max_chunk_bytes), channels, wanted
                )
            except CorruptChunk as exc:
                logger.warning(
                    "%s: chunk at byte %d is corrupt (%s); skipped", self.path, offset, exc
                )
                corrupt += 1
                continue
            chunks += 1
            messages += len(batch)
            orphans += lost
            yield batch
        logger.warning(
            "%s: drive log without a usable summary (%s): salvaged %d messages from %d chunks "
            "in the first %d of %d bytes; %d corrupt chunks skipped, %d messages of lost "
            "channels dropped",
            self.path,
            "data section complete" if self._scan_complete else "unfinished or truncated",
            messages,
            chunks,
            self._scan_end,
            self._size,
            corrupt,
            orphans,
        )

    def _scan(self, opcodes: frozenset[int]) -> Iterator[tuple[int, int, bytes]]:
        """Walk the data section; yield (opcode, offset, body) of each complete record in
        ``opcodes``. Stops at its end (``_scan_complete``) or at the first incomplete or
        unknown record; ``_scan_end`` is the offset [bytes] where the walk stopped.
        """
        self._scan_complete = False
        pos = len(MAGIC)
        while True:
            self._scan_end = pos
            self._file.seek(pos)  # the consumer may have moved the file between records
            header = self._file.read(RECORD.size)
            if len(header) < RECORD.size:
                return
            opcode, length = RECORD.unpack(header)
            end = pos + RECORD.size + length
            if opcode not in KNOWN_OPCODES or end > self._size:
                return
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self._scan_complete = True
                return
            if opcode in opcodes:
                yield opcode, pos, self._file.read(length)
            pos = end

    def _indexed_chunks(
        self, summary: Summary, wanted: frozenset[str] | None
    ) -> Iterator[list[tuple[str, int, bytes]]]:
        """Chunks found through the index, skipping those without a wanted channel.

        With ``wanted`` topics, a chunk's messages are picked through its
        message index (no walk over the records of other topics, e.g. the
        /can/tx frames between /truth samples); a message index that does not
        match the chunk's records (it is outside every CRC) falls back to the
        walk, with a warning.
        """
        channels = {ch.id: ch.topic for ch in summary.channels.values()}
        wanted_ids = None if wanted is None else {i for i, t in channels.items() if t in wanted}
        for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
            offsets = index.message_index_offsets
            if wanted_ids is not None and offsets and wanted_ids.isdisjoint(offsets):
                continue
            use_index = wanted_ids is not None and bool(offsets)
            self._file.seek(index.chunk_start_offset)
            record = self._file.read(
                index.chunk_length + (index.message_index_length if use_index else 0)
            )
            try:
                if len(record) < RECORD.size or RECORD.unpack_from(record) != (
                    Opcode.CHUNK,
                    index.chunk_length - RECORD.size,
                ):
                    raise CorruptChunk("the index points to no chunk")
                records = decompress(record[RECORD.size : index.chunk_length], self.max_chunk_bytes)
                batch = None
                if use_index:
                    assert wanted_ids is not None
                    region_start = index.chunk_start_offset + index.chunk_length
                    picks = {
                        ch: at - region_start for ch, at in offsets.items() if ch in wanted_ids
                    }
                    batch = indexed_messages(
                        records, memoryview(record)[index.chunk_length :], picks, channels
                    )
                    if batch is None:
                        logger.warning(
                            "%s: message index of the chunk at byte %d does not match it; "
                            "reading the chunk record by record",
                            self.path,
                            index.chunk_start_offset,
                        )
                if batch is None:
                    batch, _ = chunk_messages(records, channels, wanted)
            except CorruptChunk as exc:
                logger.warning(
                    "%s: chunk at byte %d (log time %d..%d ns) is corrupt (%s); skipped",
                    self.path,
                    index.chunk_start_offset,
                    index.message_start_time,
                    index.message_end_time,
                    exc,
                )
                continue
            yield batch


def read_topic_arrays(
    path: str | os.PathLike[str], topic: str, fields: Sequence[str]
) -> dict[str, np.ndarray]:
    """:meth:`DriveLogReader.arrays` of one file: the bulk path of offline analysis."""
    with DriveLogReader(path) as reader:
        return reader.arrays(topic, fields)
