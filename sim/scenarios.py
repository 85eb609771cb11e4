"""Named scenarios: a manoeuvre, a road, a payload and the sensors, by name.

``rollover scenarios`` lists them; ``sim`` and ``eval`` run them. A scenario is
built for a seed and a duration into a :class:`ScenarioRun`, which gives the
plant its inputs (:meth:`ScenarioRun.inputs`): the road under each wheel, with
the rear axle groups seeing the front profile delayed by their distance behind
the steer axle (wheelbase / speed), and the lateral acceleration.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources

import numpy as np

from service.errors import ScenarioError
from service.estimation.estimator import NOMINAL_CYCLE_S
from service.vehicle.params import Vehicle
from sim import manoeuvre as mv
from sim.plant import DriveInputs, InputSource
from sim.road import (
    CompositeRoad,
    Crossfall,
    FlatRoad,
    MeasuredRoad,
    Pothole,
    Road,
    iso8608_road,
)

FADE_IN_S = 1.0
"""The road is eased in over the first second, so that a run starts at rest."""
ENVELOPE_M = 0.25
"""Contact-patch length [m] over which the road input is averaged: a truck tyre
envelops short obstacles (basic enveloping model, Zegelaar 1998), so a point
follower would exaggerate sharp edges such as pothole rims."""
ROAD_DX_M = 0.05
"""Spacing of the road as the wheels see it [m]."""
START_MARGIN_M = 1.0
"""Road before the rearmost axle at t = 0 [m]."""
PAYLOAD_SHARE = (0.0, 0.25, 0.75)
"""How a semitrailer payload change splits over steer, drive (kingpin) and trailer axles."""
MEASURED_PROFILE = "measured_profile.csv"
MIN_DURATION_S = NOMINAL_CYCLE_S
"""The shortest run [s]: one sensor cycle (10 ms), else no measurement at all."""
MAX_DURATION_S = 4 * 3600.0
"""The longest run [s]. The simulator builds the road (5 cm spacing) and the
manoeuvre (100 Hz) of the whole run before it starts, about 0.3 GB an hour at
90 km/h; a longer drive is refused (run several) rather than streamed."""


@dataclass
class ScenarioRun:
    """One built scenario: what the plant and the sensors need."""

    name: str
    seed: int
    duration_s: float
    manoeuvre: mv.Manoeuvre
    road: Road
    payload_kg: float = 0.0

    def actual_vehicle(self, nominal: Vehicle) -> Vehicle:
        """The plant's true vehicle: the nominal one with the payload change added."""
        if self.payload_kg == 0.0:
            return nominal
        axles = tuple(
            dataclasses.replace(a, load_kg=a.load_kg + share * self.payload_kg)
            for a, share in zip(nominal.axles, PAYLOAD_SHARE, strict=True)
        )
        return dataclasses.replace(nominal, axles=axles)

    def inputs(self, vehicle: Vehicle) -> InputSource:
        """Map a time grid [s] to plant inputs: road under each wheel, a_y, speed."""
        lead = max(a.x_m for a in vehicle.axles)
        offsets = np.array([lead - a.x_m for a in vehicle.axles])
        x_grid, h_grid, dh_grid = self._enveloped_road(float(self.manoeuvre.distance[-1]) + lead)

        def source(t: np.ndarray) -> DriveInputs:
            speed, ay, dist = self.manoeuvre.at(t)
            n = len(t)
            u = np.empty((n, 6))
            ud = np.empty((n, 6))
            s = np.clip(t / FADE_IN_S, 0.0, 1.0)
            fade, dfade = s * s * (3 - 2 * s), np.where(s < 1, 6 * s * (1 - s) / FADE_IN_S, 0.0)
            for j, off in enumerate(offsets):
                x = dist + off
                for side in (0, 1):
                    h = np.interp(x, x_grid, h_grid[side])
                    u[:, 2 * j + side] = fade * h
                    ud[:, 2 * j + side] = (
                        fade * speed * np.interp(x, x_grid, dh_grid[side]) + dfade * h
                    )
            return DriveInputs(u, ud, ay, speed)

        return source

    def _enveloped_road(self, length_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The road on a 5 cm grid from the rearmost axle's start, averaged over the
        contact patch: (x [m] relative to that start, h (2, n) [m], dh/dx (2, n))."""
        x0 = (self.road.x_start if np.isfinite(self.road.x_start) else 0.0) + START_MARGIN_M
        half = round(ENVELOPE_M / 2 / ROAD_DX_M)
        x = np.arange(-half, round(length_m / ROAD_DX_M) + half + 2) * ROAD_DX_M
        h = self.road.elevation(x0 + x)
        kernel = np.ones(2 * half + 1) / (2 * half + 1)
        h = np.stack([np.convolve(h[k], kernel, mode="same") for k in (0, 1)])
        dh = np.gradient(h, ROAD_DX_M, axis=1)
        return x[half:-half], h[:, half:-half], dh[:, half:-half]


@dataclass(frozen=True)
class Scenario:
    """A named scenario: description, default duration [s], builder (seed, duration)."""

    name: str
    description: str
    duration_s: float
    build_fn: Callable[[int, float], tuple[mv.Manoeuvre, Road]]
    payload_kg: float = 0.0
    rolls_over: bool = False
    family: str = ""

    def build(self, seed: int = 0, duration_s: float | None = None) -> ScenarioRun:
        """The scenario for this seed and duration (default: its own) [s]."""
        duration = self.duration_s if duration_s is None else float(duration_s)
        if not MIN_DURATION_S <= duration <= MAX_DURATION_S:
            raise ScenarioError(
                f"scenario {self.name}: duration must be {MIN_DURATION_S:g} .. "
                f"{MAX_DURATION_S:g} s (one sensor cycle .. 4 h, the road and the manoeuvre "
                f"are built whole), got {duration_s!r}"
            )
        manoeuvre, road = self.build_fn(seed, duration)
        return ScenarioRun(self.name, seed, duration, manoeuvre, road, self.payload_kg)


def _length(m: mv.Manoeuvre) -> float:
    """Road length a manoeuvre needs, with room for the axle offsets [m]."""
    return float(m.distance[-1]) + 50.0 + START_MARGIN_M


Builder = Callable[[int, float], tuple[mv.Manoeuvre, Road]]


def on_iso_road(
    road_class: str, manoeuvre: Callable[[float], mv.Manoeuvre], *events: Road
) -> Builder:
    """A builder: the manoeuvre (of the duration [s]) on a seeded ISO 8608 road of
    ``road_class``, long enough for it, with discrete ``events`` added."""

    def build(seed: int, duration_s: float) -> tuple[mv.Manoeuvre, Road]:
        m = manoeuvre(duration_s)
        road = iso8608_road(road_class, _length(m), seed)
        return m, CompositeRoad([road, *events]) if events else road

    return build


def _measured_road(seed: int, d: float) -> tuple[mv.Manoeuvre, Road]:
    del seed  # the measured profile is fixed
    path = resources.files("sim") / "data" / MEASURED_PROFILE
    with resources.as_file(path) as p:
        road = MeasuredRoad.from_csv(p, beyond="wrap")
    return mv.straight(d, 70.0), road


def _normal_mix(seed: int, d: float) -> tuple[mv.Manoeuvre, Road]:
    m = mv.normal_mix(d, seed)
    return m, iso8608_road("B", _length(m), seed)


def _flat_straight(seed: int, d: float) -> tuple[mv.Manoeuvre, Road]:
    del seed
    return mv.straight(d, 60.0), FlatRoad()


STEER_TRACK_M = 2.05
"""Track over which the crossfall angle is laid [m] (the steer axle's)."""

HARD_BUT_SAFE = "hard-but-safe"
"""The family of long hard turns that stay clear of a lift-off (true band |LTR| below
about 0.8): a warning there is a nuisance."""
HARD_TURN_S = 300.0
"""Length of the hard-but-safe turns [s]."""
HARD_TURNS = (("B", 0.18, 0.22), ("C", 0.18, 0.20))
"""(road class, a_y low, a_y high [g]) of each hard-but-safe turn at 70 km/h. Class C
only to 0.20 g: at 0.21-0.22 g its filtered true |LTR| reaches 0.78-0.82 over five
minutes (seeds 1-5), at 0.20 g 0.72-0.77; class B to 0.22 g stays at 0.63-0.66. On
class C the raw true LTR touches 1 for a cycle on the worst bumps (a wheel unloaded,
not a lift-off of the vehicle)."""


def _swept(lo: float, hi: float) -> Callable[[float], mv.Manoeuvre]:
    return lambda d: mv.swept_turn(d, 70.0, lo, hi)


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        Scenario(
            "straight-iso-c",
            "80 km/h straight on an ISO 8608 class C road",
            60.0,
            on_iso_road("C", lambda d: mv.straight(d, 80.0)),
        ),
        Scenario(
            "steady-turn",
            "ISO 14792 steady circle at 60 km/h, 0.2 g, class A road",
            40.0,
            on_iso_road("A", lambda d: mv.steady_turn(d, 60.0, 0.2)),
        ),
        Scenario(
            "ramp-turn",
            "a_y rising 0.015 g/s at 60 km/h until lift-off and rollover",
            45.0,
            on_iso_road("A", lambda d: mv.ramp_turn(d, 60.0, 0.015)),
            rolls_over=True,
        ),
        Scenario(
            "j-turn",
            "step steer to 0.55 g at 70 km/h (above the SRT): rolls over",
            15.0,
            on_iso_road("A", lambda d: mv.j_turn(d, 70.0, 0.55)),
            rolls_over=True,
        ),
        Scenario(
            "lane-change",
            "single lane change, 0.12 g sine over 4 s at 80 km/h, class B",
            20.0,
            on_iso_road("B", lambda d: mv.lane_change(d, 80.0, 0.12)),
        ),
        Scenario(
            "double-lane-change",
            "double lane change, 0.3 g, 3 s periods, 70 km/h, class B",
            20.0,
            on_iso_road("B", lambda d: mv.double_lane_change(d, 70.0, 0.3)),
        ),
        Scenario(
            "fishhook",
            "fishhook: 0.3 g one way, then 0.55 g the other, 65 km/h: rolls over",
            15.0,
            on_iso_road("A", lambda d: mv.fishhook(d, 65.0, 0.3, 0.55)),
            rolls_over=True,
        ),
        Scenario(
            "crossfall",
            "60 km/h straight onto a 4 % crossfall (right track drops)",
            30.0,
            on_iso_road(
                "A",
                lambda d: mv.straight(d, 60.0),
                Crossfall.from_angle(100.0, 30.0, 0.04, STEER_TRACK_M, side="right"),
            ),
        ),
        Scenario(
            "pothole",
            "60 km/h, class B road, 25 mm x 0.5 m pothole under the left wheels",
            20.0,
            on_iso_road(
                "B",
                lambda d: mv.straight(d, 60.0),
                Pothole(120.0, length=0.5, depth=0.025, side="left"),
            ),
        ),
        Scenario(
            "measured-road",
            "70 km/h over the shipped APL-format profile (sim/data)",
            90.0,
            _measured_road,
        ),
        Scenario(
            "normal-mix",
            "an hour of ordinary driving: 50-85 km/h, curves <= 0.12 g, "
            "lane changes, class B road; must never warn",
            3600.0,
            _normal_mix,
        ),
        Scenario(
            "payload-offset",
            "60 km/h straight on a flat road with 3 t more payload than "
            "the parameter file (level offsets)",
            20.0,
            _flat_straight,
            payload_kg=3000.0,
        ),
        *(
            Scenario(
                f"steady-turn-hard-{c.lower()}",
                f"five minutes at 70 km/h in a turn sweeping {lo:.2f}-{hi:.2f} g (100 s "
                f"period), class {c} road: hard but safe, must not warn",
                HARD_TURN_S,
                on_iso_road(c, _swept(lo, hi)),
                family=HARD_BUT_SAFE,
            )
            for c, lo, hi in HARD_TURNS
        ),
    ]
}


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name``; ScenarioError listing the known ones otherwise."""
    try:
        return SCENARIOS[name]
    except KeyError:
        known = ", ".join(SCENARIOS)
        raise ScenarioError(f"unknown scenario '{name}' (known: {known})") from None
