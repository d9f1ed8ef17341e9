"""The end-point loop's 10 kHz sample, compiled (numba): :class:`~mami_drake.control.micro_loop.EndpointLoop`'s
``compute`` (the interval's bookkeeping, the model's refresh through the mechanism's compiled
step, the observer, the command, the harmonics' cancellation, the stroke barrier, the payload
regression's data) and ``received``, written once more on packed arrays.

The Python methods of :class:`~mami_drake.control.micro_loop.EndpointLoop` stay the reference
(the tests compare the two at 1e-12 sample by sample): this file repeats their arithmetic term
by term, in their order, so the two differ only where NumPy calls BLAS or LAPACK (the 3 x 3
products and the small solves, which round differently from these loops: a few ulp).

Conventions as in :mod:`mami_drake.kernels.compiled`: no Python objects cross the boundary. A
loop is two packed arrays, ``LF`` (floats) and ``LI`` (integers), laid out by
:func:`pack_loop` (header slots ``L_*``); the mechanism is its own ``MF``, ``MI``. A step that
cannot be taken here (the mechanism's compiled step fails, a singular matrix) returns a non-zero
status and writes nothing the caller keeps: the caller re-runs the reference, which raises the
error with its message.
"""

from __future__ import annotations

import math

import numpy as np

from mami_drake.kernels import compiled as K
from mami_drake.kernels import gear
from mami_drake.kernels.jit import njit
from mami_drake.kernels.linalg import lu_factor, lu_solve_mat, lu_solve_vec

__all__ = ["LOOP_LAYOUT", "compensation_outputs", "loop_outputs", "loop_received", "loop_step", "pack_compensation",
           "pack_loop", "stage_actuation", "stage_compensation_outputs", "stage_loop_outputs",
           "stage_step"]

# Integer header LI[0:L_HEADER]: sizes, flags, then offsets into LI (index arrays) and LF (floats).
(L_N, L_M, L_D, L_EVERY, L_NH, L_NMACRO, L_NQ, L_ENABLED, L_FILTER, L_LOCK, L_SERVO, L_MICRO, L_VIRTUAL,
 L_I_DRIVEN, L_I_ACT, L_I_HJOINT, L_I_IQ, L_I_IV, L_I_LAY,
 L_F_SCAL, L_F_A, L_F_BU, L_F_LG, L_F_LIM, L_F_PHI0, L_F_SLO, L_F_SHI, L_F_FLO, L_F_FHI, L_F_HRATE) = range(30)
L_HEADER = L_F_HRATE + 1
# The scalars at LF[LI[L_F_SCAL]:]: h, L, alpha, beta, kp, kd, harmonic_time, f_min, 2 pi lock bw, 2 pi barrier bw,
# then the displacement form's (harmonic_displacement: 1 or 0; omega_o; gamma, the psi'' filter's coefficient).
S_H, S_LAT, S_ALPHA, S_BETA, S_KP, S_KD, S_HTIME, S_FMIN, S_WL, S_WB, S_DISP, S_WO, S_GAMMA = range(13)
NUM_SCALARS = S_GAMMA + 1

LOOP_LAYOUT = ("x", "a_ring", "u_enc_ring", "u_ref", "phi_ref", "G_ref", "W", "inertia_diag", "offset", "count",
               "u_d", "window_sum", "window_mean", "a_filter", "harmonic", "harmonic_hold", "learnt",
               "harmonic_rate", "ok", "correction", "ff", "law_seen", "phi_ring", "reg_tau", "reg_tau_ring",
               "reg_psum", "reg_pstart", "reg_tsum", "reg_P", "reg_W", "reg_windows", "reg_bad", "regression")
"""The memory's parts (EndpointLoop's layout), in the order their offsets are packed."""
(M_X, M_ARING, M_UENC, M_UREF, M_PHIREF, M_GREF, M_W, M_IDIAG, M_OFF, M_COUNT, M_UD, M_WSUM, M_WMEAN, M_AF,
 M_HARM, M_HHOLD, M_LEARNT, M_HRATE, M_OK, M_CORR, M_FF, M_LAWSEEN, M_PHIRING, M_RTAU, M_RTAURING, M_RPSUM,
 M_RPSTART, M_RTSUM, M_RP, M_RW, M_RWIN, M_RBAD, M_REG) = range(len(LOOP_LAYOUT))

STEP_FAILED = 1
"""Status: the mechanism's compiled step failed or a matrix was singular (the reference decides)."""


def pack_loop(*, n, m, D, every, harm_joint, nmacro, nq, enabled, command_filter, lock_micro, lock_servo,
              micro_joints, virtual, driven, actuator_phi, iq, iv, layout, scalars, A, Bu, Lg, limits, phi0,
              stroke_lower, stroke_upper, fade_lower, fade_upper, harm_rate) -> tuple[np.ndarray, np.ndarray]:
    """(LF, LI) of one loop (EndpointLoop packs its own settings; ``layout``: name -> slice)."""
    header = np.zeros(L_HEADER, dtype=np.int64)
    header[:L_I_DRIVEN] = [n, m, D, every, len(harm_joint), nmacro, nq, enabled, command_filter, lock_micro,
                           lock_servo, micro_joints, virtual]
    ints, floats = [], []
    ni, nf = L_HEADER, 0
    for slot, values in ((L_I_DRIVEN, driven), (L_I_ACT, actuator_phi), (L_I_HJOINT, harm_joint), (L_I_IQ, iq),
                         (L_I_IV, iv), (L_I_LAY, [layout[name].start for name in LOOP_LAYOUT])):
        a = np.asarray(values, dtype=np.int64).ravel()
        header[slot] = ni
        ints.append(a)
        ni += a.size
    for slot, values in ((L_F_SCAL, scalars), (L_F_A, A), (L_F_BU, Bu), (L_F_LG, Lg), (L_F_LIM, limits),
                         (L_F_PHI0, phi0), (L_F_SLO, stroke_lower), (L_F_SHI, stroke_upper), (L_F_FLO, fade_lower),
                         (L_F_FHI, fade_upper), (L_F_HRATE, harm_rate)):
        a = np.asarray(values, dtype=float).ravel()
        header[slot] = nf
        floats.append(a)
        nf += a.size
    assert len(scalars) == NUM_SCALARS
    return np.concatenate(floats), np.concatenate([header, *ints])


