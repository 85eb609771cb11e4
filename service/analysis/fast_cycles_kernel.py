"""The numba kernel of :mod:`service.analysis.fast_cycles`: frames in, closed cycles out.

A compiled twin of ``Replay._inputs`` → :func:`service.cycle.replay` →
:class:`~service.cycle.CycleAssembler` → :class:`~service.can.parser.FrameParser`
→ :func:`service.cycle.measurement`, rule for rule, over flat arrays. Its tables
(message layouts, E2E, the E2E_SM window, which messages make a cycle) are filled
by :mod:`service.analysis.fast_cycles` from the codec and the live parser, never
written here; the rules themselves (the order of the checks, the state machines)
follow the Python code line by line, and ``tests/test_fast_cycles.py`` proves the
two equal. The helpers are inlined into :func:`run_block` (``inline="always"``), and
the deadline is tested before :func:`expire` is entered: passing a dozen arrays, even
to an inlined function, costs more than a frame's checks (the arrays' reference counts).

Array layouts (column indices are the constants below): ``msg_i`` (m, MI_N) int64
message tables; ``seq`` (m, 15) the E2E counter-step table
(:func:`service.can.e2e.sequence_table`); ``timeout`` (m,) [s]; ``sig_i`` (s, SI_N)
int64 and ``sig_f`` (s, 2) float64: the output signals (q1..q6, z, θ, a_y, speed);
``window`` (WIN_N,) the E2E_SM configuration; ``scal`` (SC_N,) float64 settings.
State: ``g_f`` (GF_N,) float64, ``g_i`` (GI_N,) int64, ``m_f`` (m, MF_N) float64,
``m_i`` (m, MS_N) int64, ``held`` (s,) the latest good value of each output signal
[DBC unit]. Output rows: ``out_f`` (t [s], a_y [m/s²], speed [m/s], dt [s], opened
[s]), ``out_q`` (q [m, m, rad]), ``out_b`` (inputs_fresh), ``out_fresh``, ``out_by``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.can.e2e import COUNTER_MASK, COUNTER_MODULO
from service.can.j1939 import ID_MASK, PDU2_MIN_PF, PGN_MASK
from service.can.parser import (
    TG_AGREED,
    TG_CANDIDATE,
    TG_LATEST,
    TG_N,
    TIME_FAR,
    TIME_OK,
    TIME_STEP_BACK,
    corroborated,
    time_gate,
)
from service.can.plausibility import implausible, reanchored
from service.cycle import estimator_step

MI_PGN, MI_LENGTH, MI_E2E, MI_CRC_START, MI_MEMBER, MI_NEED, MI_SA = range(7)
MI_N = 7
"""msg_i columns. MI_CRC_START: the E2E CRC register after the data ID; MI_MEMBER: the
message's bit in a cycle, -1 not a cycle message; MI_NEED: 1 when the estimator needs
it (``Measurement.fresh``); MI_SA: the expected source address (-1: any)."""
SI_MSG, SI_START, SI_MASK, SI_LO, SI_HI, SI_SIGN = range(6)
SI_N = 6
"""sig_i columns: message row, start bit, mask, valid raw range, sign bit (0 unsigned)."""
SF_SCALE, SF_OFFSET, SF_STEP, SF_PERIOD = range(4)
SF_N = 4
"""sig_f columns: scale, offset, the plausibility limit [DBC unit per cycle] (inf: none),
the message's cycle time [s] (:func:`service.can.plausibility.implausible`)."""
W_SIZE, W_FULL, W_OK_INIT, W_ERR_INIT = range(4)
W_OK_VALID, W_ERR_VALID, W_OK_INVALID, W_ERR_INVALID = range(4, 8)
WIN_N = 8
"""window: :class:`~service.can.e2e.E2EWindowConfig` and the window's bit mask."""
SC_DEADLINE, SC_CYCLE, SC_CHECK_PERIOD, SC_KMH_PER_MS = range(4)
SC_N = 4
"""scal: deadline, sensor cycle, timeout check period [s]; km/h per m/s."""
GF_LATEST, GF_CANDIDATE, GF_AGREED = TG_LATEST, TG_CANDIDATE, TG_AGREED
GF_NEXT_CHECK, GF_OPENED, GF_CLOCK = range(TG_N, TG_N + 3)
GF_N = TG_N + 3
"""g_f: the parser's time gate (:func:`~service.can.parser.time_gate`, its first TG_N
entries: latest frame time, far candidate, agreeing frames), next timeout check, open
cycle's opening time, the estimator's time (:func:`service.cycle.estimator_step`) [s]
(NaN: none)."""
GI_HEARD, GI_ALL, GI_UNKNOWN, GI_BACKWARDS, GI_MANAGEMENT, GI_SKIPPED, GI_STEPS = range(7)
GI_COMPLETE = 7
GI_MERGED = 10
"""g_i: bits of the cycle messages heard in the open cycle, all their bits, counters
(GI_STEPS: confirmed steps of the frame time); from GI_COMPLETE on, the cycles closed
each way (index + closed_by); cycles merged (``CycleAssembler.merged``)."""
GI_N = 11
MF_GOOD_S, MF_RX_S = range(2)
MF_N = 2
"""m_f: time of the last good frame (NaN: none yet), of the last authentic E2E frame [s]."""
MS_VALID, MS_TIMED_OUT, MS_STATE, MS_ERRORS, MS_SEEN, MS_COUNTER = range(6)
MS_GOOD, MS_DLC, MS_CRC, MS_SEQUENCE, MS_TIMESTAMP, MS_TIMEOUTS = range(6, 12)
MS_INVALIDATED, MS_REVALIDATED, MS_IMPLAUSIBLE, MS_OTHER_SENDER = range(12, 16)
MS_IMPLAUSIBLE_RUN = 16
MS_N = 17
"""m_i: valid, timed out; the E2E_SM (state, failure bits, frames seen); the last
authentic E2E counter (-1: none); the counters of
:class:`~service.can.parser.MessageHealth`; how often the window made the message
invalid and valid (again); implausible frames; frames of its PGN from another source
address; implausible frames in a row."""
CLOSED_COMPLETE, CLOSED_NEXT, CLOSED_DEADLINE = range(3)
"""``CycleArrays.closed_by`` codes."""
OF_T, OF_AY, OF_SPEED, OF_DT, OF_OPENED = range(5)
OF_N = 5
Q_N = 8
INPUTS_N = 5
SLOT_AY, SLOT_SPEED = Q_N, Q_N + 1
"""Output signal rows after q1..q6, z, θ: the IMU's a_y, then the vehicle speed."""
NODATA, INIT, VALID, INVALID = range(4)
"""E2EState, as int."""
INITIAL = 2
"""P01Status.INITIAL, the last accepted status."""


