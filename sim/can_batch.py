"""A numpy batch decoder: all frames of one message at once, the baseline that
``rollover bench`` measures the live parser against (:mod:`sim.can_bench`).

Nothing on the truck or in ``analyze`` runs it (``analyze`` runs the service's own
chain, compiled). The layouts are the same compiled tables the live path uses, the
"missing" rules are the same (raw outside the valid range -> NaN), and the E2E check
is a vectorised :class:`~service.can.e2e.P01Receiver` (:func:`check_batch`); the
tests hold ``BatchResult.held()`` equal to what
:class:`~service.can.parser.FrameParser` shows in ``values`` after each frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from service.can import j1939
from service.can.database import CanDatabase, MessageLayout
from service.can.e2e import (
    COUNTER_MASK,
    COUNTER_MODULO,
    DEFAULT_MAX_DELTA,
    P01Status,
    crc_batch,
    sequence_table,
)
from service.errors import DecodeError

FloatArray = npt.NDArray[np.float64]


def check_batch(
    data_id: int,
    frames: npt.NDArray[np.uint8],
    timestamps_s: npt.NDArray[np.float64] | None = None,
    *,
    max_delta: int = DEFAULT_MAX_DELTA,
    reset_gap_s: float | None = None,
) -> npt.NDArray[np.uint8]:
    """Vectorised :class:`P01Receiver` over a whole recording of one message.

    ``frames`` is (n, length) uint8 in reception order, ``timestamps_s`` [s]
    their reception times (needed only with ``reset_gap_s``). Returns the
    :class:`P01Status` of every frame as uint8, the same as a fresh
    :class:`P01Receiver` fed the frames in order would give.
    """
    frames = np.asarray(frames, dtype=np.uint8)
    n = frames.shape[0]
    status = np.empty(n, dtype=np.uint8)
    crc_ok = crc_batch(data_id, frames) == frames[:, 0]
    counter = (frames[:, 1] & COUNTER_MASK).astype(np.int16)
    counter_ok = counter < COUNTER_MODULO
    status[~crc_ok] = P01Status.WRONG_CRC
    status[crc_ok & ~counter_ok] = P01Status.BAD_COUNTER
    authentic = crc_ok & counter_ok
    index = np.flatnonzero(authentic)
    if index.size == 0:
        return status
    c = counter[index]
    delta = np.empty(index.size, dtype=np.int16)
    delta[0] = -1
    delta[1:] = (c[1:] - c[:-1]) % COUNTER_MODULO
    initial = np.zeros(index.size, dtype=bool)
    initial[0] = True
    if reset_gap_s is not None:
        if timestamps_s is None:
            raise DecodeError("check_batch needs timestamps_s when reset_gap_s is set")
        t = np.asarray(timestamps_s, dtype=np.float64)[index]
        initial[1:] |= (t[1:] - t[:-1]) > reset_gap_s
    table = np.array(sequence_table(max_delta), dtype=np.uint8)
    s = table[delta % COUNTER_MODULO]
    s[initial] = P01Status.INITIAL
    status[index] = s
    return status


@dataclass(frozen=True, slots=True, eq=False)
class BatchResult:
    """Decoded frames of one message, in reception order.

    ``values`` holds every frame's decoded signals [DBC units] (NaN where
    missing), rejected frames included; ``ok`` tells which frames pass every
    check (DLC, E2E CRC and counter), i.e. which the live path would use.
    """

    name: str
    values: dict[str, FloatArray]
    ok: npt.NDArray[np.bool_]
    timestamps_s: FloatArray | None = None
    status: npt.NDArray[np.uint8] | None = None
    """:class:`~service.can.e2e.P01Status` per frame (E2E messages; 255 = wrong DLC)."""
    counter: npt.NDArray[np.uint8] | None = None
    """E2E alive counter per frame (E2E messages)."""

    def __len__(self) -> int:
        return int(self.ok.size)

    def accepted(self) -> dict[str, FloatArray]:
        """The values of the frames that pass every check."""
        return {k: v[self.ok] for k, v in self.values.items()}

    def held(self) -> dict[str, FloatArray]:
        """Per frame, the values of the latest accepted frame up to it (NaN before any).

        This is the live parser's ``values[name]`` right after each frame.
        """
        n = self.ok.size
        last = np.where(self.ok, np.arange(n), -1)
        np.maximum.accumulate(last, out=last)
        seen = last >= 0
        index = np.where(seen, last, 0)
        out = {}
        for k, v in self.values.items():
            h = v[index] if n else v.copy()
            h[~seen] = np.nan
            out[k] = h
        return out


WRONG_DLC_STATUS = 255


class BatchDecoder:
    """Vectorised decoder over the compiled layouts of a database.

    ``timeout_cycles`` must equal the live parser's (it sets the silence
    after which the E2E counter sequence restarts).
    """

    def __init__(self, database: CanDatabase, *, timeout_cycles: float = 3) -> None:
        self.database = database
        self.timeout_cycles = timeout_cycles

    def decode(
        self,
        name: str,
        payloads: npt.ArrayLike | Sequence[bytes],
        timestamps_s: npt.ArrayLike | None = None,
        *,
        dlc: npt.ArrayLike | None = None,
    ) -> BatchResult:
        """Decode all frames of message ``name``.

        ``payloads`` is an (n, 8) uint8 array, an (n,) uint64 array of
        little-endian payloads, or a sequence of ``bytes``; ``timestamps_s``
        [s] the reception times (needed for E2E messages with a cycle time,
        to restart the counter check after a silence); ``dlc`` the received
        lengths (default: all correct).
        """
        layout = self.database.message(name)
        frames = _as_frames(payloads, layout.length)
        n = frames.shape[0]
        ts = None if timestamps_s is None else np.asarray(timestamps_s, dtype=np.float64)
        if ts is not None and ts.shape != (n,):
            raise DecodeError(f"{name}: {ts.shape} timestamps for {n} frames")
        dlc_ok = np.ones(n, dtype=bool)
        if dlc is not None:
            dlc_ok = np.asarray(dlc) == layout.length
            if dlc_ok.shape != (n,):
                raise DecodeError(f"{name}: {dlc_ok.shape} DLCs for {n} frames")
        raw = _as_uint64(frames)
        values = decode_signals(layout, raw)
        status = counter = None
        if layout.e2e is not None:
            reset_gap_s = None
            if layout.cycle_time_s:
                if ts is None:
                    raise DecodeError(f"{name}: E2E batch check needs timestamps_s")
                reset_gap_s = (self.timeout_cycles + 0.5) * layout.cycle_time_s
            status = np.full(n, WRONG_DLC_STATUS, dtype=np.uint8)
            sel = np.flatnonzero(dlc_ok)
            status[sel] = check_batch(
                layout.e2e.data_id,
                frames[sel],
                None if ts is None else ts[sel],
                max_delta=layout.e2e.max_delta,
                reset_gap_s=reset_gap_s,
            )
            ok = status <= P01Status.INITIAL
            counter = frames[:, 1] & COUNTER_MASK
        else:
            ok = dlc_ok
        return BatchResult(name, values, ok, ts, status, counter)

    def decode_frames(
        self,
        timestamps_s: npt.ArrayLike,
        arbitration_ids: npt.ArrayLike,
        payloads: npt.ArrayLike,
        *,
        dlc: npt.ArrayLike | None = None,
        messages: Sequence[str] | None = None,
        source_addresses: Mapping[str, int | None] | None = None,
    ) -> dict[str, BatchResult]:
        """Split a mixed recording by message (J1939 matching) and decode each.

        ``arbitration_ids`` are the 29-bit identifiers, ``payloads`` an (n, 8)
        uint8 array (shorter frames padded, with their ``dlc``). Frames match
        a message on its PGN and, unless ``source_addresses`` maps it to None,
        on its expected source address (default the DBC's).
        """
        ids = np.asarray(arbitration_ids, dtype=np.int64)
        ts = np.asarray(timestamps_s, dtype=np.float64)
        frames = np.asarray(payloads, dtype=np.uint8)
        dlcs = None if dlc is None else np.asarray(dlc)
        pgn = (ids >> 8) & j1939.PGN_MASK
        pdu1 = ((pgn >> 8) & 0xFF) < j1939.PDU2_MIN_PF
        pgn = np.where(pdu1, pgn & 0x3FF00, pgn)
        pgn[(ids < 0) | (ids > j1939.ID_MASK)] = -1  # wider than 29 bits: matches nothing
        sa = ids & 0xFF
        source_addresses = source_addresses or {}
        out = {}
        names = messages if messages is not None else self.database.names
        for name in names:
            layout: MessageLayout = self.database.message(name)
            expected = source_addresses.get(name, layout.source_address)
            mask = pgn == layout.pgn
            if expected is not None:
                mask &= sa == expected
            sel = np.flatnonzero(mask)
            out[name] = self.decode(
                name,
                frames[sel, : layout.length],
                ts[sel],
                dlc=None if dlcs is None else dlcs[sel],
            )
        return out


def decode_signals(layout: MessageLayout, raw: npt.NDArray[np.uint64]) -> dict[str, FloatArray]:
    """Every data signal of ``layout`` from little-endian payload ints [DBC units]."""
    out = {}
    for s in layout.signals:
        r = (raw >> np.uint64(s.start)) & np.uint64(s.mask)
        if s.is_signed:
            sign = np.int64(1 << (s.length - 1))
            r = (r.astype(np.int64) ^ sign) - sign
        valid = (r >= s.raw_min) & (r <= s.raw_max)
        v = r.astype(np.float64) * s.scale + s.offset
        v[~valid] = np.nan
        out[s.name] = v
    return out


def _as_frames(payloads: npt.ArrayLike | Sequence[bytes], length: int) -> npt.NDArray[np.uint8]:
    """Payloads as a C-contiguous (n, length) uint8 array."""
    if isinstance(payloads, np.ndarray):
        a = payloads
    elif isinstance(payloads, Sequence) and payloads and isinstance(payloads[0], bytes | bytearray):
        if any(len(p) != length for p in payloads):
            raise DecodeError("payloads of different lengths: pass an (n, 8) array and dlc")
        a = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(-1, length)
    else:
        a = np.asarray(payloads)
        if a.size == 0:
            a = a.reshape(0, length).astype(np.uint8)
    if a.dtype == np.uint64 and a.ndim == 1:
        a = a.astype("<u8").view(np.uint8).reshape(-1, 8)[:, :length]
    if a.ndim != 2 or a.shape[1] != length:
        raise DecodeError(f"payloads must be (n, {length}) bytes, got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.uint8)


def _as_uint64(frames: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint64]:
    n, length = frames.shape
    if length == 8:
        return frames.view("<u8").reshape(n).astype(np.uint64, copy=False)
    padded = np.zeros((n, 8), dtype=np.uint8)
    padded[:, :length] = frames
    return padded.view("<u8").reshape(n).astype(np.uint64, copy=False)
