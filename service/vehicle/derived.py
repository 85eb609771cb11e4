"""Derived figures of a parameter set: modes, roll gain, rollover threshold.

* natural frequencies from the undamped linearisation of the nominal model at
  static equilibrium (K from the model's own forces, M = M(0)), with each mode
  named by where its kinetic energy sits (sprung heave → body bounce, the wheels
  of one group moving in phase → that group's wheel hop);
* the quasi-static roll response of MODEL.md §4 (linear, no lift-off):
  θ_ss = Ms·h_r·a_y / (Σ Kφ_j − Ms·g·h_r) and LTR_j, and from it the roll gain
  [deg/g] and the static rollover threshold SRT [g] (first |LTR_j| = 1).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.linalg

from service.vehicle.model import (
    ITH,
    IZ,
    MU,
    N_DOF,
    accelerations,
    jacobian,
    mass_matrix,
    model_arrays,
)
from service.vehicle.params import N_WHEELS, Vehicle


def stiffness_matrix(v: Vehicle) -> np.ndarray:
    """Linearised stiffness K = −∂Q/∂q at static equilibrium [N/m, N, N·m/rad] (8×8).

    Q = M(0)·q̈ from the nominal model, differentiated by central differences (the
    nominal forces are linear near equilibrium, so this is exact to round-off).
    """
    m = model_arrays(v)
    mm = mass_matrix(0.0, m)
    zero6 = np.zeros(N_WHEELS)
    k = np.zeros((N_DOF, N_DOF))
    h = 1e-6
    for col in range(N_DOF):
        dq = np.zeros(N_DOF)
        dq[col] = h
        qp, _ = accelerations(dq, np.zeros(N_DOF), zero6, zero6, 0.0, m)
        qm, _ = accelerations(-dq, np.zeros(N_DOF), zero6, zero6, 0.0, m)
        k[:, col] = -mm @ (qp - qm) / (2 * h)
    return 0.5 * (k + k.T)


def modes(v: Vehicle) -> tuple[np.ndarray, np.ndarray]:
    """Undamped natural frequencies [Hz] (ascending) and mode shapes (columns of q)."""
    m = model_arrays(v)
    lam, vec = scipy.linalg.eigh(stiffness_matrix(v), mass_matrix(0.0, m))
    return np.sqrt(np.maximum(lam, 0.0)) / (2 * math.pi), vec


def _energy_shares(v: Vehicle, shape: np.ndarray) -> tuple[float, np.ndarray]:
    """Kinetic-energy share of sprung heave and of each wheel's velocity in a mode."""
    m = model_arrays(v)
    zw = jacobian(0.0, m) @ shape
    e_wheels = m.wheel[:, MU] * zw**2
    e_heave = v.Ms * shape[IZ] ** 2
    e_roll = v.Ix * shape[ITH] ** 2
    total = e_wheels.sum() + e_heave + e_roll
    return e_heave / total, zw


def bounce_and_hop(v: Vehicle) -> tuple[float, list[float]]:
    """Body bounce frequency [Hz] and in-phase wheel-hop frequency per group [Hz]."""
    freq, vec = modes(v)
    shares = [_energy_shares(v, vec[:, k]) for k in range(N_DOF)]
    bounce = float(freq[int(np.argmax([s[0] for s in shares]))])
    hop = []
    for j in range(len(v.axles)):
        best, best_score = 0.0, -1.0
        for k in range(N_DOF):
            zw = shares[k][1]
            left, right = zw[2 * j], zw[2 * j + 1]
            # in phase and dominated by this group's wheels
            score = (left + right) ** 2 / max(float(np.sum(zw**2)) * 2, 1e-300)
            if score > best_score:
                best, best_score = float(freq[k]), score
        hop.append(best)
    return bounce, hop


def roll_stiffness(v: Vehicle) -> np.ndarray:
    """Kφ_j [N·m/rad]: suspension roll stiffness (ks·T²/2 + Karb) in series with the
    tyres' (kt·T²/2), :attr:`Vehicle.roll_stiffness` as an array."""
    return np.array(v.roll_stiffness)


def quasi_static(v: Vehicle, ay: float) -> tuple[float, np.ndarray]:
    """Steady roll θ_ss [rad] and LTR_j [-] at lateral acceleration ay [m/s²] (MODEL.md §4)."""
    kphi = roll_stiffness(v)
    theta = v.Ms * v.h_r * ay / (kphi.sum() - v.Ms * v.g * v.h_r)
    ltr = []
    for j, a in enumerate(v.axles):
        geo = (a.sprung_kg * v.h_rc + a.mu_kg * v.r_w) * ay / a.track_m
        ltr.append((2 * kphi[j] * theta / a.track_m + 2 * geo) / (a.load_kg * v.g))
    return theta, np.array(ltr)


def derived_figures(v: Vehicle) -> dict[str, Any]:
    """The ``derived`` block of ``rollover params --json`` (SI units unless named)."""
    bounce, hop = bounce_and_hop(v)
    theta_1g, ltr_1g = quasi_static(v, v.g)
    srt = 1.0 / float(np.max(np.abs(ltr_1g)))  # LTR is linear in a_y
    return {
        "Ms": v.Ms,
        "total_mass_kg": v.total_mass_kg,
        "static_wheel_load_n": [a.load_kg * v.g / 2 for a in v.axles for _ in (0, 1)],
        "bounce_hz": bounce,
        "hop_hz": hop,
        "modes_hz": [float(f) for f in modes(v)[0]],
        "roll_stiffness_nm_per_rad": [float(k) for k in roll_stiffness(v)],
        "roll_gain_deg_per_g": math.degrees(theta_1g),
        "srt_g": srt,
        "srt_critical_axle": v.axles[int(np.argmax(np.abs(ltr_1g)))].name,
    }
