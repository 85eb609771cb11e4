"""The drive log: an MCAP file of JSON messages on the topics of :mod:`service.topics`.

:class:`DriveLogWriter` wraps mcap's :class:`~mcap.writer.Writer` the way its
lifecycle asks (start → register → add → finish) as a context manager, and
bounds what a crash can lose: a background thread ends the open chunk and
fsyncs the file every ``flush_interval_s`` of wall-clock time, and a chunk is
also ended (and synced) as soon as it reaches ``chunk_size``. A process killed
with SIGKILL therefore loses at most the last ``flush_interval_s`` of
messages; a power cut, that plus one fsync.

:class:`DriveLogReader` reads a finished file through its summary and chunk
index, and salvages an unfinished, truncated or damaged one by a sequential
scan: every complete chunk that passes its CRC is returned, a ``logging``
warning says how much was recovered, and truncation never raises.
:func:`read_topic_arrays` is the bulk path for offline analysis (one topic,
NumPy columns).

Times: ``log_time_ns`` is integer nanoseconds on the caller's timebase
(monotonic for the service); message fields follow CLI.md (SI units).
"""

import io
import json
import logging
import math
import os
import struct
import threading
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Self

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Metadata
from mcap.summary import Summary
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from service import __version__
from service.errors import LogError
from service.topics import MESSAGE_ENCODING, SCHEMA_ENCODING, TOPICS

logger = logging.getLogger(__name__)

Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

MAGIC = b"\x89MCAP0\r\n"
_RECORD = struct.Struct("<BQ")  # every record: opcode, length of the body [bytes]
_MESSAGE = struct.Struct("<H4xQ")  # message body: channel id, (sequence), log time [ns]
_MESSAGE_HEAD = 22  # message body bytes before the data: channel 2, sequence 4, times 8 + 8
_CHUNK_HEAD = struct.Struct("<16xQII")  # chunk body: (start, end), uncompressed size, CRC, len
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, CRC
_KNOWN_OPCODES = frozenset(Opcode)
_NO_SIZE_TRIGGER = 2**62  # mcap's own chunk-size trigger is off: DriveLogWriter ends chunks