@njit(cache=True, inline="always")
def _at(LI, part):
    return LI[LI[L_I_LAY] + part]


@njit(cache=True)
def _received(LF, LI, law, mem, applied, total):
    """EndpointLoop.received: total = law + ff + correction (phi order), applied its clip."""
    n = LI[L_N]
    off_ff, off_c, lim = _at(LI, M_FF), _at(LI, M_CORR), LI[L_F_LIM]
    for i in range(n):
        t = law[i] + mem[off_ff + i] + mem[off_c + i]
        total[i] = t
        hi = LF[lim + i]
        applied[i] = min(max(t, -hi), hi)  # np.clip(t, -hi, hi)


@njit(cache=True)
def _law_phi(LI, law_actuation):
    n = LI[L_N]
    act = LI[L_I_ACT]
    law = np.empty(n)
    for i in range(n):
        law[LI[act + i]] = law_actuation[i]
    return law


@njit(cache=True)
def loop_received(LF, LI, law_actuation, mem, out):
    """The ``actuation`` port: clip(law + latched) in actuator order, into ``out``; returns whether it clips."""
    n = LI[L_N]
    law = _law_phi(LI, law_actuation)
    applied, total = np.empty(n), np.empty(n)
    _received(LF, LI, law, mem, applied, total)
    act = LI[L_I_ACT]
    clipped = False
    for i in range(n):
        out[i] = applied[LI[act + i]]
        if applied[i] != total[i]:
            clipped = True
    return clipped


@njit(cache=True)
def loop_interval_law(LI, law_actuation, law_interval, has_interval, mem):
    """EndpointLoop._interval_input in phi order: the torque before the loop over the current interval."""
    if has_interval:
        return _law_phi(LI, law_interval)
    count = int(round(mem[_at(LI, M_COUNT)]))
    if count >= 1 and (count - 1) % LI[L_EVERY] != 0:
        n = LI[L_N]
        o = _at(LI, M_LAWSEEN)
        return mem[o : o + n].copy()  # law_phi of law_seen[actuator order]: law_seen itself
    return _law_phi(LI, law_actuation)


@njit(cache=True)
def _close_interval(LF, LI, law, mem):
    n, m, D, every = LI[L_N], LI[L_M], LI[L_D], LI[L_EVERY]
    sc = LI[L_F_SCAL]
    applied, total = np.empty(n), np.empty(n)
    _received(LF, LI, law, mem, applied, total)
    off_ff = _at(LI, M_FF)
    saturated = False
    for i in range(n):
        if applied[i] != total[i]:
            saturated = True
    if LI[L_ENABLED] and LI[L_NH] > 0:
        o_hold = _at(LI, M_HHOLD)
        hold = int(round(mem[o_hold]))
        if mem[_at(LI, M_OK)] < 0.5 or saturated:
            hold = int(round(LF[sc + S_HTIME] / LF[sc + S_H]))
        elif hold > 0:
            hold -= 1
        else:
            oh, ol = _at(LI, M_HARM), _at(LI, M_LEARNT)
            for i in range(2 * m * LI[L_NH]):
                mem[oh + i] = mem[ol + i]
        mem[o_hold] = hold
    # Anti-windup: the task acceleration of what the loop added, through B = W^-1 (W of t_k-1).
    oW = _at(LI, M_W)
    W = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            W[i, j] = mem[oW + i * m + j]
    drv = LI[L_I_DRIVEN]
    added = np.empty(m)
    for i in range(m):
        k = LI[drv + i]
        added[i] = applied[k] - law[k] - mem[off_ff + k]
    LU, perm, ok = lu_factor(W)
    if not ok:
        return False
    acc = lu_solve_vec(LU, perm, added)
    oa = _at(LI, M_ARING)
    for r in range(D):
        for i in range(m):
            mem[oa + r * m + i] = mem[oa + (r + 1) * m + i]
    for i in range(m):
        mem[oa + D * m + i] = acc[i]
    o_rt, o_ws = _at(LI, M_RTAU), _at(LI, M_WSUM)
    for i in range(n):
        mem[o_rt + i] = applied[i] - mem[off_ff + i]
    j = (int(round(mem[_at(LI, M_COUNT)])) - 1) % every
    o_wm = _at(LI, M_WMEAN)
    for i in range(n):
        if j == 0:
            w = applied[i] - mem[off_ff + i]
        else:
            w = mem[o_ws + i] + applied[i] - mem[off_ff + i]
        mem[o_ws + i] = w
        if j == every - 1:
            mem[o_wm + i] = w / every
    return True


