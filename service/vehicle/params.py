"""The vehicle parameter set: loading and validating the TOML file.

The default is the 40 t tractor-semitrailer shipped as ``service/vehicle.toml``
(MODEL.md §6). Every key is checked on load; a bad file raises
:class:`~service.errors.ConfigError` with one line naming the file and the key.

Units are SI throughout: kg, m, N/m, N·s/m, N·m/rad, m/s².
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

from service.config import Bounds, Rule, config_number, load_toml, parse_toml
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
    """Plant-only refinements, per axle group: simulator physics that no estimator
    of the service knows or reads (packed by :func:`sim.plant.plant_arrays` only).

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
    h_rc: roll-axis height [m]; r_w: wheel radius [m]; plant: the simulator-only
    refinements (:class:`PlantExtras`); sections: the tables of the file that other
    modules turn into their configurations (observer, warning, ukf, smoother), raw
    here, each validated where the file is loaded for use
    (:func:`service.vehicle_file.validate_sections`).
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

    @property
    def roll_stiffness(self) -> tuple[float, ...]:
        """Kφ_j per axle group [N·m/rad]: the suspension's ks·T²/2 + Karb in series
        with the tyres' kt·T²/2."""
        out = []
        for a in self.axles:
            k_s = a.ks * a.track_m**2 / 2 + a.karb
            k_t = a.kt * a.track_m**2 / 2
            out.append(k_s * k_t / (k_s + k_t))
        return tuple(out)


# Plausibility ranges of a heavy vehicle's parameters (a lumped axle group of one to
# three axles, per side where the key says so). Wide on purpose: they reject
# typos and unit slips (kg for t, mm for m), not unusual vehicles.
_AXLE_KEYS: dict[str, Rule] = {
    "load_kg": Bounds(500.0, 60_000.0),  # an EU tri-axle group carries 24 t
    "mu_kg": Bounds(20.0, 10_000.0),
    "track_m": Bounds(1.0, 3.5),  # road vehicles are at most 2.55 m wide
    "kt": Bounds(1e5, 1e8),  # one tyre ~0.9 MN/m, three per side 2.7 MN/m
    "ks": Bounds(1e4, 1e8),  # air and leaf springs 0.2-1 MN/m
    "cs": Bounds(0.0, 1e6),
    "karb": Bounds(0.0, 1e8),
    "x_m": Bounds(0.0, 30.0),  # EU combinations are at most 18.75 m long
}
_TOP_KEYS: dict[str, Rule] = {
    "g": Bounds(9.7, 9.9),  # 9.78 at the equator, 9.83 at the poles
    "Ix": Bounds(100.0, 1e6),
    "h_cg": Bounds(0.3, 4.0),  # road vehicles are at most 4 m high
    "h_rc": Bounds(0.0, 4.0),
    "r_w": Bounds(0.2, 1.5),
}
_PLANT_KEYS: dict[str, Rule] = {
    "ct": Bounds(0.0, 1e5),
    "progressive_q_m": Bounds(0.01, 10.0),
    "bump_gap_m": Bounds(0.005, 0.5),
    "rebound_gap_m": Bounds(0.005, 0.5),
    "stop_k": Bounds(0.0, 1e9),
}
_REBOUND_RATIO = Bounds(0.2, 10.0)
_FREE_SECTIONS = ("observer", "warning", "ukf", "smoother")
"""Tables owned by other modules; kept raw on the Vehicle (:mod:`service.vehicle_file`)."""


def _number(src: str, key: str, value: Any, rule: Rule) -> float:
    return config_number(f"{src}: key '{key}'", value, rule)


def _check_keys(src: str, where: str, table: dict[str, Any], allowed: set[str]) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{src}: unknown key '{where}{key}'")
    for key in sorted(allowed - set(table)):
        raise ConfigError(f"{src}: missing key '{where}{key}'")


def _triple(src: str, key: str, value: Any, rule: Rule) -> tuple[float, ...]:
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
        rebound_ratio=_number(
            src, "plant.rebound_ratio", plant_raw["rebound_ratio"], _REBOUND_RATIO
        ),
    )
    sections = {}
    for name in _FREE_SECTIONS:
        if name in data:
            if not isinstance(data[name], dict):
                raise ConfigError(f"{src}: key '{name}' must be a table")
            sections[name] = data[name]
    v = Vehicle(
        name=data["name"], axles=tuple(axles), plant=plant, source=src, sections=sections, **top
    )
    _check_physics(v)
    return v


def _check_physics(v: Vehicle) -> None:
    """Relations between keys that make a vehicle at all (MODEL.md §1, §4).

    The wheel centre lies below the sprung CoG, and the roll stiffness exceeds the
    sprung mass's overturning rate: Σ Kφ_j > Ms·g·h_r [N·m/rad], else the body is
    statically unstable in roll (a negative roll gain, a "rollover" at rest).
    """
    src = v.source
    if v.r_w >= v.h_cg:
        raise ConfigError(f"{src}: key 'r_w' must be below 'h_cg' (wheel centre under the CoG)")
    k_roll, k_grav = sum(v.roll_stiffness), v.Ms * v.g * v.h_r
    if k_roll <= k_grav:
        raise ConfigError(
            f"{src}: keys 'axles[*].ks', 'karb', 'kt', 'track_m' give a roll stiffness of "
            f"{k_roll:.4g} N*m/rad, not above Ms*g*h_r = {k_grav:.4g} N*m/rad"
            " (statically unstable in roll: check 'h_cg' and 'load_kg')"
        )


def load_vehicle(path: str | Path | None = None) -> Vehicle:
    """Load and validate the parameter set of a vehicle TOML file (default: the
    packaged 40 t vehicle); the tables other modules own are checked by
    :func:`service.vehicle_file.load_vehicle_file`, which the commands use."""
    if path is None:
        ref = resources.files("service") / DEFAULT_VEHICLE
        return vehicle_from_dict(parse_toml(ref.read_bytes(), str(ref)), str(ref))
    return vehicle_from_dict(load_toml(path, "vehicle file"), str(path))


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