@njit(cache=True, inline="always")
def pgn_of(can_id: int) -> int:
    """:func:`service.can.j1939.pgn_of`: priority, source address (and PDU1 destination)
    masked."""
    pgn = (can_id >> 8) & PGN_MASK
    if ((pgn >> 8) & 0xFF) < PDU2_MIN_PF:
        pgn &= 0x3FF00
    return pgn


@njit(cache=True, inline="always")
def _member(value: int, values: np.ndarray) -> bool:
    """``value in values`` without allocating."""
    found = False
    for j in range(values.size):
        found = found or values[j] == value
    return found


@njit(cache=True, inline="always")
def _bits(x: int) -> int:
    n = 0
    while x:
        x &= x - 1
        n += 1
    return n


@njit(cache=True, inline="always")
def _advance(m_i: np.ndarray, i: int, window: np.ndarray) -> bool:
    """:meth:`E2EStateMachine._advance` of message ``i``; returns whether it is valid."""
    if m_i[i, MS_SEEN] < window[W_SIZE]:
        m_i[i, MS_SEEN] += 1
    errors = _bits(m_i[i, MS_ERRORS])
    oks = m_i[i, MS_SEEN] - errors
    state = m_i[i, MS_STATE]
    if state == NODATA:
        state = INIT
    if state == INIT:
        if errors > window[W_ERR_INIT]:
            state = INVALID
        elif oks >= window[W_OK_INIT]:
            state = VALID
    elif state == VALID:
        if errors > window[W_ERR_VALID] or oks < window[W_OK_VALID]:
            state = INVALID
    elif errors <= window[W_ERR_INVALID] and oks >= window[W_OK_INVALID]:
        state = VALID
    m_i[i, MS_STATE] = state
    return state == VALID