def _nonfinite_to_null(value: Any) -> Any:
    """``value`` with every NaN and ±∞ replaced by None (JSON has no such numbers)."""
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {key: _nonfinite_to_null(item) for key, item in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [_nonfinite_to_null(item) for item in value]
    return value


def _json_default(value: Any) -> Any:
    """JSON form of the NumPy values a caller may pass (arrays, scalars)."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_json_default)


class DriveLogWriter:
    """Writes a drive log; use as a context manager so that the file is finished.

    :param path: the ``.mcap`` file to create (truncated if it exists).
    :param compression: chunk compression, ``"zstd"``, ``"lz4"`` or ``"none"``.
    :param chunk_size: a chunk is ended once its uncompressed messages reach
        this size [bytes].
    :param flush_interval_s: the open chunk is ended and the file fsynced at
        least this often [s of wall-clock time]; the most a crash can lose.
    :param profile: the MCAP header profile.

    Each topic's schema and channel are registered on first use (topics that
    share a schema share one schema record). Not for use after :meth:`finish`.
    Thread-safe.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        compression: Compression = "zstd",
        chunk_size: int = 1024 * 1024,
        flush_interval_s: float = 1.0,
        profile: str = "rollover",
    ) -> None:
        self.path = Path(path)
        if compression not in _COMPRESSION:
            raise LogError(f"{self.path}: unknown compression {compression!r}")
        if chunk_size <= 0 or not flush_interval_s > 0:
            raise LogError(
                f"{self.path}: chunk_size ({chunk_size} B) and flush_interval_s "
                f"({flush_interval_s} s) must be positive"
            )
        self._chunk_size = chunk_size
        self._flush_interval_s = flush_interval_s
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 -- closed by finish()
        except OSError as exc:
            raise LogError(f"{self.path}: cannot create drive log: {exc.strerror}") from exc
        self._writer = Writer(
            self._file, chunk_size=_NO_SIZE_TRIGGER, compression=_COMPRESSION[compression]
        )
        self._writer.start(profile, f"rollover-warning/{__version__} {LIBRARY_IDENTIFIER}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._chunk_bytes = 0  # message bytes in the open chunk
        self._unsynced = False  # bytes handed to the OS but not yet fsynced
        self._closed = False
        self._error: OSError | None = None  # raised from the sync thread
        self._lock = threading.Lock()
        self._sync_now = threading.Event()
        self.flush()  # the header is on disk at once: a log killed early is still MCAP
        self._syncer = threading.Thread(
            target=self._sync_loop, name=f"drivelog-sync:{self.path.name}", daemon=True
        )
        self._syncer.start()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.finish()

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        """Append one message (a JSON-serialisable mapping; NumPy values allowed).

        NaN and ±∞ are written as ``null`` (JSON has no such numbers); the
        schemas mark the fields where that is expected (``"default": null``).

        :param topic: one of :data:`service.topics.TOPICS`.
        :param log_time_ns: log (and publish) time [ns], 0 ≤ t < 2⁶⁴.
        :raises LogError: unknown topic, bad time, a value JSON cannot hold,
            a closed writer or a failed disk write.
        """
        try:
            try:
                text = _ENCODER.encode(message)
            except ValueError:  # a NaN or ±∞: rare, so only then walk the message
                text = _ENCODER.encode(_nonfinite_to_null(message))
        except (TypeError, ValueError, RecursionError) as exc:
            raise LogError(f"{self.path}: message on {topic} is not valid JSON: {exc}") from exc
        data = text.encode()
        if not 0 <= log_time_ns < 2**64:
            raise LogError(f"{self.path}: log time {log_time_ns} ns on {topic} is out of range")
        with self._lock:
            self._check_open()
            channel_id = self._channels.get(topic) or self._register(topic)
            self._writer.add_message(channel_id, log_time_ns, data, log_time_ns)
            self._chunk_bytes += len(data) + _RECORD.size + _MESSAGE_HEAD
            if self._chunk_bytes >= self._chunk_size:
                self._end_chunk()
                self._sync_now.set()

    def write_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (e.g. ``"scenario"`` → ``{"name": …, "seed": …}``); synced at once.

        :raises LogError: a key or value that is not a ``str``, or a closed writer.
        """
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise LogError(f"{self.path}: metadata {name!r} must map str to str: {data!r}")
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, dict(data))  # written outside any chunk
            self._file.flush()
            self._unsynced = True
        self._sync_now.set()

    def flush(self) -> None:
        """End the open chunk and fsync the file now (the sync thread does this on its own)."""
        with self._lock:
            self._check_open()
            self._end_chunk()
            fd = self._file.fileno()
            self._unsynced = False
        self._fsync(fd)

    def finish(self) -> None:
        """Write the last chunk, the summary and the index, fsync and close; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._sync_now.set()
        self._syncer.join()
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            raise LogError(f"{self.path}: cannot finish drive log: {exc.strerror}") from exc
        finally:
            self._file.close()

    def _check_open(self) -> None:
        if self._error is not None:
            raise LogError(f"{self.path}: drive log write failed: {self._error}") from self._error
        if self._closed:
            raise LogError(f"{self.path}: drive log is finished")

    def _register(self, topic: str) -> int:
        """Register the schema (once per schema) and the channel of ``topic``; lock held."""
        spec = TOPICS.get(topic)
        if spec is None:
            raise LogError(f"{self.path}: unknown drive log topic {topic!r}; known: {list(TOPICS)}")
        schema_id = self._schemas.get(spec.schema_name)
        if schema_id is None:
            schema = json.dumps(spec.schema, separators=(",", ":")).encode()
            schema_id = self._writer.register_schema(spec.schema_name, SCHEMA_ENCODING, schema)
            self._schemas[spec.schema_name] = schema_id
        channel_id = self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id)
        self._channels[topic] = channel_id
        return channel_id

    def _end_chunk(self) -> None:
        """End the open chunk (if it holds a message) and hand every byte to the OS; lock held.

        ``Writer.flush()`` (mcap ≥ 1.6) is the one way mcap's Python writer ends a
        chunk before its size trigger; it also flushes the file object.
        """
        try:
            self._writer.flush()
        except OSError as exc:
            self._error = exc
            raise LogError(f"{self.path}: drive log write failed: {exc.strerror}") from exc
        self._chunk_bytes = 0
        self._unsynced = True

    def _fsync(self, fd: int) -> None:
        try:
            os.fsync(fd)
        except OSError as exc:
            self._error = exc
            raise LogError(f"{self.path}: fsync failed: {exc.strerror}") from exc

    def _sync_loop(self) -> None:
        """Every ``flush_interval_s``: end the open chunk and fsync; on a full chunk: fsync now.

        The fsync runs without the lock, so writers are not held up by the disk.
        finish() joins this thread before it closes the file.
        """
        while True:
            chunk_full = self._sync_now.wait(self._flush_interval_s)
            self._sync_now.clear()
            with self._lock:
                if self._closed or self._error is not None:
                    return
                try:
                    if self._chunk_bytes and not chunk_full:
                        self._end_chunk()
                except LogError:
                    logger.exception("%s: drive log sync failed; writes will fail", self.path)
                    return
                if not self._unsynced:
                    continue
                self._unsynced = False
                fd = self._file.fileno()
            try:
                self._fsync(fd)
            except LogError:
                logger.exception("%s: drive log sync failed; writes will fail", self.path)
                return


