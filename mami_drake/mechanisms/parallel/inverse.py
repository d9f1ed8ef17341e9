"""The closed-form inverse of the parallel mechanism: the plate pose in, phi and elbows out.

With the small joints fixed, each leg is a two-link arm from its base point to its plate
vertex whose second link is the rigid pair distal + small link; the elbow is kept on its
home side. Newton then only polishes the residual to the solver's tolerance, so the result
is on the home assembly mode even far from home, where Newton from the home pose can fail.
"""

from __future__ import annotations

import math

import numpy as np

from mami_drake.mechanisms.base import ClosureError, ClosureSolution
from mami_drake.mechanisms.parallel.kinematics import MamiKinematics

__all__ = ["inverse_kinematics", "inverse_closure"]


def inverse_kinematics(kinematics: MamiKinematics, u, phi_s=None) -> np.ndarray:
    """phi = (phi_l, phi_s) placing the plate at pose u; see :func:`inverse_closure`."""
    return _inverse(kinematics, u, phi_s)[0]


def inverse_closure(kinematics: MamiKinematics, u, phi_s=None) -> ClosureSolution:
    """The whole assembled configuration with the plate at pose u (small joints at phi_s).

    The closed form gives phi and the elbows; Newton then only polishes the residual to
    the solver's tolerance (one or two steps), so the result is on the home assembly mode
    even far from home, where Newton from the home pose can fail or change mode.
    """
    phi, q_e = _inverse(kinematics, u, phi_s)
    y = np.concatenate([q_e, np.asarray(u, dtype=float)])
    return kinematics.solve_closure(phi, y)


def _inverse(kinematics: MamiKinematics, u, phi_s=None) -> tuple[np.ndarray, np.ndarray]:
    """phi = (phi_l, phi_s) placing the plate at pose u with the small joints at phi_s.

    Closed form: with phi_s fixed, each leg is a two-link arm whose second link is the
    rigid pair distal + small link; the elbow is kept on its home side.

    Raises:
        ClosureError: a leg cannot reach its vertex (names the leg and the shortfall).
    """
    u = np.asarray(u, dtype=float)
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        raise ValueError(f"pose u must be 3 finite numbers (x, y, theta), got {u}")
    kin = kinematics
    phi_s = np.zeros(3) if phi_s is None else np.asarray(phi_s, dtype=float)
    ct, st = math.cos(u[2]), math.sin(u[2])
    phi_l = np.empty(3)
    q_e = np.empty(3)
    for k in range(3):
        L1, L2, Ls = kin.lengths[k]
        a1, a2, a3 = kin.home_angles[k]
        rel = a3 - a2 + phi_s[k]
        w = np.array([L2 + Ls * math.cos(rel), Ls * math.sin(rel)])
        ell = float(np.hypot(*w))
        v = kin.vertices_P[k]
        V = u[:2] + np.array([ct * v[0] - st * v[1], st * v[0] + ct * v[1]])
        d_vec = V - kin.base[k]
        d = float(np.hypot(*d_vec))
        if d > L1 + ell or d < abs(L1 - ell):
            short = d - (L1 + ell) if d > L1 + ell else abs(L1 - ell) - d
            raise ClosureError(
                f"leg {k + 1} cannot reach its plate vertex at pose {np.array2string(u, precision=4)}: "
                f"base-to-vertex distance {d:.4f} m is outside its reach "
                f"[{abs(L1 - ell):.4f}, {L1 + ell:.4f}] m by {short:.3g} m",
                loop=k + 1,
                residual=short,
                phi=np.full(6, np.nan),
            )
        # Home branch: the elbow's side of the base-to-vertex line at home.
        E_home = kin.base[k] + L1 * np.array([math.cos(a1), math.sin(a1)])
        home_tip = E_home + np.array(
            [
                L2 * math.cos(a2) + Ls * math.cos(a3),
                L2 * math.sin(a2) + Ls * math.sin(a3),
            ]
        )
        h = home_tip - kin.base[k]
        side = np.sign(h[0] * (E_home - kin.base[k])[1] - h[1] * (E_home - kin.base[k])[0])
        cos_b = (L1**2 + d**2 - ell**2) / (2 * L1 * d)
        beta = math.acos(max(-1.0, min(1.0, cos_b)))
        base_angle = math.atan2(d_vec[1], d_vec[0])
        alpha1 = base_angle + side * beta
        phi_l[k] = math.atan2(math.sin(alpha1 - a1), math.cos(alpha1 - a1))
        # The elbow: the rigid pair distal + small link points from E to V, rotated back
        # by the angle of w; q_e = alpha2 - alpha1 - (a2 - a1).
        E = kin.base[k] + L1 * np.array([math.cos(alpha1), math.sin(alpha1)])
        alpha2 = math.atan2(V[1] - E[1], V[0] - E[0]) - math.atan2(w[1], w[0])
        d_e = alpha2 - alpha1 - (a2 - a1)
        q_e[k] = math.atan2(math.sin(d_e), math.cos(d_e))
    return np.concatenate([phi_l, phi_s]), q_e
