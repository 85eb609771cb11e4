"""AUTOSAR E2E Profile 1 (data ID mode BOTH) for 8-byte CAN frames.

Layout (variant 1A, as ``../shared/docs/CAN.md`` fixes it): byte 0 is the CRC,
the low nibble of byte 1 the alive counter 0..14, the data ID is 16 bits.

The CRC is CRC-8 with polynomial 0x1D (SAE J1850), computed over the data
ID's low byte, then its high byte, then bytes 1..n-1 of the frame. The
effective register starts at 0x00 and has no final XOR: Profile 1 chains
AUTOSAR's ``Crc_CalculateCRC8`` (start 0xFF, final XOR 0xFF) so that the two
cancel. This agrees with the ``autosar-e2e`` package (``e2e.p01``); a
textbook CRC-8/SAE-J1850 (start 0xFF, final XOR 0xFF) gives other values.

The receiver (:class:`P01Receiver`, one frame at a time) classifies every frame
with a :class:`P01Status` by these rules:

* a frame whose CRC fails (``WRONG_CRC``) or whose counter is 15
  (``BAD_COUNTER``) is not authentic and leaves the state alone;
* the first authentic frame, or the first after a silence longer than
  ``reset_gap_s`` since the previous authentic one, is ``INITIAL`` (accepted,
  no sequence check: the sender kept counting while we heard nothing);
* otherwise the counter step ``delta = (counter - previous) mod 15`` decides:
  1 is ``OK``, 2..``max_delta`` is ``OK_SOME_LOST`` (both accepted), 0 is
  ``REPEATED`` (rejected: a frozen sender) and more is ``WRONG_SEQUENCE``
  (rejected, and the new counter becomes the reference so that the next step
  is judged from it).

That step rule is written once, :func:`sequence_status` (counter step -> status);
:func:`sequence_table` tabulates it for the vectorised check.

A rejected frame is one frame lost; whether the *message* may be used is a
separate decision over a sliding window of frame results, AUTOSAR's E2E state
machine (E2E_SM), :class:`E2EStateMachine` with :class:`E2EWindowConfig`
(defaults: a window of 10 frames; valid after 3 good frames at start, invalid
when more than 2 of the last 10 frames failed, valid again after 3 good frames
with at most 1 failure left in the window).

Each rule is one compiled function (numba) over a message's packed state, named
by the index constants below: :func:`p01_check` (CRC, counter, sequence) over the
``E2E_*`` entries and :func:`window_ok` / :func:`window_error` /
:func:`window_reset` (the E2E_SM) over the same int state and a configuration
array (``W_*``, :meth:`E2EWindowConfig.array`). The frame parser keeps these
entries first in its rows of message state and calls the rules from its compiled
frame step; :class:`P01Receiver` and :class:`E2EStateMachine` are thin holders of
one message's state for callers outside the parser.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
from numba import njit

from service.config import Bounds, Rule, check_fields
from service.errors import ConfigError, DatabaseError, DecodeError

CRC8_POLY: Final = 0x1D
"""CRC-8 SAE J1850 polynomial x^8 + x^4 + x^3 + x^2 + 1."""

COUNTER_MODULO: Final = 15
"""The alive counter runs 0..14 and wraps 14 -> 0 (15 is invalid)."""
COUNTER_MASK: Final = 0x0F
"""The alive counter's bits in the second payload byte (its low nibble)."""

DEFAULT_MAX_DELTA: Final = 2
"""Largest accepted counter step (a step of 2 means one frame was lost)."""


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE: Final[tuple[int, ...]] = _make_table(CRC8_POLY)
"""The 256-entry table of the MSB-first CRC-8, polynomial 0x1D."""

CRC8_TABLE_NP: Final[npt.NDArray[np.uint8]] = np.array(CRC8_TABLE, dtype=np.uint8)
CRC8_TABLE_NP.setflags(write=False)


class P01Status(enum.IntEnum):
    """Outcome of the Profile 1 check of one frame."""

    OK = 0
    """Counter advanced by exactly 1."""
    OK_SOME_LOST = 1
    """Counter advanced by 2..max_delta: frames were lost, data accepted."""
    INITIAL = 2
    """First authentic frame (or first after a long silence): accepted."""
    REPEATED = 3
    """Same counter as the previous authentic frame: rejected."""
    WRONG_SEQUENCE = 4
    """Counter jumped by more than max_delta: rejected, reference resynchronised."""
    WRONG_CRC = 5
    """CRC mismatch: rejected, state unchanged."""
    BAD_COUNTER = 6
    """Counter value 15 (outside 0..14): rejected, state unchanged."""

    @property
    def accepted(self) -> bool:
        """True when the frame's data may be used."""
        return self <= P01Status.INITIAL


