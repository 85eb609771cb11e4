"""Argument types shared by the subcommands: bad values exit 2 with one line."""

from __future__ import annotations

import argparse
import math


def seed(text: str) -> int:
    """A random seed: an integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"seed must be an integer >= 0, got {text!r}")
    return value


def seconds(text: str) -> float:
    """A duration [s]: finite and > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"duration must be a number of seconds, got {text!r}"
        ) from None
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"duration must be finite and > 0 s, got {text!r}")
    return value


def rates(text: str) -> list[float]:
    """Comma-separated sensor rates [Hz], each finite and > 0."""
    out = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"rates must be comma-separated numbers of Hz, got {text!r}"
            ) from None
        if not 0 < value < math.inf:
            raise argparse.ArgumentTypeError(f"a rate must be finite and > 0 Hz, got {part!r}")
        out.append(value)
    return out