@njit(cache=True)
def model_terms(MF, MI, LI, xs):
    """(ok, u, G, I*) of the controller's model at the encoders ``xs`` (EndpointLoop's
    PoseKinematics: the mechanism's compiled step warm-started from the state's positions)."""
    n, nq = LI[L_N], LI[L_NQ]
    iq, iv = LI[L_I_IQ], LI[L_I_IV]
    phi, phidot = np.empty(n), np.empty(n)
    for i in range(n):
        phi[i] = xs[LI[iq + i]]
        phidot[i] = xs[nq + LI[iv + i]]
    hint = K.hint_from_q(MF, MI, xs[:nq].copy())
    out = K.model_step(MF, MI, phi, phidot, hint)
    return out[0] == 0, out[4], out[5], out[8]


@njit(cache=True)
def _refresh_model(LF, LI, phi, U, G, inertia, mem):
    """u_ref, phi_ref, G_ref, W and I*'s diagonal from the model's terms at the encoders."""
    n, m = LI[L_N], LI[L_M]
    drv = LI[L_I_DRIVEN]
    B = np.zeros((m, m))
    if LI[L_LOCK]:
        # The micro joints held: the plate moves with the macro joints alone (B = G_k I*_kk^-1).
        Ikk = np.empty((m, m))
        for i in range(m):
            for j in range(m):
                Ikk[i, j] = inertia[LI[drv + i], LI[drv + j]]
        LU, perm, ok = lu_factor(Ikk)
        if not ok:
            return False
        inv = lu_solve_mat(LU, perm, np.eye(m))
        for i in range(m):
            for j in range(m):
                s = 0.0
                for p in range(m):
                    s += G[i, LI[drv + p]] * inv[p, j]
                B[i, j] = s
    else:
        S = np.zeros((n, m))
        for i in range(m):
            S[LI[drv + i], i] = 1.0
        LU, perm, ok = lu_factor(inertia)
        if not ok:
            return False
        X = lu_solve_mat(LU, perm, S)
        for i in range(m):
            for j in range(m):
                s = 0.0
                for p in range(n):
                    s += G[i, p] * X[p, j]
                B[i, j] = s
    LU, perm, ok = lu_factor(B)
    if not ok:
        return False
    W = lu_solve_mat(LU, perm, np.eye(m))
    ou, op, og, ow, od = _at(LI, M_UREF), _at(LI, M_PHIREF), _at(LI, M_GREF), _at(LI, M_W), _at(LI, M_IDIAG)
    for i in range(m):
        mem[ou + i] = U[i]
        for j in range(n):
            mem[og + i * n + j] = G[i, j]
        for j in range(m):
            mem[ow + i * m + j] = W[i, j]
    for i in range(n):
        mem[op + i] = phi[i]
        mem[od + i] = inertia[i, i]
    return True


@njit(cache=True)
def _regression_sample(LF, LI, count, ok, y, u_enc_then, phi, mem):
    """EndpointLoop._regression_sample (step 7)."""
    n, m, D, M, nmacro = LI[L_N], LI[L_M], LI[L_D], LI[L_EVERY], LI[L_NMACRO]
    h = LF[LI[L_F_SCAL] + S_H]
    o_ring = _at(LI, M_PHIRING)
    p = np.empty(n)
    for i in range(n):
        p[i] = mem[o_ring + (D - 1) * n + i] if count >= D else phi[i]
    for r in range(D - 1, 0, -1):
        for i in range(n):
            mem[o_ring + r * n + i] = mem[o_ring + (r - 1) * n + i]
    for i in range(n):
        mem[o_ring + i] = phi[i]
    clean = ok and count >= D + 1
    if ok:
        og = _at(LI, M_GREF)
        Gl = np.empty((m, nmacro))
        for i in range(m):
            for j in range(nmacro):
                Gl[i, j] = mem[og + i * n + j]
        r = np.empty(m)
        for i in range(m):
            r[i] = y[i] - u_enc_then[i]
        LU, perm, good = lu_factor(Gl)
        if good:
            dp = lu_solve_vec(LU, perm, r)
            for j in range(nmacro):
                p[j] += dp[j]
        else:
            clean = False
    o_tr, o_rt = _at(LI, M_RTAURING), _at(LI, M_RTAU)
    tau_then = np.empty(n)
    for i in range(n):
        tau_then[i] = mem[o_tr + (D - 1) * n + i]
    for r in range(D - 1, 0, -1):
        for i in range(n):
            mem[o_tr + r * n + i] = mem[o_tr + (r - 1) * n + i]
    for i in range(n):
        mem[o_tr + i] = mem[o_rt + i]
    o_bad = _at(LI, M_RBAD)
    bad = int(round(mem[o_bad]))
    if not clean:
        bad = 3 * M + 1
    o_ts, o_ps, o_pst = _at(LI, M_RTSUM), _at(LI, M_RPSUM), _at(LI, M_RPSTART)
    for i in range(n):
        mem[o_ts + i] += tau_then[i]
    if (count + 1) % M == 0:
        o_P, o_W, o_out, o_win = _at(LI, M_RP), _at(LI, M_RW), _at(LI, M_REG), _at(LI, M_RWIN)
        windows = int(round(mem[o_win])) + 1
        valid = windows >= 4 and bad == 0
        H = M * h
        for i in range(n):
            P_k = (mem[o_ps + i] + 0.5 * (mem[o_pst + i] + p[i])) / M
            W_k = mem[o_ts + i] / M
            P0, P1 = mem[o_P + i], mem[o_P + n + i]
            W0 = mem[o_W + i]
            mem[o_out + i] = (P_k - 2.0 * P0 + P1) / (H * H)
            mem[o_out + n + i] = W0
            mem[o_out + 2 * n + i] = P0
            mem[o_out + 3 * n + i] = (P_k - P1) / (2.0 * H)
            mem[o_P + 2 * n + i] = P1
            mem[o_P + n + i] = P0
            mem[o_P + i] = P_k
            mem[o_W + n + i] = W0
            mem[o_W + i] = W_k
            mem[o_pst + i] = p[i]
            mem[o_ps + i] = 0.0
            mem[o_ts + i] = 0.0
        mem[o_out + 4 * n] = 1.0 if valid else 0.0
        mem[o_win] = windows
    else:
        for i in range(n):
            mem[o_ps + i] += p[i]
    mem[o_bad] = max(bad - 1, 0)


