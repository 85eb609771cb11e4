"""The vehicle file as the commands load it: the parameter set and every table of it
that another module owns, each built once so that a bad key fails on load.

:mod:`service.vehicle.params` reads the parameter set and keeps the ``[observer]``,
``[warning]``, ``[warning.ttr]``, ``[ukf]`` and ``[smoother]`` tables raw; their
owners build their configurations from them. This module sits above those owners
(they import :mod:`service.vehicle.params`, never the other way round).
"""

from __future__ import annotations

from pathlib import Path

from service.analysis.smoother import smoother_config
from service.estimation.observer.gains import ObserverGains
from service.estimation.ttr import TtrConfig
from service.estimation.ukf_config import ukf_config
from service.estimation.warning import WarningConfig
from service.vehicle.params import Vehicle, load_vehicle


def validate_sections(v: Vehicle) -> None:
    """Build every configuration the file's tables hold, so that a bad ``[observer]``,
    ``[warning]``, ``[warning.ttr]``, ``[ukf]`` or ``[smoother]`` key fails on load
    (``rollover params`` included), not only when an estimator is built.

    Raises the owner's ConfigError naming the file and the key.
    """
    ObserverGains.from_table(v.sections.get("observer", {}), v.source)
    WarningConfig.from_vehicle(v)
    TtrConfig.from_vehicle(v)
    ukf_config(v)
    if "smoother" in v.sections:
        smoother_config(v)


def load_vehicle_file(path: str | Path | None = None) -> Vehicle:
    """:func:`service.vehicle.params.load_vehicle` and :func:`validate_sections`: the vehicle
    file (default: the packaged 40 t vehicle) with every table checked."""
    vehicle = load_vehicle(path)
    validate_sections(vehicle)
    return vehicle
