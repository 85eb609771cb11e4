"""Recorded drives → CAN frames, streaming, block by block.

Inputs (CLI.md ``analyze``): MCAP drive logs (``.mcap``) and every format
python-can's :func:`can.LogReader` reads — candump ``-L`` ``.log``, Vector
``.asc`` and ``.blf``, PEAK ``.trc``, python-can ``.csv`` and ``.db``, ``.mf4``
(with asammdf) — and their gzip-compressed forms (``.log.gz``, …).

* MCAP: the frames the service *received* (``/can/rx``, a service recording)
  when present, else those the simulator *sent* (``/can/tx``, a simulator log; in a
  log with ``/truth`` these first, since ``sim --live`` records the service's output
  frames it received on ``/can/rx``);
  of each, the compact raw-frame twin (``/can/rx_raw``, ``/can/tx_raw``,
  :data:`service.drivelog.topics.RAW_TOPICS`) when the file has it — the same frames, read
  without one JSON decode per frame. A truncated or damaged file is salvaged by
  :class:`~service.drivelog.DriveLogReader` (a warning names what was recovered).
* candump ``-L`` (``.log``, ``.log.gz``): :func:`read_candump`, a reader of its
  own that gives exactly python-can's frames (a test) at a fraction of its cost
  (python-can parses the payload a byte at a time through ``int(…, 16)``).
* Everything else: python-can's :func:`can.LogReader`. A file it cannot read
  (:data:`PYTHON_CAN_READ_ERRORS`: a damaged BLF container fails its zlib check, a
  file that is not SQLite, …) is bad input naming the file when not one frame came
  out of it; later, the read stops with a warning and the frames before it are
  analysed (as a cut MCAP or candump log).

Error and remote frames are skipped (the service's parser ignores them too) and
counted in :attr:`FrameSource.skipped`.
"""

from __future__ import annotations

import gzip
import logging
import sqlite3
import struct
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

import can
import numpy as np
from can.io.blf import BLFParseError
from can.io.player import MESSAGE_READERS

from service.drivelog import DriveLogReader
from service.drivelog.topics import FrameBlock
from service.errors import ConfigError, LogError

log = logging.getLogger(__name__)

BLOCK_FRAMES = 4096
"""Frames per block from the text and python-can readers [-]."""
MCAP_SUFFIX = ".mcap"
CANDUMP_SUFFIX = ".log"
PYTHON_CAN_SUFFIXES: tuple[str, ...] = tuple(sorted(MESSAGE_READERS))
"""The suffixes python-can reads (``.asc``, ``.blf``, ``.csv``, ``.db``, ``.log``, …)."""
FRAME_TOPICS: tuple[tuple[str, str], ...] = (
    ("/can/rx_raw", "/can/rx"),
    ("/can/tx_raw", "/can/tx"),
)
"""(raw twin, JSON topic) in order of preference: received frames, then sent frames;
in a simulator's log (it has ``/truth``) the other way round: the frames it sent are
the sensor inputs, those it received (``sim --live``) the service's outputs."""
PYTHON_CAN_READ_ERRORS: tuple[type[Exception], ...] = (
    OSError,
    EOFError,
    ValueError,
    struct.error,
    zlib.error,
    sqlite3.DatabaseError,
    BLFParseError,
    can.CanError,
)
"""What python-can's readers raise on a damaged or foreign file (none of them derives
from :class:`can.CanError`)."""
_CAN_ERR_FLAG = 0x20000000
_CAN_ERR_BUSERROR = 0x00000080
_ID_MASK = 0x1FFFFFFF

Frame = tuple[float, int, bytes, bool]
"""(t [s], arbitration id, payload, extended) — what the replay chain takes."""


