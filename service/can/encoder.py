"""Encode frames of the bus contract, with E2E protection and running counters.

:class:`FrameEncoder` turns a ``{signal: value}`` mapping [DBC units] into
the payload bytes: every value range-checked against the DBC min/max, None
(or NaN) encoded as the signal's "not available" raw value, unused bits set
to 1 (J1939), and on E2E messages the alive counter (0..14, +1 per frame of
that message, wrapping 14 -> 0) and the Profile 1 CRC filled in.

Two paths, one set of definitions (the compiled :class:`MessageLayout` rows):
:meth:`FrameEncoder.encode` one frame at a time, and
:meth:`FrameEncoder.encode_many`, numpy over all frames of one message at once
(tens of times cheaper a frame once a call holds hundreds of frames), for the
simulator. Both give the same bytes for the same values (a hypothesis test)
and share the running counters.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from service.errors import DatabaseError, EncodeError

from .database import _RAW_EPS, CanDatabase, MessageLayout
from .e2e import COUNTER_MODULO, crc_batch, crc_function, next_counter

_COUNTER_BITS = np.uint64(0xF << 8)
"""The E2E alive counter: low nibble of byte 1 (bits 8..11 of the payload)."""


@dataclass(frozen=True, slots=True, eq=False)
class _BatchPlan:
    """One message's layout as numpy columns, one entry per data signal (start-bit order).

    Units: ``scale`` [unit per LSB], ``offset``, ``low``, ``high`` [unit]
    (``low``/``high``: the DBC min/max widened by the 1e-6 LSB tolerance of
    :meth:`SignalLayout.raw_value`); raw values are integers.
    """

    layout: MessageLayout
    index: Mapping[str, int]
    start: npt.NDArray[np.uint64]
    scale: npt.NDArray[np.float64]
    offset: npt.NDArray[np.float64]
    low: npt.NDArray[np.float64]
    high: npt.NDArray[np.float64]
    raw_min: npt.NDArray[np.float64]
    raw_max: npt.NDArray[np.float64]
    raw_sna: npt.NDArray[np.float64]
    """"Not available" raw value; NaN where the signal has none."""
    mask: npt.NDArray[np.int64]
    base: np.uint64
    """Unused bits set to 1 (J1939), little-endian payload as an integer."""

    @classmethod
    def of(cls, layout: MessageLayout) -> _BatchPlan:
        """The plan of ``layout``; EncodeError if it does not fit a 64-bit payload."""
        if layout.length > 8 or any(s.length > 63 for s in layout.signals):
            raise EncodeError(
                f"message {layout.name}: the batch encoder packs payloads of at most 8 bytes "
                "with signals of at most 63 bits"
            )
        signals = layout.signals

        def column(values: list[float]) -> npt.NDArray[np.float64]:
            return np.array(values, dtype=np.float64).reshape(len(signals), 1)

        return cls(
            layout=layout,
            index={s.name: i for i, s in enumerate(signals)},
            start=np.array([s.start for s in signals], dtype=np.uint64).reshape(-1, 1),
            scale=column([s.scale for s in signals]),
            offset=column([s.offset for s in signals]),
            low=column([s.minimum - _RAW_EPS * s.scale for s in signals]),
            high=column([s.maximum + _RAW_EPS * s.scale for s in signals]),
            raw_min=column([s.raw_min for s in signals]),
            raw_max=column([s.raw_max for s in signals]),
            raw_sna=column([np.nan if s.raw_sna is None else s.raw_sna for s in signals]),
            mask=np.array([s.mask for s in signals], dtype=np.int64).reshape(-1, 1),
            base=np.uint64(((1 << (8 * layout.length)) - 1) & ~layout.used_mask),
        )


class FrameEncoder:
    """Encoder of one transmitter: a running E2E counter per message.

    Parameters
    ----------
    database:
        The compiled DBC.
    source_addresses:
        Source address per message name for :meth:`arbitration_id`,
        overriding the DBC's.
    """

    def __init__(
        self, database: CanDatabase, *, source_addresses: Mapping[str, int] | None = None
    ) -> None:
        self.database = database
        self._source_addresses = dict(source_addresses or {})
        self._counters: dict[str, int] = {}
        self._crc = {
            m.name: crc_function(m.e2e.data_id, m.length) for m in database.messages if m.e2e
        }
        self._plans: dict[str, _BatchPlan] = {}

    def arbitration_id(self, name: str) -> int:
        """The 29-bit identifier to send message ``name`` with."""
        return self._layout(name).arbitration_id(self._source_addresses.get(name))

    def next_counter(self, name: str) -> int:
        """The E2E counter the next frame of ``name`` will carry."""
        return self._counters.get(name, 0)

    def reset(self, name: str | None = None) -> None:
        """Restart the counter of ``name`` (or of every message) at 0."""
        if name is None:
            self._counters.clear()
        else:
            self._counters.pop(name, None)

    def _layout(self, name: str) -> MessageLayout:
        try:
            return self.database.message(name)
        except DatabaseError as exc:
            raise EncodeError(str(exc)) from None

    def encode(
        self,
        name: str,
        values: Mapping[str, float | int | None],
        *,
        counter: int | None = None,
        fill_missing: bool = False,
    ) -> bytes:
        """Encode one frame of message ``name`` from ``values`` [DBC units].

        Every data signal must be given unless ``fill_missing`` (then missing
        ones are sent as "not available"); unknown names are an error. On E2E
        messages ``counter`` overrides the running counter for this frame
        (for fault injection) without advancing it. Raises
        :class:`EncodeError` naming the message and signal.
        """
        layout = self._layout(name)
        unknown = set(values) - set(layout.signal_names)
        if unknown:
            raise EncodeError(f"message {name} has no signal(s) {sorted(unknown)}")
        raw = ((1 << (8 * layout.length)) - 1) & ~layout.used_mask
        for s in layout.signals:
            if s.name in values:
                value = values[s.name]
            elif fill_missing:
                value = None
            else:
                raise EncodeError(f"message {name}: signal {s.name} is missing")
            try:
                r = s.raw_value(value)
            except EncodeError as exc:
                raise EncodeError(f"message {name}: {exc}") from exc
            raw |= r << s.start
        data = bytearray(raw.to_bytes(layout.length, "little"))
        if layout.e2e is not None:
            if counter is None:
                c = self._counters.get(name, 0)
                self._counters[name] = next_counter(c)
            elif 0 <= counter < COUNTER_MODULO:
                c = counter
            else:
                raise EncodeError(f"message {name}: E2E counter {counter} is outside 0..14")
            data[1] = (data[1] & 0xF0) | c
            data[0] = self._crc[name](bytes(data))
        return bytes(data)

    def encode_frame(
        self,
        name: str,
        values: Mapping[str, float | int | None],
        *,
        counter: int | None = None,
        fill_missing: bool = False,
    ) -> tuple[int, bytes]:
        """``(arbitration_id, data)`` of one frame; see :meth:`encode`."""
        data = self.encode(name, values, counter=counter, fill_missing=fill_missing)
        return self.arbitration_id(name), data

    def encode_many(
        self,
        name: str,
        values: Mapping[str, npt.ArrayLike],
        n: int | None = None,
        *,
        counters: npt.ArrayLike | None = None,
        fill_missing: bool = False,
    ) -> npt.NDArray[np.uint8]:
        """Encode ``n`` frames of message ``name`` at once; an (n, DLC) uint8 array.

        ``values``: signal → n values [DBC units] (NaN: "not available");
        ``n`` is needed only when ``values`` is empty. Row i is exactly what
        :meth:`encode` gives for ``{s: values[s][i]}`` with the same options,
        frame after frame: E2E counters run on from the running counter (which
        then stands n frames later), or come from ``counters`` (n values in
        0..14, for fault injection; the running counter is left alone).
        Raises :class:`EncodeError` naming the message, frame and signal, as
        :meth:`encode` would at the first bad frame; then nothing is encoded
        and no counter advances.
        """
        plan = self._plan(name)
        layout = plan.layout
        unknown = set(values) - set(plan.index)
        if unknown:
            raise EncodeError(f"message {name} has no signal(s) {sorted(unknown)}")
        try:
            columns = {k: np.asarray(v, dtype=np.float64) for k, v in values.items()}
        except (TypeError, ValueError) as exc:
            raise EncodeError(f"message {name}: values are not numbers: {exc}") from exc
        for k, v in columns.items():
            if v.ndim != 1 or (n is not None and v.size != n):
                raise EncodeError(f"message {name}: signal {k} has {v.shape} values, not ({n},)")
            n = v.size
        if n is None:
            raise EncodeError(f"message {name}: no values, so the number of frames n is needed")
        k = len(layout.signals)
        grid = np.full((k, n), np.nan)
        for s in layout.signals:
            if s.name in columns:
                grid[plan.index[s.name]] = columns[s.name]
            elif not fill_missing and n:
                raise EncodeError(f"message {name}: signal {s.name} is missing")
        missing = np.isnan(grid)
        bad = ~missing & ~((plan.low <= grid) & (grid <= plan.high))
        bad |= missing & np.isnan(plan.raw_sna)
        if bad.any():
            frame = int(np.argmax(bad.any(axis=0)))
            s = layout.signals[int(np.argmax(bad[:, frame]))]
            try:
                s.raw_value(float(grid[plan.index[s.name], frame]))
            except EncodeError as exc:
                raise EncodeError(f"message {name}: frame {frame}: {exc}") from exc
            raise AssertionError(f"{name}.{s.name}: batch and single-frame range checks differ")
        raw = np.floor((grid - plan.offset) / plan.scale + 0.5)
        np.clip(raw, plan.raw_min, plan.raw_max, out=raw)
        raw = np.where(missing, plan.raw_sna, raw).astype(np.int64) & plan.mask
        payload = np.bitwise_or.reduce(raw.astype(np.uint64) << plan.start, axis=0)
        payload = np.full(n, plan.base, dtype=np.uint64) | payload
        if layout.e2e is not None:
            if counters is None:
                first = self._counters.get(name, 0)
                counter = (first + np.arange(n, dtype=np.uint64)) % np.uint64(COUNTER_MODULO)
            else:
                counter = np.asarray(counters)
                if (
                    counter.shape != (n,)
                    or not np.issubdtype(counter.dtype, np.integer)
                    or not np.all((counter >= 0) & (counter < COUNTER_MODULO))
                ):
                    raise EncodeError(f"message {name}: E2E counters must be {n} values in 0..14")
                counter = counter.astype(np.uint64)
            payload = (payload & ~_COUNTER_BITS) | (counter << np.uint64(8))
        frames = payload.astype("<u8").view(np.uint8).reshape(n, 8)[:, : layout.length]
        frames = np.ascontiguousarray(frames)
        if layout.e2e is not None:
            frames[:, 0] = crc_batch(layout.e2e.data_id, frames)
            if counters is None:
                self._counters[name] = (self._counters.get(name, 0) + n) % COUNTER_MODULO
        return frames

    def _plan(self, name: str) -> _BatchPlan:
        plan = self._plans.get(name)
        if plan is None:
            plan = self._plans[name] = _BatchPlan.of(self._layout(name))
        return plan


def payload_bytes(frames: npt.NDArray[np.uint8]) -> list[bytes]:
    """The rows of an (n, DLC) uint8 array (e.g. from :meth:`FrameEncoder.encode_many`) as bytes."""
    n, length = frames.shape
    blob = np.ascontiguousarray(frames, dtype=np.uint8).tobytes()
    return [blob[i : i + length] for i in range(0, n * length, length)]
