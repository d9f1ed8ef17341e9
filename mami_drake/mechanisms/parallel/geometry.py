"""Frozen parameter sets of the MAMI manipulator, with the paper's values as defaults.

Every number that shapes the mechanism or its model lives here, beside the place of
the paper (or of ``docs/paper-errata.md``) it comes from. Calc methods read these objects;
they hold no numbers of their own.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["MechanismGeometry", "ModelParameters"]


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
    """Base points on a circle of this radius [m] (docs/paper-errata.md §1: G_l, G_s condition ~1.4)."""
    plate_side: float = 1.0
    """Side of the equilateral plate ("upper ternary") [m] (section 3.4)."""
    large_link_length: float = 1.0
    """Proximal and distal large links [m] (section 3.4)."""
    small_link_length: float = 0.05
    """Small links [m] (section 3.4: 5 cm)."""
    vertex_angles_deg: tuple[float, float, float] = (90.0, 210.0, 330.0)
    """Polar angles of the plate vertices at home, one per leg (docs/paper-errata.md §1)."""
    elbow_side: int = +1
    """+1: every small link turns counter-clockwise from its distal link (same side, docs/paper-errata.md §1)."""
    large_link_mass: float = 20.0
    """Each large link [kg], thin uniform bar, centre of mass at mid-length (section 3.4)."""
    small_link_mass: float = 5.0
    """Each small link [kg], thin uniform bar (section 3.4)."""
    plate_mass: float = 30.0
    """Plate [kg], uniform triangle, centre of mass at the centroid (section 3.4)."""
    small_joint_limit: float = 0.5
    """Micro range |phi_s - phi_s0| <= this [rad]; keeps the small link >= 60 deg away
    from collinear with its distal link, where G_s would be singular (docs/paper-errata.md §1)."""

    @property
    def plate_circumradius(self) -> float:
        """Centroid-to-vertex distance of the equilateral plate [m]."""
        return self.plate_side / math.sqrt(3.0)


@dataclass(frozen=True)
class ModelParameters:
    """Overrides applied when the SDF model is loaded (the file itself is not edited).

    ``None`` keeps the value written in the SDF. The plate's rotational inertia is
    scaled with its mass (a uniform plate whose density changes), so the reduced
    dynamics stay affine in the plate mass (docs/paper-errata.md §3.9).
    """

    time_step: float = 1e-3
    """Discrete SAP plant period [s] (docs/paper-errata.md §4; the paper's controller rate)."""
    plate_mass: float | None = None
    """Mass of the plate with its payload [kg]; None: the SDF's 30 kg (section 3.4)."""
    payload_error: float = 0.0
    """Relative error of the plate mass: m = m_nominal (1 + payload_error) (section 3.4: +-20 %)."""
    large_link_mass: float | None = None
    """Mass of each large link [kg]; None: the SDF's value."""
    small_link_mass: float | None = None
    """Mass of each small link [kg]; None: the SDF's value."""
    discrete_contact_approximation: str = "sap"
    """Only SAP-family solvers simulate the loop-closure constraints (docs/paper-errata.md §4)."""

    def replace(self, **changes) -> ModelParameters:
        """A copy with ``changes`` applied (dataclasses.replace)."""
        return dataclasses.replace(self, **changes)
