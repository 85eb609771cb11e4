"""The live service's drive-log recorder: the 10 ms loop hands messages over, a thread writes.

:class:`~service.drivelog.DriveLogWriter` ends chunks, compresses them and fsyncs
at least every :data:`FLUSH_S`; any of that can take milliseconds (an eMMC fsync can
take tens). The cycle loop therefore never calls it: :meth:`Recorder.put` appends to a
bounded queue (O(1), no lock held while writing) and a writer thread drains it in
batches. When the queue is full (the disk stalled for longer than the queue holds,
about ``max_pending`` / 600 messages per second of drive) messages are dropped and
counted (``dropped``), never blocking the loop.

:meth:`Recorder.put_frame` records a CAN frame twice: as its JSON record (for
Foxglove) and into a block of the compact raw-frame twin topic
(:data:`service.drivelog.topics.RAW_TOPICS`, what ``analyze`` reads), queued every
:data:`RAW_BLOCK_FRAMES` frames or :data:`RAW_BLOCK_S` of frame time, and at
:meth:`Recorder.close`. What a SIGKILL loses: on the JSON topics the last
:data:`FLUSH_S`, on the raw topics that plus :data:`RAW_BLOCK_S` (0.7 s; CLI.md's
bound is 1 s).

The warning function never depends on the recording: no method raises. A drive log
that cannot be created (a full or read-only disk, a path under a file) or written
(the disk fills during a drive) is logged once, ``failed`` says so (the service
raises DTC ``RECORDING_FAILURE`` and shows it in ``/status``), and the messages are
dropped from then on; the file is left unfinished, its chunks salvageable.

``target`` is a ``.mcap`` file (any case of the suffix), written over if it is a
regular file; or a directory of timestamped drives (``drive-<UTC>.mcap``, created
exclusively: a second start within the same second gets ``-1``, …) whose size
budget holds during a drive as well as at start: the oldest drives go first, and a
drive is split into parts of half the budget each, so that its own older part can
go too. Only regular files named like drives are counted or removed: a symlink
(dangling or not) or a directory of that name is left alone with a warning, and no
drive log is ever opened through a symlink (``O_NOFOLLOW``).
"""

from __future__ import annotations

import logging
import math
import queue
import stat
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from service.drivelog import DriveLogWriter
from service.drivelog.topics import encode_frame_block, frame_to_record
from service.errors import LogError

log = logging.getLogger(__name__)

_BATCH = 512
"""Most messages written under one lock of the writer."""
RAW_BLOCK_FRAMES = 256
"""Frames per raw-frame block at most [-]."""
RAW_BLOCK_S = 0.2
"""Frame time one raw-frame block spans at most [s] (held in memory until then)."""
FLUSH_S = 0.5
"""The drive log's flush interval [s of wall-clock time]: the open chunk is ended and
the file fsynced at least this often."""
RAW_TWIN = {"/can/rx": "/can/rx_raw", "/can/tx": "/can/tx_raw"}
"""JSON frame topic → its raw-frame twin."""
DRIVE_GLOB = "drive-*.mcap"
"""The drives of a ``--record`` directory."""
_NAME_TRIES = 100
"""Names tried for a new drive in one second (``drive-<UTC>.mcap``, ``-1``, …) [-]."""

LOG_NS_MAX = 2**64 - 1
"""The largest MCAP log time [ns]."""


def log_time_ns(t: float) -> int:
    """A time [s] as an MCAP log time [ns], clamped to 0 .. 2⁶⁴ − 1 (0 if not finite),
    so that an absurd frame stamp cannot stop the recording."""
    if not math.isfinite(t) or t <= 0.0:
        return 0
    return LOG_NS_MAX if t >= LOG_NS_MAX / 1e9 else int(t * 1e9)


def is_drive_file(path: Path) -> bool:
    """``path`` is the name of a single drive log (``.mcap``, any case), not a directory."""
    return path.suffix.lower() == ".mcap"


