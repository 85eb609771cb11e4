"""Encode frames of the bus contract, with E2E protection and running counters.

:class:`FrameEncoder` turns a ``{signal: value}`` mapping [DBC units] into
the payload bytes: every value range-checked against the DBC min/max, None
(or NaN) encoded as the signal's "not available" raw value, unused bits set
to 1 (J1939), and on E2E messages the alive counter (0..14, +1 per frame of
that message, wrapping 14 -> 0) and the Profile 1 CRC filled in.
"""

from __future__ import annotations

from collections.abc import Mapping

from service.errors import DatabaseError, EncodeError

from .database import CanDatabase, MessageLayout
from .e2e import COUNTER_MODULO, crc_function, next_counter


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
            except (TypeError, ValueError) as exc:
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