class _CorruptChunk(Exception):
    """A chunk that cannot be decompressed, fails its CRC or is malformed."""


def _decompress(body: bytes) -> bytes:
    """The records of a chunk record's body, checked against its size and CRC."""
    try:
        size, crc, name_len = _CHUNK_HEAD.unpack_from(body)
        compression = body[_CHUNK_HEAD.size : _CHUNK_HEAD.size + name_len].decode()
        data_at = _CHUNK_HEAD.size + name_len + 8
        (data_len,) = struct.unpack_from("<Q", body, data_at - 8)
        data = body[data_at : data_at + data_len]
        if len(data) != data_len:
            raise _CorruptChunk(f"data length {data_len} B exceeds the record")
        if compression == "zstd":
            records = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        elif compression == "lz4":
            records = lz4.frame.decompress(data)
        elif compression == "":
            records = data
        else:
            raise _CorruptChunk(f"unknown compression {compression!r}")
    except (struct.error, ValueError, zstandard.ZstdError, RuntimeError) as exc:
        raise _CorruptChunk(f"{type(exc).__name__}: {exc}") from exc
    if len(records) != size or (crc and zlib.crc32(records) != crc):
        raise _CorruptChunk("size or CRC mismatch")
    return records


def _chunk_messages(
    records: bytes, channels: dict[int, str], topics: frozenset[str] | None
) -> tuple[list[tuple[str, int, bytes]], int]:
    """The (topic, log time [ns], JSON bytes) of a chunk's messages on ``topics``, and
    the number of messages dropped for an unknown channel. Learns channels as it goes.
    """
    messages: list[tuple[str, int, bytes]] = []
    orphans = 0
    pos = 0
    try:
        while pos < len(records):
            opcode, length = _RECORD.unpack_from(records, pos)
            body, pos = pos + _RECORD.size, pos + _RECORD.size + length
            if opcode == Opcode.MESSAGE:
                channel_id, log_time = _MESSAGE.unpack_from(records, body)
                topic = channels.get(channel_id)
                if topic is None:
                    orphans += 1
                elif topics is None or topic in topics:
                    messages.append((topic, log_time, records[body + _MESSAGE_HEAD : pos]))
            elif opcode == Opcode.CHANNEL:
                channel = Channel.read(ReadDataStream(io.BytesIO(records[body:pos])))
                channels[channel.id] = channel.topic
    except (struct.error, McapError, UnicodeDecodeError) as exc:
        raise _CorruptChunk(f"malformed records: {exc}") from exc
    if pos != len(records):
        raise _CorruptChunk("last record overruns the chunk")
    return messages, orphans


