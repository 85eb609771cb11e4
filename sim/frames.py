"""Sensor frames: the sensor models' samples encoded as the CAN frames they send.

:class:`SensorFrameEncoder` takes what :meth:`sim.sensors.SensorModel.sample`
returns for one plant chunk (per input message: send times [s] and signal
values in the contract units of CAN.md) and turns it into the frames on the
bus, bit-exact, through the project's codec (:class:`service.can.FrameEncoder`):

* every input message of CAN.md: ``SuspensionLevelTractor``,
  ``SuspensionLevelTrailer``, ``BodyMotion`` (these three with E2E Profile 1,
  the alive counter running 0..14 per transmitted frame of each message, kept
  across chunks), ``CCVS1`` and ``VDC2``;
* a NaN value is sent as the signal's "not available" raw value, and so is
  a signal of the DBC that the sensor model does not produce (``VDC2``'s
  ``SteerWheelTurnCounter`` and ``SteerWheelAngleSensorType``);
* a value beyond the signal's range saturates at the largest (smallest)
  value the frame can carry, as a sensor's output does at full scale; each
  such value is counted in :attr:`SensorFrameEncoder.saturated` and logged
  once per signal;
* the frames of one chunk come out in time order; frames sent at the same
  instant are ordered by arbitration ID (the order in which CAN arbitration
  lets them onto the bus). A frame's timestamp is the sensor's send time [s]
  (no bus transmission delay is added).

Frames are :class:`service.topics.Frame` tuples, ready for
:func:`service.topics.frame_to_record` (``/can/tx``) or a python-can
``Message`` (:func:`to_can_message`, e.g. for a candump ``-L`` log).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Final

import can
import numpy as np

from service.can import CanDatabase, FrameEncoder
from service.errors import EncodeError
from service.topics import Frame
from sim.sensors import MessageSamples

log = logging.getLogger(__name__)

INPUT_MESSAGES: Final = (
    "SuspensionLevelTractor",
    "SuspensionLevelTrailer",
    "BodyMotion",
    "CCVS1",
    "VDC2",
)
"""The input messages of CAN.md, in table order."""


class SensorFrameEncoder:
    """Encodes sensor samples into time-ordered CAN frames, chunk after chunk.

    Parameters
    ----------
    database:
        The compiled DBC (:func:`service.can.load_database`).
    messages:
        The messages to send (default: every input message of CAN.md); a
        message of the samples that is not among them is an error.
    encoder:
        The transmitter's encoder (default: a new one, counters at 0). Its E2E
        counters advance by one per frame, so one instance must see the
        chunks of a drive in order.
    """

    def __init__(
        self,
        database: CanDatabase,
        messages: Iterable[str] = INPUT_MESSAGES,
        *,
        encoder: FrameEncoder | None = None,
    ) -> None:
        self.database = database
        self.encoder = encoder if encoder is not None else FrameEncoder(database)
        self.messages = tuple(messages)
        self._ids = {m: self.encoder.arbitration_id(m) for m in self.messages}
        self._limits: dict[str, dict[str, tuple[float, float]]] = {}
        for m in self.messages:
            self._limits[m] = {
                s.name: (s.raw_min * s.scale + s.offset, s.raw_max * s.scale + s.offset)
                for s in database.message(m).signals
            }
        self.saturated: dict[tuple[str, str], int] = {}
        """(message, signal) → values sent saturated at the range limit so far."""
        self.frames_sent: dict[str, int] = dict.fromkeys(self.messages, 0)
        """Message → frames encoded so far."""

    def encode(self, samples: Mapping[str, MessageSamples]) -> list[Frame]:
        """The frames of one chunk's samples, in time order (ties: arbitration ID).

        ``samples``: message → :class:`~sim.sensors.MessageSamples` (send times
        [s], values in the DBC units). Raises :class:`EncodeError` for a
        message that is not sent or a signal the message does not have.
        """
        keyed: list[tuple[float, int, int, bytes]] = []
        for name, ms in samples.items():
            if name not in self._ids:
                raise EncodeError(
                    f"sensor samples of {name!r}, which is not sent (sent: {list(self.messages)})"
                )
            can_id = self._ids[name]
            for seq, (t, data) in enumerate(
                zip(ms.t.tolist(), self._payloads(name, ms), strict=True)
            ):
                keyed.append((t, can_id, seq, data))
            self.frames_sent[name] += len(ms.t)
        keyed.sort()
        return [Frame(t, can_id, True, False, data) for t, can_id, _, data in keyed]

    def _payloads(self, name: str, ms: MessageSamples) -> list[bytes]:
        """Encode every frame of one message (E2E counters advance in send order)."""
        limits = self._limits[name]
        unknown = set(ms.values) - set(limits)
        if unknown:
            raise EncodeError(f"message {name} has no signal(s) {sorted(unknown)}")
        names = list(ms.values)
        columns = [self._saturate(name, s, ms.values[s], *limits[s]).tolist() for s in names]
        rows = zip(*columns, strict=True) if names else (() for _ in range(len(ms.t)))
        encode = self.encoder.encode
        return [encode(name, dict(zip(names, row, strict=True)), fill_missing=True) for row in rows]

    def _saturate(
        self,
        msg: str,
        sig: str,
        x: np.ndarray,
        lo: float,
        hi: float,
    ) -> np.ndarray:
        """``x`` clipped to [lo, hi] [signal unit]; NaN stays NaN (sent as not available)."""
        x = np.asarray(x, dtype=float)
        with np.errstate(invalid="ignore"):
            over = (x < lo) | (x > hi)
        n = int(np.count_nonzero(over))
        if not n:
            return x
        key = (msg, sig)
        if key not in self.saturated:
            log.warning(
                "%s.%s beyond its range %g .. %g: sent saturated (first value %g)",
                msg,
                sig,
                lo,
                hi,
                float(x[over][0]),
            )
        self.saturated[key] = self.saturated.get(key, 0) + n
        return np.clip(x, lo, hi)


def to_can_message(frame: Frame, channel: str | None = None, *, is_rx: bool = False) -> can.Message:
    """The python-can message of a frame (``is_rx`` False: the simulator transmits it)."""
    return can.Message(
        timestamp=frame.timestamp_s,
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended,
        is_error_frame=frame.is_error,
        data=frame.data,
        channel=channel,
        is_rx=is_rx,
    )
