"""The vehicle parameter set: loading and validating the TOML file.

The default is the 40 t tractor-semitrailer shipped as ``service/vehicle.toml``
(MODEL.md §6). Every key is checked on load; a bad file raises
:class:`~service.errors.ConfigError` with one line naming the file and the key.

Units are SI throughout: kg, m, N/m, N·s/m, N·m/rad, m/s².
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

from service.errors import ConfigError

N_GROUPS = 3
"""Axle groups of the model: steer, drive, semitrailer."""
N_WHEELS = 6
"""Lumped wheels, two per axle group (left first), MODEL.md §1."""
DEFAULT_VEHICLE = "vehicle.toml"


@dataclass(frozen=True)
class Axle:
    """One axle group, lumped per side.

    load_kg: static axle-group load, sprung share + unsprung [kg];
    mu_kg: unsprung mass of the group [kg]; track_m: track width T [m];
    kt: tyre stiffness per side [N/m]; ks: suspension stiffness per side [N/m];
    cs: suspension damping per side [N·s/m]; karb: anti-roll stiffness [N·m/rad];
    x_m: distance behind the steer axle [m] (road delay).
    """

    name: str
    load_kg: float
    mu_kg: float
    track_m: float
    kt: float
    ks: float
    cs: float
    karb: float
    x_m: float

    @property
    def sprung_kg(self) -> float:
        """Sprung-mass share carried by this group, Ms_j [kg]."""
        return self.load_kg - self.mu_kg


@dataclass(frozen=True)
class PlantExtras:
    """Plant-only refinements, per axle group (the observer does not know them).

    ct: tyre damping per side [N·s/m]; progressive_q_m: the spring's tangent rate is
    ks·(1 + (q/q_p)²) [m]; bump_gap_m / rebound_gap_m: free travel in compression /
    extension before the stops [m]; stop_k: stop stiffness per side [N/m];
    rebound_ratio: damper rebound/bound rate ratio, mean rate kept equal to cs [-].
    """

    ct: tuple[float, ...]
    progressive_q_m: tuple[float, ...]
    bump_gap_m: tuple[float, ...]
    rebound_gap_m: tuple[float, ...]
    stop_k: tuple[float, ...]
    rebound_ratio: float


@dataclass(frozen=True)
class Vehicle:
    """The parameter set in force (MODEL.md §6 keys).

    g: gravity [m/s²]; Ix: sprung roll inertia [kg·m²]; h_cg: sprung CoG height [m];
    h_rc: roll-axis height [m]; r_w: wheel radius [m]; sections: the raw tables of
    the file that other modules validate themselves (observer, warning).
    """

    name: str
    g: float
    Ix: float
    h_cg: float
    h_rc: float
    r_w: float
    axles: tuple[Axle, ...]
    plant: PlantExtras
    source: str
    sections: dict[str, dict[str, Any]]

    @property
    def Ms(self) -> float:
        """Total sprung mass [kg]."""
        return sum(a.sprung_kg for a in self.axles)

    @property
    def h_r(self) -> float:
        """Sprung CoG height above the roll axis [m]."""
        return self.h_cg - self.h_rc

    @property
    def total_mass_kg(self) -> float:
        """Gross combination mass [kg]."""
        return sum(a.load_kg for a in self.axles)


POSITIVE = "positive"
"""Rule of :func:`config_number`: > 0."""
NONNEG = "non-negative"
"""Rule of :func:`config_number`: >= 0."""
_AXLE_KEYS: dict[str, str] = {
    "load_kg": POSITIVE,
    "mu_kg": POSITIVE,
    "track_m": POSITIVE,
    "kt": POSITIVE,
    "ks": POSITIVE,
    "cs": NONNEG,
    "karb": NONNEG,
    "x_m": NONNEG,
}
_TOP_KEYS: dict[str, str] = {
    "g": POSITIVE,
    "Ix": POSITIVE,
    "h_cg": POSITIVE,
    "h_rc": NONNEG,
    "r_w": POSITIVE,
}
_PLANT_KEYS: dict[str, str] = {
    "ct": NONNEG,
    "progressive_q_m": POSITIVE,
    "bump_gap_m": POSITIVE,
    "rebound_gap_m": POSITIVE,
    "stop_k": NONNEG,
}
_FREE_SECTIONS = ("observer", "warning", "ukf")
"""Tables owned by other modules; kept raw here and validated where used."""


def config_number(where: str, value: Any, rule: str | None = POSITIVE) -> float:
    """``value`` of a configuration file as a finite float, or a ConfigError that
    reads "<where> must be …, got <value>".

    where: what the value is, as the message names it (``"my.toml: key 'ukf.alpha'"``);
    rule: :data:`POSITIVE` (> 0), :data:`NONNEG` (≥ 0) or None (any finite number).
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
    return x