@njit(cache=True)
def _cancel_harmonics(LF, LI, phi, phidot, e_hat, mem, out, learnt, first):
    """EndpointLoop._cancel_harmonics, both forms (the acceleration form, or with
    ``harmonic_displacement`` the displacement form, which also updates psi'' in ``mem``;
    ``first``: the first sample, whose rate starts the difference)."""
    m, nh = LI[L_M], LI[L_NH]
    sc, hj, hr = LI[L_F_SCAL], LI[L_I_HJOINT], LI[L_F_HRATE]
    kp, kd, h = LF[sc + S_KP], LF[sc + S_KD], LF[sc + S_H]
    f_min, htime = LF[sc + S_FMIN], LF[sc + S_HTIME]
    displacement = LF[sc + S_DISP] > 0.5
    wo, gamma = LF[sc + S_WO], LF[sc + S_GAMMA]
    oh = _at(LI, M_HARM)
    orate = _at(LI, M_HRATE)  # rows (last rate, section 1, section 2) of nh each
    for i in range(m):
        out[i] = 0.0
    for k in range(nh):
        c_rate = LF[hr + k]
        psi = c_rate * phi[LI[hj + k]]
        rate = c_rate * phidot[LI[hj + k]]
        w = abs(rate)
        gate = min(max(w / (2.0 * math.pi * f_min) - 1.0, 0.0), 1.0)
        re, im = kp - w * w, kd * w
        mag = math.hypot(re, im)
        phase = -np.sign(rate) * math.atan2(im, re)
        c, sn = math.cos(psi), math.sin(psi)
        if displacement:
            prev = rate if first else mem[orate + k]
            s1 = mem[orate + nh + k]
            s1 += gamma * ((rate - prev) / h - s1)
            s2 = mem[orate + 2 * nh + k]
            s2 += gamma * (s1 - s2)
            mem[orate + k], mem[orate + nh + k], mem[orate + 2 * nh + k] = rate, s1, s2
            # EndpointLoop._displacement_response: R at s = j psi', P, A = R (psi'^2 - j psi'').
            sj = 1j * rate
            l1, l2 = 3.0 * wo, 3.0 * wo * wo
            R = sj * (sj * sj + (l1 + kd) * sj + l2 + kd * l1 + kp) / (sj + wo) ** 3
            P = 1.0 / (kp + kd * sj + sj * sj)
            A = R * (rate * rate - 1j * s2)
            F = P * A
            phase = math.atan2(F.imag, F.real)
            kk = gate * 2.0 * h / (htime * max(abs(F), 1e-300))
        else:
            kk = gate * 2.0 * mag * h / htime
        cp, sp = math.cos(psi + phase), math.sin(psi + phase)
        for i in range(m):
            a = mem[oh + (i * nh + k) * 2]
            b = mem[oh + (i * nh + k) * 2 + 1]
            if displacement:
                q = A * (a - 1j * b)
                out[i] += q.real * c - q.imag * sn
            else:
                out[i] += gate * (a * c + b * sn)
            learnt[(i * nh + k) * 2] = a - e_hat[i] * (kk * cp)
            learnt[(i * nh + k) * 2 + 1] = b - e_hat[i] * (kk * sp)


@njit(cache=True)
def loop_step(MF, MI, LF, LI, xs, law_actuation, law_interval, has_interval, desired, pose, valid, feedforward,
              has_feedforward, mem, diag, out):
    """EndpointLoop.compute at one sample: ``mem`` (a copy of the memory) updated in place, the
    diagnostics into ``diag``, the actuation (actuator order) into ``out``. Returns 0, or
    STEP_FAILED (``mem`` then partly written: the caller discards it and runs the reference)."""
    count = int(round(mem[_at(LI, M_COUNT)]))
    if count % LI[L_EVERY] == 0:
        ok, U, G, inertia = model_terms(MF, MI, LI, xs)
        if not ok:
            return STEP_FAILED
    else:
        ok, U, G, inertia = True, np.empty(0), np.empty((0, 0)), np.empty((0, 0))
    return loop_step_with(MF, MI, LF, LI, xs, law_actuation, law_interval, has_interval, desired, pose, valid,
                          feedforward, has_feedforward, mem, diag, out, U, G, inertia)


