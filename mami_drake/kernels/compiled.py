"""The mechanism's compiled numerics (numba ``njit(cache=True)``): the closure of the parallel
mechanism (Newton, Eqs. 2-3, 13-14), the reduced dynamics of a planar tree of revolute joints
about the vertical and prismatic joints along the plane, with joint springs and dampers
(Eq. 1), and its closure, the model step a control period needs, and the exact plant's
derivative. Drake (:mod:`mami_drake.mechanisms`) stays the reference: the tests compare these
with it at 1e-12 over random states.

The laws, the payload estimator, the encoders, the observer and the control period that
composes them are not here: each is written once, in its own module above
(:mod:`mami_drake.control`), and called by both the Python and the compiled path. numba's
cache, keyed on the package's sources (:mod:`mami_drake.kernels.jit`), sees an edit to any of
them.

Conventions: no Python objects cross the boundary. A mechanism is two packed arrays
(``MF`` floats, ``MI`` integers, laid out by :mod:`mami_drake.kernels.mechanism`). Failures are
not raised inside compiled code: a function returns a status (``OK`` or one of the codes of
:mod:`mami_drake.kernels.jit`) and the Python caller re-runs the reference, which raises the
error with its full message.
"""

from __future__ import annotations

import math

import numpy as np

from mami_drake.kernels.jit import (  # noqa: F401 - the status codes, re-exported
    ASSUMPTION_VIOLATION,
    BAD_ESTIMATE,
    CLOSURE_NO_CONVERGENCE,
    CLOSURE_SINGULAR,
    CLOSURE_STALLED,
    NON_FINITE,
    NOT_POSITIVE_DEFINITE,
    OK,
    SINGULAR_JACOBIAN,
    njit,
)
from mami_drake.kernels.linalg import (  # noqa: F401 - re-exported for the kernels' callers
    SINGULARITY_RATIO,
    all_finite,
    lu_factor,
    lu_solve_mat,
    lu_solve_vec,
    mm,
    mv,
    solve_vec,
)
from mami_drake.kernels.newton import compiled_newton, vector_retract

# The integer header MI[0:HEADER]: sizes, then slots holding offsets into MF (``H_F_*``) or MI
# (``H_I_*``), named in order (a slot's number is its place in this list; Packer fills them).
(
    # Sizes every kind has.
    H_KIND, H_NQ, H_NV, H_NPHI, H_NMACRO, H_TASK, H_MAXIT, H_NB,
    # The parallel kind's geometry and home, the tree's dynamics, the actuator map, phi0.
    H_F_GEOM, H_F_YHOME, H_F_W, H_F_TOL, H_F_MASS, H_F_IZZ, H_F_CSIGN, H_F_CD,
    H_I_QSLOT, H_I_VSLOT, H_I_PHIX, H_I_PHIDOTX, H_I_CSTART, H_I_CJOINT, H_I_ACT,
    H_F_PHI0,
    # The planar kind (any planar tree with point-to-point loop closures, e.g. a generic
    # mechanism description): unit-payload masses, reflected rotor inertias, the points
    # (end-effector origin, then P_k, Q_k of each loop) with their chains, the passive
    # coordinates, the home closure, the home yaw.
    H_F_MASSU, H_F_IZZU, H_F_ROTOR,
    H_NPOINTS, H_NLOOPS, H_NPAS,
    H_I_PSTART, H_I_PJOINT, H_F_PSIGN, H_F_PD, H_F_PBASE,
    H_I_PASQ, H_I_PASV, H_F_QHOME, H_F_THETA0,
    # Prismatic joints: each chain entry's home axis (x, y) (zero for a revolute entry, whose sign
    # is +-1; a prismatic entry has sign 0), for the tree's chains and the points' chains.
    H_F_CAXIS, H_F_PAXIS,
    # Joint springs and dampers (the planar kind; H_NSPRING = H_JFORCES = 0 without them): per
    # spring its q and v indices, stiffness and nominal position, and the damping per velocity.
    H_JFORCES, H_NSPRING, H_I_SPRQ, H_I_SPRV, H_F_SPRK, H_F_SPRQ0, H_F_DAMP,
) = range(48)
HEADER = H_F_DAMP + 1
HEADER_NAMES = tuple(
    name for name, value in sorted(
        ((k, v) for k, v in dict(globals()).items() if k.startswith("H_") and isinstance(v, int)), key=lambda kv: kv[1]
    )
)
"""The header's slot names in slot order (for :func:`header_view` and the tests)."""


def header_view(MI):
    """The header of ``MI`` as a pydrake ``namedview`` (``.H_NQ`` ...), for reading a packed
    mechanism in Python."""
    from pydrake.common.containers import namedview

    return namedview("MechanismHeader", HEADER_NAMES)(np.asarray(MI[:HEADER]))


KIND_PARALLEL = 0
KIND_PLANAR = 1


