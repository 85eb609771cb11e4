"""The drive log's topics and their JSON Schemas: the contract of CLI.md.

Every topic carries JSON messages (message encoding ``json``) described by a
JSON Schema (schema encoding ``jsonschema``, draft 2020-12) so that Foxglove
can plot them. Field names are part of the contract; times are seconds on the
service's monotonic timebase, forces in N, displacements in m.

Foxglove's JSON Schema parser accepts one scalar ``type`` per field (a list
such as ``["number", "null"]`` makes the whole topic unreadable there) and
needs ``properties`` on every object. A number that may be undefined (no TTR
predicted; the LTR of an axle group that carries no load) therefore keeps
``"type": "number"`` and is marked ``"default": null``: it is written as JSON
``null``, as :class:`~service.drivelog.DriveLogWriter` writes every NaN or ±∞.

Raw CAN frames go on ``/can/rx`` and ``/can/tx`` as records made by
:func:`frame_to_record`; :func:`record_to_frame` turns them back into the exact
bytes that were on the bus. The same frames may also go, in blocks, on the
compact binary topics of :data:`RAW_TOPICS` (:func:`encode_frame_block`), which
``analyze`` reads many times faster than one JSON message per frame (CLI.md
allows such a channel beside the JSON topics). The simulator's ``/truth`` has a
twin of the same kind, ``/truth_raw`` (:data:`COLUMN_TOPICS`,
:func:`encode_columns`): a block of samples as columns.
"""

import base64
import binascii
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Self

import numpy as np

from service.errors import LogError
from service.estimation.warning import LEVEL_NAMES

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


@dataclass(frozen=True)
class Topic:
    """One drive-log topic: its name, the name of its schema and the schema itself."""

    name: str
    schema_name: str
    schema: dict[str, Any]


