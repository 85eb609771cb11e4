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

That step rule is written once, as the table :func:`sequence_table` (counter
step -> status), which both the scalar and the vectorised check index.

A rejected frame is one frame lost; whether the *message* may be used is a
separate decision over a sliding window of frame results, AUTOSAR's E2E state
machine (E2E_SM), :class:`E2EStateMachine` with :class:`E2EWindowConfig`
(defaults: a window of 10 frames; valid after 3 good frames at start, invalid
when more than 2 of the last 10 frames failed, valid again after 3 good frames
with at most 1 failure left in the window).
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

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


def sequence_table(max_delta: int = DEFAULT_MAX_DELTA) -> tuple[P01Status, ...]:
    """The status of each counter step ``delta = (counter - previous) mod 15`` (15,).

    0 is ``REPEATED``, 1 ``OK``, 2..``max_delta`` ``OK_SOME_LOST``, the rest
    ``WRONG_SEQUENCE``: the one definition of the sequence rule.
    """
    if not 1 <= max_delta < COUNTER_MODULO:
        raise ConfigError(f"E2E max_delta {max_delta} is outside 1..{COUNTER_MODULO - 1}")
    return tuple(
        P01Status.REPEATED
        if d == 0
        else P01Status.OK
        if d == 1
        else P01Status.OK_SOME_LOST
        if d <= max_delta
        else P01Status.WRONG_SEQUENCE
        for d in range(COUNTER_MODULO)
    )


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
    """The Profile 1 CRC of a frame: data ID (low, high), then bytes 1..n-1."""
    return crc8(data[1:], data_id_register(data_id))


def p01_crc_ok(data: bytes | bytearray | memoryview, data_id: int) -> bool:
    """True when byte 0 of ``data`` holds the Profile 1 CRC of the frame."""
    return len(data) >= 2 and data[0] == p01_crc(data, data_id)


def next_counter(counter: int) -> int:
    """The alive counter after ``counter``: +1, wrapping 14 -> 0."""
    return (counter + 1) % COUNTER_MODULO


def crc_function(data_id: int, length: int = 8) -> Callable[[bytes], int]:
    """A fast ``f(frame) -> crc`` for frames of ``length`` bytes and one data ID.

    The data ID part of the register is precomputed and, for 8-byte frames,
    the table walk over bytes 1..7 is unrolled (about 0.2 us a frame in
    CPython instead of about 1 us for the loop). The caller guarantees
    ``len(frame) == length``.
    """
    start = data_id_register(data_id)
    t = CRC8_TABLE
    if length == 8:

        def crc_8(frame: bytes) -> int:
            _, b1, b2, b3, b4, b5, b6, b7 = frame
            return t[t[t[t[t[t[t[start ^ b1] ^ b2] ^ b3] ^ b4] ^ b5] ^ b6] ^ b7]

        return crc_8

    def crc_n(frame: bytes) -> int:
        crc = start
        for byte in frame[1:]:
            crc = t[crc ^ byte]
        return crc

    return crc_n


class P01Receiver:
    """Profile 1 check of one message's frames, one at a time, with state.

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
        Frame length [bytes]; frames of another length must not be passed.
    """

    __slots__ = (
        "_crc",
        "_table",
        "data_id",
        "last_counter",
        "last_time_s",
        "max_delta",
        "reset_gap_s",
    )

    def __init__(
        self,
        data_id: int,
        *,
        max_delta: int = DEFAULT_MAX_DELTA,
        reset_gap_s: float | None = None,
        length: int = 8,
    ) -> None:
        self._table = sequence_table(max_delta)
        self.data_id = data_id
        self.max_delta = max_delta
        self.reset_gap_s = reset_gap_s
        self._crc = crc_function(data_id, length)
        self.last_counter: int | None = None
        """Counter of the last authentic frame (None before the first)."""
        self.last_time_s: float = float("-inf")
        """Time [s] of the last authentic frame."""

    def reset(self) -> None:
        """Forget the sequence: the next authentic frame is ``INITIAL``."""
        self.last_counter = None
        self.last_time_s = float("-inf")

    def check(self, data: bytes, timestamp_s: float = 0.0) -> P01Status:
        """Check one frame received at ``timestamp_s`` [s] and update the state."""
        if self._crc(data) != data[0]:
            return P01Status.WRONG_CRC
        counter = data[1] & COUNTER_MASK
        if counter >= COUNTER_MODULO:
            return P01Status.BAD_COUNTER
        previous = self.last_counter
        gap = timestamp_s - self.last_time_s
        self.last_counter = counter
        self.last_time_s = timestamp_s
        if previous is None or (self.reset_gap_s is not None and gap > self.reset_gap_s):
            return P01Status.INITIAL
        return self._table[(counter - previous) % COUNTER_MODULO]