# ------------------------------------------------------------------------ parallel closure
@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _terms(geom, phi, y):
    """kinematics._terms: the residual r (6) and the per-leg parts (3 x 8)."""
    r = np.empty(6)
    parts = np.empty((3, 8))
    ct, st = math.cos(y[5]), math.sin(y[5])
    cx, cy = y[3], y[4]
    for k in range(3):
        bx, by, L1, L2, L3 = geom[k, 0], geom[k, 1], geom[k, 2], geom[k, 3], geom[k, 4]
        h1, h2, h3, vx, vy = geom[k, 5], geom[k, 6], geom[k, 7], geom[k, 8], geom[k, 9]
        ql, qe, qs = phi[k], y[k], phi[3 + k]
        a1 = h1 + ql
        a2 = h2 + ql + qe
        a3 = h3 + ql + qe + qs
        c1, s1 = L1 * math.cos(a1), L1 * math.sin(a1)
        c2, s2 = L2 * math.cos(a2), L2 * math.sin(a2)
        c3, s3 = L3 * math.cos(a3), L3 * math.sin(a3)
        Rvx = ct * vx - st * vy
        Rvy = st * vx + ct * vy
        r[2 * k] = bx + (c1 + c2 + c3) - cx - Rvx
        r[2 * k + 1] = by + (s1 + s2 + s3) - cy - Rvy
        parts[k, 0], parts[k, 1], parts[k, 2], parts[k, 3] = c1, s1, c2, s2
        parts[k, 4], parts[k, 5], parts[k, 6], parts[k, 7] = c3, s3, Rvx, Rvy
    return r, parts


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _max_abs(r):
    m = 0.0
    for v in r:
        if v != v:
            return np.nan
        a = abs(v)
        if a > m:
            m = a
    return m


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _jacobian(parts):
    J = np.zeros((6, 12))
    for k in range(3):
        c1, s1, c2, s2, c3, s3, Rvx, Rvy = (
            parts[k, 0], parts[k, 1], parts[k, 2], parts[k, 3], parts[k, 4], parts[k, 5], parts[k, 6], parts[k, 7]
        )
        ds_x, ds_y = -s3, c3
        de_x, de_y = ds_x + -s2, ds_y + c2
        dl_x, dl_y = de_x + -s1, de_y + c1
        J[2 * k, 3] = -1.0
        J[2 * k, 5] = Rvy
        J[2 * k + 1, 4] = -1.0
        J[2 * k + 1, 5] = -Rvx
        J[2 * k, k], J[2 * k + 1, k] = de_x, de_y
        J[2 * k, 6 + k], J[2 * k + 1, 6 + k] = dl_x, dl_y
        J[2 * k, 9 + k], J[2 * k + 1, 9 + k] = ds_x, ds_y
    return J


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _newton_row(parts, r, k):
    """Leg k's row of the reduced 3 x 3 system and its parts (scalars: no arrays per step)."""
    c2, s2, c3, s3, Rvx, Rvy = parts[k, 2], parts[k, 3], parts[k, 4], parts[k, 5], parts[k, 6], parts[k, 7]
    ex, ey = -s3 + -s2, c3 + c2
    rx, ry = r[2 * k], r[2 * k + 1]
    return ey, -ex, -(ey * Rvy + ex * Rvx), ex * ry - ey * rx, ex, ey, rx, ry, Rvx, Rvy


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _leg_step(dx, dy, dth, ex, ey, rx, ry, Rvx, Rvy):
    return (ex * (rx + dx - Rvy * dth) + ey * (ry + dy + Rvx * dth)) / (ex * ex + ey * ey)


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _newton_step(parts, r):
    """kinematics._newton_step: (step, ok). The 3 x 3 system is held in scalars (the same
    arithmetic as the Python text's arrays)."""
    a, b, c, g1, ex0, ey0, rx0, ry0, Rvx0, Rvy0 = _newton_row(parts, r, 0)
    d, e, f, g2, ex1, ey1, rx1, ry1, Rvx1, Rvy1 = _newton_row(parts, r, 1)
    p, q, s, g3, ex2, ey2, rx2, ry2, Rvx2, Rvy2 = _newton_row(parts, r, 2)
    C11, C12, C13 = e * s - f * q, f * p - d * s, d * q - e * p
    det = a * C11 + b * C12 + c * C13
    step = np.zeros(6)
    if det == 0.0 or det != det:
        return step, False
    dx = (C11 * g1 + (c * q - b * s) * g2 + (b * f - c * e) * g3) / det
    dy = (C12 * g1 + (a * s - c * p) * g2 + (c * d - a * f) * g3) / det
    dth = (C13 * g1 + (b * p - a * q) * g2 + (a * e - b * d) * g3) / det
    step[3], step[4], step[5] = dx, dy, dth
    step[0] = _leg_step(dx, dy, dth, ex0, ey0, rx0, ry0, Rvx0, Rvy0)
    step[1] = _leg_step(dx, dy, dth, ex1, ey1, rx1, ry1, Rvx1, Rvy1)
    step[2] = _leg_step(dx, dy, dth, ex2, ey2, rx2, ry2, Rvx2, Rvy2)
    return step, True


closure_terms = njit(cache=True)(_terms.py_func)
""":func:`_terms` callable from Python (the parallel kinematics' closure: one text)."""
closure_jacobian = njit(cache=True)(_jacobian.py_func)
""":func:`_jacobian` callable from Python."""
closure_newton_step = njit(cache=True)(_newton_step.py_func)
""":func:`_newton_step` callable from Python."""


@njit(cache=True, inline="always")
def _parallel_residual(MF, MI, phi, y):
    """newton.RESIDUAL of the parallel closure: (max |r|, r, the legs' parts)."""
    geom = MF[MI[H_F_GEOM] : MI[H_F_GEOM] + 30].reshape(3, 10)
    r, parts = _terms(geom, phi, y)
    return _max_abs(r), r, parts


@njit(cache=True, inline="always")
def _parallel_direction(MF, MI, phi, y, r, parts):
    """newton.DIRECTION of the parallel closure (the closed-form 3 x 3 reduction)."""
    return _newton_step(parts, r)


_parallel_newton = compiled_newton("parallel", _parallel_residual, _parallel_direction,
                                   njit(cache=True, inline="always")(vector_retract), inline=True)


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def parallel_solve(MF, MI, phi, y0):
    """kinematics._solve (newton.damped_newton): (status, y, r, parts, iterations)."""
    return _parallel_newton(MF, MI, phi, y0.copy(), MF[MI[H_F_TOL]], MI[H_MAXIT])


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _bias_c(parts, phidot, ydot):
    """r's acceleration at zero angular accelerations (kinematics._task_from_solution)."""
    c = np.empty(6)
    thetadot2 = ydot[5] * ydot[5]
    for k in range(3):
        c1, s1, c2, s2, c3, s3, Rvx, Rvy = (
            parts[k, 0], parts[k, 1], parts[k, 2], parts[k, 3], parts[k, 4], parts[k, 5], parts[k, 6], parts[k, 7]
        )
        w1 = phidot[k]
        w2 = w1 + ydot[k]
        w3 = w2 + phidot[3 + k]
        w1, w2, w3 = w1 * w1, w2 * w2, w3 * w3
        c[2 * k] = -(w1 * c1 + w2 * c2 + w3 * c3) + thetadot2 * Rvx
        c[2 * k + 1] = -(w1 * s1 + w2 * s2 + w3 * s3) + thetadot2 * Rvy
    return c


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _negate(a):
    """a = -a in place (1-D): the same values as ``-a``, without the new array."""
    for i in range(a.size):
        a[i] = -a[i]


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def _negate_rows(A):
    """A = -A in place (2-D)."""
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            A[i, j] = -A[i, j]


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def parallel_task(parts, phidot):
    """(ok, D (6x6), ydot (6), b (6), LU, perm) at a solved closure (Eqs. 2-3), with
    D = -(dr/dy)^-1 dr/dphi and b = -(dr/dy)^-1 c; (LU, perm) factor dr/dy for more biases."""
    J = _jacobian(parts)
    LU, perm, ok = lu_factor(J[:, :6])
    if not ok:
        z = np.zeros((6, 6))
        return False, z, np.zeros(6), np.zeros(6), LU, perm
    D = lu_solve_mat(LU, perm, J[:, 6:])
    _negate_rows(D)
    ydot = mv(D, phidot)
    b = lu_solve_vec(LU, perm, _bias_c(parts, phidot, ydot))
    _negate(b)
    return True, D, ydot, b, LU, perm


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def parallel_q(MI, phi, y):
    """kinematics._q_from."""
    nq = MI[H_NQ]
    o = MI[H_I_QSLOT]
    q = np.zeros(nq)
    for k in range(3):
        q[MI[o + k]] = phi[k]
        q[MI[o + 3 + k]] = phi[3 + k]
        q[MI[o + 6 + k]] = y[k]
    q[MI[o + 9]] = y[5] - (phi[0] + y[0] + phi[3])
    return q