def _number(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _undefined_or_number(description: str) -> dict[str, Any]:
    """A number that is null when undefined (see the module docstring)."""
    return {"type": "number", "default": None, "description": f"{description}; null: undefined"}


def _vector(length: int, items: dict[str, Any], description: str) -> dict[str, Any]:
    return {
        "type": "array",
        "items": items,
        "minItems": length,
        "maxItems": length,
        "description": description,
    }


def _message(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    """An object schema whose every listed property is required (extra ones are allowed)."""
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


_T = _number("time [s], monotonic")
_TTR = {
    "type": "number",
    "minimum": 0,
    "default": None,
    "description": "time to rollover [s]; null when none is predicted within the horizon",
}
_LTR_AXLES = _vector(
    3, _undefined_or_number("load transfer ratio [-]"), "per axle group: steer, drive, trailer"
)
_LTR_VEHICLE = _undefined_or_number("load transfer ratio of the whole vehicle [-]")
_WHEELS = "per wheel, MODEL.md order: steer L/R, drive L/R, trailer L/R"

_CAN_FRAME = _message(
    "rollover.CanFrame",
    "One CAN frame as seen on the bus, bit-exact",
    {
        "timestamp": _number("reception or transmission time [s]"),
        "id": {
            "type": "integer",
            "minimum": 0,
            "maximum": 0x1FFFFFFF,
            "description": "arbitration ID (11 or 29 bit)",
        },
        "is_extended": {"type": "boolean", "description": "29-bit identifier"},
        "is_error": {"type": "boolean", "description": "error frame"},
        "dlc": {
            "type": "integer",
            "minimum": 0,
            "maximum": 64,
            "description": "data length [bytes]",
        },
        "data": {"type": "string", "contentEncoding": "base64", "description": "payload, base64"},
    },
)

TOPICS: dict[str, Topic] = {
    topic.name: topic
    for topic in (
        Topic("/can/rx", "rollover.CanFrame", _CAN_FRAME),
        Topic("/can/tx", "rollover.CanFrame", _CAN_FRAME),
        Topic(
            "/truth",
            "rollover.Truth",
            _message(
                "rollover.Truth",
                "Ground truth of the simulated plant at each sensor sample (100 Hz)",
                {
                    "t": _T,
                    "q": _vector(8, {"type": "number"}, "q1..q6 [m], z [m], θ [rad] (MODEL.md)"),
                    "qd": _vector(8, {"type": "number"}, "time derivative of q [m/s, rad/s]"),
                    "fn": _vector(6, {"type": "number"}, f"tyre normal force [N], {_WHEELS}"),
                    "ltr_axles": _LTR_AXLES,
                    "ltr_vehicle": _LTR_VEHICLE,
                    "u": _vector(6, {"type": "number"}, f"road elevation [m], {_WHEELS}"),
                    "ay": _number("lateral acceleration [m/s²]"),
                    "speed": _number("forward speed [m/s]"),
                    "lifted": _vector(6, {"type": "boolean"}, f"wheel lifted (Fn = 0), {_WHEELS}"),
                },
            ),
        ),
        Topic(
            "/estimate",
            "rollover.Estimate",
            _message(
                "rollover.Estimate",
                "Observer output, every observer cycle",
                {
                    "t": _T,
                    "qd": _vector(8, {"type": "number"}, "estimated q̇ [m/s, rad/s]"),
                    "fn": _vector(6, {"type": "number"}, f"estimated tyre force [N], {_WHEELS}"),
                    "ltr_axles": _LTR_AXLES,
                    "ltr_vehicle": _LTR_VEHICLE,
                    "ttr": _TTR,
                    "valid": {"type": "boolean", "description": "inputs fresh and observer sane"},
                    "u": _vector(
                        6,
                        {"type": "number", "default": None},
                        f"estimated road under each wheel [m], {_WHEELS}",
                    ),
                },
            ),
        ),
        Topic(
            "/warning",
            "rollover.Warning",
            _message(
                "rollover.Warning",
                "A change of the rollover warning level",
                {
                    "t": _T,
                    "level": {
                        "type": "integer",
                        "minimum": 0,
                        "maximum": 3,
                        "description": "0 None, 1 Caution, 2 Warning, 3 Critical",
                    },
                    "name": {"type": "string", "enum": list(LEVEL_NAMES)},
                    "ltr": _undefined_or_number("signed LTR of the critical axle group [-]"),
                    "ttr": _TTR,
                    "axle": {
                        "type": "integer",
                        "minimum": 0,
                        "maximum": 3,
                        "description": "critical axle group: 0 steer, 1 drive, 2 trailer, 3 none",
                    },
                },
            ),
        ),
        Topic(
            "/status",
            "rollover.Status",
            _message(
                "rollover.Status",
                "Service health (10 Hz)",
                {
                    "t": _T,
                    "state": {"type": "string", "description": "service state"},
                    "inputs_fresh": {
                        "type": "boolean",
                        "description": "every input frame arrived within its timeout",
                    },
                    "counters": {
                        "type": "object",
                        "properties": {},
                        "description": "named event counters (frames, errors, …); open set",
                    },
                },
            ),
        ),
    )
}


class Frame(NamedTuple):
    """A CAN frame as :func:`record_to_frame` returns it."""

    timestamp_s: float
    arbitration_id: int
    is_extended: bool
    is_error: bool
    data: bytes


def frame_to_record(
    timestamp_s: float, arbitration_id: int, is_extended: bool, is_error: bool, data: bytes
) -> dict[str, Any]:
    """The ``/can/rx`` or ``/can/tx`` message of one frame; ``dlc`` is ``len(data)`` [bytes]."""
    return {
        "timestamp": float(timestamp_s),
        "id": int(arbitration_id),
        "is_extended": bool(is_extended),
        "is_error": bool(is_error),
        "dlc": len(data),
        "data": base64.b64encode(data).decode("ascii"),
    }


def record_to_frame(record: dict[str, Any]) -> Frame:
    """The frame of a ``/can/rx`` or ``/can/tx`` message, bit-exact.

    Raises :class:`LogError` for a record with missing fields, bad base64 or a
    ``dlc`` that does not match the payload length.
    """
    try:
        data = base64.b64decode(record["data"], validate=True)
        frame = Frame(
            float(record["timestamp"]),
            int(record["id"]),
            bool(record["is_extended"]),
            bool(record["is_error"]),
            data,
        )
        dlc = record["dlc"]
    except (KeyError, TypeError, binascii.Error) as exc:
        raise LogError(f"not a CAN frame record ({exc!r}): {record!r}") from exc
    if dlc != len(data):
        raise LogError(f"CAN frame record has dlc {dlc} but {len(data)} data bytes: {record!r}")
    return frame


def estimate_message(estimate: Any, ttr: float | None) -> dict[str, Any]:
    """The ``/estimate`` message of one cycle (CLI.md fields, plus ``u``: the road
    under each wheel [m]) from an :class:`~service.estimation.estimator.Estimate` and its TTR [s]
    (None: none in the horizon). NaN stays NaN (written as null)."""
    return {
        "t": float(estimate.t),
        "qd": estimate.qd.tolist(),
        "fn": estimate.fn.tolist(),
        "ltr_axles": estimate.ltr_axles.tolist(),
        "ltr_vehicle": float(estimate.ltr_vehicle),
        "ttr": ttr,
        "valid": bool(estimate.valid),
        "u": estimate.u.tolist(),
    }


# --- the compact raw-frame channel -------------------------------------------------

RAW_FRAME_ENCODING = "rollover.frames.v1"
"""Message encoding of the raw-frame topics (no schema: Foxglove lists the topic and
leaves it alone; the JSON twins stay for plotting)."""
RAW_TOPICS: dict[str, str] = {"/can/rx_raw": "/can/rx", "/can/tx_raw": "/can/tx"}
"""Raw-frame topic → its JSON twin: the same frames, one message per block of frames."""
_BLOCK_HEAD = struct.Struct("<4sIH2x")  # magic, frames n, payload width [bytes]
_BLOCK_MAGIC = b"RFB1"
_EXTENDED_BIT = 1 << 31
_ERROR_BIT = 1 << 30
_ID_MASK = 0x1FFFFFFF


@dataclass(frozen=True, eq=False)
class FrameBlock:
    """A block of CAN frames as arrays, in reception order.

    t: (n,) timestamps [s]; ids: (n,) arbitration IDs; extended, error: (n,) flags;
    dlc: (n,) payload lengths [bytes]; data: (n, width) payloads, zero-padded.
    """

    t: np.ndarray
    ids: np.ndarray
    extended: np.ndarray
    error: np.ndarray
    dlc: np.ndarray
    data: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)

    @classmethod
    def from_columns(
        cls,
        t: Sequence[float] | np.ndarray,
        ids: Sequence[int] | np.ndarray,
        extended: Sequence[bool] | np.ndarray,
        error: Sequence[bool] | np.ndarray,
        payloads: Sequence[bytes],
    ) -> Self:
        """A block of frames given as columns (payloads zero-padded to 8 or 64 bytes)."""
        dlc, data = _pad(payloads)
        return cls(
            np.asarray(t, np.float64),
            np.asarray(ids, np.int64),
            np.asarray(extended, bool),
            np.asarray(error, bool),
            dlc,
            np.frombuffer(data, np.uint8).reshape(len(payloads), -1 if payloads else 8),
        )

    def payloads(self) -> list[bytes]:
        """Each frame's payload, ``dlc`` bytes."""
        width = self.data.shape[1]
        flat = self.data.tobytes()
        starts = range(0, len(flat), width)
        if np.all(self.dlc == width):
            return [flat[s : s + width] for s in starts]
        return [flat[s : s + n] for s, n in zip(starts, self.dlc.tolist(), strict=True)]


def encode_frame_block(
    t: Sequence[float] | np.ndarray,
    ids: Sequence[int] | np.ndarray,
    extended: Sequence[bool] | np.ndarray,
    error: Sequence[bool] | np.ndarray,
    payloads: Sequence[bytes],
) -> bytes:
    """One raw-frame message: a 12-byte header (``RFB1``, n, width), then t float64 [s],
    ids uint32 (bit 31 extended, bit 30 error), dlc uint8, payloads uint8 (n × width),
    little-endian. Bit-exact with the frames; about 21 bytes a classical frame."""
    n = len(payloads)
    dlc, data = _pad(payloads)
    width = len(data) // n if n else 8
    words = np.asarray(ids, np.uint32) & _ID_MASK
    words |= np.where(np.asarray(extended, bool), _EXTENDED_BIT, 0).astype(np.uint32)
    words |= np.where(np.asarray(error, bool), _ERROR_BIT, 0).astype(np.uint32)
    return b"".join(
        (
            _BLOCK_HEAD.pack(_BLOCK_MAGIC, n, width),
            np.asarray(t, "<f8").tobytes(),
            words.astype("<u4").tobytes(),
            dlc.tobytes(),
            data,
        )
    )


def _pad(payloads: Sequence[bytes]) -> tuple[np.ndarray, bytes]:
    """The lengths (uint8) of ``payloads`` and their bytes zero-padded to 8 (or 64) each."""
    dlc = np.fromiter((len(p) for p in payloads), np.uint8, len(payloads))
    width = 8 if int(dlc.max(initial=0)) <= 8 else 64
    if np.all(dlc == width):
        return dlc, b"".join(payloads)
    return dlc, b"".join(p.ljust(width, b"\0") for p in payloads)


def decode_frame_block(message: bytes) -> FrameBlock:
    """The frames of one raw-frame message (:func:`encode_frame_block`).

    Raises :class:`LogError` for a message that is not a frame block.
    """
    try:
        magic, n, width = _BLOCK_HEAD.unpack_from(message)
    except struct.error as exc:
        raise LogError(f"raw frame block too short ({len(message)} bytes)") from exc
    if magic != _BLOCK_MAGIC or len(message) != _BLOCK_HEAD.size + n * (13 + width):
        raise LogError(f"not a raw frame block (magic {magic!r}, {len(message)} bytes)")
    at = _BLOCK_HEAD.size
    t = np.frombuffer(message, "<f8", n, at)
    words = np.frombuffer(message, "<u4", n, at + 8 * n)
    dlc = np.frombuffer(message, np.uint8, n, at + 12 * n)
    data = np.frombuffer(message, np.uint8, n * width, at + 13 * n).reshape(n, width)
    return FrameBlock(
        t.astype(np.float64),
        (words & _ID_MASK).astype(np.int64),
        (words & _EXTENDED_BIT) != 0,
        (words & _ERROR_BIT) != 0,
        dlc,
        data,
    )


COLUMNS_ENCODING = "rollover.columns.v1"
"""Message encoding of the column-block topics (no schema, as the raw-frame topics)."""
COLUMN_TOPICS: dict[str, str] = {"/truth_raw": "/truth"}
"""Column-block topic → its JSON twin: the same samples, one message per block of them
(the simulator's truth: ``analyze`` scores against it without one JSON decode per
sample; the JSON topic stays for Foxglove)."""
BINARY_ENCODINGS: dict[str, str] = {
    **dict.fromkeys(RAW_TOPICS, RAW_FRAME_ENCODING),
    **dict.fromkeys(COLUMN_TOPICS, COLUMNS_ENCODING),
}
"""Every binary topic (raw frames, column blocks) → its message encoding (no schema)."""
_COLUMNS_HEAD = struct.Struct("<4sIH2x")  # magic, rows n, columns
_COLUMN_HEAD = struct.Struct("<B1sH")  # name length [bytes], kind (f, i, b), width
_COLUMNS_MAGIC = b"RCB1"
_KINDS = {"f": "<f8", "i": "<i8", "b": "u1"}


def encode_columns(columns: dict[str, np.ndarray]) -> bytes:
    """One column-block message: a header (``RCB1``, n rows, k columns), then per column
    its name, kind (``f`` float64, ``i`` int64, ``b`` bool) and width (values a row), then
    the n × width values, little-endian. Every column has the same n rows."""
    arrays = {name: np.asarray(a) for name, a in columns.items()}
    sizes = {a.shape[0] if a.ndim else 0 for a in arrays.values()}
    if len(sizes) != 1 or any(a.ndim not in (1, 2) for a in arrays.values()):
        raise LogError(f"column block: columns of one row count, 1-D or 2-D, got {sizes}")
    (n,) = sizes
    parts = [_COLUMNS_HEAD.pack(_COLUMNS_MAGIC, n, len(arrays))]
    for name, a in arrays.items():
        kind = {"f": "f", "i": "i", "u": "i", "b": "b"}.get(a.dtype.kind)
        if kind is None:
            raise LogError(f"column block: {name} of dtype {a.dtype} cannot be stored")
        key = name.encode()
        width = 1 if a.ndim == 1 else a.shape[1]
        parts += [_COLUMN_HEAD.pack(len(key), kind.encode(), width), key]
        parts.append(np.ascontiguousarray(a, _KINDS[kind]).tobytes())
    return b"".join(parts)


def decode_columns(message: bytes) -> dict[str, np.ndarray]:
    """The columns of one column-block message (:func:`encode_columns`): float64, int64
    or bool arrays, (n,) or (n, width).

    Raises :class:`LogError` for a message that is not a column block.
    """
    try:
        magic, n, k = _COLUMNS_HEAD.unpack_from(message)
        if magic != _COLUMNS_MAGIC:
            raise LogError(f"not a column block (magic {magic!r})")
        at = _COLUMNS_HEAD.size
        out: dict[str, np.ndarray] = {}
        for _ in range(k):
            size, kind, width = _COLUMN_HEAD.unpack_from(message, at)
            at += _COLUMN_HEAD.size
            name = message[at : at + size].decode()
            at += size
            dtype = np.dtype(_KINDS[kind.decode()])
            values = np.frombuffer(message, dtype, n * width, at)
            at += values.nbytes
            values = values.astype(bool) if kind == b"b" else values.astype(dtype.newbyteorder("="))
            out[name] = values if width == 1 else values.reshape(n, width)
    except (struct.error, ValueError, KeyError, UnicodeDecodeError) as exc:
        raise LogError(f"damaged column block ({len(message)} bytes): {exc}") from exc
    if at != len(message):
        raise LogError(f"column block of {len(message)} bytes holds {at}")
    return out