@njit(cache=True)
def loop_step_with(MF, MI, LF, LI, xs, law_actuation, law_interval, has_interval, desired, pose, valid, feedforward,
                   has_feedforward, mem, diag, out, U, G, inertia):
    """:func:`loop_step` with the model's terms at ``xs`` given (read at a refresh sample only)."""
    n, m, D, every, nh = LI[L_N], LI[L_M], LI[L_D], LI[L_EVERY], LI[L_NH]
    nq, nmacro = LI[L_NQ], LI[L_NMACRO]
    sc = LI[L_F_SCAL]
    iq, iv = LI[L_I_IQ], LI[L_I_IV]
    phi, phidot = np.empty(n), np.empty(n)
    for i in range(n):
        phi[i] = xs[LI[iq + i]]
        phidot[i] = xs[nq + LI[iv + i]]
    law = _law_phi(LI, law_actuation)
    count = int(round(mem[_at(LI, M_COUNT)]))
    if count >= 1:
        interval = loop_interval_law(LI, law_actuation, law_interval, has_interval, mem)
        if not _close_interval(LF, LI, interval, mem):
            return STEP_FAILED
    if count % every == 0:
        if not _refresh_model(LF, LI, phi, U, G, inertia, mem):
            return STEP_FAILED
    act = LI[L_I_ACT]
    ff = np.zeros(n)
    if has_feedforward:
        for i in range(n):
            ff[LI[act + i]] = feedforward[i]
    L = LF[sc + S_LAT]
    u_d_then = np.empty(m)
    for i in range(m):
        u_d_then[i] = desired[i] - L * desired[m + i] + 0.5 * L * L * desired[2 * m + i]
    # The encoder pose now (u_ref + G_ref (phi - phi_ref)) and the one of the reading's time.
    ou, og, op = _at(LI, M_UREF), _at(LI, M_GREF), _at(LI, M_PHIREF)
    u_enc = np.empty(m)
    for i in range(m):
        s = 0.0
        for j in range(n):
            s += mem[og + i * n + j] * (phi[j] - mem[op + j])
        u_enc[i] = mem[ou + i] + s
    o_ring = _at(LI, M_UENC)
    u_enc_then = np.empty(m)
    for i in range(m):
        u_enc_then[i] = mem[o_ring + (D - 1) * m + i] if count >= D else u_enc[i]
    ok = valid >= 0.5
    _regression_sample(LF, LI, count, ok, pose, u_enc_then, phi, mem)
    o_off = _at(LI, M_OFF)
    alpha = LF[sc + S_ALPHA]
    off = np.empty(m)
    y_used = np.empty(m)
    for i in range(m):
        o = mem[o_off + i]
        if ok:
            off[i] = o + alpha * ((pose[i] - u_enc_then[i]) - o) if count >= D else pose[i] - u_enc_then[i]
            y_used[i] = pose[i]
        else:
            off[i] = o
            y_used[i] = u_enc_then[i] + o
    p0 = LI[L_F_PHI0]
    if LI[L_VIRTUAL]:
        for i in range(m):
            s = 0.0
            for j in range(nmacro, n):
                s += mem[og + i * n + j] * (phi[j] - LF[p0 + j])
            y_used[i] = y_used[i] - s
    e_meas = np.empty(m)
    for i in range(m):
        e_meas[i] = y_used[i] - u_d_then[i]
    # The observer at t - L, corrected with e_meas, then predicted over the latency.
    oA, oB, oL = LI[L_F_A], LI[L_F_BU], LI[L_F_LG]
    ox, oa = _at(LI, M_X), _at(LI, M_ARING)
    x = np.empty((3, m))
    if count == 0:
        for i in range(m):
            x[0, i] = e_meas[i]
            x[1, i] = 0.0
            x[2, i] = 0.0
    else:
        for i in range(3):
            for j in range(m):
                s = 0.0
                for p in range(3):
                    s += LF[oA + 3 * i + p] * mem[ox + p * m + j]
                x[i, j] = s + LF[oB + i] * mem[oa + j]
        for j in range(m):
            r = e_meas[j] - x[0, j]
            for i in range(3):
                x[i, j] = x[i, j] + LF[oL + i] * r
    xp = x.copy()
    xn = np.empty((3, m))
    for r in range(1, D + 1):
        for i in range(3):
            for j in range(m):
                s = 0.0
                for p in range(3):
                    s += LF[oA + 3 * i + p] * xp[p, j]
                xn[i, j] = s + LF[oB + i] * mem[oa + r * m + j]
        xp[:, :] = xn
    correction = np.zeros(n)
    oW, od = _at(LI, M_W), _at(LI, M_IDIAG)
    drv = LI[L_I_DRIVEN]
    if LI[L_ENABLED]:
        kp, kd = LF[sc + S_KP], LF[sc + S_KD]
        a_cmd = np.empty(m)
        for i in range(m):
            a_cmd[i] = -kp * xp[0, i] - kd * xp[1, i] - xp[2, i]
        if LI[L_FILTER]:
            beta = LF[sc + S_BETA]
            of = _at(LI, M_AF)
            for i in range(m):
                mem[of + i] += beta * (a_cmd[i] - mem[of + i])
                mem[of + m + i] += beta * (mem[of + i] - mem[of + m + i])
                a_cmd[i] = mem[of + m + i]
        if nh > 0:
            a_h = np.empty(m)
            ol = _at(LI, M_LEARNT)
            learnt = np.empty(2 * m * nh)
            _cancel_harmonics(LF, LI, phi, phidot, xp[0], mem, a_h, learnt, count == 0)
            for i in range(m):
                a_cmd[i] = a_cmd[i] + a_h[i]
            for i in range(2 * m * nh):
                mem[ol + i] = learnt[i]
        for i in range(m):
            s = 0.0
            for j in range(m):
                s += mem[oW + i * m + j] * a_cmd[j]
            correction[LI[drv + i]] = s
    at_limit = 0.0
    if LI[L_LOCK] and LI[L_SERVO]:
        wl = LF[sc + S_WL]
        for j in range(nmacro, n):
            err = phi[j] - LF[p0 + j]
            correction[j] += -mem[od + j] * (wl * wl * err + 2.0 * wl * phidot[j])
    elif LI[L_MICRO] and not LI[L_LOCK]:
        slo, shi, flo, fhi = LI[L_F_SLO], LI[L_F_SHI], LI[L_F_FLO], LI[L_F_FHI]
        any_pen = False
        for j in range(nmacro, n):
            s = j - nmacro
            over = min(max(phi[j], LF[slo + s]), LF[shi + s])
            if phi[j] - over != 0.0:
                any_pen = True
        if any_pen:
            at_limit = 1.0
            wb = LF[sc + S_WB]
            for j in range(nmacro, n):
                s = j - nmacro
                over = min(max(phi[j], LF[slo + s]), LF[shi + s])
                pen = phi[j] - over
                cm = correction[j]
                margin = LF[fhi + s] if pen > 0.0 else LF[flo + s]
                keep = 1.0 - min(max(abs(pen) / margin, 0.0), 1.0)
                c = keep * cm if cm * pen > 0.0 else cm
                pen_rate = phidot[j] if pen != 0.0 else 0.0
                correction[j] = c + -mem[od + j] * (wb * wb * pen + 2.0 * wb * pen_rate)
    # The memory of this sample.
    for i in range(3):
        for j in range(m):
            mem[ox + i * m + j] = x[i, j]
    for r in range(D - 1, 0, -1):
        for i in range(m):
            mem[o_ring + r * m + i] = mem[o_ring + (r - 1) * m + i]
    for i in range(m):
        mem[o_ring + i] = u_enc[i]
        mem[o_off + i] = off[i]
        mem[_at(LI, M_UD) + i] = desired[i]
    mem[_at(LI, M_COUNT)] = count + 1
    oc, off_ff, ols = _at(LI, M_CORR), _at(LI, M_FF), _at(LI, M_LAWSEEN)
    for i in range(n):
        mem[oc + i] = correction[i]
        mem[off_ff + i] = ff[i]
        mem[ols + i] = law[i]
    mem[_at(LI, M_OK)] = 1.0 if ok else 0.0
    applied, total = np.empty(n), np.empty(n)
    _received(LF, LI, law, mem, applied, total)
    clipped = False
    for i in range(m):
        diag[i] = e_meas[i]
        diag[m + i] = xp[0, i]
        diag[2 * m + i] = xp[1, i]
        diag[3 * m + i] = xp[2, i]
    for i in range(n):
        diag[4 * m + i] = applied[i] - law[i] - ff[i]
        diag[4 * m + n + i] = applied[i]
        if applied[i] != total[i]:
            clipped = True
        out[i] = applied[LI[act + i]]
    diag[4 * m + 2 * n] = at_limit
    diag[4 * m + 2 * n + 1] = 1.0 if ok else 0.0
    diag[4 * m + 2 * n + 2] = 1.0 if clipped else 0.0
    return 0