@njit(cache=True, inline="always")
def parallel_y_from_q(MF, MI, q):
    """kinematics._y_list_from_positions."""
    o = MI[H_I_QSLOT]
    geom = MF[MI[H_F_GEOM] : MI[H_F_GEOM] + 30].reshape(3, 10)
    bx, by, L1, L2, L3 = geom[0, 0], geom[0, 1], geom[0, 2], geom[0, 3], geom[0, 4]
    h1, h2, h3, vx, vy = geom[0, 5], geom[0, 6], geom[0, 7], geom[0, 8], geom[0, 9]
    ql, qe, qs = q[MI[o]], q[MI[o + 6]], q[MI[o + 3]]
    a1 = h1 + ql
    a2 = h2 + (ql + qe)
    a3 = h3 + (ql + qe + qs)
    tip_x = bx + (L1 * math.cos(a1) + L2 * math.cos(a2) + L3 * math.cos(a3))
    tip_y = by + (L1 * math.sin(a1) + L2 * math.sin(a2) + L3 * math.sin(a3))
    theta = ql + qe + qs + q[MI[o + 9]]
    ct, st = math.cos(theta), math.sin(theta)
    y = np.empty(6)
    y[0], y[1], y[2] = qe, q[MI[o + 7]], q[MI[o + 8]]
    y[3] = tip_x - (ct * vx - st * vy)
    y[4] = tip_y - (st * vx + ct * vy)
    y[5] = theta
    return y


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def parallel_velocity_map(MI, D, b):
    """S (nv x 6), s (nv): kinematics.generalized_velocity_map."""
    nv = MI[H_NV]
    o = MI[H_I_VSLOT]
    S = np.zeros((nv, 6))
    s = np.zeros(nv)
    for k in range(3):
        S[MI[o + k], k] = 1.0
        S[MI[o + 3 + k], 3 + k] = 1.0
        ie = MI[o + 6 + k]
        for j in range(6):
            S[ie, j] = D[k, j]
        s[ie] = b[k]
    iv = MI[o + 9]
    for j in range(6):
        S[iv, j] = -D[0, j] + D[5, j]
    S[iv, 0] += -1.0
    S[iv, 3] += -1.0
    s[iv] = -b[0] + b[5]
    return S, s


# ------------------------------------------------------------------- planar tree dynamics
@njit(cache=True, no_cpython_wrapper=True)
def chain_forward(MF, MI, o_joint, o_sign, o_d, o_axis, k0, k1, q, v, px, py):
    """The planar chain walk, root to leaf, over entries k0..k1-1 (joint indices at MI[o_joint],
    axis signs at MF[o_sign], home vectors at MF[o_d], prismatic axes at MF[o_axis]).

    A revolute entry (sign +-1) turns: theta_i = sign_i q_ci, Theta_i the running sum, and its
    segment is R(Theta_i) d_i. A prismatic entry (sign 0) slides along its home axis a_i,
    turned with the chain: Theta_i = Theta_(i-1), u_i = R(Theta_i) a_i, segment
    R(Theta_i) d_i + q_ci u_i. Returns (segments x, y, the point (px, py) plus the segments,
    Theta, the bias acceleration (x, y), u_i x, y (zero on revolute entries)); the bias is
    sum_i (-Thetadot_i^2 seg_i + 2 Thetadot_i qdot_ci u_i^perp), the second term on prismatic
    entries only (the Coriolis acceleration of a slider on a turning link)."""
    segx = np.empty(k1 - k0)
    segy = np.empty(k1 - k0)
    ux = np.zeros(k1 - k0)
    uy = np.zeros(k1 - k0)
    px, py, theta, ax, ay = chain_forward_into(MF, MI, o_joint, o_sign, o_d, o_axis, k0, k1, q, v, px, py,
                                               segx, segy, ux, uy, np.empty((4, 0)), np.empty(0, dtype=np.bool_))
    return segx, segy, px, py, theta, ax, ay, ux, uy


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def chain_forward_into(MF, MI, o_joint, o_sign, o_d, o_axis, k0, k1, q, v, px, py, segx, segy, ux, uy, turns,
                       seen):
    """:func:`chain_forward` writing the segments and the axes into the given arrays (index
    i - k0; ux, uy are written on prismatic entries only) and returning (px, py, Theta, ax, ay).

    ``turns`` (4 x nv: Theta, Thetadot, cos Theta, sin Theta after each joint's entry) and
    ``seen`` (nv) cache the running turn by joint, for walks over chains of one tree at one
    (q, v) (empty arrays: no cache). In a tree the path from the world to a joint is unique, so
    every chain through joint j reaches it with the same running sums, computed by the same
    additions in the same order: a cached value is the one the walk would compute, to the
    bit, and the chains of a body's links share their trigonometry."""
    cached = seen.size > 0
    theta = 0.0
    thetadot = 0.0
    ax = 0.0
    ay = 0.0
    for i in range(k0, k1):
        j = MI[o_joint + i]
        sg = MF[o_sign + i]
        if cached and seen[j]:
            theta, thetadot, c, sn = turns[0, j], turns[1, j], turns[2, j], turns[3, j]
        else:
            if sg != 0.0:
                theta += sg * q[j]
                thetadot += sg * v[j]
            c, sn = math.cos(theta), math.sin(theta)
            if cached:
                turns[0, j], turns[1, j], turns[2, j], turns[3, j] = theta, thetadot, c, sn
                seen[j] = True
        dx, dy = MF[o_d + 2 * i], MF[o_d + 2 * i + 1]
        if sg == 0.0:  # prismatic
            ex, ey = MF[o_axis + 2 * i], MF[o_axis + 2 * i + 1]
            uxi = c * ex - sn * ey
            uyi = sn * ex + c * ey
            sx = (c * dx - sn * dy) + q[j] * uxi
            sy = (sn * dx + c * dy) + q[j] * uyi
            ux[i - k0] = uxi
            uy[i - k0] = uyi
            segx[i - k0] = sx
            segy[i - k0] = sy
            px += sx
            py += sy
            w2 = thetadot * thetadot
            cor = 2.0 * thetadot * v[j]
            ax -= w2 * sx + cor * uyi
            ay -= w2 * sy - cor * uxi
            continue
        sx = c * dx - sn * dy
        sy = sn * dx + c * dy
        segx[i - k0] = sx
        segy[i - k0] = sy
        px += sx
        py += sy
        w2 = thetadot * thetadot
        ax -= w2 * sx
        ay -= w2 * sy
    return px, py, theta, ax, ay


