"""Sensor frames: the sensor models' samples encoded as the CAN frames they send.

:class:`SensorFrameEncoder` takes what :meth:`sim.sensors.SensorModel.sample`
returns for one plant chunk (per input message: send times [s] and signal
values in the contract units of CAN.md) and turns it into the frames on the
bus, bit-exact, through the project's codec (the batch path
:meth:`service.can.FrameEncoder.encode_many`, numpy over all frames of one
message in the chunk, bit-identical to :meth:`~service.can.FrameEncoder.encode`):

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

:meth:`SensorFrameEncoder.encode_batch` gives a chunk's frames as columns
(:class:`FrameBatch`); :meth:`SensorFrameEncoder.encode` as
:class:`service.drivelog.topics.Frame` tuples, ready for
:func:`service.drivelog.topics.frame_to_record` (``/can/tx``) or a python-can
``Message`` (:func:`to_can_message`, e.g. for a candump ``-L`` log).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import can
import numpy as np
import numpy.typing as npt

from service.can import CanDatabase, FrameEncoder
from service.can.encoder import payload_bytes
from service.drivelog.topics import Frame
from service.errors import EncodeError
from service.estimation.inputs import INPUT_MESSAGES
from sim.sensors import MessageSamples

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, eq=False)
class FrameBatch:
    """The frames of one chunk in bus order, as columns.

    ``timestamps_s``: send times [s] (float64); ``arbitration_ids``: 29-bit
    identifiers (int64); ``data``: the payloads. All frames are extended
    data frames (no error frames).
    """

    timestamps_s: npt.NDArray[np.float64]
    arbitration_ids: npt.NDArray[np.int64]
    data: list[bytes]

    def __len__(self) -> int:
        return len(self.data)

    def frames(self) -> list[Frame]:
        """The frames as :class:`~service.drivelog.topics.Frame` tuples."""
        return [
            Frame(t, can_id, True, False, data)
            for t, can_id, data in zip(
                self.timestamps_s.tolist(), self.arbitration_ids.tolist(), self.data, strict=True
            )
        ]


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
        return self.encode_batch(samples).frames()

    def encode_batch(self, samples: Mapping[str, MessageSamples]) -> FrameBatch:
        """:meth:`encode` as columns: the same frames in the same order."""
        times: list[npt.NDArray[np.float64]] = []
        ids: list[npt.NDArray[np.int64]] = []
        seqs: list[npt.NDArray[np.int64]] = []
        data: list[bytes] = []
        for name, ms in samples.items():
            if name not in self._ids:
                raise EncodeError(
                    f"sensor samples of {name!r}, which is not sent (sent: {list(self.messages)})"
                )
            t = np.asarray(ms.t, dtype=np.float64)
            data += payload_bytes(self._payloads(name, ms))
            times.append(t)
            ids.append(np.full(t.size, self._ids[name], dtype=np.int64))
            seqs.append(np.arange(t.size, dtype=np.int64))
            self.frames_sent[name] += t.size
        if not data:
            return FrameBatch(np.empty(0), np.empty(0, dtype=np.int64), [])
        t_all, id_all = np.concatenate(times), np.concatenate(ids)
        order = np.lexsort((np.concatenate(seqs), id_all, t_all))  # last key sorts first
        return FrameBatch(t_all[order], id_all[order], [data[i] for i in order.tolist()])

    def _payloads(self, name: str, ms: MessageSamples) -> npt.NDArray[np.uint8]:
        """Encode every frame of one message (E2E counters advance in send order)."""
        limits = self._limits[name]
        unknown = set(ms.values) - set(limits)
        if unknown:
            raise EncodeError(f"message {name} has no signal(s) {sorted(unknown)}")
        columns = {s: self._saturate(name, s, x, *limits[s]) for s, x in ms.values.items()}
        return self.encoder.encode_many(name, columns, len(ms.t), fill_missing=True)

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
