"""The drive-log writer: mcap's lifecycle as a context manager, what a crash can lose bounded
by a sync thread (:mod:`service.drivelog`)."""

import contextlib
import json
import logging
import os
import threading
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from mcap.writer import LIBRARY_IDENTIFIER

from service import __version__
from service.drivelog.mcapfile import ChunkedMcapFile
from service.drivelog.records import COMPRESSIONS, BadLogTime, Compression, encode_json
from service.drivelog.topics import (
    BINARY_ENCODINGS,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    TOPICS,
)
from service.errors import LogError

logger = logging.getLogger(__name__)


class DriveLogWriter:
    """Writes a drive log; use as a context manager: the file is finished when the block
    ends normally and :meth:`abandon`-ed (left unfinished, its messages kept) when it
    raises, so that a failed run never leaves a complete-looking log.

    :param path: the ``.mcap`` file to create (truncated if it is a regular file; never
        opened through a symlink).
    :param exclusive: fail (``LogError`` from ``FileExistsError``) if ``path`` exists.
    :param compression: chunk compression, ``"zstd"``, ``"lz4"`` or ``"none"``.
    :param chunk_size: a chunk is ended once its uncompressed message records
        reach this size [bytes].
    :param chunk_window_s: if given, a chunk holds the messages of one window of log time
        ``[k·w, (k + 1)·w)`` [s] only (it is ended before a message of another): what one
        damaged chunk can lose, when its binary blocks keep to the same windows (the
        simulator, which writes a drive in much less than its duration).
    :param flush_interval_s: the open chunk is ended and the file fsynced at
        least this often [s of wall-clock time]; the most a crash can lose.
    :param profile: the MCAP header profile.
    :param binary_chunks: put the binary topics' messages in chunks of their own (the
        simulator, which writes each kind in batches of its own: ``analyze`` then reads
        a tenth of the file); off for the service's recorder, which interleaves a raw
        block every 0.5 s with its JSON and would end four times as many chunks.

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
        chunk_window_s: float | None = None,
        flush_interval_s: float = 1.0,
        profile: str = "rollover",
        binary_chunks: bool = False,
        exclusive: bool = False,
    ) -> None:
        self.path = Path(path)
        self._binary_chunks = binary_chunks
        if compression not in COMPRESSIONS:
            raise LogError(f"{self.path}: unknown compression {compression!r}")
        window_ok = chunk_window_s is None or chunk_window_s >= 1e-9
        if chunk_size <= 0 or not flush_interval_s > 0 or not window_ok:
            raise LogError(
                f"{self.path}: chunk_size ({chunk_size} B), chunk_window_s ({chunk_window_s} s) "
                f"and flush_interval_s ({flush_interval_s} s) must be positive"
            )
        self._chunk_size = chunk_size
        self._chunk_window_ns = None if chunk_window_s is None else round(chunk_window_s * 1e9)
        self._flush_interval_s = flush_interval_s
        flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | (os.O_EXCL if exclusive else os.O_TRUNC)
        try:
            self._file = os.fdopen(os.open(self.path, flags, 0o644), "wb")
        except OSError as exc:
            raise LogError(f"{self.path}: cannot create drive log: {exc.strerror}") from exc
        library = f"rollover-warning/{__version__} {LIBRARY_IDENTIFIER}"
        self._mcap = ChunkedMcapFile(self._file, compression, profile, library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._binary_ids: set[int] = set()
        """Channels of the binary topics (raw frames, column blocks)."""
        self._chunk_binary = False
        """The open chunk holds binary messages (else JSON ones)."""
        self._size = 0  # bytes handed to the OS (after the last chunk ended) [bytes]
        self._unsynced = False  # bytes handed to the OS but not yet fsynced
        self._closed = False
        self._error: OSError | None = None  # raised from the sync thread
        self._lock = threading.Lock()
        self._sync_now = threading.Event()
        try:
            self.flush()  # the header is on disk at once: a log killed early is still MCAP
        except LogError:
            self._closed = True
            self._close_file()
            self.path.unlink(missing_ok=True)  # no empty drive log left by a full disk
            raise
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
        if exc_type is None:
            self.finish()
        else:
            self.abandon()

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> None:
        """Append one message (a JSON-serialisable mapping; NumPy values allowed).

        NaN and ±∞ are written as ``null`` (JSON has no such numbers); the
        schemas mark the fields where that is expected (``"default": null``).

        :param topic: one of :data:`service.drivelog.topics.TOPICS`.
        :param log_time_ns: log (and publish) time [ns], an integer 0 ≤ t < 2⁶⁴.
        :raises LogError: unknown topic, bad time, a value JSON cannot hold,
            a closed writer or a failed disk write.
        """
        self.write_many(((topic, log_time_ns, message),))

    def write_many(self, messages: Iterable[tuple[str, int, Mapping[str, Any] | bytes]]) -> None:
        """Append ``(topic, log_time_ns, message)`` items in order, as :meth:`write` does each.

        A message given as ``bytes`` is written as it is (a raw-frame block of
        :func:`service.drivelog.topics.encode_frame_block`, or JSON already encoded).

        One lock and one pass for the batch, and a chunk may end inside it as
        between :meth:`write` calls. On an error (see :meth:`write`) the items
        before the bad one are written, the rest are not.
        """
        topics: list[str] = []
        log_times: list[int] = []
        data: list[bytes] = []
        error: LogError | None = None
        for topic, log_time_ns, message in messages:
            try:
                encoded = message if isinstance(message, bytes) else encode_json(message)
            except (TypeError, ValueError, RecursionError) as exc:
                error = LogError(f"{self.path}: message on {topic} is not valid JSON: {exc}")
                error.__cause__ = exc
                break
            topics.append(topic)
            log_times.append(log_time_ns)
            data.append(encoded)
        self.write_encoded(topics, log_times, data)
        if error is not None:
            raise error

    def write_encoded(
        self, topics: str | Sequence[str], log_times_ns: Sequence[int], data: Sequence[bytes]
    ) -> None:
        """Append messages already encoded by :func:`encode_json`: ``data[i]`` at
        ``log_times_ns[i]`` [ns] on ``topics[i]`` (or all on ``topics``, one topic).

        The bulk path of the simulator: a producer that encodes each message
        as it builds it keeps no Python containers alive for the batch, so
        the garbage collector stays idle. The bytes are not checked here.

        :raises LogError: as :meth:`write`; the messages before the bad one are written.
        """
        if isinstance(topics, str):
            topics = [topics] * len(data)
        if not len(topics) == len(log_times_ns) == len(data):
            raise LogError(
                f"{self.path}: {len(topics)} topics, {len(log_times_ns)} times and "
                f"{len(data)} messages"
            )
        with self._lock:
            self._check_open()
            channels = self._channels
            error: LogError | None = None
            channel_ids: list[int] = []
            try:
                for topic in topics:
                    channel_ids.append(channels.get(topic) or self._register(topic))
            except LogError as exc:
                error = exc  # the messages before it are written
            done = 0
            binary = self._binary_ids if self._binary_chunks else frozenset()
            while done < len(channel_ids):
                kind = channel_ids[done] in binary
                if self._mcap.chunk_messages and kind != self._chunk_binary:
                    self._end_chunk()  # binary topics in chunks of their own (module docstring)
                self._chunk_binary = kind
                run = done + 1
                while run < len(channel_ids) and (channel_ids[run] in binary) == kind:
                    run += 1
                try:
                    done = self._mcap.add_messages(
                        channel_ids[:run],
                        log_times_ns,
                        data,
                        done,
                        self._chunk_size,
                        self._chunk_window_ns,
                    )
                except BadLogTime as exc:
                    channel_id, bad = exc.args
                    topic = next(t for t, i in channels.items() if i == channel_id)
                    raise LogError(
                        f"{self.path}: log time {bad!r} ns on {topic} is out of range "
                        "(an integer 0 ≤ t < 2⁶⁴)"
                    ) from exc
                if self._mcap.message_bytes >= self._chunk_size or done < run:
                    self._end_chunk()  # full (in bytes or in log time)
                    self._sync_now.set()
            if error is not None:
                raise error

    def write_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (e.g. ``"scenario"`` → ``{"name": …, "seed": …}``); synced at once.

        :raises LogError: a key or value that is not a ``str``, or a closed writer.
        """
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise LogError(f"{self.path}: metadata {name!r} must map str to str: {data!r}")
        with self._lock:
            self._check_open()
            try:
                self._mcap.add_metadata(name, dict(data))  # written outside any chunk
                self._file.flush()
            except OSError as exc:
                self._error = exc
                raise LogError(f"{self.path}: drive log write failed: {exc.strerror}") from exc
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
        self._close(complete=True)

    def abandon(self) -> None:
        """Close after a failure: the messages so far are written and fsynced, but no
        summary or footer, so that the file reads as unfinished (salvaged with a warning)
        rather than as a complete drive; idempotent, and quiet about a failing disk (the
        failure being handled is the one to report)."""
        self._close(complete=False)

    def _close(self, *, complete: bool) -> None:
        """Stop the sync thread, write the last chunk (and, if complete, the summary),
        fsync and close, once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._sync_now.set()
        self._syncer.join()
        try:
            if self._error is not None:
                raise self._error  # a failed write: the file's tail is unknown, add nothing
            if complete:
                self._mcap.finish()
            else:
                self._mcap.end_chunk()
            self._file.flush()
            self._size = self._file.tell()
            os.fsync(self._file.fileno())
        except OSError as exc:
            self._close_file()
            if complete:
                raise LogError(f"{self.path}: cannot finish drive log: {exc.strerror}") from exc
            logger.warning("%s: abandoned drive log not synced: %s", self.path, exc.strerror)
        else:
            self._close_file()

    def _close_file(self) -> None:
        """Close the file; the bytes a failed disk still holds in the buffer are lost."""
        with contextlib.suppress(OSError):  # the descriptor is closed even then
            self._file.close()

    @property
    def size(self) -> int:
        """The file's size [bytes] when a chunk last ended (the open chunk not counted)."""
        return self._size

    def _check_open(self) -> None:
        if self._error is not None:
            raise LogError(f"{self.path}: drive log write failed: {self._error}") from self._error
        if self._closed:
            raise LogError(f"{self.path}: drive log is finished")

    def _register(self, topic: str) -> int:
        """Register the schema (once per schema) and the channel of ``topic``; lock held."""
        binary = BINARY_ENCODINGS.get(topic)
        if binary is not None:  # binary blocks, no schema (schema id 0)
            channel_id = self._mcap.register_channel(topic, binary, 0)
            self._channels[topic] = channel_id
            self._binary_ids.add(channel_id)
            return channel_id
        spec = TOPICS.get(topic)
        if spec is None:
            known = [*TOPICS, *BINARY_ENCODINGS]
            raise LogError(f"{self.path}: unknown drive log topic {topic!r}; known: {known}")
        schema_id = self._schemas.get(spec.schema_name)
        if schema_id is None:
            schema = json.dumps(spec.schema, separators=(",", ":")).encode()
            schema_id = self._mcap.register_schema(spec.schema_name, SCHEMA_ENCODING, schema)
            self._schemas[spec.schema_name] = schema_id
        channel_id = self._mcap.register_channel(topic, MESSAGE_ENCODING, schema_id)
        self._channels[topic] = channel_id
        return channel_id

    def _end_chunk(self) -> None:
        """End the open chunk (if it holds a message) and hand every byte to the OS; lock held."""
        try:
            self._mcap.end_chunk()
            self._file.flush()
        except OSError as exc:
            self._error = exc
            raise LogError(f"{self.path}: drive log write failed: {exc.strerror}") from exc
        self._size = self._file.tell()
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
                    if self._mcap.chunk_messages and not chunk_full:
                        self._end_chunk()
                except LogError as exc:
                    logger.error("%s; writes will fail", exc)
                    return
                if not self._unsynced:
                    continue
                self._unsynced = False
                fd = self._file.fileno()
            try:
                self._fsync(fd)
            except LogError as exc:
                logger.error("%s; writes will fail", exc)
                return