@njit(cache=True, no_cpython_wrapper=True, inline="always")
def chain_jacobian(MF, MI, o_joint, o_sign, k0, k1, segx, segy, ux, uy, J, w):
    """The chain's Jacobian, leaf to root, added into J (2 x nv: the column of a revolute
    c_l is sign_l sum_{i >= l} seg_i^perp, of a prismatic c_l its axis u_l) and its
    angular-velocity row into w (sign_l; a prismatic entry turns nothing)."""
    cx = 0.0
    cy = 0.0
    for i in range(k1 - 1, k0 - 1, -1):
        cx += -segy[i - k0]
        cy += segx[i - k0]
        j = MI[o_joint + i]
        sg = MF[o_sign + i]
        if sg == 0.0:  # prismatic
            J[0, j] += ux[i - k0]
            J[1, j] += uy[i - k0]
            continue
        J[0, j] += sg * cx
        J[1, j] += sg * cy
        w[j] += sg


@njit(cache=True, no_cpython_wrapper=True)
def tree_dynamics_of(MF, MI, mass, izz, q, v):
    """(M, C v) of a planar tree of revolute joints about the vertical and prismatic joints
    along the plane, gravity-free.

    Body b's centre of mass is reached from the world by the chain of joints c_1..c_k
    (root to leaf); a revolute c_i turns by theta_i = sign_i q_ci, a prismatic one slides by
    q_ci along its home axis a_i. With d_i the home (q = 0) vectors from pivot i to pivot i+1
    (the last to the centre of mass; a joint's pivot is its frame's origin) and Theta_i the sum
    of the revolute angles up to i, the segments are seg_i = R(Theta_i) (d_i + q_ci a_i)
    (a_i = 0 on a revolute) and p_b = P_1 + sum_i seg_i, so J_v's column of a revolute c_l is
    sign_l sum_{i >= l} seg_i^perp and of a prismatic one u_l = R(Theta_l) a_l,
    omega_b = sum_l sign_l v_cl over the revolutes, and the bias acceleration is
    sum_i (-Thetadot_i^2 seg_i + 2 Thetadot_i qdot_ci u_i^perp) (chain_forward).
    M = sum_b m_b J_v^T J_v + I_b w_b w_b^T, C v = sum_b m_b J_v^T a_bias (a body turning
    about a principal axis has no gyroscopic term).
    """
    nv = MI[H_NV]
    nb = MI[H_NB]
    o_start = MI[H_I_CSTART]
    o_joint = MI[H_I_CJOINT]
    o_sign = MI[H_F_CSIGN]
    o_d = MI[H_F_CD]
    o_axis = MI[H_F_CAXIS]
    M = np.zeros((nv, nv))
    Cv = np.zeros(nv)
    jx = np.zeros((2, nv))
    w = np.zeros(nv)
    # One set of work arrays for every body (a chain has at most nv entries), and the running
    # turns cached by joint: the links of a leg share their trigonometry (chain_forward_into).
    work = np.empty((4, nv))
    turns = np.empty((4, nv))
    seen = np.zeros(nv, dtype=np.bool_)
    segx, segy, ux, uy = work[0], work[1], work[2], work[3]  # the rows' views, made once
    for bdy in range(nb):
        k0, k1 = MI[o_start + bdy], MI[o_start + bdy + 1]
        px, py, theta, ax, ay = chain_forward_into(
            MF, MI, o_joint, o_sign, o_d, o_axis, k0, k1, q, v, 0.0, 0.0, segx, segy, ux, uy, turns, seen)
        chain_jacobian(MF, MI, o_joint, o_sign, k0, k1, segx, segy, ux, uy, jx, w)
        m = mass[bdy]
        I = izz[bdy]
        for i in range(k0, k1):
            a = MI[o_joint + i]
            Cv[a] += m * (jx[0, a] * ax + jx[1, a] * ay)
            for l in range(k0, k1):
                bb = MI[o_joint + l]
                M[a, bb] += m * (jx[0, a] * jx[0, bb] + jx[1, a] * jx[1, bb]) + I * w[a] * w[bb]
        for i in range(k0, k1):
            j = MI[o_joint + i]
            jx[0, j] = 0.0
            jx[1, j] = 0.0
            w[j] = 0.0
    return M, Cv


@njit(cache=True)
def tree_dynamics(MF, MI, q, v):
    """(M, C v) of the mechanism's tree (the reflected rotor inertias on M's diagonal)."""
    nb = MI[H_NB]
    M, Cv = tree_dynamics_of(
        MF, MI, MF[MI[H_F_MASS] : MI[H_F_MASS] + nb], MF[MI[H_F_IZZ] : MI[H_F_IZZ] + nb], q, v
    )
    if MI[H_KIND] == KIND_PLANAR:
        rotor = MF[MI[H_F_ROTOR] : MI[H_F_ROTOR] + MI[H_NV]]
        for j in range(MI[H_NV]):
            M[j, j] += rotor[j]
    return M, Cv


