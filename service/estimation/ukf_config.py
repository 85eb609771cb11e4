"""The ``[ukf]`` table of the vehicle file: the UKF baseline's settings.

Apart from :mod:`service.estimation.ukf` so that checking a vehicle file (``service.vehicle.params``
validates every table on load) does not load filterpy, and through it most of
scipy (tens of MB of the onboard service's memory), where the UKF is not run.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from service.config import NONNEG, Bounds, Rule, check_fields, field_defaults, table_to_dataclass
from service.errors import ConfigError
from service.vehicle.params import Vehicle


@dataclass(frozen=True)
class UkfConfig:
    """The ``[ukf]`` table of the vehicle file (every key optional; SI units as the
    key names say).

    level/heave/roll_noise: R, σ of the white measurement noise [m, m, rad];
    wheel/heave/roll_accel_noise: Q, σ_a of the white acceleration noise on q1..q6, z
    [m/s²] and θ [rad/s²]; road_gd0_m3: design road Gd(n0) of the random walk of u
    [m³]; min_speed_m_s / fallback_speed_m_s: speed floor and the speed used while it
    is unknown [m/s]; p0_*: initial standard deviations of q1..q6 and z [m], θ [rad],
    q̇ [m/s], θ̇ [rad/s], u [m]; alpha, beta, kappa: Van der Merwe's scaled sigma
    points [-], alpha in (0, 1]; substeps: RK4 sub-steps per cycle [-];
    valid_fn_sigma: convergence threshold on the posterior σ of F̂n_i / Fc_i [-].

    The R defaults are the white-noise figures of the simulator's default sensors
    (``sim.sensors.SensorSpec``): the baseline is tuned to the sensors the eval
    scenarios simulate; a bus with other sensors needs its own ``[ukf]`` figures
    (tests/test_ukf.py runs it on other figures too).
    """

    level_noise_m: float = 0.2e-3
    heave_noise_m: float = 0.5e-3
    roll_noise_rad: float = math.radians(0.02)
    wheel_accel_noise_m_s2: float = 3.0
    heave_accel_noise_m_s2: float = 0.3
    roll_accel_noise_rad_s2: float = 0.1
    road_gd0_m3: float = 128e-6
    min_speed_m_s: float = 5.0
    fallback_speed_m_s: float = 25.0
    p0_q_m: float = 0.02
    p0_roll_rad: float = 0.02
    p0_qd_m_s: float = 0.2
    p0_roll_rate_rad_s: float = 0.1
    p0_u_m: float = 0.03
    alpha: float = 0.5
    beta: float = 2.0
    kappa: float = 0.0
    substeps: int = 2
    valid_fn_sigma: float = 0.25

    def __post_init__(self) -> None:
        check_fields(self, "ukf.", _UKF_RULES)
        if self.min_speed_m_s > self.fallback_speed_m_s:
            raise ConfigError("key 'ukf.min_speed_m_s' must not exceed 'ukf.fallback_speed_m_s'")


_UKF_RULES: dict[str, Rule] = {
    "kappa": NONNEG,
    "alpha": Bounds(0.0, 1.0, lo_open=True),
    "substeps": Bounds(1, 1000),
}
"""Rules of the ``[ukf]`` keys (:func:`service.vehicle.params.check_fields`); every other
number must be > 0."""

UKF_DEFAULTS: dict[str, float] = field_defaults(UkfConfig)
"""The ``[ukf]`` keys and their defaults (:class:`UkfConfig`)."""


def ukf_config(vehicle: Vehicle) -> dict[str, float]:
    """The ``[ukf]`` table of the vehicle file checked and merged over the defaults.

    Raises ConfigError naming the file and the key (unknown key, not a number,
    not finite, out of range).
    """
    cfg = table_to_dataclass(UkfConfig, vehicle.sections.get("ukf", {}), "ukf.", vehicle.source)
    return asdict(cfg)