def log_format(path: Path) -> str:
    """``"mcap"``, ``"candump"`` or ``"python-can"`` for a file's suffix.

    Raises :class:`ConfigError` for a suffix no reader knows.
    """
    suffixes = [s.lower() for s in path.suffixes]
    last = suffixes[-1] if suffixes else ""
    inner = suffixes[-2] if last == ".gz" and len(suffixes) >= 2 else last
    if last == MCAP_SUFFIX:
        return "mcap"
    if inner == CANDUMP_SUFFIX:
        return "candump"
    if inner in MESSAGE_READERS:
        return "python-can"
    known = ", ".join((MCAP_SUFFIX, *PYTHON_CAN_SUFFIXES))
    raise ConfigError(
        f"{path}: unknown log format {''.join(path.suffixes)!r} (known: {known}, .gz)"
    )


def is_log(path: Path) -> bool:
    """True for a file whose suffix a reader knows."""
    try:
        log_format(path)
    except ConfigError:
        return False
    return True


def find_logs(inputs: Iterable[Path]) -> list[Path]:
    """The log files named by ``inputs``: files as given (their format must be known), and
    every log under a directory (recursively, sorted by path).

    Raises :class:`ConfigError` for a missing input, a file of unknown format or a
    directory without logs.
    """
    found: list[Path] = []
    for path in inputs:
        if path.is_dir():
            logs = sorted(p for p in path.rglob("*") if p.is_file() and is_log(p))
            if not logs:
                raise ConfigError(f"{path}: no drive logs in this directory")
            found.extend(logs)
        elif path.is_file():
            log_format(path)
            found.append(path)
        elif path.exists():  # a FIFO, a device: reading it could block or never end
            raise ConfigError(f"{path}: not a regular file or directory")
        else:
            raise ConfigError(f"{path}: no such file or directory")
    return found