@njit(cache=True, no_cpython_wrapper=True)
def payload_tree_dynamics(MF, MI, q, v):
    """d(M, C v)/dm: the tree with the payload at unit mass and every other body massless."""
    nb = MI[H_NB]
    return tree_dynamics_of(
        MF, MI, MF[MI[H_F_MASSU] : MI[H_F_MASSU] + nb], MF[MI[H_F_IZZU] : MI[H_F_IZZU] + nb], q, v
    )


@njit(cache=True, no_cpython_wrapper=True)
def reduced_dynamics(MF, MI, q, S, s, phidot):
    """(I*, N, v): I* = S^T M S (symmetrized), N = S^T (C v + M s), v = S phidot (Eq. 1).

    The same arithmetic as ``mm(S.T, mm(M, S))``, ``0.5 * (I + I.T)`` and ``mv(S.T, Cv +
    mv(M, s))``, with the symmetrization and the sum done in place (fewer arrays per call)."""
    v = mv(S, phidot)
    M, Cv = tree_dynamics(MF, MI, q, v)
    inertia = mm(S.T, mm(M, S))
    k = inertia.shape[0]
    for i in range(k):
        inertia[i, i] = 0.5 * (inertia[i, i] + inertia[i, i])
        for j in range(i + 1, k):
            a, b = inertia[i, j], inertia[j, i]
            inertia[i, j] = 0.5 * (a + b)
            inertia[j, i] = 0.5 * (b + a)
    Ms = mv(M, s)
    for i in range(Cv.size):
        Cv[i] = Cv[i] + Ms[i]
    bias = mv(S.T, Cv)
    return inertia, bias, v


# ------------------------------------------------------------------------- the model step
@njit(cache=True, no_cpython_wrapper=True)
def _failed_step(MI, status, y):
    """model_step's return on a failure (zeros; the caller reads only the status)."""
    n, m = MI[H_NPHI], MI[H_TASK]
    z, zn = np.zeros((n, n)), np.zeros(n)
    return (status, y, np.zeros(MI[H_NQ]), np.zeros(MI[H_NV]), np.zeros(2 * m), np.zeros((2 * m, n)),
            np.zeros(2 * m), np.zeros(2 * m), z, zn, z.copy(), zn.copy(), np.zeros(m))


@njit(cache=True, no_cpython_wrapper=True)
def parallel_model_step(MF, MI, phi, phidot, y0):
    """All of one step's model work (mechanism.step): returns (status, y, q, v, A, I*, N, I_m,
    N_m, h_ll) with A = (u, G, u_dot, Gdot phidot, u_hat, G_hat, u_hat_dot, G_hat_dot phidot)
    packed as the augmented rows: U (2m), Gt (2m x n) = G~, Ud (2m), H (2m) = H~ phidot.

    h_ll: Gdot phidot of the actual closure at phidot with its micro rates zeroed
    (mechanism.task_bias, Eqs. 8-9).
    """
    n = MI[H_NPHI]
    m = MI[H_TASK]
    nm = MI[H_NMACRO]
    U = np.zeros(2 * m)
    Gt = np.zeros((2 * m, n))
    Ud = np.zeros(2 * m)
    H = np.zeros(2 * m)
    status, y, r, parts, it = parallel_solve(MF, MI, phi, y0)
    if status != OK:
        return _failed_step(MI, status, y)
    ok, D, ydot, b, LU, perm = parallel_task(parts, phidot)
    if not ok:
        return _failed_step(MI, CLOSURE_SINGULAR, y)
    q = parallel_q(MI, phi, y)
    for i in range(m):
        U[i] = y[3 + i]
        Ud[i] = ydot[3 + i]
        H[i] = b[3 + i]
        for j in range(n):
            Gt[i, j] = D[3 + i, j]
    # h_ll: the same bias at phidot with the micro rates zeroed.
    pl = phidot.copy()
    pl[nm:] = 0.0
    ydot_l = mv(D, pl)
    b_l = lu_solve_vec(LU, perm, _bias_c(parts, pl, ydot_l))
    h_ll = np.empty(m)
    for i in range(m):
        h_ll[i] = -b_l[3 + i]
    # The virtual closure at (phi_l, phi_s0), phidot_s = 0, from the actual solution.
    phi0 = MF[MI[H_F_PHI0] : MI[H_F_PHI0] + n]
    phi_v = phi.copy()
    phi_v[nm:] = phi0[nm:]
    phidot_v = phidot.copy()
    phidot_v[nm:] = 0.0
    status, yv, rv, parts_v, itv = parallel_solve(MF, MI, phi_v, y)
    if status != OK:
        return _failed_step(MI, status, y)
    ok, Dv, ydotv, bv, _, _ = parallel_task(parts_v, phidot_v)
    if not ok:
        return _failed_step(MI, CLOSURE_SINGULAR, y)
    for i in range(m):
        U[m + i] = yv[3 + i]
        Ud[m + i] = ydotv[3 + i]
        H[m + i] = bv[3 + i]
        for j in range(nm):
            Gt[m + i, j] = Dv[3 + i, j]
    S, s = parallel_velocity_map(MI, D, b)
    inertia, bias, v = reduced_dynamics(MF, MI, q, S, s, phidot)
    # Payload sensitivity: I_m = G^T W G, N_m = G^T W Gdot phidot (mechanism.mass_derivative).
    Wd = MF[MI[H_F_W] : MI[H_F_W] + m]
    G = Gt[:m]
    WG = np.empty((m, n))
    for i in range(m):
        for j in range(n):
            WG[i, j] = Wd[i] * G[i, j]
    I_m = mm(G.T, WG)
    N_m = mv(WG.T, H[:m])
    return OK, y, q, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll


