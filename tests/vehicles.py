"""Vehicles for the tests: a vehicle with keys of its ``[observer]`` table changed."""

from __future__ import annotations

from dataclasses import replace

from service.vehicle.params import Vehicle


def with_observer(vehicle: Vehicle, **keys: object) -> Vehicle:
    """``vehicle`` with these ``[observer]`` keys set (the others kept)."""
    return replace(
        vehicle, sections={**vehicle.sections, "observer": {**vehicle.sections["observer"], **keys}}
    )


def noise_aware(vehicle: Vehicle, **keys: object) -> Vehicle:
    """``vehicle`` with the noise-aware form of the observer (and other keys) configured."""
    return with_observer(vehicle, form="noise-aware", **keys)