def _number(src: str, key: str, value: Any, rule: str) -> float:
    return config_number(f"{src}: key '{key}'", value, rule)


def _check_keys(src: str, where: str, table: dict[str, Any], allowed: set[str]) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{src}: unknown key '{where}{key}'")
    for key in sorted(allowed - set(table)):
        raise ConfigError(f"{src}: missing key '{where}{key}'")


def _triple(src: str, key: str, value: Any, rule: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != N_GROUPS:
        raise ConfigError(f"{src}: key '{key}' must be a list of {N_GROUPS} numbers")
    return tuple(_number(src, f"{key}[{k}]", v, rule) for k, v in enumerate(value))


def vehicle_from_dict(data: dict[str, Any], src: str = "<dict>") -> Vehicle:
    """Validate a parsed parameter table and build the :class:`Vehicle`.

    Raises ConfigError naming ``src`` and the first bad key.
    """
    top_allowed = {"name", "axles", "plant", *_TOP_KEYS, *_FREE_SECTIONS}
    for key in data:
        if key not in top_allowed:
            raise ConfigError(f"{src}: unknown key '{key}'")
    for key in ("name", "axles", "plant", *_TOP_KEYS):
        if key not in data:
            raise ConfigError(f"{src}: missing key '{key}'")
    if not isinstance(data["name"], str):
        raise ConfigError(f"{src}: key 'name' must be a string")
    top = {k: _number(src, k, data[k], rule) for k, rule in _TOP_KEYS.items()}
    if top["h_cg"] <= top["h_rc"]:
        raise ConfigError(f"{src}: key 'h_cg' must exceed 'h_rc' (CoG above the roll axis)")

    raw_axles = data["axles"]
    if not isinstance(raw_axles, list) or len(raw_axles) != N_GROUPS:
        raise ConfigError(f"{src}: key 'axles' must hold {N_GROUPS} [[axles]] tables")
    axles = []
    for k, table in enumerate(raw_axles):
        where = f"axles[{k}]."
        if not isinstance(table, dict):
            raise ConfigError(f"{src}: key 'axles[{k}]' must be a table")
        _check_keys(src, where, table, {"name", *_AXLE_KEYS})
        if not isinstance(table["name"], str):
            raise ConfigError(f"{src}: key '{where}name' must be a string")
        vals = {
            key: _number(src, where + key, table[key], rule) for key, rule in _AXLE_KEYS.items()
        }
        if vals["mu_kg"] >= vals["load_kg"]:
            raise ConfigError(f"{src}: key '{where}mu_kg' must be below '{where}load_kg'")
        axles.append(Axle(name=table["name"], **vals))

    plant_raw = data["plant"]
    if not isinstance(plant_raw, dict):
        raise ConfigError(f"{src}: key 'plant' must be a table")
    _check_keys(src, "plant.", plant_raw, {"rebound_ratio", *_PLANT_KEYS})
    plant = PlantExtras(
        **{k: _triple(src, f"plant.{k}", plant_raw[k], rule) for k, rule in _PLANT_KEYS.items()},
        rebound_ratio=_number(src, "plant.rebound_ratio", plant_raw["rebound_ratio"], POSITIVE),
    )
    sections = {}
    for name in _FREE_SECTIONS:
        if name in data:
            if not isinstance(data[name], dict):
                raise ConfigError(f"{src}: key '{name}' must be a table")
            sections[name] = data[name]
    return Vehicle(
        name=data["name"], axles=tuple(axles), plant=plant, source=src, sections=sections, **top
    )


def load_vehicle(path: str | Path | None = None) -> Vehicle:
    """Load and validate a vehicle TOML file (default: the packaged 40 t vehicle)."""
    if path is None:
        ref = resources.files("service") / DEFAULT_VEHICLE
        src, text = str(ref), ref.read_text(encoding="utf-8")
    else:
        src = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{src}: cannot read vehicle file ({exc.strerror})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: not valid TOML ({exc})") from exc
    return vehicle_from_dict(data, src)


def vehicle_to_dict(v: Vehicle) -> dict[str, Any]:
    """The parameter set with the keys of MODEL.md §6 / CLI.md ``params --json``."""
    return {
        "name": v.name,
        "axles": [{f.name: getattr(a, f.name) for f in fields(a)} for a in v.axles],
        "g": v.g,
        "Ix": v.Ix,
        "h_cg": v.h_cg,
        "h_rc": v.h_rc,
        "r_w": v.r_w,
        "plant": {f.name: getattr(v.plant, f.name) for f in fields(v.plant)},
        "source": v.source,
    }