@njit(cache=True, no_cpython_wrapper=True)
def parallel_reduced_state(MF, MI, phi, phidot, y0, dm):
    """What the exact plant needs (mechanism.reduced_state): (status, y, q, v, I*, N), with the
    payload dm [kg] heavier than the model's: I* + dm I_m, N + dm N_m (I_m = G^T W G, N_m =
    G^T W Gdot phidot, mechanism.mass_derivative)."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    status, y, r, parts, it = parallel_solve(MF, MI, phi, y0)
    z = np.zeros((n, n))
    if status != OK:
        return status, y, np.zeros(MI[H_NQ]), np.zeros(MI[H_NV]), z, np.zeros(n)
    ok, D, ydot, b, _, _ = parallel_task(parts, phidot)
    if not ok:
        return CLOSURE_SINGULAR, y, np.zeros(MI[H_NQ]), np.zeros(MI[H_NV]), z, np.zeros(n)
    q = parallel_q(MI, phi, y)
    S, s = parallel_velocity_map(MI, D, b)
    inertia, bias, v = reduced_dynamics(MF, MI, q, S, s, phidot)
    if dm != 0.0:
        Wd = MF[MI[H_F_W] : MI[H_F_W] + m]
        G = np.ascontiguousarray(D[3 : 3 + m])
        WG = np.empty((m, n))
        for i in range(m):
            for j in range(n):
                WG[i, j] = Wd[i] * G[i, j]
        inertia = inertia + dm * mm(G.T, WG)
        bias = bias + dm * mv(WG.T, b[3 : 3 + m].copy())
    return OK, y, q, v, inertia, bias


@njit(cache=True, no_cpython_wrapper=True)
def point_kinematics(MF, MI, k, q, v):
    """Point k's world position p (2), Jacobian J (2 x nv), bias acceleration a (2) and its
    body's yaw Theta and angular-velocity row w (nv), on the chain machinery of tree_dynamics."""
    nv = MI[H_NV]
    k0, k1 = MI[MI[H_I_PSTART] + k], MI[MI[H_I_PSTART] + k + 1]
    o_joint, o_sign, o_d, o_axis = MI[H_I_PJOINT], MI[H_F_PSIGN], MI[H_F_PD], MI[H_F_PAXIS]
    J = np.zeros((2, nv))
    w = np.zeros(nv)
    segx, segy, px, py, theta, ax, ay, ux, uy = chain_forward(
        MF, MI, o_joint, o_sign, o_d, o_axis, k0, k1, q, v, MF[MI[H_F_PBASE] + 2 * k],
        MF[MI[H_F_PBASE] + 2 * k + 1])
    chain_jacobian(MF, MI, o_joint, o_sign, k0, k1, segx, segy, ux, uy, J, w)
    p = np.empty(2)
    p[0], p[1] = px, py
    a = np.empty(2)
    a[0], a[1] = ax, ay
    return p, J, a, theta, w


@njit(cache=True, no_cpython_wrapper=True)
def planar_residual(MF, MI, q):
    """r (2K): p_W(P_k) - p_W(Q_k), loop by loop, and max_k |r_k| (NaN-safe)."""
    K = MI[H_NLOOPS]
    nv = MI[H_NV]
    r = np.empty(2 * K)
    zero = np.zeros(nv)
    err = 0.0
    for k in range(K):
        pP, _, _, _, _ = point_kinematics(MF, MI, 1 + 2 * k, q, zero)
        pQ, _, _, _, _ = point_kinematics(MF, MI, 2 + 2 * k, q, zero)
        r[2 * k] = pP[0] - pQ[0]
        r[2 * k + 1] = pP[1] - pQ[1]
        e = math.sqrt(r[2 * k] * r[2 * k] + r[2 * k + 1] * r[2 * k + 1])
        if e != e:
            err = np.nan
        elif e > err:
            err = e
    return r, err


@njit(cache=True, no_cpython_wrapper=True)
def planar_constraint(MF, MI, q, v):
    """J = dr/dv (2K x nv) and its bias Jdot v (2K) at (q, v)."""
    K = MI[H_NLOOPS]
    nv = MI[H_NV]
    J = np.empty((2 * K, nv))
    bias = np.empty(2 * K)
    for k in range(K):
        _, JP, aP, _, _ = point_kinematics(MF, MI, 1 + 2 * k, q, v)
        _, JQ, aQ, _, _ = point_kinematics(MF, MI, 2 + 2 * k, q, v)
        for j in range(nv):
            J[2 * k, j] = JP[0, j] - JQ[0, j]
            J[2 * k + 1, j] = JP[1, j] - JQ[1, j]
        bias[2 * k] = aP[0] - aQ[0]
        bias[2 * k + 1] = aP[1] - aQ[1]
    return J, bias


@njit(cache=True)
def _planar_residual(MF, MI, phi, q):
    """newton.RESIDUAL of the planar loops: (max_k |r_k|, r, nothing)."""
    r, err = planar_residual(MF, MI, q)
    return err, r, 0


@njit(cache=True)
def _planar_direction(MF, MI, phi, q, r, aux):
    """newton.DIRECTION of the planar loops: J_p^-1 r over the passive coordinates."""
    npas = MI[H_NPAS]
    pas_v = MI[MI[H_I_PASV] : MI[H_I_PASV] + npas]
    J, _ = planar_constraint(MF, MI, q, np.zeros(MI[H_NV]))
    Jp = np.empty((2 * MI[H_NLOOPS], npas))
    for a in range(Jp.shape[0]):
        for b in range(npas):
            Jp[a, b] = J[a, pas_v[b]]
    return solve_vec(Jp, r)


@njit(cache=True)
def _planar_retract(MF, MI, q, t, step):
    """newton.RETRACT of the planar loops: only the passive coordinates move."""
    npas = MI[H_NPAS]
    pas_q = MI[MI[H_I_PASQ] : MI[H_I_PASQ] + npas]
    q_new = q.copy()
    for b in range(npas):
        q_new[pas_q[b]] -= t * step[b]
    return q_new


_planar_newton = compiled_newton("planar", _planar_residual, _planar_direction, _planar_retract)


@njit(cache=True, no_cpython_wrapper=True)
def planar_solve(MF, MI, phi, q_start):
    """generic._closure (newton.damped_newton) over the passive coordinates: (status, q, iterations)."""
    n = MI[H_NPHI]
    q = q_start.copy()
    phi_q = MI[MI[H_I_PHIX] : MI[H_I_PHIX] + n]
    for i in range(n):
        q[phi_q[i]] = phi[i]
    if MI[H_NLOOPS] == 0:
        return OK, q, 0
    status, q, r, aux, it = _planar_newton(MF, MI, phi, q, MF[MI[H_F_TOL]], MI[H_MAXIT])
    return status, q, it


