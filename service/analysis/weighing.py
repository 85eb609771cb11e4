"""Onboard weighing: static axle loads from the mean wheel loads, and overload flags.

The static load of an axle group is the mean of its two wheel loads' sum over the
valid cycles of a drive, divided by g [kg]; the gross mass is their sum. Dynamic
load transfer (turns, braking, the road) averages out over a drive; what stays
is what the suspension carries at rest, plus the observer's bias.

The vehicle model lumps the axles into three groups (service/vehicle/params.py,
vehicle.toml): the steer axle, the drive axle and the semitrailer's tri-axle
group, so the figures are per group — the 5 axles of the combination are 3
figures here, and an overloaded single axle inside the tridem is not seen.

Default limits: Council Directive 96/53/EC, Annex I (maximum authorised weights
in international traffic; consolidated text, legislation.gov.uk/eudr/1996/53/annexes,
and the ITF/OECD weights-and-dimensions tables), for a 2-axle tractor with a
3-axle semitrailer:

* point 3.1, single non-driving axle: 10 t (the steer axle);
* point 3.4, driving axle of motor vehicles: 11.5 t;
* point 3.3, tri-axles of trailers and semi-trailers: 21 t for an axle spacing
  d ≤ 1.3 m, 24 t for 1.3 m < d ≤ 1.4 m — 24 t taken here (common 1.31–1.36 m
  tridems);
* point 2.2.2 (a), articulated vehicle of five or six axles, two-axle motor
  vehicle with a three-axle semi-trailer: 40 t.

Other limits: ``analyze --weight-limits STEER,DRIVE,TRAILER,GROSS`` [kg] (the
vehicle file has no table for them: service/vehicle/params.py owns its keys).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from service.config import POSITIVE, config_number
from service.errors import ConfigError

GROUP_NAMES = ("steer", "drive", "trailer")


@dataclass(frozen=True)
class WeightLimits:
    """Overload limits [kg]: per axle group and gross (defaults: 96/53/EC, module docstring)."""

    steer_kg: float = 10_000.0
    drive_kg: float = 11_500.0
    trailer_kg: float = 24_000.0
    gross_kg: float = 40_000.0
    tolerance: float = 0.02
    """A load is flagged only above limit × (1 + tolerance) [-]: the onboard estimate's
    uncertainty (the payload-offset drive weighs 3 t extra to ±0.45 t, and the nominal
    40.0 t vehicle reads 40.0–40.4 t), so a vehicle at its limit is not flagged."""

    @classmethod
    def parse(cls, text: str) -> WeightLimits:
        """Limits from ``"STEER,DRIVE,TRAILER,GROSS"`` [kg] (``analyze --weight-limits``).

        Raises :class:`ConfigError` unless four positive numbers are given.
        """
        parts = text.split(",")
        if len(parts) != 4:
            raise ConfigError(f"weight limits must be STEER,DRIVE,TRAILER,GROSS kg, got {text!r}")
        try:
            numbers = [float(p) for p in parts]
        except ValueError:
            raise ConfigError(f"weight limits must be numbers [kg], got {text!r}") from None
        names = [f.name for f in fields(cls) if f.name != "tolerance"]
        return cls(
            *(
                config_number(f"weight limit {n}", x, POSITIVE)
                for n, x in zip(names, numbers, strict=True)
            )
        )

    @property
    def axles_kg(self) -> tuple[float, float, float]:
        """The per-group limits, steer, drive, trailer [kg]."""
        return (self.steer_kg, self.drive_kg, self.trailer_kg)


@dataclass(frozen=True)
class Weighing:
    """axle_kg: static axle-group loads (3,) [kg]; gross_kg [kg]; overload: the names of
    the groups (and ``"gross"``) above their limits by more than the tolerance; cycles:
    valid cycles averaged [-]."""

    axle_kg: tuple[float, float, float]
    gross_kg: float
    overload: list[str]
    cycles: int


def weigh(wheel_load_mean_n: np.ndarray, cycles: int, g: float, limits: WeightLimits) -> Weighing:
    """Axle-group and gross loads from the mean wheel loads (6,) [N] over ``cycles`` valid
    cycles, and the overload flags; NaN (and no flag) when no cycle was valid."""
    pairs = np.asarray(wheel_load_mean_n, dtype=np.float64).reshape(3, 2).sum(axis=1) / g
    axle = (float(pairs[0]), float(pairs[1]), float(pairs[2]))
    gross = float(pairs.sum())
    margin = 1.0 + limits.tolerance
    over = [
        n
        for n, kg, lim in zip(GROUP_NAMES, axle, limits.axles_kg, strict=True)
        if kg > lim * margin
    ]
    if gross > limits.gross_kg * margin:
        over.append("gross")
    return Weighing(axle, gross, over, cycles)