def crc_batch(data_id: int, frames: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """Profile 1 CRCs of many frames at once: ``frames`` is (n, length) uint8."""
    frames = np.asarray(frames, dtype=np.uint8)
    if frames.ndim != 2 or frames.shape[1] < 2:
        raise DecodeError(f"frames must be an (n, length >= 2) uint8 array, got {frames.shape}")
    crc = np.full(frames.shape[0], data_id_register(data_id), dtype=np.uint8)
    for column in range(1, frames.shape[1]):
        crc = CRC8_TABLE_NP[crc ^ frames[:, column]]
    return crc


class E2EState(enum.IntEnum):
    """States of AUTOSAR's E2E state machine (E2E_SM)."""

    NODATA = 0
    """No frame since the start or the last reset (a timeout)."""
    INIT = 1
    """Frames arrive, not yet enough good ones to trust the message."""
    VALID = 2
    INVALID = 3


_VALID: Final = E2EState.VALID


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


class E2EStateMachine:
    """AUTOSAR's E2E_SM over the frame results of one message.

    :meth:`ok` and :meth:`error` add one frame's result (accepted / rejected for
    any reason: CRC, counter, DLC) to the window and return whether the message
    is valid; :meth:`reset` (a timeout, a restart) returns to ``NODATA``.
    """

    __slots__ = ("_errors", "_full", "_seen", "config", "settled", "state")

    def __init__(self, config: E2EWindowConfig | None = None) -> None:
        self.config = config if config is not None else E2EWindowConfig()
        self._full = (1 << self.config.window_size) - 1
        self.reset()

    def reset(self) -> None:
        """Forget the window: state ``NODATA``."""
        self.state = E2EState.NODATA
        self._errors = 0
        """Bit i set: the frame i results ago failed."""
        self._seen = 0
        self.settled = False
        """VALID with a full window and no failure in it: :meth:`ok` would change
        nothing (the parser's hot path skips the call then)."""

    @property
    def valid(self) -> bool:
        """The message may be used (state ``VALID``)."""
        return self.state is E2EState.VALID

    @property
    def error_count(self) -> int:
        """Failed frames in the window [-]."""
        return self._errors.bit_count()

    @property
    def ok_count(self) -> int:
        """Good frames in the window [-]."""
        return self._seen - self._errors.bit_count()

    def ok(self) -> bool:
        """One accepted frame; returns :attr:`valid`."""
        self._errors = errors = (self._errors << 1) & self._full
        if self.state is _VALID:  # fewer errors and one more good: stays valid
            if self._seen < self.config.window_size:
                self._seen += 1
            elif not errors:
                self.settled = True
            return True
        return self._advance()

    def error(self) -> bool:
        """One rejected frame; returns :attr:`valid`."""
        self._errors = ((self._errors << 1) | 1) & self._full
        self.settled = False
        return self._advance()

    def _advance(self) -> bool:
        c = self.config
        if self._seen < c.window_size:
            self._seen += 1
        errors = self._errors.bit_count()
        oks = self._seen - errors
        state = self.state
        if state is E2EState.NODATA:
            state = E2EState.INIT
        if state is E2EState.INIT:
            if errors > c.max_error_init:
                state = E2EState.INVALID
            elif oks >= c.min_ok_init:
                state = E2EState.VALID
        elif state is E2EState.VALID:
            if errors > c.max_error_valid or oks < c.min_ok_valid:
                state = E2EState.INVALID
        elif errors <= c.max_error_invalid and oks >= c.min_ok_invalid:
            state = E2EState.VALID
        self.state = state
        return state is E2EState.VALID