@njit(cache=True, no_cpython_wrapper=True)
def planar_velocity_map(MF, MI, q):
    """(ok, S (nv x n), LU, perm of J_p): v = S phidot on the closure (generic._velocity_map)."""
    n = MI[H_NPHI]
    nv = MI[H_NV]
    npas = MI[H_NPAS]
    phi_v = MI[MI[H_I_PHIDOTX] : MI[H_I_PHIDOTX] + n]
    pas_v = MI[MI[H_I_PASV] : MI[H_I_PASV] + npas]
    nq = MI[H_NQ]
    S = np.zeros((nv, n))
    for i in range(n):
        S[phi_v[i] - nq, i] = 1.0
    Jp = np.zeros((2 * MI[H_NLOOPS], npas))
    if npas == 0:  # a tree: S is the identity's columns, and there is no J_p to factor
        return True, S, np.zeros((0, 0)), np.arange(0)
    J, _ = planar_constraint(MF, MI, q, np.zeros(nv))
    Ja = np.empty((2 * MI[H_NLOOPS], n))
    for a in range(Jp.shape[0]):
        for b in range(npas):
            Jp[a, b] = J[a, pas_v[b]]
        for b in range(n):
            Ja[a, b] = J[a, phi_v[b] - nq]
    LU, perm, ok = lu_factor(Jp)
    if not ok:
        return False, S, LU, perm
    X = lu_solve_mat(LU, perm, Ja)
    for b in range(npas):
        for i in range(n):
            S[pas_v[b], i] = -X[b, i]
    return True, S, LU, perm


@njit(cache=True, no_cpython_wrapper=True)
def planar_acceleration(MF, MI, q, S, LU, perm, phidot):
    """(v, s, Gdot phidot): v = S phidot, s_p = -J_p^-1 (Jdot v), Gdot phidot = J_E s + a_E."""
    nv = MI[H_NV]
    npas = MI[H_NPAS]
    m = MI[H_TASK]
    pas_v = MI[MI[H_I_PASV] : MI[H_I_PASV] + npas]
    v = mv(S, phidot)
    s = np.zeros(nv)
    if npas > 0:
        _, bias = planar_constraint(MF, MI, q, v)
        sp = lu_solve_vec(LU, perm, bias)
        for b in range(npas):
            s[pas_v[b]] = -sp[b]
    _, JE, aE, _, wE = point_kinematics(MF, MI, 0, q, v)
    gdp = np.zeros(m)
    for j in range(nv):
        gdp[0] += JE[0, j] * s[j]
        gdp[1] += JE[1, j] * s[j]
        gdp[2] += wE[j] * s[j]
    gdp[0] += aE[0]
    gdp[1] += aE[1]
    return v, s, gdp


@njit(cache=True, no_cpython_wrapper=True)
def planar_task(MF, MI, q, S):
    """(u, G) of the end-effector frame: its origin and yaw from home (Eq. 2)."""
    n = MI[H_NPHI]
    nv = MI[H_NV]
    pE, JE, _, thE, wE = point_kinematics(MF, MI, 0, q, np.zeros(nv))
    u = np.empty(3)
    u[0], u[1] = pE[0], pE[1]
    d = thE - MF[MI[H_F_THETA0]]
    u[2] = d - 2.0 * math.pi * np.round(d / (2.0 * math.pi))  # math.remainder(d, 2 pi)
    G = np.zeros((3, n))
    for i in range(n):
        for j in range(nv):
            G[0, i] += JE[0, j] * S[j, i]
            G[1, i] += JE[1, j] * S[j, i]
            G[2, i] += wE[j] * S[j, i]
    return u, G


@njit(cache=True, no_cpython_wrapper=True)
def joint_forces(MF, MI, q, v):
    """tau_k (nv): the joint springs' and dampers' generalized force at (q, v),
    -k (q_j - q_j0) on each spring's coordinate and -d v on every damped velocity
    (generic.DrakeMechanism's _joint_forces)."""
    nv = MI[H_NV]
    damping = MF[MI[H_F_DAMP] : MI[H_F_DAMP] + nv]
    tau = np.empty(nv)
    for j in range(nv):
        tau[j] = -(damping[j] * v[j])
    o_q, o_v, o_k, o_0 = MI[H_I_SPRQ], MI[H_I_SPRV], MI[H_F_SPRK], MI[H_F_SPRQ0]
    for i in range(MI[H_NSPRING]):
        tau[MI[o_v + i]] -= MF[o_k + i] * (q[MI[o_q + i]] - MF[o_0 + i])
    return tau


@njit(cache=True, no_cpython_wrapper=True)
def planar_dynamics(MF, MI, q, S, s, v):
    """(I*, N, I_m, N_m) (Eq. 1 and the payload sensitivity), S^T M S symmetrized; N holds
    the joint springs and dampers, -S^T tau_k (I_m, N_m do not: they do not scale with the
    payload)."""
    M, Cv = tree_dynamics(MF, MI, q, v)
    inertia = mm(S.T, mm(M, S))
    inertia = 0.5 * (inertia + inertia.T)
    bias = mv(S.T, Cv + mv(M, s))
    if MI[H_JFORCES] != 0:
        bias = bias - mv(S.T, joint_forces(MF, MI, q, v))
    Mm, Cm = payload_tree_dynamics(MF, MI, q, v)
    I_m = mm(S.T, mm(Mm, S))
    I_m = 0.5 * (I_m + I_m.T)
    N_m = mv(S.T, Cm + mv(Mm, s))
    return inertia, bias, I_m, N_m