@njit(cache=True)
def loop_outputs(LF, LI, law_actuation, law_interval, has_interval, mem, diag_state, actuation, interval_actuation,
                 diagnostics, period_torque):
    """Every output port of the loop at once (EndpointLoop's ``_calc_*``): ``actuation``
    (actuator order), ``interval_actuation`` (actuator order), ``diagnostics`` (the last
    sample's, with the current interval's torque), ``period_torque`` (phi order)."""
    n, m, every = LI[L_N], LI[L_M], LI[L_EVERY]
    act = LI[L_I_ACT]
    applied, total = np.empty(n), np.empty(n)
    law = _law_phi(LI, law_actuation)
    _received(LF, LI, law, mem, applied, total)
    for i in range(n):
        actuation[i] = applied[LI[act + i]]
    ilaw = loop_interval_law(LI, law_actuation, law_interval, has_interval, mem)
    _received(LF, LI, ilaw, mem, applied, total)
    off_ff = _at(LI, M_FF)
    for i in range(n):
        interval_actuation[i] = applied[LI[act + i]]
    for i in range(diag_state.size):
        diagnostics[i] = diag_state[i]
    clipped = False
    for i in range(n):
        diagnostics[4 * m + i] = applied[i] - ilaw[i] - mem[off_ff + i]
        diagnostics[4 * m + n + i] = applied[i]
        if applied[i] != total[i]:
            clipped = True
    diagnostics[4 * m + 2 * n + 2] = 1.0 if clipped else 0.0
    # period_torque: the model period that ends with the current interval at the law's instants.
    count = int(round(mem[_at(LI, M_COUNT)]))
    j_open = (count - 1) % every
    o_wm, o_ws = _at(LI, M_WMEAN), _at(LI, M_WSUM)
    if count < 1 or j_open != every - 1:
        for i in range(n):
            period_torque[i] = mem[o_wm + i]
    else:
        for i in range(n):
            partial = mem[o_ws + i] if j_open > 0 else 0.0
            period_torque[i] = (partial + applied[i] - mem[off_ff + i]) / every


# --------------------------------------------------------------------- the macro compensation
# Integer header CI[0:C_HEADER], then the index arrays; floats CF: per joint the rotor B, the
# observer's g and J, the friction (active, fc, fs, vs, vr, viscous) and the compliance (active,
# slopes, K1, K2, K3, T1, T2, delta1, delta2).
C_N, C_M, C_NQ, C_ROTOR, C_FEEDBACK, C_OBSERVER, C_I_IQ, C_I_IV, C_I_ACT = range(9)
C_HEADER = C_I_ACT + 1
C_FRICTION = 6
C_COMPLIANCE = 9