@njit(cache=True, inline="always")
def _fail(m_i: np.ndarray, i: int, window: np.ndarray) -> None:
    """A rejected frame of message ``i``: :meth:`E2EStateMachine.error`, then the
    parser's ``_fail`` (valid → invalid)."""
    m_i[i, MS_ERRORS] = ((m_i[i, MS_ERRORS] << 1) | 1) & window[W_FULL]
    if not _advance(m_i, i, window) and m_i[i, MS_VALID]:
        m_i[i, MS_VALID] = 0
        m_i[i, MS_INVALIDATED] += 1


@njit(cache=True, inline="always")
def _ok(m_i: np.ndarray, i: int, window: np.ndarray) -> None:
    """An accepted frame of message ``i``: :meth:`E2EStateMachine.ok`, then the
    parser's "valid again"."""
    m_i[i, MS_ERRORS] = (m_i[i, MS_ERRORS] << 1) & window[W_FULL]
    if m_i[i, MS_STATE] == VALID:
        if m_i[i, MS_SEEN] < window[W_SIZE]:
            m_i[i, MS_SEEN] += 1
        valid = True
    else:
        valid = _advance(m_i, i, window)
    if valid and not m_i[i, MS_VALID]:
        m_i[i, MS_VALID] = 1
        m_i[i, MS_REVALIDATED] += 1


@njit(cache=True, inline="always")
def _check_timeouts(
    now: float,
    g_f: np.ndarray,
    m_f: np.ndarray,
    m_i: np.ndarray,
    timeout: np.ndarray,
    scal: np.ndarray,
) -> None:
    """:meth:`FrameParser.check_timeouts` at ``now`` [s] (finite)."""
    g_f[GF_NEXT_CHECK] = now + scal[SC_CHECK_PERIOD]
    for i in range(m_i.shape[0]):
        if m_i[i, MS_TIMED_OUT] or math.isnan(m_f[i, MF_GOOD_S]):
            continue
        if now - m_f[i, MF_GOOD_S] > timeout[i]:
            m_i[i, MS_TIMED_OUT] = 1
            m_i[i, MS_VALID] = 0
            m_i[i, MS_STATE] = NODATA
            m_i[i, MS_ERRORS] = 0
            m_i[i, MS_SEEN] = 0
            m_i[i, MS_TIMEOUTS] += 1


@njit(cache=True, inline="always")
def _resolve(can_id: int, ext: bool, msg_i: np.ndarray, m_i: np.ndarray) -> int:
    """The tracked message of an identifier (-1: none), as ``FrameParser._resolve``; an
    extended frame of a tracked PGN from another source address counts as its
    ``other_sender``."""
    if not 0 <= can_id <= ID_MASK:
        return -1
    pgn = pgn_of(can_id)
    for i in range(msg_i.shape[0]):
        if msg_i[i, MI_PGN] == pgn:
            if msg_i[i, MI_SA] >= 0 and (can_id & 0xFF) != msg_i[i, MI_SA]:
                if ext:
                    m_i[i, MS_OTHER_SENDER] += 1
                return -1
            return i
    return -1


@njit(cache=True, inline="always")
def _value(raw: int, s: int, sig_i: np.ndarray, sig_f: np.ndarray) -> float:
    """Output signal ``s`` of a payload ``raw`` [DBC unit] (NaN: out of its range)."""
    sign = sig_i[s, SI_SIGN]
    r = (((raw >> sig_i[s, SI_START]) & sig_i[s, SI_MASK]) ^ sign) - sign
    if sig_i[s, SI_LO] <= r <= sig_i[s, SI_HI]:
        return r * sig_f[s, SF_SCALE] + sig_f[s, SF_OFFSET]
    return np.nan