@njit(cache=True, no_cpython_wrapper=True)
def planar_model_step(MF, MI, phi, phidot, q_start):
    """generic.DrakeMechanism.step compiled; returns as parallel_model_step (y = q)."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    nm = MI[H_NMACRO]
    status, q, it = planar_solve(MF, MI, phi, q_start)
    if status != OK:
        return _failed_step(MI, status, q)
    ok, S, LU, perm = planar_velocity_map(MF, MI, q)
    if not ok:
        return _failed_step(MI, CLOSURE_SINGULAR, q)
    v, s, gdp = planar_acceleration(MF, MI, q, S, LU, perm, phidot)
    u, G = planar_task(MF, MI, q, S)
    inertia, bias, I_m, N_m = planar_dynamics(MF, MI, q, S, s, v)
    pl = phidot.copy()
    pl[nm:] = 0.0
    _, _, h_ll = planar_acceleration(MF, MI, q, S, LU, perm, pl)
    # The virtual closure from the actual one moved to second order along phi_v - phi.
    phi0 = MF[MI[H_F_PHI0] : MI[H_F_PHI0] + n]
    phi_v = phi.copy()
    phi_v[nm:] = phi0[nm:]
    phidot_v = phidot.copy()
    phidot_v[nm:] = 0.0
    dphi = phi_v - phi
    _, s_dphi, _ = planar_acceleration(MF, MI, q, S, LU, perm, dphi)
    q_v = q + mv(S, dphi) + 0.5 * s_dphi
    status, qv, itv = planar_solve(MF, MI, phi_v, q_v)
    if status != OK:
        return _failed_step(MI, status, q)
    ok, Sv, LUv, permv = planar_velocity_map(MF, MI, qv)
    if not ok:
        return _failed_step(MI, CLOSURE_SINGULAR, q)
    _, _, gdpv = planar_acceleration(MF, MI, qv, Sv, LUv, permv, phidot_v)
    uv, Gv = planar_task(MF, MI, qv, Sv)
    U = np.empty(2 * m)
    Ud = np.empty(2 * m)
    H = np.empty(2 * m)
    Gt = np.zeros((2 * m, n))
    udot = mv(G, phidot)
    for i in range(nm, n):
        for r in range(m):
            Gv[r, i] = 0.0
    udotv = mv(Gv, phidot)
    for i in range(m):
        U[i], U[m + i] = u[i], uv[i]
        Ud[i], Ud[m + i] = udot[i], udotv[i]
        H[i], H[m + i] = gdp[i], gdpv[i]
        for j in range(n):
            Gt[i, j] = G[i, j]
            Gt[m + i, j] = Gv[i, j]
    return OK, q, q, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll


@njit(cache=True, no_cpython_wrapper=True)
def planar_reduced_state(MF, MI, phi, phidot, q_start, dm):
    """generic.DrakeMechanism.reduced_state compiled: (status, q, q, v, I*, N), the payload dm
    [kg] heavier than the model's (I* + dm I_m, N + dm N_m)."""
    n = MI[H_NPHI]
    status, q, it = planar_solve(MF, MI, phi, q_start)
    z = np.zeros((n, n))
    if status != OK:
        return status, q, q, np.zeros(MI[H_NV]), z, np.zeros(n)
    ok, S, LU, perm = planar_velocity_map(MF, MI, q)
    if not ok:
        return CLOSURE_SINGULAR, q, q, np.zeros(MI[H_NV]), z, np.zeros(n)
    v, s, _ = planar_acceleration(MF, MI, q, S, LU, perm, phidot)
    M, Cv = tree_dynamics(MF, MI, q, v)
    inertia = mm(S.T, mm(M, S))
    inertia = 0.5 * (inertia + inertia.T)
    bias = mv(S.T, Cv + mv(M, s))
    if MI[H_JFORCES] != 0:
        bias = bias - mv(S.T, joint_forces(MF, MI, q, v))
    if dm != 0.0:
        Mm, Cm = payload_tree_dynamics(MF, MI, q, v)
        I_m = mm(S.T, mm(Mm, S))
        inertia = inertia + dm * (0.5 * (I_m + I_m.T))
        bias = bias + dm * mv(S.T, Cm + mv(Mm, s))
    return OK, q, q, v, inertia, bias


# ------------------------------------------------------------------- the kind dispatchers
@njit(cache=True, inline="always")
def hint_from_q(MF, MI, q):
    """The closure's warm start from a measured plant q (y for the parallel kind, q itself)."""
    if MI[H_KIND] == KIND_PARALLEL:
        return parallel_y_from_q(MF, MI, q)
    return q.copy()


@njit(cache=True)
def home_hint(MF, MI):
    if MI[H_KIND] == KIND_PARALLEL:
        o = MI[H_F_YHOME]
        return MF[o : o + 6].copy()
    o = MI[H_F_QHOME]
    return MF[o : o + MI[H_NQ]].copy()


@njit(cache=True, inline="always")
def model_step(MF, MI, phi, phidot, hint):
    """All of one step's model work (mechanism.step), for either kind."""
    if MI[H_KIND] == KIND_PARALLEL:
        return parallel_model_step(MF, MI, phi, phidot, hint)
    return planar_model_step(MF, MI, phi, phidot, hint)


@njit(cache=True)
def reduced_state(MF, MI, phi, phidot, hint, dm=0.0):
    """What the exact plant needs (mechanism.reduced_state): (status, hint', q, v, I*, N), with
    the payload dm [kg] heavier than the model's."""
    if MI[H_KIND] == KIND_PARALLEL:
        return parallel_reduced_state(MF, MI, phi, phidot, hint, dm)
    return planar_reduced_state(MF, MI, phi, phidot, hint, dm)


@njit(cache=True)
def reduced_state_warm(MF, MI, phi, phidot, q_warm, dm):
    """:func:`reduced_state` from the plant configuration ``q_warm`` (the exact plant's warm
    start), retried from the home closure when Newton fails from it (as ReducedPlant does)."""
    status, y, q, v, inertia, bias = reduced_state(MF, MI, phi, phidot, hint_from_q(MF, MI, q_warm), dm)
    if status != OK:
        status, y, q, v, inertia, bias = reduced_state(MF, MI, phi, phidot, home_hint(MF, MI), dm)
    return status, q, v, inertia, bias


@njit(cache=True)
def plant_derivative(MF, MI, x, actuation, q_warm, dm):
    """The exact plant's xdot = (phidot, I*^-1 (T - N)) at x = (phi, phidot) (Eq. 1), in one
    call; ``actuation`` in the plant's actuator order. Returns (status, xdot)."""
    n = MI[H_NPHI]
    xdot = np.zeros(2 * n)
    if not all_finite(actuation):
        return NON_FINITE, xdot
    phi = x[:n].copy()
    phidot = x[n:].copy()
    status, q, v, inertia, bias = reduced_state_warm(MF, MI, phi, phidot, q_warm, dm)
    if status != OK:
        return status, xdot
    act = MI[MI[H_I_ACT] : MI[H_I_ACT] + n]
    torque = np.empty(n)
    for i in range(n):
        torque[act[i]] = actuation[i]
    a, ok = solve_vec(inertia, torque - bias)
    if not ok:
        return CLOSURE_SINGULAR, xdot
    xdot[:n] = phidot
    xdot[n:] = a
    return OK, xdot
