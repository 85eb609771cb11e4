"""The drive log's record layout (the MCAP structs its bulk paths pack and unpack) and
its message encoding (JSON by orjson)."""

import struct
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
import orjson
from mcap.opcode import Opcode

Compression = Literal["zstd", "lz4", "none"]
COMPRESSIONS = ("zstd", "lz4", "none")

MAGIC = b"\x89MCAP0\r\n"
RECORD = struct.Struct("<BQ")  # every record: opcode, length of the body [bytes]
MESSAGE = struct.Struct("<H4xQ")  # message body: channel id, (sequence), log time [ns]
MESSAGE_HEAD = 22  # message body bytes before the data: channel 2, sequence 4, times 8 + 8
MESSAGE_RECORD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish time
CHUNK_HEAD = struct.Struct("<16xQII")  # chunk body: (start, end), uncompressed size, CRC, len
FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, CRC
DATA_END = struct.Struct("<BQI")  # opcode, length, data-section CRC
KNOWN_OPCODES = frozenset(Opcode)

_JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def _json_default(value: Any) -> Any:
    """JSON form of the NumPy values orjson does not take directly (strided arrays, float16…)."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def encode_json(message: Mapping[str, Any]) -> bytes:
    """The JSON bytes of a message as the drive log stores them.

    NumPy arrays and scalars are allowed; NaN and ±∞ become ``null`` (JSON has
    no such numbers; orjson writes them so). Keys that are not ``str`` are
    written as strings, as the stdlib encoder does (a slower retry).

    :raises TypeError: a value JSON cannot hold (``orjson.JSONEncodeError``).
    """
    try:
        return orjson.dumps(message, default=_json_default, option=_JSON_OPTIONS)
    except orjson.JSONEncodeError:
        return orjson.dumps(
            message, default=_json_default, option=_JSON_OPTIONS | orjson.OPT_NON_STR_KEYS
        )


class BadLogTime(ValueError):
    """A log time that an MCAP message record cannot hold (channel id, the time)."""