@njit(cache=True, inline="always")
def _decode(
    i: int,
    row: np.ndarray,
    length: int,
    since: float,
    reanchor: bool,
    sig_i: np.ndarray,
    sig_f: np.ndarray,
    held: np.ndarray,
) -> bool:
    """The output signals of message ``i`` from its payload ``row`` into ``held``, unless
    one moved implausibly far in ``since`` [s] and ``reanchor`` is False (then False,
    ``held`` untouched)."""
    raw = np.int64(0)
    for b in range(length):
        raw |= np.int64(row[b]) << (8 * b)
    for s in range(sig_i.shape[0]):
        if (
            not reanchor
            and sig_i[s, SI_MSG] == i
            and implausible(
                _value(raw, s, sig_i, sig_f),
                held[s],
                since,
                sig_f[s, SF_STEP],
                sig_f[s, SF_PERIOD],
            )
        ):
            return False
    for s in range(sig_i.shape[0]):
        if sig_i[s, SI_MSG] == i:
            held[s] = _value(raw, s, sig_i, sig_f)
    return True


@njit(cache=True, inline="always")
def _update(
    t: float,
    i: int,
    extended: bool,
    dlc: int,
    row: np.ndarray,
    msg_i: np.ndarray,
    seq: np.ndarray,
    timeout: np.ndarray,
    sig_i: np.ndarray,
    sig_f: np.ndarray,
    window: np.ndarray,
    crc_table: np.ndarray,
    scal: np.ndarray,
    g_f: np.ndarray,
    g_i: np.ndarray,
    m_f: np.ndarray,
    m_i: np.ndarray,
    held: np.ndarray,
) -> None:
    """:meth:`FrameParser.update` of one frame of message ``i`` (-1: untracked) at t [s]."""
    finite = t - t == 0.0
    if finite:
        now = corroborated(g_f[:TG_N], t)
        if now >= g_f[GF_NEXT_CHECK] and time_gate(g_f[:TG_N], t, False) != TIME_FAR:
            _check_timeouts(now, g_f, m_f, m_i, timeout, scal)
    if i < 0 or not extended:
        g_i[GI_UNKNOWN] += 1
        return
    if not finite:
        m_i[i, MS_TIMESTAMP] += 1
        _fail(m_i, i, window)
        return
    latest = g_f[GF_LATEST]
    verdict = time_gate(g_f[:TG_N], t, True)
    if verdict == TIME_FAR:
        m_i[i, MS_TIMESTAMP] += 1
        _fail(m_i, i, window)
        return
    if verdict == TIME_OK and t < latest:
        g_i[GI_BACKWARDS] += 1
    elif verdict != TIME_OK:
        g_i[GI_STEPS] += 1
        if verdict == TIME_STEP_BACK:  # FrameParser.rebase
            g_f[GF_NEXT_CHECK] = min(g_f[GF_NEXT_CHECK], t)
            for r in range(m_f.shape[0]):
                if not math.isnan(m_f[r, MF_GOOD_S]):
                    m_f[r, MF_GOOD_S] = min(m_f[r, MF_GOOD_S], t)
                m_f[r, MF_RX_S] = min(m_f[r, MF_RX_S], t)
    length = msg_i[i, MI_LENGTH]
    if dlc != length:
        m_i[i, MS_DLC] += 1
        _fail(m_i, i, window)
        return
    if msg_i[i, MI_E2E]:
        crc = msg_i[i, MI_CRC_START]
        for b in range(1, length):
            crc = crc_table[crc ^ row[b]]
        if crc != row[0]:
            m_i[i, MS_CRC] += 1
            _fail(m_i, i, window)
            return
        counter = row[1] & COUNTER_MASK
        if counter >= COUNTER_MODULO:
            m_i[i, MS_SEQUENCE] += 1
            _fail(m_i, i, window)
            return
        previous = m_i[i, MS_COUNTER]
        gap = t - m_f[i, MF_RX_S]
        m_i[i, MS_COUNTER] = counter
        m_f[i, MF_RX_S] = t
        sequenced = previous >= 0 and not gap > timeout[i]  # else INITIAL: accepted
        if sequenced and seq[i, (counter - previous) % COUNTER_MODULO] > INITIAL:
            m_i[i, MS_SEQUENCE] += 1
            _fail(m_i, i, window)
            return
    reanchor = reanchored(m_i[i, MS_IMPLAUSIBLE_RUN])
    if not _decode(i, row, length, t - m_f[i, MF_GOOD_S], reanchor, sig_i, sig_f, held):
        m_i[i, MS_IMPLAUSIBLE] += 1
        m_i[i, MS_IMPLAUSIBLE_RUN] += 1
        _fail(m_i, i, window)
        return
    m_i[i, MS_IMPLAUSIBLE_RUN] = 0
    m_f[i, MF_GOOD_S] = t
    m_i[i, MS_GOOD] += 1
    m_i[i, MS_TIMED_OUT] = 0
    _ok(m_i, i, window)