class FrameSource:
    """The frames of one recorded drive, read block by block (see the module docstring).

    path: the log file. ``topic``: the MCAP topic read (None for other formats);
    ``has_truth``: the MCAP file has the simulator's ``/truth``; ``skipped``:
    error and remote frames left out [-].

    Raises :class:`LogError` for an MCAP file without CAN frames or that is not MCAP,
    :class:`ConfigError` for an unknown format.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.format = log_format(path)
        self.topic: str | None = None
        self.has_truth = False
        self.skipped = 0
        if self.format == "mcap":
            with DriveLogReader(path) as reader:
                topics = reader.topics()
            self.has_truth = topics.get("/truth", 0) > 0
            order = FRAME_TOPICS[::-1] if self.has_truth else FRAME_TOPICS
            for raw, json_topic in order:
                if topics.get(raw, 0) > 0 or topics.get(json_topic, 0) > 0:
                    self.topic = raw if topics.get(raw, 0) > 0 else json_topic
                    break
            else:
                raise LogError(f"{path}: no CAN frames (no /can/rx or /can/tx topic)")

    def blocks(self) -> Iterator[FrameBlock]:
        """The frames as blocks of arrays, in recorded order."""
        if self.format == "mcap":
            assert self.topic is not None
            with DriveLogReader(self.path) as reader:
                yield from reader.frame_blocks(self.topic)
        elif self.format == "candump":
            yield from read_candump(self.path)
        else:
            yield from _python_can_blocks(self.path)

    def frames(self) -> Iterator[Frame]:
        """Every data frame (error and remote frames skipped and counted), in order."""
        for block in self.blocks():
            keep = ~block.error
            self.skipped += int(np.count_nonzero(block.error))
            payloads = block.payloads()
            t, ids, ext = block.t.tolist(), block.ids.tolist(), block.extended.tolist()
            if keep.all():
                yield from zip(t, ids, payloads, ext, strict=True)
            else:
                for k in np.flatnonzero(keep).tolist():
                    yield t[k], ids[k], payloads[k], ext[k]


def read_candump(path: Path, block_frames: int = BLOCK_FRAMES) -> Iterator[FrameBlock]:
    """The frames of a candump ``-L`` log (``.log`` or ``.log.gz``) as blocks, streaming.

    The same frames as python-can's :class:`can.CanutilsLogReader` (a test):
    ``(timestamp) channel id#data``, an optional `` R``/`` T`` direction, CAN FD
    (``id##Fdata``); remote frames (``id#R``) are left out, error frames (the
    error flag with the bus-error class) are returned flagged ``error``.

    Raises :class:`LogError` naming the file and line of a malformed line.
    """
    opener = gzip.open if path.suffix.lower() == ".gz" else open
    try:
        stream: IO[bytes] = opener(path, "rb")  # type: ignore[operator]
    except OSError as exc:
        raise LogError(f"{path}: cannot open candump log: {exc.strerror}") from exc
    with stream:
        ts: list[float] = []
        ids: list[int] = []
        ext: list[bool] = []
        err: list[bool] = []
        data: list[bytes] = []
        try:
            for number, line in enumerate(stream, 1):
                parts = line.split()
                if not parts:
                    continue
                try:
                    stamp, frame = parts[0], parts[2]
                    can_id_text, _, payload = frame.partition(b"#")
                    can_id = int(can_id_text, 16)
                    if payload[:1] == b"#":  # CAN FD: flags nibble, then the data
                        payload = payload[2:]
                    elif payload[:1] in (b"R", b"r"):
                        continue  # remote frame: no data for the parser
                    body = bytes.fromhex(payload.decode("ascii"))
                    t = float(stamp[1:-1])
                except (IndexError, ValueError, UnicodeDecodeError) as exc:
                    raise LogError(
                        f"{path}: line {number}: not a candump -L frame ({exc})"
                    ) from exc
                ts.append(t)
                ids.append(can_id & _ID_MASK)
                ext.append(len(can_id_text) > 3)
                err.append(bool(can_id & _CAN_ERR_FLAG and can_id & _CAN_ERR_BUSERROR))
                data.append(body)
                if len(ts) >= block_frames:
                    yield FrameBlock.from_columns(ts, ids, ext, err, data)
                    ts, ids, ext, err, data = [], [], [], [], []
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            log.warning("%s: read stopped (%s); analysing the frames before", path, exc)
        if ts:
            yield FrameBlock.from_columns(ts, ids, ext, err, data)


def _python_can_blocks(path: Path, block_frames: int = BLOCK_FRAMES) -> Iterator[FrameBlock]:
    """The frames of any python-can log format as blocks (remote frames left out).

    Raises :class:`LogError` naming the file when it cannot be read before its first
    frame (module docstring), :class:`ConfigError` when its reader needs a package
    that is not installed (``.mf4``: asammdf).
    """
    ts: list[float] = []
    ids: list[int] = []
    ext: list[bool] = []
    err: list[bool] = []
    data: list[bytes] = []
    read = 0
    try:
        reader = can.LogReader(path)
    except NotImplementedError as exc:  # python-can's word for a missing optional package
        raise ConfigError(f"{path}: cannot read this format here: {exc}") from exc
    except PYTHON_CAN_READ_ERRORS as exc:
        raise LogError(f"{path}: cannot read CAN log: {exc}") from exc
    try:
        with reader:
            for msg in reader:
                read += 1
                if msg.is_remote_frame:
                    continue
                ts.append(float(msg.timestamp))
                ids.append(int(msg.arbitration_id))
                ext.append(bool(msg.is_extended_id))
                err.append(bool(msg.is_error_frame))
                data.append(bytes(msg.data))
                if len(ts) >= block_frames:
                    yield FrameBlock.from_columns(ts, ids, ext, err, data)
                    ts, ids, ext, err, data = [], [], [], [], []
    except PYTHON_CAN_READ_ERRORS as exc:
        if read == 0:
            raise LogError(f"{path}: cannot read CAN log: {exc}") from exc
        log.warning("%s: read stopped (%s); analysing the frames before", path, exc)
    if ts:
        yield FrameBlock.from_columns(ts, ids, ext, err, data)
