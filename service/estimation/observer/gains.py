"""The observer's settings (``[observer]`` of the vehicle file)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, make_dataclass
from typing import Any

import numpy as np

from service.config import NONNEG, Bounds, Rule, check_fields, table_to_dataclass
from service.errors import ConfigError
from service.estimation.estimator import NOMINAL_CYCLE_S, substeps_for
from service.vehicle.params import N_WHEELS

# Rows of the gain table: wheel coordinates q1..q6, heave z, roll θ.
_KINDS = ("wheel", "heave", "roll")
ROW_KIND = np.array([0] * N_WHEELS + [1, 2])
_GAIN_RULES: dict[str, Rule] = {
    "substeps": Bounds(1, 100),
    "converge_s": NONNEG,
    "road_bw": NONNEG,
    "kf_substeps": Bounds(1, 100),
    "level_resolution_m": NONNEG,
    "outer_gain": NONNEG,
    "preview_track_m": NONNEG,
    "design_cycle_s": Bounds(1e-4, 0.1),
    "start_sigma_factor": Bounds(1.0, 1e3),
    "weigh_s": NONNEG,
    "stiffness_s": NONNEG,
}
"""Rules of the ``[observer]`` keys (:func:`service.vehicle.params.check_fields`); the gain
triples, the noise figures and ``max_gap_s`` must be > 0."""
FORM_GONE = (
    "key 'observer.form' is gone: the sliding mode observer is MODEL.md's form (estimator "
    "smo) and the former noise-aware form is its own estimator, the road-state Kalman "
    "filter: remove the key and run it with --estimator kf (eval: --estimators kf)"
)
"""The error for a vehicle file that still has ``[observer] form``."""


@dataclass(frozen=True)
class ObserverGains:
    """The settings of the two estimators on the observer's cycle
    (:mod:`service.estimation.observer.cycle`): the sliding mode observer ``smo``
    (MODEL.md §5, :func:`smo_cycle`) and the road-state Kalman filter ``kf``
    (:func:`kf_cycle`, gains from :func:`kf_design`), and what both use.

    Sliding mode observer: h1 [m/s | rad/s], eps1 [m | rad], tau1 [s]; h2 [m/s² | rad/s²],
    eps2 [m/s | rad/s], tau2 [s]; substeps per nominal 10 ms sensor cycle [-] (a
    longer cycle gets proportionally more, so a sub-step is never longer than
    10 ms / substeps); road_bw: bandwidth of the road states [rad/s] (0: no road
    model, f without tyre terms as in MODEL.md); smo_weighing: the SMO's model takes
    the onboard weighing (weigh_s) and the spring identification (stiffness_s): the
    body's mass, roll inertia and roll moment scaled by the weighed mass, the static
    spring load of the weighed payload out of the heave row, the roll-centre transfer
    weighed, the springs as identified (off: the file's, as MODEL.md).

    Road-state Kalman filter (the design of :func:`kf_design`): kf_substeps, RK4
    sub-steps of the prediction per nominal cycle [-]; level_noise_m,
    heave_noise_m [m], roll_noise_rad [rad]: white-noise σ of the measurements
    (CAN.md / sim's SensorSpec: 0.2 mm, 0.5 mm, 0.02°); level_resolution_m: the
    level signals' quantisation step [m] (DBC: 0.05 mm; adds step²/12 to the
    variance); accel_noise: σ of the unmodelled acceleration per kind [m/s²,
    m/s², rad/s²], white over one nominal cycle; road_gd0_min_m3, road_gd0_max_m3:
    the range of ISO 8608 Gd(n0) designed for [m³] (MODEL.md §7; 16e-6 and 1024e-6:
    the class A and D means) and speed_min_m_s, speed_max_m_s the range of speeds
    [m/s]: the road input is Gd(n0)·V, and :data:`N_GRID` designs span it
    log-spaced, from the smoothest road at the lowest speed to the roughest at the
    highest (a maximum below the minimum: one design); adapt_s: the time constant
    of the innovation mean square that selects among them [s]; road_cutoff_n: the
    corner of the road slope's Gauss–Markov spectrum [cycle/m] (correlation time
    1/(2π·n·V) at the range's geometric-mean speed V); layer_sigmas:
    the boundary layer's half-width per measured coordinate in σ of its
    steady-state innovation [-]; outer_gain: the sign injection outside the layer,
    in layer widths [-] (0: none, a plain Kalman correction); heave_walk [m/s²/√s],
    roll_walk [rad/s²/√s]: the random walks of the unknown heave and roll
    accelerations (a payload, a roll moment the nominal model does not know);
    preview: the wheelbase preview of the rear groups' road (:mod:`service.estimation.preview`),
    preview_track_m: the RMS difference between the road under a rear wheel and the
    steer wheel's at the same distance [m] (track offsets, twin tyres; not a
    speed-scale error), preview_offset_walk: the random walk of the offset between them [m/√s];
    design_cycle_s: the sample period the designs are made for [s] (the bus's 10 ms;
    the sensor-rate study sets its own); start_sigma_factor: the uncertainty of a
    start (or restart) from the measurement, in σ of the steady state [-]: the first
    N_START cycles, within converge_s, use the Kalman filter's own transient gains
    from it (:func:`start_gains`); weigh_s: the time constant of the onboard weighing
    that scales the roll-centre load transfer by the sprung mass the levels show [s]
    (0: the file's mass; :func:`weighing_table`); stiffness_s: the time constant of
    the onboard identification of the spring rate from the body's heave [s] (0: the
    file's rates; off without the weighing, whose mass it needs;
    :mod:`service.estimation.stiffness`).

    Both: converge_s, time after a reset before the estimate is reported valid
    [s]; max_gap_s: a cycle longer than this [s] restarts the observer from the
    measurement (> 0).
    """

    h1: tuple[float, float, float] = (1.2, 0.4, 0.2)
    eps1: tuple[float, float, float] = (0.002, 0.005, 0.0025)
    tau1: tuple[float, float, float] = (0.004, 0.002, 0.002)
    h2: tuple[float, float, float] = (180.0, 8.0, 4.0)
    eps2: tuple[float, float, float] = (1.2, 0.4, 0.2)
    tau2: tuple[float, float, float] = (0.004, 0.002, 0.002)
    substeps: int = 10
    converge_s: float = 0.5
    road_bw: float = 2.0
    max_gap_s: float = 0.25
    kf_substeps: int = 2
    level_noise_m: float = 0.2e-3
    heave_noise_m: float = 0.5e-3
    roll_noise_rad: float = 3.4907e-4
    level_resolution_m: float = 0.05e-3
    accel_noise: tuple[float, float, float] = (2.0, 0.3, 0.1)
    road_gd0_min_m3: float = 16e-6
    road_gd0_max_m3: float = 1024e-6
    speed_min_m_s: float = 8.0
    speed_max_m_s: float = 30.0
    adapt_s: float = 2.0
    road_cutoff_n: float = 3.0
    layer_sigmas: float = 4.0
    outer_gain: float = 0.25
    heave_walk: float = 0.05
    roll_walk: float = 0.02
    preview_track_m: float = 1.0e-3
    preview_offset_walk: float = 0.2e-3
    design_cycle_s: float = NOMINAL_CYCLE_S
    start_sigma_factor: float = 10.0
    weigh_s: float = 10.0
    stiffness_s: float = 30.0
    preview: bool = True
    smo_weighing: bool = False

    def __post_init__(self) -> None:
        for key in ("preview", "smo_weighing"):
            if not isinstance(getattr(self, key), bool):
                raise ConfigError(
                    f"key 'observer.{key}' must be true or false, got {getattr(self, key)!r}"
                )
        numbers = _ObserverNumbers(
            **{f.name: getattr(self, f.name) for f in fields(_ObserverNumbers)}
        )
        check_fields(numbers, "observer.", _GAIN_RULES, item_names=_KINDS)

    @classmethod
    def from_table(cls, table: dict[str, Any], src: str = "[observer]") -> ObserverGains:
        """Gains from the vehicle TOML's ``[observer]`` table (missing keys: defaults;
        the former ``form`` key: :data:`FORM_GONE`, naming ``src``)."""
        if isinstance(table, dict) and "form" in table:
            raise ConfigError(f"{src}: {FORM_GONE}")
        return table_to_dataclass(cls, table, "observer.", src)

    @property
    def level_var_m2(self) -> float:
        """Variance of a level reading: white noise and quantisation (step²/12) [m²]."""
        return self.level_noise_m**2 + self.level_resolution_m**2 / 12

    def cycle_substeps(self, kalman: bool) -> int:
        """Sub-steps per nominal cycle [-] of the road-state Kalman filter (``kalman``)
        or the sliding mode observer."""
        return self.kf_substeps if kalman else self.substeps

    def substeps_for(self, dt: float, kalman: bool = False) -> int:
        """Sub-steps for a cycle of dt [s]: :meth:`cycle_substeps` per nominal cycle, at
        least that many (so a sub-step is at most 10 ms / cycle_substeps long)."""
        return int(substeps_for(dt, self.cycle_substeps(kalman)))

    def rows(self, name: str) -> np.ndarray:
        """The gain ``name`` expanded to the eight coordinates (8,)."""
        return np.asarray(getattr(self, name), float)[ROW_KIND]


_ObserverNumbers = make_dataclass(
    "_ObserverNumbers",
    [
        (f.name, f.type, field(default=f.default))
        for f in fields(ObserverGains)
        if f.name not in ("preview", "smo_weighing")
    ],
    frozen=True,
)
"""The numeric keys of :class:`ObserverGains` (what :func:`check_fields` checks)."""
