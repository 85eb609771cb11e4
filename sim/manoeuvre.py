"""Manoeuvres: a speed profile and a lateral-acceleration profile.

The lateral excitation is given as a **lateral acceleration profile** a_y(t)
(MODEL.md §9 allows either that or a steer input to a single-track model). The
commanded profile passes through a first-order lag (τ = 0.3 s by default, the
steer-to-a_y response of a loaded articulated truck, ISO 14793 step-steer
tests give 0.2–0.5 s), so steps and reversals have the rise times of a real
vehicle. The steer-wheel angle and yaw rate that the VDC2 frame reports are
derived from the steady single-track relations, r = a_y/v and
δ_sw = i_s·(L·r/v + K_us·a_y), with the understeer gradient K_us.

Profiles are sampled on a 100 Hz grid and interpolated linearly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal

G = 9.81
GRID_HZ = 100.0
LAG_TAU_S = 0.3
STEER_RATIO = 20.0  # steering-wheel to road-wheel ratio i_s [-]
WHEELBASE_M = 3.8  # tractor wheelbase L [m]
UNDERSTEER_RAD_PER_MS2 = 0.004  # K_us [rad/(m/s²)], a loaded tractor (~2.3 deg/g)


def kmh(v: float) -> float:
    """km/h → m/s."""
    return v / 3.6


@dataclass(frozen=True)
class Manoeuvre:
    """A sampled manoeuvre: t [s], speed [m/s], ay [m/s²] (after the lag), distance [m]."""

    t: np.ndarray
    speed: np.ndarray
    ay: np.ndarray
    distance: np.ndarray

    @property
    def duration_s(self) -> float:
        """Length of the profile [s]."""
        return float(self.t[-1])

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(speed [m/s], ay [m/s²], distance [m]) at times t, held after the end."""
        return (
            np.interp(t, self.t, self.speed),
            np.interp(t, self.t, self.ay),
            np.interp(t, self.t, self.distance),
        )

    def steer_and_yaw(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Steering-wheel angle [rad] and yaw rate [rad/s] implied at times t."""
        v, ay, _ = self.at(t)
        v = np.maximum(v, 0.5)
        r = ay / v
        return STEER_RATIO * (WHEELBASE_M * r / v + UNDERSTEER_RAD_PER_MS2 * ay), r


def from_commands(speed: np.ndarray, ay_cmd: np.ndarray, *, tau_s: float = LAG_TAU_S) -> Manoeuvre:
    """Build a manoeuvre from commanded speed and a_y on the 100 Hz grid."""
    n = len(speed)
    t = np.arange(n) / GRID_HZ
    a = math.exp(-1.0 / (GRID_HZ * tau_s)) if tau_s > 0 else 0.0
    # exact discretisation of τ·ẏ + y = x for a zero-order-hold input
    ay = scipy.signal.lfilter([1.0 - a], [1.0, -a], np.asarray(ay_cmd, float))
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) / GRID_HZ)])
    return Manoeuvre(t, np.asarray(speed, float), ay, dist)


def _grid(duration_s: float) -> np.ndarray:
    return np.arange(round(duration_s * GRID_HZ) + 1) / GRID_HZ


def _constant(t: np.ndarray, speed_kmh: float) -> np.ndarray:
    """A constant speed [km/h] on the grid t, in m/s."""
    return np.full(len(t), kmh(speed_kmh))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def straight(duration_s: float, speed_kmh: float) -> Manoeuvre:
    """Constant speed, no lateral acceleration."""
    t = _grid(duration_s)
    return from_commands(_constant(t, speed_kmh), np.zeros(len(t)))


def steady_turn(
    duration_s: float, speed_kmh: float, ay_g: float, *, ramp_s: float = 3.0, start_s: float = 2.0
) -> Manoeuvre:
    """ISO 14792-style steady circle: a_y eased in over ramp_s, then held [g]."""
    t = _grid(duration_s)
    ay = ay_g * G * _smoothstep((t - start_s) / ramp_s)
    return from_commands(_constant(t, speed_kmh), ay)


def swept_turn(
    duration_s: float,
    speed_kmh: float,
    ay_low_g: float,
    ay_high_g: float,
    *,
    period_s: float = 100.0,
    ramp_s: float = 3.0,
    start_s: float = 2.0,
) -> Manoeuvre:
    """A long steady turn whose a_y sweeps slowly between ay_low_g and ay_high_g [g]:
    eased in to ay_low_g over ramp_s, then ay_low + (ay_high - ay_low)·(1 - cos)/2 with
    the given period (a curve tightening and opening; quasi-static, the roll mode is
    1.7 Hz)."""
    t = _grid(duration_s)
    swing = 0.5 * (1.0 - np.cos(2 * math.pi * np.maximum(t - start_s - ramp_s, 0.0) / period_s))
    ay = G * _smoothstep((t - start_s) / ramp_s) * (ay_low_g + (ay_high_g - ay_low_g) * swing)
    return from_commands(_constant(t, speed_kmh), ay)


def ramp_turn(
    duration_s: float, speed_kmh: float, rate_g_per_s: float, *, start_s: float = 2.0
) -> Manoeuvre:
    """a_y rising slowly and linearly (quasi-static) until the vehicle lifts off and rolls."""
    t = _grid(duration_s)
    ay = rate_g_per_s * G * np.maximum(t - start_s, 0.0)
    return from_commands(_constant(t, speed_kmh), ay)


def j_turn(
    duration_s: float, speed_kmh: float, ay_g: float, *, start_s: float = 2.0, rise_s: float = 0.4
) -> Manoeuvre:
    """Step steer (ISO 14793): a_y command rises to ay_g [g] in rise_s and is held."""
    t = _grid(duration_s)
    ay = ay_g * G * _smoothstep((t - start_s) / rise_s)
    return from_commands(_constant(t, speed_kmh), ay)


def _sine_pulses(t: np.ndarray, start_s: float, period_s: float, amps: list[float]) -> np.ndarray:
    """Consecutive full-sine periods of the given amplitudes starting at start_s."""
    ay = np.zeros_like(t)
    for k, amp in enumerate(amps):
        t0 = start_s + k * period_s
        m = (t >= t0) & (t < t0 + period_s)
        ay[m] = amp * np.sin(2 * math.pi * (t[m] - t0) / period_s)
    return ay


def lane_change(
    duration_s: float, speed_kmh: float, ay_g: float, *, period_s: float = 4.0, start_s: float = 3.0
) -> Manoeuvre:
    """Single lane change (ISO 14791 single sine): one full a_y sine period [g]."""
    t = _grid(duration_s)
    return from_commands(_constant(t, speed_kmh), _sine_pulses(t, start_s, period_s, [ay_g * G]))


def double_lane_change(
    duration_s: float,
    speed_kmh: float,
    ay_g: float,
    *,
    period_s: float = 3.0,
    gap_s: float = 1.5,
    start_s: float = 3.0,
) -> Manoeuvre:
    """Double lane change (ISO 3888-like path): a sine period, a straight gap, a reversed one."""
    t = _grid(duration_s)
    ay = _sine_pulses(t, start_s, period_s, [ay_g * G])
    ay -= _sine_pulses(t, start_s + period_s + gap_s, period_s, [ay_g * G])
    return from_commands(_constant(t, speed_kmh), ay)


def fishhook(
    duration_s: float,
    speed_kmh: float,
    ay1_g: float,
    ay2_g: float,
    *,
    start_s: float = 2.0,
    first_s: float = 1.5,
    reverse_s: float = 0.8,
) -> Manoeuvre:
    """NHTSA-style fishhook: steer one way (ay1_g), then quickly the other way and hold (ay2_g)."""
    t = _grid(duration_s)
    up = _smoothstep((t - start_s) / 0.4)
    over = _smoothstep((t - start_s - first_s) / reverse_s)
    ay = G * (ay1_g * up * (1 - over) - ay2_g * over)
    return from_commands(_constant(t, speed_kmh), ay)


def normal_mix(duration_s: float, seed: int) -> Manoeuvre:
    """Ordinary driving: speed changes between 50 and 85 km/h, gentle curves
    (|a_y| ≤ 0.12 g), lane changes (≤ 0.08 g) and straights, chosen at random."""
    rng = np.random.default_rng(seed)
    t = _grid(duration_s)
    n = len(t)
    speed = np.empty(n)
    ay = np.zeros(n)
    k = 0
    v = kmh(70.0)
    while k < n:
        seg = int(rng.uniform(15.0, 90.0) * GRID_HZ)
        end = min(n, k + seg)
        v_next = kmh(rng.uniform(50.0, 85.0))
        x = _smoothstep(np.linspace(0.0, 1.0, end - k) * 3.0)
        speed[k:end] = v + (v_next - v) * x
        kind = rng.choice(["straight", "curve", "lane"], p=[0.4, 0.4, 0.2])
        tt = t[k:end] - t[k]
        length = tt[-1] if len(tt) else 0.0
        if kind == "curve" and length > 10:
            amp = rng.uniform(0.03, 0.12) * G * rng.choice([-1.0, 1.0])
            ay[k:end] = amp * _smoothstep(tt / 4.0) * _smoothstep((length - tt) / 4.0)
        elif kind == "lane" and length > 10:
            amp = rng.uniform(0.03, 0.08) * G * rng.choice([-1.0, 1.0])
            period = rng.uniform(4.0, 7.0)
            ay[k:end] = _sine_pulses(tt, 2.0, period, [amp])
        v = v_next
        k = end
    return from_commands(speed, ay)