_OK: Final = int(P01Status.OK)
_OK_SOME_LOST: Final = int(P01Status.OK_SOME_LOST)
_INITIAL: Final = int(P01Status.INITIAL)
_REPEATED: Final = int(P01Status.REPEATED)
_WRONG_SEQUENCE: Final = int(P01Status.WRONG_SEQUENCE)
_WRONG_CRC: Final = int(P01Status.WRONG_CRC)
_BAD_COUNTER: Final = int(P01Status.BAD_COUNTER)

E2E_STATE, E2E_ERRORS, E2E_SEEN, E2E_COUNTER = range(4)
E2E_I_N: Final = 4
"""A message's E2E int state (E2E_I_N,) int64: the E2E_SM's state (:class:`E2EState`),
its failure bits (bit i: the frame i results ago failed), the frames in its window
[-]; the alive counter of the last authentic frame (-1: none yet)."""
E2E_RX_S: Final = 0
E2E_F_N: Final = 1
"""A message's E2E float state (E2E_F_N,) float64: the time of the last authentic frame
[s] (-inf: none yet)."""


def new_e2e_state(rows: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The int (rows, E2E_I_N) and float (rows, E2E_F_N) E2E state of ``rows`` messages
    before any frame."""
    e_i = np.zeros((rows, E2E_I_N), np.int64)
    e_i[:, E2E_COUNTER] = -1
    return e_i, np.full((rows, E2E_F_N), -np.inf)


@njit(cache=True, inline="always")
def sequence_status(delta: int, max_delta: int) -> int:
    """The :class:`P01Status` value of a counter step ``delta = (counter - previous) mod
    15`` [-]: 0 ``REPEATED``, 1 ``OK``, 2..``max_delta`` ``OK_SOME_LOST``, more
    ``WRONG_SEQUENCE``: the one definition of the sequence rule."""
    if delta == 0:
        return _REPEATED
    if delta == 1:
        return _OK
    if delta <= max_delta:
        return _OK_SOME_LOST
    return _WRONG_SEQUENCE


def check_max_delta(max_delta: int) -> None:
    """Raise :class:`ConfigError` unless 1 <= ``max_delta`` <= 14."""
    if not 1 <= max_delta < COUNTER_MODULO:
        raise ConfigError(f"E2E max_delta {max_delta} is outside 1..{COUNTER_MODULO - 1}")


def sequence_table(max_delta: int = DEFAULT_MAX_DELTA) -> tuple[P01Status, ...]:
    """The status of each counter step 0..14 (15,), by :func:`sequence_status`."""
    check_max_delta(max_delta)
    return tuple(P01Status(sequence_status(d, max_delta)) for d in range(COUNTER_MODULO))


def crc8(data: Iterable[int], crc: int = 0x00) -> int:
    """CRC-8 (poly 0x1D, no reflection, no final XOR) of ``data`` from register ``crc``."""
    table = CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def _check_data_id(data_id: int) -> None:
    if not 0 <= data_id <= 0xFFFF:
        raise DatabaseError(f"E2E data ID {data_id:#x} does not fit in 16 bits")


def data_id_register(data_id: int) -> int:
    """The CRC register after the data ID's low byte then high byte (mode BOTH)."""
    _check_data_id(data_id)
    return CRC8_TABLE[CRC8_TABLE[data_id & 0xFF] ^ (data_id >> 8)]


def p01_crc(data: bytes | bytearray | memoryview, data_id: int) -> int:
    """The Profile 1 CRC of a frame (2..8 bytes): data ID (low, high), then bytes 1..n-1
    (:func:`p01_crc_of`)."""
    return crc_function(data_id, len(data))(bytes(data))


def p01_crc_ok(data: bytes | bytearray | memoryview, data_id: int) -> bool:
    """True when byte 0 of ``data`` holds the Profile 1 CRC of the frame."""
    return len(data) >= 2 and data[0] == p01_crc(data, data_id)


def next_counter(counter: int) -> int:
    """The alive counter after ``counter``: +1, wrapping 14 -> 0."""
    return (counter + 1) % COUNTER_MODULO


@njit(cache=True, inline="always")
def p01_crc_of(raw: int, length: int, start: int) -> int:
    """The Profile 1 CRC of a frame of ``length`` bytes given as its little-endian payload
    int ``raw`` (int64, bytes wrapped into the sign bit), from the data ID's register
    ``start`` (:func:`data_id_register`): bytes 1..length-1."""
    crc = start
    for b in range(1, length):
        crc = CRC8_TABLE_NP[crc ^ ((raw >> (8 * b)) & 0xFF)]
    return crc


@njit(cache=True, inline="always")
def p01_check(
    e_i: np.ndarray,
    e_f: np.ndarray,
    raw: int,
    length: int,
    start: int,
    max_delta: int,
    reset_gap_s: float,
    t: float,
) -> int:
    """The :class:`P01Status` value of one frame (payload int ``raw`` of ``length``
    bytes, data ID register ``start``) received at t [s], given the message's E2E state
    ``e_i`` (E2E_I_N,) and ``e_f`` (E2E_F_N,), which follow it (the module docstring;
    ``reset_gap_s`` [s]: the silence after which the sequence restarts, inf: never)."""
    if p01_crc_of(raw, length, start) != raw & 0xFF:
        return _WRONG_CRC
    counter = (raw >> 8) & COUNTER_MASK
    if counter >= COUNTER_MODULO:
        return _BAD_COUNTER
    previous = e_i[E2E_COUNTER]
    gap = t - e_f[E2E_RX_S]
    e_i[E2E_COUNTER] = counter
    e_f[E2E_RX_S] = t
    if previous < 0 or gap > reset_gap_s:
        return _INITIAL
    return sequence_status((counter - previous) % COUNTER_MODULO, max_delta)


class P01Receiver:
    """Profile 1 check of one message's frames, one at a time, with state
    (:func:`p01_check` over its own state).

    Parameters
    ----------
    data_id:
        The 16-bit data ID of the message.
    max_delta:
        Largest accepted counter step (default 2).
    reset_gap_s:
        Silence [s] after which the next authentic frame restarts the sequence
        check (``INITIAL``); ``None`` never restarts.
    length:
        Frame length [bytes] (2..8); frames of another length must not be passed.
    """

    __slots__ = ("_f", "_i", "_start", "data_id", "length", "max_delta", "reset_gap_s")

    def __init__(
        self,
        data_id: int,
        *,
        max_delta: int = DEFAULT_MAX_DELTA,
        reset_gap_s: float | None = None,
        length: int = 8,
    ) -> None:
        check_max_delta(max_delta)
        if not 2 <= length <= 8:
            raise ConfigError(f"E2E frame length {length} is outside 2..8 bytes")
        self._start = data_id_register(data_id)
        self.data_id = data_id
        self.max_delta = max_delta
        self.reset_gap_s = reset_gap_s
        self.length = length
        e_i, e_f = new_e2e_state()
        self._i, self._f = e_i[0], e_f[0]

    @property
    def last_counter(self) -> int | None:
        """Counter of the last authentic frame (None before the first)."""
        counter = int(self._i[E2E_COUNTER])
        return None if counter < 0 else counter

    @property
    def last_time_s(self) -> float:
        """Time [s] of the last authentic frame (-inf: none)."""
        return float(self._f[E2E_RX_S])

    def reset(self) -> None:
        """Forget the sequence: the next authentic frame is ``INITIAL``."""
        self._i[E2E_COUNTER] = -1
        self._f[E2E_RX_S] = -math.inf

    def rebase(self, t: float) -> None:
        """The frames' clock went back to t [s]: the last authentic frame's time is at
        most t."""
        self._f[E2E_RX_S] = min(self._f[E2E_RX_S], t)

    def check(self, data: bytes, timestamp_s: float = 0.0) -> P01Status:
        """Check one frame received at ``timestamp_s`` [s] and update the state."""
        gap = math.inf if self.reset_gap_s is None else self.reset_gap_s
        raw = int.from_bytes(data, "little", signed=True)
        return P01Status(
            p01_check(
                self._i, self._f, raw, self.length, self._start, self.max_delta, gap, timestamp_s
            )
        )


def crc_function(data_id: int, length: int = 8) -> Callable[[bytes], int]:
    """``f(frame) -> crc`` for frames of ``length`` bytes (2..8) and one data ID, by
    :func:`p01_crc_of` (the data ID's register precomputed). The caller guarantees
    ``len(frame) == length``."""
    if not 2 <= length <= 8:
        raise DecodeError(f"E2E frames are 2..8 bytes, got {length}")
    start = data_id_register(data_id)

    def crc(frame: bytes) -> int:
        return int(p01_crc_of(int.from_bytes(frame, "little", signed=True), length, start))

    return crc


@njit(cache=True)
def payload_of(row: np.ndarray, n: int) -> int:
    """The little-endian int of the first ``n`` (<= 8) bytes of a uint8 row, bytes wrapped
    into the sign bit (int64): as ``int.from_bytes(row[:n], "little", signed=True)``."""
    raw = np.int64(0)
    for b in range(n):
        raw |= np.int64(row[b]) << (8 * b)
    return raw


@njit(cache=True)
def _crc_rows(frames: np.ndarray, start: int) -> np.ndarray:
    out = np.empty(frames.shape[0], np.uint8)
    for r in range(frames.shape[0]):
        out[r] = p01_crc_of(payload_of(frames[r], frames.shape[1]), frames.shape[1], start)
    return out


def crc_batch(data_id: int, frames: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """Profile 1 CRCs of many frames at once: ``frames`` is (n, length) uint8, length
    2..8 (:func:`p01_crc_of` row by row, compiled)."""
    frames = np.ascontiguousarray(frames, dtype=np.uint8)
    if frames.ndim != 2 or not 2 <= frames.shape[1] <= 8:
        raise DecodeError(f"frames must be an (n, 2..8) uint8 array, got {frames.shape}")
    return _crc_rows(frames, data_id_register(data_id))


class E2EState(enum.IntEnum):
    """States of AUTOSAR's E2E state machine (E2E_SM)."""

    NODATA = 0
    """No frame since the start or the last reset (a timeout)."""
    INIT = 1
    """Frames arrive, not yet enough good ones to trust the message."""
    VALID = 2
    INVALID = 3


_NODATA: Final = int(E2EState.NODATA)
_INIT: Final = int(E2EState.INIT)
_VALID: Final = int(E2EState.VALID)
_INVALID: Final = int(E2EState.INVALID)

W_SIZE, W_FULL, W_OK_INIT, W_ERR_INIT = range(4)
W_OK_VALID, W_ERR_VALID, W_OK_INVALID, W_ERR_INVALID = range(4, 8)
W_N: Final = 8
"""The E2E_SM configuration as an array (W_N,) int64 (:meth:`E2EWindowConfig.array`):
the window size, its bit mask, then the counts of :class:`E2EWindowConfig`."""


@dataclass(frozen=True, slots=True)
class E2EWindowConfig:
    """The E2E_SM configuration: counts over the last ``window_size`` frames.

    The AUTOSAR names: WindowSize, MinOkStateInit / MaxErrorStateInit (INIT ->
    VALID when at least ``min_ok_init`` good frames and at most
    ``max_error_init`` failed ones are in the window; more failures -> INVALID),
    MinOkStateValid / MaxErrorStateValid (VALID stays while at least
    ``min_ok_valid`` good and at most ``max_error_valid`` failed), and
    MinOkStateInvalid / MaxErrorStateInvalid (INVALID -> VALID). The defaults
    ride through one or two corrupted frames in ten (each is a lost frame) and
    give up on a message when more than two in ten fail.
    """

    window_size: int = 10
    min_ok_init: int = 3
    max_error_init: int = 2
    min_ok_valid: int = 1
    max_error_valid: int = 2
    min_ok_invalid: int = 3
    max_error_invalid: int = 1

    def __post_init__(self) -> None:
        n = self.window_size if type(self.window_size) is int else 64  # else refused first
        rules: dict[str, Rule] = {"window_size": Bounds(1, 64)}
        for state in ("init", "valid", "invalid"):
            rules[f"min_ok_{state}"] = Bounds(1, n)
            rules[f"max_error_{state}"] = Bounds(0, n - 1)
        check_fields(self, "e2e.", rules)

    def array(self) -> np.ndarray:
        """The configuration as the compiled rules take it (W_N,) int64 (``W_*``)."""
        full = (1 << self.window_size) - 1
        return np.array(
            [
                self.window_size,
                full if full < 2**63 else -1,  # 64 bits: all of them, two's complement
                self.min_ok_init,
                self.max_error_init,
                self.min_ok_valid,
                self.max_error_valid,
                self.min_ok_invalid,
                self.max_error_invalid,
            ],
            np.int64,
        )


@njit(cache=True, inline="always")
def _bit_count(x: int) -> int:
    """Set bits of x (int64; a negative one has its sign bit counted) [-]."""
    n = 0
    while x:
        x &= x - 1
        n += 1
    return n


@njit(cache=True, inline="always")
def _advance(e_i: np.ndarray, w: np.ndarray) -> bool:
    """The E2E_SM's transition after one frame's result went into the window."""
    if e_i[E2E_SEEN] < w[W_SIZE]:
        e_i[E2E_SEEN] += 1
    errors = _bit_count(e_i[E2E_ERRORS])
    oks = e_i[E2E_SEEN] - errors
    state = e_i[E2E_STATE]
    if state == _NODATA:
        state = _INIT
    if state == _INIT:
        if errors > w[W_ERR_INIT]:
            state = _INVALID
        elif oks >= w[W_OK_INIT]:
            state = _VALID
    elif state == _VALID:
        if errors > w[W_ERR_VALID] or oks < w[W_OK_VALID]:
            state = _INVALID
    elif errors <= w[W_ERR_INVALID] and oks >= w[W_OK_INVALID]:
        state = _VALID
    e_i[E2E_STATE] = state
    return state == _VALID


@njit(cache=True, inline="always")
def window_ok(e_i: np.ndarray, w: np.ndarray) -> bool:
    """One accepted frame into the E2E_SM of state ``e_i`` (E2E_I_N,), configuration
    ``w`` (W_N,); returns whether the message is valid."""
    e_i[E2E_ERRORS] = (e_i[E2E_ERRORS] << 1) & w[W_FULL]
    if e_i[E2E_STATE] == _VALID:  # fewer errors and one more good: stays valid
        if e_i[E2E_SEEN] < w[W_SIZE]:
            e_i[E2E_SEEN] += 1
        return True
    return _advance(e_i, w)


@njit(cache=True, inline="always")
def window_error(e_i: np.ndarray, w: np.ndarray) -> bool:
    """One rejected frame (CRC, counter, DLC, time, plausibility) into the E2E_SM of
    state ``e_i``, configuration ``w``; returns whether the message is valid."""
    e_i[E2E_ERRORS] = ((e_i[E2E_ERRORS] << 1) | 1) & w[W_FULL]
    return _advance(e_i, w)


@njit(cache=True, inline="always")
def window_reset(e_i: np.ndarray) -> None:
    """Forget the window of state ``e_i`` (a timeout, a restart): ``NODATA``."""
    e_i[E2E_STATE] = _NODATA
    e_i[E2E_ERRORS] = 0
    e_i[E2E_SEEN] = 0


@njit(cache=True)
def window_errors(e_i: np.ndarray) -> int:
    """Failed frames in the window of state ``e_i`` [-]."""
    return _bit_count(e_i[E2E_ERRORS])


class E2EStateMachine:
    """AUTOSAR's E2E_SM over the frame results of one message: a thin holder of its
    state (:func:`window_ok`, :func:`window_error`, :func:`window_reset`).

    :meth:`ok` and :meth:`error` add one frame's result (accepted / rejected for
    any reason: CRC, counter, DLC) to the window and return whether the message
    is valid; :meth:`reset` (a timeout, a restart) returns to ``NODATA``.
    ``state``: the (E2E_I_N,) int64 state to hold (a view into the frame parser's
    message state; default: its own).
    """

    __slots__ = ("_i", "_w", "config")

    def __init__(
        self, config: E2EWindowConfig | None = None, state: np.ndarray | None = None
    ) -> None:
        self.config = config if config is not None else E2EWindowConfig()
        self._w = self.config.array()
        self._i = new_e2e_state()[0][0] if state is None else state

    def reset(self) -> None:
        """Forget the window: state ``NODATA``."""
        window_reset(self._i)

    @property
    def state(self) -> E2EState:
        """The E2E_SM's state."""
        return E2EState(int(self._i[E2E_STATE]))

    @property
    def valid(self) -> bool:
        """The message may be used (state ``VALID``)."""
        return self._i[E2E_STATE] == _VALID

    @property
    def error_count(self) -> int:
        """Failed frames in the window [-]."""
        return int(window_errors(self._i))

    @property
    def ok_count(self) -> int:
        """Good frames in the window [-]."""
        return int(self._i[E2E_SEEN]) - self.error_count

    def ok(self) -> bool:
        """One accepted frame; returns :attr:`valid`."""
        return bool(window_ok(self._i, self._w))

    def error(self) -> bool:
        """One rejected frame; returns :attr:`valid`."""
        return bool(window_error(self._i, self._w))
