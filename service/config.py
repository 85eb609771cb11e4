"""Reading configuration: TOML input files within bounds, and checked numbers and
tables for the dataclasses that hold each table (the vehicle file's and the tables
other modules own). Imports only the errors, so that every owner of a table can
import it.
"""

from __future__ import annotations

import math
import os
import re
import stat
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any, TypeVar

from service.errors import ConfigError

MAX_FILE_BYTES = 1 << 20
"""A TOML input (vehicle or config file) is read up to this size [bytes] (the packaged
vehicle is ~9 kB): a huge file is refused instead of read without bound."""
MAX_NESTING = 16
"""Deepest nesting of arrays and inline tables (``[``, ``{``) in a TOML input [levels]:
the vehicle file needs 2 (``[[axles]]``). tomllib parses a nesting by recursion, so a
file nested thousands deep ended in a RecursionError instead of one clear line."""

POSITIVE = "positive"
"""Rule of :func:`config_number`: > 0."""
NONNEG = "non-negative"
"""Rule of :func:`config_number`: >= 0."""


@dataclass(frozen=True)
class Bounds:
    """A plausibility range [lo, hi] of a configuration number (same unit);
    ``lo_open`` / ``hi_open`` exclude the end itself."""

    lo: float
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, x: float) -> bool:
        above = self.lo < x if self.lo_open else self.lo <= x
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def __str__(self) -> str:
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"{left}{self.lo:g}, {self.hi:g}{right}"


Rule = str | Bounds | None
"""What :func:`config_number` checks: :data:`POSITIVE`, :data:`NONNEG`, a
:class:`Bounds` range, or None (any finite number)."""


