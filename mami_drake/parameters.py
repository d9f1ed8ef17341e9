"""Frozen parameter sets of the MAMI manipulator, with the paper's values as defaults.

Every number that shapes the mechanism or its model lives here, beside the place of
the paper (or of ``paper-notes.md``) it comes from. Calc methods read these objects;
they hold no numbers of their own.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["FeedbackGains", "MechanismGeometry", "ModelParameters", "TaskGains"]


@dataclass(frozen=True)
class MechanismGeometry:
    """The parallel-type MAMI manipulator of paper section 3.4 (Figure 1 is lost).

    Three identical legs, 120 degrees apart. Leg k from the base: actuated large joint
    at a fixed base point, proximal large link, passive elbow, distal large link,
    actuated small joint, small link, passive joint at vertex k of the plate.
    This is the geometry the SDF file ``models/mami_parallel.sdf`` was generated from
    (``tools/generate_model.py``); at run time the kinematics reads the geometry back
    from the loaded plant, so the SDF stays the single source of truth.
    """

    base_radius: float = 1.6
    """Base points on a circle of this radius [m] (paper-notes 1: G_l, G_s condition ~1.4)."""
    plate_side: float = 1.0
    """Side of the equilateral plate ("upper ternary") [m] (section 3.4)."""
    large_link_length: float = 1.0
    """Proximal and distal large links [m] (section 3.4)."""
    small_link_length: float = 0.05
    """Small links [m] (section 3.4: 5 cm)."""
    vertex_angles_deg: tuple[float, float, float] = (90.0, 210.0, 330.0)
    """Polar angles of the plate vertices at home, one per leg (paper-notes 1)."""
    elbow_side: int = +1
    """+1: every small link turns counter-clockwise from its distal link (same side, paper-notes 1)."""
    large_link_mass: float = 20.0
    """Each large link [kg], thin uniform bar, centre of mass at mid-length (section 3.4)."""
    small_link_mass: float = 5.0
    """Each small link [kg], thin uniform bar (section 3.4)."""
    plate_mass: float = 30.0
    """Plate [kg], uniform triangle, centre of mass at the centroid (section 3.4)."""
    small_joint_limit: float = 0.5
    """Micro range |phi_s - phi_s0| <= this [rad]; keeps the small link >= 60 deg away
    from collinear with its distal link, where G_s would be singular (paper-notes 1)."""

    @property
    def plate_circumradius(self) -> float:
        """Centroid-to-vertex distance of the equilateral plate [m]."""
        return self.plate_side / math.sqrt(3.0)


@dataclass(frozen=True)
class ModelParameters:
    """Overrides applied when the SDF model is loaded (the file itself is not edited).

    ``None`` keeps the value written in the SDF. The plate's rotational inertia is
    scaled with its mass (a uniform plate whose density changes), so the reduced
    dynamics stay affine in the plate mass (paper-notes 3.9).
    """

    time_step: float = 1e-3
    """Discrete SAP plant period [s] (paper-notes 4; the paper's controller rate)."""
    plate_mass: float | None = None
    """Mass of the plate with its payload [kg]; None: the SDF's 30 kg (section 3.4)."""
    payload_error: float = 0.0
    """Relative error of the plate mass: m = m_nominal (1 + payload_error) (section 3.4: +-20 %)."""
    large_link_mass: float | None = None
    """Mass of each large link [kg]; None: the SDF's value."""
    small_link_mass: float | None = None
    """Mass of each small link [kg]; None: the SDF's value."""
    discrete_contact_approximation: str = "sap"
    """Only SAP-family solvers simulate the loop-closure constraints (paper-notes 4)."""

    def replace(self, **changes) -> ModelParameters:
        """A copy with ``changes`` applied (dataclasses.replace)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class FeedbackGains:
    """Gains of the augmented-error law (Eqs. 58-60, 84-85, 110-116).

    The augmented error eps = (e, e_bar) has 6 components; component i gets the double
    closed-loop eigenvalue -lambda_i. A_hat = [[0, I], [K_p, K_v]] (Eqs. 60, 84) with

        K_p = diag(-lambda_i^2)   (Eq. 110)
        K_v = diag(-2 lambda_i)   (Eq. 111 with its sign corrected, paper-notes 3.1:
                                   the printed +2 lambda_i gives eigenvalue +lambda_i)

    and the Lyapunov weight Q = q_scale * blockdiag(diag(lambda_i), I) (Eq. 113; the
    scale s of paper-notes 3.6, 1 reproduces the paper).
    """

    lambdas: tuple[float, ...] = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0)
    """lambda_1..3 = 10 on e, lambda_4..6 = 5 on e_bar [1/s] (Eqs. 115-116)."""
    q_scale: float = 1.0
    """Scale s of Q (Eq. 113); P scales with it (paper-notes 3.6)."""

    def __post_init__(self):
        lam = np.asarray(self.lambdas, dtype=float)
        if lam.shape != (6,) or not np.all(np.isfinite(lam)) or np.any(lam <= 0):
            raise ValueError(f"lambdas must be 6 positive finite numbers, got {self.lambdas!r}")
        if not (math.isfinite(self.q_scale) and self.q_scale > 0):
            raise ValueError(f"q_scale must be positive and finite, got {self.q_scale!r}")

    @functools.cached_property
    def kp_diagonal(self) -> np.ndarray:
        """The diagonal of K_p, -lambda_i^2 (Eq. 110)."""
        return -np.asarray(self.lambdas, dtype=float) ** 2

    @functools.cached_property
    def kv_diagonal(self) -> np.ndarray:
        """The diagonal of K_v, -2 lambda_i (Eq. 111, sign corrected)."""
        return -2.0 * np.asarray(self.lambdas, dtype=float)

    @property
    def K_p(self) -> np.ndarray:
        """diag(-lambda_i^2) (Eq. 110)."""
        return np.diag(-np.asarray(self.lambdas) ** 2)

    @property
    def K_v(self) -> np.ndarray:
        """diag(-2 lambda_i) (Eq. 111, sign corrected: paper-notes 3.1)."""
        return np.diag(-2.0 * np.asarray(self.lambdas))

    @property
    def A_hat(self) -> np.ndarray:
        """[[0, I], [K_p, K_v]] (Eqs. 60, 84): Hurwitz, double eigenvalues -lambda_i."""
        n = len(self.lambdas)
        return np.block([[np.zeros((n, n)), np.eye(n)], [self.K_p, self.K_v]])

    @property
    def Q(self) -> np.ndarray:
        """q_scale * blockdiag(diag(lambda_i), I) (Eq. 113)."""
        n = len(self.lambdas)
        return self.q_scale * np.block(
            [[np.diag(self.lambdas), np.zeros((n, n))], [np.zeros((n, n)), np.eye(n)]]
        )


@dataclass(frozen=True)
class TaskGains:
    """Gains of the 3-dof task-space laws (resolved acceleration, Eqs. 5-6, 11-12).

    eta = u_dd_d - K_v (u_dot - u_dot_d) - K_p (u - u_d), with positive gains here
    (the paper's sign convention for Eq. 11-12 uses u_d - u); the defaults give the
    double eigenvalue -lambda = -10 of the section-3 law's actual-error channel, so
    baseline and augmented-error law are compared at the same bandwidth.
    """

    lambda_e: float = 10.0
    """Closed-loop double eigenvalue on the actual error e [1/s] (Eq. 115)."""
    lambda_virtual: float = 5.0
    """Double eigenvalue on the virtual error e_bar for Proposition 4 [1/s] (Eq. 116)."""

    def __post_init__(self):
        for name in ("lambda_e", "lambda_virtual"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