def pack_compensation(*, n, m, nq, rotor, feedback, observer, iq, iv, actuator_phi, B, g, J, friction,
                      compliance) -> tuple[np.ndarray, np.ndarray]:
    """(CF, CI) of a MacroCompensation (it packs its own joints: ``friction`` (n, C_FRICTION),
    ``compliance`` (n, C_COMPLIANCE) rows, zero rows where a part is off)."""
    header = np.array([n, m, nq, rotor, feedback, observer, C_HEADER, C_HEADER + n, C_HEADER + 2 * n],
                      dtype=np.int64)
    CI = np.concatenate([header, np.asarray(iq, dtype=np.int64), np.asarray(iv, dtype=np.int64),
                         np.asarray(actuator_phi, dtype=np.int64)])
    CF = np.concatenate([np.asarray(a, dtype=float).ravel() for a in (B, g, J, friction, compliance)])
    return CF, CI


@njit(cache=True)
def _friction(CF, n, j, v):
    """Friction.torque at one joint's velocity v (0 where it has none; gear.friction_torque)."""
    o = 3 * n + C_FRICTION * j
    if CF[o] == 0.0:
        return 0.0
    return gear.friction_torque(v, CF[o + 1], CF[o + 2], CF[o + 3], CF[o + 5], CF[o + 4])


@njit(cache=True)
def _deflection(CF, n, j, torque):
    """Compliance.deflection of joint j at a static transmission torque (gear.deflection)."""
    o = 3 * n + C_FRICTION * n + C_COMPLIANCE * j
    return gear.deflection(torque, CF[o + 1] == 1.0, CF[o + 2], CF[o + 3], CF[o + 4], CF[o + 5], CF[o + 6],
                           CF[o + 7], CF[o + 8])


@njit(cache=True)
def compensation_outputs(MF, MI, CF, CI, xs, applied, desired, law_actuation, z, link_state, feedforward):
    """MacroCompensation's ``link_state`` and ``feedforward`` at once (its ``_calc_link``,
    ``_calc_feedforward``; ``z`` the observer's state, ignored without one). Returns 0, or
    STEP_FAILED where the mechanism's compiled step fails or a matrix is singular (the caller runs
    the reference)."""
    n, m, nq = CI[C_N], CI[C_M], CI[C_NQ]
    iq, iv, act = CI[C_I_IQ], CI[C_I_IV], CI[C_I_ACT]
    theta, thetadot = np.empty(n), np.empty(n)
    for i in range(n):
        theta[i] = xs[CI[iq + i]]
        thetadot[i] = xs[nq + CI[iv + i]]
    rotor = np.zeros(n)
    if CI[C_ROTOR]:
        hint = K.hint_from_q(MF, MI, xs[:nq].copy())
        out = K.model_step(MF, MI, theta, thetadot, hint)
        if out[0] != 0:
            return STEP_FAILED
        rhs = np.empty(n)
        if CI[C_FEEDBACK]:
            # a = I*^-1 (T_law - N): the joint acceleration the law's torque asks for.
            A = out[8]
            tau = np.zeros(n)
            for i in range(n):
                tau[CI[act + i]] = law_actuation[i]
            for i in range(n):
                rhs[i] = tau[i] - out[9][i]
        else:
            # phiddot_d = G~^-1 ((u_d_ddot, u_d_ddot) - H~ phidot).
            A = out[5]
            for i in range(n):
                rhs[i] = desired[2 * m + i % m] - out[7][i]
        LU, perm, ok = lu_factor(A)
        if not ok:
            return STEP_FAILED
        acc = lu_solve_vec(LU, perm, rhs)
        for i in range(n):
            rotor[i] = CF[i] * acc[i]
    applied_phi = np.empty(n)
    for i in range(n):
        applied_phi[CI[act + i]] = applied[i]
    f = np.empty(n)
    for j in range(n):
        f[j] = _friction(CF, n, j, thetadot[j])
        if CI[C_ROTOR]:
            f[j] = f[j] + rotor[j]
    for i in range(xs.size):
        link_state[i] = xs[i]
    for j in range(n):
        if CF[3 * n + C_FRICTION * n + C_COMPLIANCE * j] != 0.0:
            link_state[CI[iq + j]] = theta[j] - _deflection(CF, n, j, applied_phi[j] - f[j])
    for j in range(n):
        ff = f[j]
        if CI[C_OBSERVER]:
            g, J = CF[n + j], CF[2 * n + j]
            ff = ff - ((z[j] + g * J * thetadot[j]) if g > 0 else 0.0)
        f[j] = ff
    for i in range(n):
        feedforward[i] = f[CI[act + i]]
    return 0


# --------------------------------------------------------------------- the whole 10 kHz stage
@njit(cache=True)
def _actuator_order(LI, phi_vector):
    n = LI[L_N]
    act = LI[L_I_ACT]
    out = np.empty(n)
    for i in range(n):
        out[i] = phi_vector[LI[act + i]]
    return out


@njit(cache=True)
def _loop_input(LFc, LIc, has_centering, law, mem_c):
    """The torque before the last loop (actuator order): the centring loop's ``actuation`` (clip
    of the law's torque + its latched correction) and its ``interval_actuation``, or the law's
    torque itself without a centring loop."""
    if not has_centering:
        return law.copy(), law.copy()
    n = LIc[L_N]
    applied, total = np.empty(n), np.empty(n)
    _received(LFc, LIc, _law_phi(LIc, law), mem_c, applied, total)
    now = _actuator_order(LIc, applied)
    _received(LFc, LIc, loop_interval_law(LIc, law, law, False, mem_c), mem_c, applied, total)
    return now, _actuator_order(LIc, applied)


