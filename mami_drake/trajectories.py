"""Desired task trajectories and the workspace check (paper Eqs. 117-119).

:class:`PaperTrajectory` is a Drake source of (u_d, u_d_dot, u_d_ddot) for

    x_d(t) = x_0 + A (1 - cos(2 pi f t)),   y_d(t) = y_0 + A (1 - cos(2 pi f t)),
    theta_d(t) = theta_0                                          (Eqs. 117-119)

with exact derivatives. :func:`inverse_kinematics` is the closed-form inverse of the
mechanism with the small joints at nominal (each leg is then a two-link arm from its
base point to its plate vertex), used to check before a run that a trajectory stays in
the workspace and to start a run from an offset plate pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import LeafSystem

from .kinematics import ClosureError, ClosureSolution, MamiKinematics

__all__ = [
    "TrajectoryParameters",
    "PaperTrajectory",
    "inverse_kinematics",
    "inverse_closure",
    "check_workspace",
]


@dataclass(frozen=True)
class TrajectoryParameters:
    """The paper's desired motion (Eqs. 117-119)."""

    amplitude: float = 0.15
    """A [m] (Eqs. 117-118)."""
    frequency: float = 0.5
    """f [Hz] (section 3.4: 0.5 Hz)."""
    duration: float = 2.0
    """Length of the planned motion [s] (0 <= t <= 2); the pose is held afterwards."""

    def __post_init__(self):
        for name in ("amplitude", "frequency", "duration"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"trajectory {name} must be a finite number, got {v!r}")
        if self.frequency <= 0:
            raise ValueError(f"trajectory frequency must be positive, got {self.frequency!r}")
        if self.duration <= 0:
            raise ValueError(f"trajectory duration must be positive, got {self.duration!r}")

    def evaluate(self, t: float, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
        """(u_d, u_d_dot, u_d_ddot) at time t (9)."""
        A, w = self.amplitude, 2.0 * math.pi * self.frequency
        tt = min(max(t, 0.0), self.duration)
        moving = 0.0 <= t <= self.duration
        p = A * (1.0 - math.cos(w * tt))
        v = A * w * math.sin(w * tt) if moving else 0.0
        a = A * w * w * math.cos(w * tt) if moving else 0.0
        x0, y0, th0 = origin
        return np.array([x0 + p, y0 + p, th0, v, v, 0.0, a, a, 0.0])


class PaperTrajectory(LeafSystem):
    """Source of the desired trajectory of Eqs. 117-119.

    .. pydrake_system::

        name: PaperTrajectory
        output_ports:
        - desired

    Port ``desired``: (u_d, u_d_dot, u_d_ddot) (9).
    """

    def __init__(self, parameters: TrajectoryParameters = TrajectoryParameters(), origin=(0.0, 0.0, 0.0)):
        super().__init__()
        self.parameters = parameters
        self.origin = tuple(float(v) for v in origin)
        self.desired_output = self.DeclareVectorOutputPort(
            "desired",
            9,
            lambda context, output: output.SetFromVector(
                self.parameters.evaluate(context.get_time(), self.origin)
            ),
            prerequisites_of_calc={self.time_ticket()},
        )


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
                leg=k + 1,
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


def check_workspace(
    kinematics: MamiKinematics,
    trajectory: TrajectoryParameters,
    *,
    origin=(0.0, 0.0, 0.0),
    samples_per_second: float = 200.0,
) -> None:
    """Checks that the planned motion is reachable with the small joints at nominal.

    Raises:
        ClosureError: naming the first time at which a leg cannot reach, and the leg.
    """
    n = max(2, int(math.ceil(trajectory.duration * samples_per_second)) + 1)
    for t in np.linspace(0.0, trajectory.duration, n):
        u = trajectory.evaluate(float(t), origin)[:3]
        try:
            inverse_closure(kinematics, u)
        except ClosureError as exc:
            raise exc.prefixed(f"the trajectory leaves the workspace at t={t:.4g} s: ") from exc