class Recorder:
    """A drive log written from a thread of its own (see the module docstring).

    target: a ``.mcap`` file or a directory of drives; budget_bytes: the size budget of
    a directory [bytes] (None: none); max_pending: queue bound [messages].
    """

    def __init__(
        self,
        target: str | Path,
        *,
        budget_bytes: float | None = None,
        max_pending: int = 200_000,
    ) -> None:
        self.target = Path(target)
        self._budget = budget_bytes if not is_drive_file(self.target) else None
        self._queue: queue.SimpleQueue[tuple[str, int, Mapping[str, Any] | bytes] | None] = (
            queue.SimpleQueue()
        )
        self._raw: dict[str, list[tuple[float, int, bool, bool, bytes]]] = {}
        self._max_pending = max_pending
        self._lock = threading.Lock()
        """Held while the writer is used or replaced (the thread, metadata, close)."""
        self._metadata: dict[str, Mapping[str, str]] = {}
        """Metadata written so far: repeated at the head of every part of a split drive."""
        self._others: list[tuple[Path, int]] = []
        """The other drives of the directory, oldest first, with their sizes [bytes]."""
        self.written = 0
        self.dropped = 0
        """Messages not recorded because the queue was full or a write failed."""
        self.error: LogError | None = None
        """The recording failure (None while recording)."""
        self._closed = False
        self._writer: DriveLogWriter | None = None
        self.path = self.target
        """The drive log being written (the latest part of a split drive)."""
        try:
            self._writer = self._open()
        except LogError as exc:
            self._fail(exc)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    @property
    def failed(self) -> bool:
        """Recording has stopped on a failure (:attr:`error`)."""
        return self.error is not None

    def put(self, topic: str, log_time_ns: int, message: Mapping[str, Any] | bytes) -> None:
        """Queue one message for ``topic`` (never blocks, never raises)."""
        if self._closed or self.error is not None:
            return
        if self._queue.qsize() >= self._max_pending:
            self.dropped += 1
            return
        self._queue.put((topic, log_time_ns, message))

    def put_frame(
        self, topic: str, t: float, can_id: int, is_extended: bool, is_error: bool, data: bytes
    ) -> None:
        """Queue one CAN frame received (``/can/rx``) or sent (``/can/tx``) at t [s]: its
        JSON record now, and into the raw-frame block of the twin topic (never blocks)."""
        if self._closed or self.error is not None:
            return
        record = frame_to_record(t, can_id, is_extended, is_error, data)
        self.put(topic, log_time_ns(t), record)
        block = self._raw.setdefault(topic, [])
        block.append((t, can_id, is_extended, is_error, data))
        if len(block) >= RAW_BLOCK_FRAMES or t - block[0][0] >= RAW_BLOCK_S:
            self._put_raw(topic)

    def flush_frames(self) -> None:
        """Queue the pending raw-frame blocks now (the bus fell silent: the frames just
        before a sensor failure must not wait in memory for the next frame)."""
        for topic in list(self._raw):
            self._put_raw(topic)

    def _put_raw(self, topic: str) -> None:
        """Queue the pending raw-frame block of ``topic`` (log time: its first frame)."""
        block = self._raw.pop(topic, [])
        if block:
            t, ids, ext, err, data = zip(*block, strict=True)
            self.put(RAW_TWIN[topic], log_time_ns(t[0]), encode_frame_block(t, ids, ext, err, data))

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record now (start-up and shutdown only: takes the writer lock;
        never raises)."""
        with self._lock:
            if self._writer is None:
                return
            self._metadata[name] = dict(data)
            try:
                self._writer.write_metadata(name, data)
            except LogError as exc:
                self._fail(exc)

    # ------------------------------------------------------------ the files

    def _open(self) -> DriveLogWriter:
        """The writer of a new drive log: ``target`` itself, or a new drive in the directory
        ``target`` after the oldest drives have gone to make room. Sets :attr:`path`.

        :raises LogError: the directory or the file cannot be created or written.
        """
        if is_drive_file(self.target):
            return DriveLogWriter(self.target, flush_interval_s=FLUSH_S)
        try:
            self.target.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LogError(f"{self.target}: cannot create directory ({exc.strerror})") from exc
        self._others = self._drives()
        self._keep_budget(0)
        stamp = time.strftime("drive-%Y%m%dT%H%M%SZ", time.gmtime())
        for n in range(_NAME_TRIES):
            path = self.target / (f"{stamp}.mcap" if n == 0 else f"{stamp}-{n}.mcap")
            try:
                writer = DriveLogWriter(path, flush_interval_s=FLUSH_S, exclusive=True)
            except LogError as exc:
                if isinstance(exc.__cause__, FileExistsError):
                    continue  # a drive of the same second (or a symlink there): the next name
                raise
            self.path = path
            return writer
        raise LogError(f"{self.target}: {_NAME_TRIES} drives named {stamp}* exist already")

    def _drives(self) -> list[tuple[Path, int]]:
        """The drives of the directory (regular files only), oldest first, with sizes."""
        found = []
        for path in self.target.glob(DRIVE_GLOB):
            try:
                st = path.lstat()
            except OSError:
                continue  # gone meanwhile
            if not stat.S_ISREG(st.st_mode):
                log.warning("%s: not a regular file; left alone, outside the budget", path)
                continue
            found.append((st.st_mtime, path, st.st_size))
        return [(path, size) for _, path, size in sorted(found)]

    def _keep_budget(self, current: int) -> None:
        """Remove the oldest other drives while they and the current one's ``current``
        [bytes] exceed the budget."""
        if self._budget is None:
            return
        while self._others and current + sum(s for _, s in self._others) > self._budget:
            oldest, _ = self._others.pop(0)
            log.info("record budget: removing %s", oldest)
            try:
                oldest.unlink(missing_ok=True)
            except OSError as exc:
                log.warning("record budget: cannot remove %s (%s)", oldest, exc.strerror)

    def _check_budget(self) -> None:
        """During a drive (lock held): the oldest drives go first; a drive that reaches half
        the budget is finished and the next part started."""
        if self._budget is None or self._writer is None:
            return
        current = self._writer.size
        if current + sum(s for _, s in self._others) > self._budget:
            self._keep_budget(current)
        if current >= self._budget / 2:
            done, self._writer = self._writer, None
            done.finish()
            self._others.append((done.path, done.size))
            log.info("record budget: %s ends at %d B; next part", done.path, done.size)
            self._writer = self._open()
            for name, data in self._metadata.items():
                self._writer.write_metadata(name, data)

    def _fail(self, exc: LogError) -> None:
        """Stop recording on ``exc``: logged once, the file left unfinished."""
        if self.error is None:
            log.error("drive log %s: %s; recording stopped, the service runs on", self.path, exc)
            self.error = exc
        if self._writer is not None:
            self._writer.abandon()
            self._writer = None

    # ------------------------------------------------------------ the thread

    def _run(self) -> None:
        q = self._queue
        while True:
            item = q.get()
            batch = []
            while item is not None:
                batch.append(item)
                if len(batch) >= _BATCH:
                    break
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
            with self._lock:
                if batch and self._writer is not None:
                    try:
                        self._writer.write_many(batch)
                        self.written += len(batch)
                        self._check_budget()
                    except Exception as exc:  # any failure stops the log, never the service
                        self.dropped += len(batch)
                        self._fail(exc if isinstance(exc, LogError) else LogError(repr(exc)))
            if item is None:
                return

    def close(self) -> None:
        """Write what is queued, finish the file (summary, index) and stop the thread;
        never raises (a failure is logged and kept in :attr:`error`)."""
        if self._closed:
            return
        for topic in list(self._raw):
            self._put_raw(topic)
        self._closed = True
        self._queue.put(None)
        self._thread.join()
        with self._lock:
            if self._writer is None:
                return
            try:
                self._writer.finish()
            except LogError as exc:
                self._fail(exc)
            self._writer = None
