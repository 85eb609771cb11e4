"""Vehicles for the tests: a vehicle with keys of its ``[observer]`` table changed."""

from __future__ import annotations

from dataclasses import replace

from service.vehicle.params import Vehicle


def with_observer(vehicle: Vehicle, **keys: object) -> Vehicle:
    """``vehicle`` with these ``[observer]`` keys set (the others kept)."""
    return replace(
        vehicle, sections={**vehicle.sections, "observer": {**vehicle.sections["observer"], **keys}}
    )