@njit(cache=True)
def _applied(LFl, LIl, loop_law, mem_l):
    n = LIl[L_N]
    applied, total = np.empty(n), np.empty(n)
    _received(LFl, LIl, _law_phi(LIl, loop_law), mem_l, applied, total)
    return _actuator_order(LIl, applied)


@njit(cache=True)
def stage_step(MF, MI, CF, CI, has_compensation, LFc, LIc, has_centering, LFl, LIl, max_lead, max_age, t, xs, law,
               desired, pose, valid, stamp, mem_c, diag_c, mem_l, diag_l):
    """One 10 kHz sample of the end-point stage as the separate systems take it at one instant
    (each reads the values before the instant's events): the reading's freshness
    (EndpointFreshness), the compensation's outputs at the loops' latched torque
    (MacroCompensation), the centring loop's sample, then the last loop's on the centring loop's
    torque before this sample. ``mem_*``, ``diag_*`` (the current state) are updated in place.
    Returns 0 or STEP_FAILED (the state then partly written: the caller runs the reference)."""
    age = t - stamp
    fresh = -max_lead <= age <= max_age
    v = valid if fresh else 0.0
    loop_law, loop_interval = _loop_input(LFc, LIc, has_centering, law, mem_c)
    n = LIl[L_N]
    link = xs.copy()
    ff = np.zeros(n)
    if has_compensation:
        applied = _applied(LFl, LIl, loop_law, mem_l)
        if compensation_outputs(MF, MI, CF, CI, xs, applied, desired, law, np.zeros(n), link, ff) != 0:
            return STEP_FAILED
    out = np.empty(n)
    # Both loops read the same encoders (the law's reading) and refresh their model at the same
    # samples: the mechanism's step once for both.
    count = int(round(mem_l[_at(LIl, M_COUNT)]))
    if count % LIl[L_EVERY] == 0:
        ok, U, G, inertia = model_terms(MF, MI, LIl, link)
        if not ok:
            return STEP_FAILED
    else:
        U, G, inertia = np.empty(0), np.empty((0, 0)), np.empty((0, 0))
    if has_centering:
        count_c = int(round(mem_c[_at(LIc, M_COUNT)]))
        if count_c % LIc[L_EVERY] == 0 and count_c % LIl[L_EVERY] != 0 or count_c != count:
            return STEP_FAILED  # not the separate loops' lockstep: the reference decides
        if loop_step_with(MF, MI, LFc, LIc, link, law, law, False, desired, pose, v, ff, False, mem_c, diag_c, out,
                          U, G, inertia) != 0:
            return STEP_FAILED
    return loop_step_with(MF, MI, LFl, LIl, link, loop_law, loop_interval, has_centering, desired, pose, v, ff,
                          has_compensation, mem_l, diag_l, out, U, G, inertia)


@njit(cache=True)
def stage_loop_outputs(LFc, LIc, has_centering, LFl, LIl, law, mem_c, state_c, mem_l, state_l, actuation,
                       loop_diagnostics, centering_diagnostics, period_torque, regression):
    """The loops' outputs at the current state and law torque (the separate loops' ports): the
    plant's torque, both loops' diagnostics, the period torque and the payload regression's
    sample. A feedthrough of the law's torque alone, as the separate loops' (no plant input)."""
    n = LIl[L_N]
    loop_law, loop_interval = _loop_input(LFc, LIc, has_centering, law, mem_c)
    interval_out = np.empty(n)
    loop_outputs(LFl, LIl, loop_law, loop_interval, has_centering, mem_l, state_l, actuation, interval_out,
                 loop_diagnostics, period_torque)
    if has_centering:
        scratch_a, scratch_b = np.empty(n), np.empty(n)
        loop_outputs(LFc, LIc, law, law, False, mem_c, state_c, scratch_a, scratch_b, centering_diagnostics,
                     np.empty(n))
    o = _at(LIl, M_REG)
    for i in range(regression.size):
        regression[i] = mem_l[o + i]


@njit(cache=True)
def stage_actuation(LFc, LIc, has_centering, LFl, LIl, law, mem_c, mem_l, out):
    """The plant's torque alone (``actuation``, actuator order, into ``out``): the last loop's
    clip of the centring loop's torque (or the law's) plus its latched correction, as
    :func:`stage_loop_outputs` gives it, without the diagnostics."""
    if has_centering:
        n = LIc[L_N]
        applied, total = np.empty(n), np.empty(n)
        _received(LFc, LIc, _law_phi(LIc, law), mem_c, applied, total)
        loop_law = _actuator_order(LIc, applied)
    else:
        loop_law = law
    a = _applied(LFl, LIl, loop_law, mem_l)
    for i in range(a.size):
        out[i] = a[i]


@njit(cache=True)
def stage_compensation_outputs(MF, MI, CF, CI, LFc, LIc, has_centering, LFl, LIl, xs, law, desired, mem_c, mem_l,
                               link, feedforward):
    """The compensation's outputs (``law_reading``, ``feedforward``) at the torque the loops
    apply now. Returns 0 or STEP_FAILED (its compiled step failed: the caller runs the reference)."""
    n = LIl[L_N]
    loop_law, _ = _loop_input(LFc, LIc, has_centering, law, mem_c)
    applied = _applied(LFl, LIl, loop_law, mem_l)
    return compensation_outputs(MF, MI, CF, CI, xs, applied, desired, law, np.zeros(n), link, feedforward)