@njit(cache=True, inline="always")
def _close(
    opened: float,
    t: float,
    closed_by: int,
    k: int,
    msg_i: np.ndarray,
    timeout: np.ndarray,
    factor: np.ndarray,
    inputs: np.ndarray,
    scal: np.ndarray,
    g_f: np.ndarray,
    g_i: np.ndarray,
    m_f: np.ndarray,
    m_i: np.ndarray,
    held: np.ndarray,
    out_f: np.ndarray,
    out_q: np.ndarray,
    out_b: np.ndarray,
    out_fresh: np.ndarray,
    out_by: np.ndarray,
) -> int:
    """``CycleAssembler._close`` and :func:`service.cycle.measurement` at t [s] into
    output row ``k``; returns k + 1 (k: merged, no row). The opening time is no
    later than t (``CycleAssembler._close``)."""
    opened = min(opened, t)
    dt, clock = estimator_step(opened, g_f[GF_CLOCK], scal[SC_CYCLE])
    g_f[GF_CLOCK] = clock
    g_f[GF_OPENED] = np.nan
    g_i[GI_HEARD] = 0
    g_i[GI_COMPLETE + closed_by] += 1
    if dt == 0.0:
        g_i[GI_MERGED] += 1
        return k
    _check_timeouts(t, g_f, m_f, m_i, timeout, scal)
    for j in range(Q_N):
        out_q[k, j] = held[j] * factor[j]
    fresh = True
    for i in range(msg_i.shape[0]):
        if msg_i[i, MI_NEED] and not m_i[i, MS_VALID]:
            fresh = False
    for j in range(INPUTS_N):
        out_b[k, j] = inputs[j] >= 0 and m_i[inputs[j], MS_VALID] != 0
    out_f[k, OF_T] = t
    out_f[k, OF_AY] = held[SLOT_AY]
    out_f[k, OF_SPEED] = held[SLOT_SPEED] / scal[SC_KMH_PER_MS]
    out_f[k, OF_DT] = dt
    out_f[k, OF_OPENED] = opened
    out_fresh[k] = fresh
    out_by[k] = closed_by
    return k + 1


@njit(cache=True, inline="always")
def _expired(now: float, opened: float, deadline_s: float) -> bool:
    """A cycle opened at ``opened`` [s] (NaN: none open) is past its deadline at ``now``."""
    return not math.isnan(opened) and now > opened + deadline_s


@njit(cache=True, inline="always")
def expire(
    now: float,
    k: int,
    msg_i: np.ndarray,
    timeout: np.ndarray,
    factor: np.ndarray,
    inputs: np.ndarray,
    scal: np.ndarray,
    g_f: np.ndarray,
    g_i: np.ndarray,
    m_f: np.ndarray,
    m_i: np.ndarray,
    held: np.ndarray,
    out_f: np.ndarray,
    out_q: np.ndarray,
    out_b: np.ndarray,
    out_fresh: np.ndarray,
    out_by: np.ndarray,
) -> int:
    """:meth:`CycleAssembler.expire` at ``now`` [s]; returns the next output row."""
    opened = g_f[GF_OPENED]
    if not _expired(now, opened, scal[SC_DEADLINE]):
        return k
    return _close(
        opened, opened + scal[SC_DEADLINE], CLOSED_DEADLINE, k, msg_i, timeout, factor,
        inputs, scal, g_f, g_i, m_f, m_i, held, out_f, out_q, out_b, out_fresh, out_by,
    )  # fmt: skip