def config_number(where: str, value: Any, rule: Rule = POSITIVE) -> float:
    """``value`` of a configuration file as a finite float, or a ConfigError that
    reads "<where> must be …, got <value>".

    where: what the value is, as the message names it (``"my.toml: key 'ukf.alpha'"``);
    rule: :data:`POSITIVE` (> 0), :data:`NONNEG` (≥ 0), a :class:`Bounds` range or
    None (any finite number).
    Every table of the vehicle file is checked with it, here and where it is used.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(f"{where} must be finite, got {value!r}")
    if rule == POSITIVE and x <= 0.0:
        raise ConfigError(f"{where} must be > 0, got {value!r}")
    if rule == NONNEG and x < 0.0:
        raise ConfigError(f"{where} must be >= 0, got {value!r}")
    if isinstance(rule, Bounds) and x not in rule:
        raise ConfigError(f"{where} must be in {rule}, got {value!r}")
    return x


def check_fields(
    obj: Any, prefix: str, rules: Mapping[str, Rule], *, item_names: Sequence[str] = ()
) -> None:
    """Check every field of a configuration dataclass against its rule (the one
    validator of the ``[observer]``, ``[warning]``, ``[warning.ttr]`` and ``[ukf]``
    tables; call it from ``__post_init__``).

    The kind of a field comes from its default: a bool must be a TOML boolean, an int
    an integer, a tuple as many numbers as the default (``item_names`` name them in
    messages); each number is checked by ``rules[name]`` (default :data:`POSITIVE`,
    see :func:`config_number`). Messages read "key '<prefix><name>' must be …".
    """
    for f in fields(obj):
        value = getattr(obj, f.name)
        rule = rules.get(f.name, POSITIVE)
        where = f"key '{prefix}{f.name}'"
        default = f.default
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where} must be true or false, got {value!r}")
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{where} must be an integer, got {value!r}")
            config_number(where, value, rule)
        elif isinstance(default, tuple):
            n = len(default)
            if not isinstance(value, tuple) or len(value) != n:
                names = f" ({', '.join(item_names)})" if item_names else ""
                raise ConfigError(f"{where} must be a list of {n} numbers{names}")
            for k, x in enumerate(value):
                label = f" ({item_names[k]})" if item_names else ""
                config_number(f"key '{prefix}{f.name}[{k}]'{label}", x, rule)
        else:
            config_number(where, value, rule)


T = TypeVar("T")


def table_to_dataclass(
    cls: type[T], table: Any, prefix: str, src: str | None = None, skip: Sequence[str] = ()
) -> T:
    """A configuration dataclass from a parsed TOML table: missing keys take the
    field defaults, lists become tuples, unknown keys and bad values raise one
    ConfigError "<src>: key '<prefix><key>' …" (the class checks its own values,
    :func:`check_fields`).

    prefix: the table's dotted name with a trailing dot (``"warning.ttr."``); src:
    the file, or None where the caller adds it; skip: sub-tables owned elsewhere.
    """
    lead = f"{src}: " if src is not None else ""
    if not isinstance(table, dict):
        raise ConfigError(f"{lead}key '{prefix.rstrip('.')}' must be a table")
    known = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key in skip:
            continue
        if key not in known:
            raise ConfigError(f"{lead}unknown key '{prefix}{key}'")
        if isinstance(value, int) and not isinstance(value, bool) and _is_float(known[key]):
            value = float(value)  # `confirm_s = 0`: a float, as the compiled kernels take it
        values[key] = tuple(value) if isinstance(value, list) else value
    try:
        return cls(**values)
    except ConfigError as exc:
        if src is None:
            raise
        raise ConfigError(f"{src}: {exc}") from exc


def _is_float(f: Any) -> bool:
    """A dataclass field declared ``float`` (an integer TOML value is converted)."""
    return f.type in (float, "float")


def field_defaults(cls: type) -> dict[str, Any]:
    """Field name -> default of a dataclass (the keys of its table)."""
    return {f.name: f.default for f in fields(cls) if f.default is not MISSING}


_TOML_TOKEN = re.compile(
    r'"""(?:[^\\]|\\.)*?"""(?:"{0,2})'  # multi-line basic string (ends with up to 5 ")
    r"|'''.*?'''(?:'{0,2})"  # multi-line literal string
    r'|"(?:[^"\\\n]|\\.)*"'  # basic string (a key or a value)
    r"|'[^'\n]*'"  # literal string
    r"|#[^\n]*"  # comment
    r"|[\[\]{}]",  # what nests
    re.DOTALL,
)


def _check_nesting(text: str, src: str) -> None:
    """ConfigError when brackets and braces outside strings and comments nest deeper
    than :data:`MAX_NESTING` (names the line)."""
    depth = 0
    for token in _TOML_TOKEN.finditer(text):
        c = token.group()
        if c in "[{":
            depth += 1
            if depth > MAX_NESTING:
                line = text.count("\n", 0, token.start()) + 1
                raise ConfigError(
                    f"{src}: arrays or tables nested deeper than {MAX_NESTING} levels (line {line})"
                )
        elif c in "]}":
            depth -= 1


def read_input(path: str | Path, what: str) -> bytes:
    """The bytes of an input file the CLI reads (a vehicle or a config file): a regular
    file of at most :data:`MAX_FILE_BYTES`. A device, a FIFO or a directory is refused
    without a read (a FIFO is opened non-blocking, so no writer is waited for), a larger
    file after reading one byte more than the cap.

    what: the kind of file, as the messages name it (``"vehicle file"``). Raises
    ConfigError "<path>: …" (one line).
    """
    src = str(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read {what} ({exc.strerror})") from exc
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{src}: not a regular file, cannot be a {what}")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read {what} ({exc.strerror})") from exc
    finally:
        os.close(fd)
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{src}: larger than {MAX_FILE_BYTES} bytes, cannot be a {what}")
    return raw


def parse_toml(raw: bytes, src: str) -> dict[str, Any]:
    """A TOML document's bytes as a table: UTF-8 text, nested at most
    :data:`MAX_NESTING` deep, valid TOML; else ConfigError naming ``src`` (one line)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(
            f"{src}: not UTF-8 text (byte {exc.start}, line {line}); save it as UTF-8"
        ) from exc
    _check_nesting(text, src)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: not valid TOML ({exc})") from exc


def load_toml(path: str | Path, what: str) -> dict[str, Any]:
    """An input TOML file (:func:`read_input`, :func:`parse_toml`) as a table."""
    return parse_toml(read_input(path, what), str(path))