def _column_layout(topic: str, field: str, schema: dict[str, Any]) -> tuple[type, tuple[int, ...]]:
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
    :raises LogError: the file does not exist, cannot be read or is not MCAP
        (its first bytes are not the MCAP magic). A file that stops anywhere
        (even inside the magic) is salvaged instead.

    ``finished`` tells whether the summary and index were found intact.
    Messages come in file order (the order they were written).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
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
        """Yield ``(topic, log_time_ns, message)`` for every message (on ``topics``, if given)."""
        for batch in self._chunks(topics):
            for topic, log_time, data in batch:
                yield topic, log_time, json.loads(data)

    def topics(self) -> dict[str, int]:
        """Topic → number of messages (a salvaged file is scanned, without JSON decoding)."""
        if self._summary is None:
            counts: dict[str, int] = {}
            for batch in self._chunks(None):
                for topic, _, _ in batch:
                    counts[topic] = counts.get(topic, 0) + 1
            return counts
        stats = self._summary.statistics
        per_channel = stats.channel_message_counts if stats else {}
        return {ch.topic: per_channel.get(ch.id, 0) for ch in self._summary.channels.values()}

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata record name → its key/value pairs (a later record of a name wins)."""
        if self._summary is not None:
            self._file.seek(0)
            return {m.name: m.metadata for m in make_reader(self._file).iter_metadata()}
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
        spec = TOPICS.get(topic)
        if spec is None:
            raise LogError(f"{self.path}: unknown drive log topic {topic!r}")
        properties = spec.schema["properties"]
        layout: dict[str, tuple[type, tuple[int, ...]]] = {}
        for field in fields:
            if field not in properties:
                raise LogError(f"{self.path}: topic {topic} has no field {field!r}")
            layout[field] = _column_layout(topic, field, properties[field])
        times: list[int] = []
        parts: dict[str, list[np.ndarray]] = {field: [] for field in fields}
        for batch in self._chunks([topic]):
            times.extend(log_time for _, log_time, _ in batch)
            decoded = json.loads(b"[" + b",".join(data for _, _, data in batch) + b"]")
            for field, (dtype, shape) in layout.items():
                # one array per chunk: keeps few Python objects alive (the GC stays cheap)
                try:
                    column = np.array([message[field] for message in decoded], dtype=dtype)
                    parts[field].append(column.reshape(len(decoded), *shape))
                except KeyError as exc:
                    raise LogError(f"{self.path}: a {topic} message lacks field {exc}") from exc
                except (ValueError, TypeError) as exc:
                    raise LogError(f"{self.path}: {topic} field {field!r}: {exc}") from exc
        out = {"log_time_ns": np.array(times, dtype=np.int64)}
        for field, (dtype, shape) in layout.items():
            out[field] = np.concatenate([np.empty((0, *shape), dtype), *parts[field]])
        return out

    def _read_summary(self) -> Summary | None:
        """The summary of a finished file whose footer and summary CRC check out, else None."""
        footer_at = self._size - len(MAGIC) - _FOOTER.size
        if footer_at < len(MAGIC):
            return None
        self._file.seek(footer_at)
        tail = self._file.read(_FOOTER.size + len(MAGIC))
        opcode, length, start, _, crc = _FOOTER.unpack_from(tail)
        if tail[_FOOTER.size :] != MAGIC or opcode != Opcode.FOOTER or length != _FOOTER.size - 9:
            return None
        if not len(MAGIC) <= start < footer_at:
            return None  # no summary section: read sequentially (this is not damage)
        self._file.seek(start)
        summary = self._file.read(footer_at - start)
        if crc and zlib.crc32(tail[: _FOOTER.size - 4], zlib.crc32(summary)) != crc:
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
                batch, lost = _chunk_messages(_decompress(body), channels, wanted)
            except _CorruptChunk as exc:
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
            header = self._file.read(_RECORD.size)
            if len(header) < _RECORD.size:
                return
            opcode, length = _RECORD.unpack(header)
            end = pos + _RECORD.size + length
            if opcode not in _KNOWN_OPCODES or end > self._size:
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
        """Chunks found through the index, skipping those without a wanted channel."""
        channels = {ch.id: ch.topic for ch in summary.channels.values()}
        wanted_ids = None if wanted is None else {i for i, t in channels.items() if t in wanted}
        for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
            offsets = index.message_index_offsets
            if wanted_ids is not None and offsets and wanted_ids.isdisjoint(offsets):
                continue
            self._file.seek(index.chunk_start_offset)
            record = self._file.read(index.chunk_length)
            try:
                if len(record) < _RECORD.size or _RECORD.unpack_from(record) != (
                    Opcode.CHUNK,
                    index.chunk_length - _RECORD.size,
                ):
                    raise _CorruptChunk("the index points to no chunk")
                batch, _ = _chunk_messages(_decompress(record[_RECORD.size :]), channels, wanted)
            except _CorruptChunk as exc:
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
