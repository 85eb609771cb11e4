"""The observer's packed arrays: the rows of its state, the offsets of the estimate
it writes each cycle, the layout of the road-state Kalman filter's gain table, the state's
physical bounds."""

from __future__ import annotations

import math

import numpy as np

from service.estimation.preview import N_PREVIEW, PV_LAG
from service.estimation.stiffness import N_TABLE_ROWS, SID_SIZE
from service.vehicle.model import N_DOF
from service.vehicle.params import N_GROUPS, N_WHEELS

Q_BOUNDS = np.array([1.0] * N_WHEELS + [1.0, math.pi / 2])
"""|q̂| or a held |q| beyond these (8,) [m, m, rad] is no vehicle: the observer
diverged (or was fed an impossible measurement)."""

# The road-state Kalman filter: its linear state [q (8), q̇ (8), u_r (6), u̇_r (6), d (2)] (d: the
# unknown accelerations of heave and roll), with the wheelbase preview four offsets b
# more, and the rows of its gain table (kf_cycle's g).
_KF_U, _KF_S, _KF_D = 2 * N_DOF, 2 * N_DOF + N_WHEELS, 2 * N_DOF + 2 * N_WHEELS
N_KF = _KF_D + 2
N_KF_PV = N_KF + N_PREVIEW
"""States of the preview design: the 30 of the filter and the offsets b (4,) [m]."""
KF_COLS = N_DOF + N_PREVIEW
"""Columns of the gain table: the eight measured coordinates, then the four previewed
roads (:mod:`service.estimation.preview`)."""
KF_KNP = N_KF_PV
KF_KLAG = KF_KNP + N_KF
KF_EPS = KF_KLAG + 2 * PV_LAG
KF_RHO, KF_WC = KF_EPS + 1, KF_EPS + 2
"""Rows of one design in the gain table: K with the preview (rows 0..33, 12 columns),
K without it (:data:`KF_KNP`, 30 rows, 8 columns), the steer road smoother's lag rows
(:data:`KF_KLAG`, 2·PV_LAG rows, 8 columns), the layer half-widths ε (8,) [m, m, rad],
the outer sign amplitudes ρ (8,) (same units) and, in its first entry, the road slope's
corner frequency ω_c [rad/s]."""
KF_BLOCK = KF_WC + 1
"""Rows of one design in the gain table."""
N_GRID = N_DOF
"""Designs per gain table (road input Gd(n0)·V log-spaced over its range)."""
KF_S2, KF_ADAPT, KF_X = N_GRID * KF_BLOCK, N_GRID * KF_BLOCK + 1, N_GRID * KF_BLOCK + 2
"""Rows of the gain table after the designs: the innovation variance of the steer
levels per design (N_GRID,) [m²]; adapt_s, converge_s [s] and the preview switch (1/0)
in its first three entries; each wheel's distance behind the steer axle x_m (6,) [m]."""
N_START = 50
"""Cycles of the start-up gains (the Kalman filter's own transient from an uncertain
start, :func:`start_gains`), at most converge_s."""
KF_W = N_GRID * KF_BLOCK + 3
"""Row of the onboard weighing (:func:`weighing_table`, :func:`onboard_table`): per
wheel the sprung part of the roll-centre transfer coefficient Ms_j·h_rc/T_j [kg]
(columns 0..5), the sprung mass change per metre of the axle group's mean level,
−2·ks_j/g [kg/m] (columns 6..11); the sprung mass Ms_j [kg] in KF_W + 1 (columns
0..5) and, in its column 6, 1/weigh_s [1/s] (0: no weighing)."""
ID_W, ID_KS = 0, 2
"""Rows of the identification table (:func:`identification_table`, the onboard
weighing and the spring identification, in both estimators' gain tables): the
weighing (two rows, as at :data:`KF_W`), the spring identification (N_TABLE_ROWS)."""
N_ID = ID_KS + N_TABLE_ROWS
"""Rows of the identification table."""
KF_KS = KF_W + ID_KS
"""Rows of the spring rate's identification
(:func:`service.estimation.stiffness.stiffness_table`)."""
SMO_ID = 6
"""First row of the identification table in the SMO's gain table (after its six gain
rows h1, eps1, tau1, h2, eps2, tau2)."""
N_SMO_ROWS = SMO_ID + N_ID
"""Rows of the SMO's gain table (12 columns, the gains in the first 8)."""
KF_START = KF_KS + N_TABLE_ROWS
"""First row of the start-up gains: N_START blocks of N_KF rows (8 columns)."""
N_KF_ROWS = KF_START + N_START * N_KF
# Rows of the packed observer state and slices of the packed outputs.
X1, X2, S1, V2, YP, UR, WM, SID = range(8)
N_ST = SID + -(-SID_SIZE // N_DOF)
"""Rows of the packed observer state (the last ones only the Kalman filter's: WM
the slow mean level of each axle group, entries 0..2 [m], and in entry 3 whether it
has started; from SID on the spring rate's identifier, :mod:`service.estimation.stiffness`)."""
OUT_QD, OUT_QDD, OUT_FN, OUT_U, OUT_LTR, OUT_Q = 0, 8, 16, 22, 28, 31
"""Offsets of the packed estimate (N_OUT,) of a cycle: q̂̇, q̂̈ (8 each), F̂n, û (6 each),
the LTR per axle group (3), q (8, the measurement in force)."""
N_OUT = OUT_Q + N_DOF
S_QD, S_QDD = slice(OUT_QD, OUT_QD + N_DOF), slice(OUT_QDD, OUT_QDD + N_DOF)
S_FN, S_U = slice(OUT_FN, OUT_FN + N_WHEELS), slice(OUT_U, OUT_U + N_WHEELS)
S_LTR, S_Q = slice(OUT_LTR, OUT_LTR + N_GROUPS), slice(OUT_Q, OUT_Q + N_DOF)