@njit(cache=True)
def run_block(
    t: float,
    ids: np.ndarray,
    extended: bool,
    error: np.ndarray,
    dlc: int,
    data: np.ndarray,
    msg_i: np.ndarray,
    seq: np.ndarray,
    timeout: np.ndarray,
    sig_i: np.ndarray,
    sig_f: np.ndarray,
    factor: np.ndarray,
    inputs: np.ndarray,
    window: np.ndarray,
    crc_table: np.ndarray,
    management: np.ndarray,
    scal: np.ndarray,
    g_f: np.ndarray,
    g_i: np.ndarray,
    m_f: np.ndarray,
    m_i: np.ndarray,
    held: np.ndarray,
    out_f: np.ndarray,
    out_q: np.ndarray,
    out_b: np.ndarray,
    out_fresh: np.ndarray,
    out_by: np.ndarray,
) -> int:
    """Every frame of one block (the arrays of a ``FrameBlock``) through the chain, in
    order: error frames and J1939 management frames skipped and counted; then, for a
    frame with a finite time, ``expire`` at it; then ``CycleAssembler.feed``. Writes
    the closed cycles from output row 0 (room for two per frame); returns how many."""
    k = 0
    for f in range(t.size):
        if error[f]:
            g_i[GI_SKIPPED] += 1
            continue
        can_id = ids[f]
        ext = extended[f]
        if ext:
            pgn = pgn_of(can_id)
            if _member(pgn, management):
                g_i[GI_MANAGEMENT] += 1
                continue
        tf = t[f]
        finite = tf - tf == 0.0
        far = finite and time_gate(g_f[:TG_N], tf, False) == TIME_FAR
        now = corroborated(g_f[:TG_N], tf) if finite and not far else tf
        if finite and not far and _expired(now, g_f[GF_OPENED], scal[SC_DEADLINE]):
            k = expire(
                now, k, msg_i, timeout, factor, inputs, scal, g_f, g_i, m_f, m_i, held,
                out_f, out_q, out_b, out_fresh, out_by,
            )  # fmt: skip
        i = _resolve(can_id, ext, msg_i, m_i)
        bit = msg_i[i, MI_MEMBER] if i >= 0 and ext else -1
        row = data[f]
        if bit < 0 or not finite or far:  # not a cycle frame, or t NaN/±inf/far: parser
            _update(
                tf, i, ext, dlc[f], row, msg_i, seq, timeout, sig_i, sig_f, window,
                crc_table, scal, g_f, g_i, m_f, m_i, held,
            )  # fmt: skip
            continue
        mask = np.int64(1) << bit
        opened = g_f[GF_OPENED]
        second = not math.isnan(opened) and (g_i[GI_HEARD] & mask) != 0
        if second:  # a second frame of a message: close the open cycle first
            k = _close(
                opened, now, CLOSED_NEXT, k, msg_i, timeout, factor, inputs, scal, g_f, g_i,
                m_f, m_i, held, out_f, out_q, out_b, out_fresh, out_by,
            )  # fmt: skip
        _update(
            tf, i, ext, dlc[f], row, msg_i, seq, timeout, sig_i, sig_f, window, crc_table,
            scal, g_f, g_i, m_f, m_i, held,
        )  # fmt: skip
        if math.isnan(g_f[GF_OPENED]):
            g_f[GF_OPENED] = tf
        g_i[GI_HEARD] |= mask
        if not second and g_i[GI_HEARD] == g_i[GI_ALL]:
            k = _close(
                g_f[GF_OPENED], now, CLOSED_COMPLETE, k, msg_i, timeout, factor, inputs, scal,
                g_f, g_i, m_f, m_i, held, out_f, out_q, out_b, out_fresh, out_by,
            )  # fmt: skip
    return k
