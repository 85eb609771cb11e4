"""Argument types shared by the subcommands: bad values exit 2 with one line."""

from __future__ import annotations

import argparse
import math

from service.config import Bounds
from service.estimation.inputs import INPUT_MESSAGES

SPEEDUP = Bounds(0.1, 100.0)
"""The range of ``--speedup`` [-] (sensor seconds per wall second). The service waits
for a frame at most 50 ms of sensor time per turn of its loop, which is 0.5 s of wall
time at 0.1: the longest a SIGTERM or the end of ``--duration`` waits (at 1e-9 it
was 1.6 years, so neither was seen). At 100 a 10 ms sensor cycle is 100 µs of wall
time and that wait 0.5 ms: the loop still sleeps between frames (above, it spins; at
1e300 the scaled wall clock overflows to inf), and the frames' timebase (wall clock ×
speedup, about 2e11 s) keeps a resolution of 30 µs, under 1 % of a cycle. The slowest
use is the HIL guest's 0.1; whether a machine keeps up at a high speedup is what the
summaries' ``cycle_overruns`` and ``late_frames`` tell."""


def integer(text: str, what: str, minimum: int) -> int:
    """``text`` as an integer >= ``minimum``, else an argparse error naming ``what``."""
    try:
        value = int(text)
    except ValueError:
        value = minimum - 1
    if value < minimum:
        raise argparse.ArgumentTypeError(f"{what} must be an integer >= {minimum}, got {text!r}")
    return value


def seed(text: str) -> int:
    """A random seed: an integer >= 0."""
    return integer(text, "seed", 0)


def workers(text: str) -> int:
    """A number of worker processes: an integer >= 1."""
    return integer(text, "workers", 1)


def bitrate(text: str) -> int:
    """A bit rate [bit/s]: an integer >= 1."""
    return integer(text, "bitrate [bit/s]", 1)


def positive(text: str, what: str, unit: str) -> float:
    """``text`` as a finite number > 0, else an argparse error naming ``what`` [unit]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{what} must be a number [{unit}], got {text!r}"
        ) from None
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"{what} must be finite and > 0 [{unit}], got {text!r}")
    return value


def seconds(text: str) -> float:
    """A duration [s]: finite and > 0."""
    return positive(text, "duration", "s")


def rates(text: str) -> list[float]:
    """Comma-separated sensor rates [Hz], each finite and > 0."""
    return [positive(part, "a rate", "Hz") for part in text.split(",")]


def speedup(text: str) -> float:
    """A speed-up: sensor (or simulated) seconds per wall second [-], in :data:`SPEEDUP`."""
    value = positive(text, "speedup", "-")
    if value not in SPEEDUP:
        raise argparse.ArgumentTypeError(f"speedup must be in {SPEEDUP} [-], got {text!r}")
    return value


def megabytes(text: str) -> float:
    """A size [MB]: finite and > 0."""
    return positive(text, "size", "MB")


def source_address(text: str) -> int:
    """A J1939 source address 0..253 (decimal or 0x..)."""
    try:
        value = int(text, 0)
    except ValueError:
        value = -1
    if not 0 <= value <= 253:
        raise argparse.ArgumentTypeError(f"source address must be 0..253, got {text!r}")
    return value


def input_addresses(text: str) -> dict[str, int]:
    """``MSG=SA[,MSG=SA...]``: the source address each named input is accepted from."""
    out: dict[str, int] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, sa = item.partition("=")
        if not sep or name.strip() not in INPUT_MESSAGES:
            raise argparse.ArgumentTypeError(
                f"input address must be MSG=SA with MSG one of {', '.join(INPUT_MESSAGES)}, "
                f"got {item!r}"
            )
        out[name.strip()] = source_address(sa.strip())
    return out


def add_input_address(p: argparse.ArgumentParser, help_text: str) -> None:
    """``--input-address MSG=SA[,MSG=SA...]`` (:func:`input_addresses`), for ``run`` and
    ``analyze``."""
    p.add_argument(
        "--input-address",
        type=input_addresses,
        default={},
        metavar="MSG=SA[,MSG=SA...]",
        help=help_text,
    )
