"""The model report: degrees of freedom, home pose, Jacobian conditioning, inertia.

Also the model's pictures in numbers: the conditioning of G_l, G_s and G~ over a grid
of plate positions (:func:`conditioning_grid`) and the polylines of the legs and the
plate at a configuration (:func:`mechanism_outline`), used by
``notebooks/01_model_and_kinematics.ipynb``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mami_drake.mechanisms.parallel.dynamics import MamiModel
from mami_drake.mechanisms.parallel.kinematics import ClosureError

__all__ = ["ConditioningGrid", "conditioning_grid", "format_report", "mechanism_outline", "model_report"]


def model_report(model: MamiModel) -> dict:
    """Facts about the loaded model at its home pose, as a JSON-ready dict."""
    plant = model.plant
    phi0 = model.phi0
    step = model.step(phi0, np.zeros(6))
    G_l, G_s = step.actual.G_l, step.actual.G_s
    eig = np.linalg.eigvalsh(step.inertia)
    mami = model.mami
    return {
        "model_path": str(mami.model_path),
        "plate_mass_kg": mami.plate_mass,
        "tree_positions": plant.num_positions(),
        "actuators": plant.num_actuators(),
        "loop_constraints": plant.num_constraints(),
        "mobility": plant.num_positions() - 2 * plant.num_constraints(),
        "actuator_order": [
            plant.get_joint_actuator(a).joint().name()
            for a in plant.GetJointActuatorIndices(mami.model_instance)
        ],
        "home_pose_xy_theta": step.actual.u.round(12).tolist(),
        "home_closure_residual_m": step.actual.solution.residual,
        "cond_G_l": float(np.linalg.cond(G_l)),
        "cond_G_s": float(np.linalg.cond(G_s)),
        "cond_G_tilde": float(np.linalg.cond(step.G_tilde)),
        "gain_ratio_G_l_over_G_s": float(np.linalg.norm(G_l, 2) / np.linalg.norm(G_s, 2)),
        "inertia_eigenvalues": eig.tolist(),
        "small_joint_limits_rad": [
            [float(j.position_lower_limits()[0]), float(j.position_upper_limits()[0])]
            for j in mami.small_joints
        ],
    }


def format_report(report: dict) -> str:
    lines = ["mami-drake model report"]
    for key, value in report.items():
        if isinstance(value, float):
            value = f"{value:.6g}"
        elif isinstance(value, list) and value and isinstance(value[0], float):
            value = "[" + ", ".join(f"{v:.6g}" for v in value) + "]"
        lines.append(f"  {key}: {value}")
    return "\n".join(lines)


@dataclass(frozen=True)
class ConditioningGrid:
    """2-norm condition numbers of the task Jacobians over a grid of plate positions.

    Attributes:
        xs, ys: the grid's plate positions [m]; theta: the plate orientation [rad].
        cond_G_l, cond_G_s, cond_G_tilde: arrays of shape (len(ys), len(xs)) (row = y),
            NaN where the pose is out of reach with the small joints at ``phi_s``.
        residual: max loop-closure residual over the reachable grid points [m].
    """

    xs: np.ndarray
    ys: np.ndarray
    theta: float
    cond_G_l: np.ndarray
    cond_G_s: np.ndarray
    cond_G_tilde: np.ndarray
    residual: float

    @property
    def reachable(self) -> np.ndarray:
        return np.isfinite(self.cond_G_tilde)


def conditioning_grid(model: MamiModel, xs, ys, *, theta: float = 0.0, phi_s=None) -> ConditioningGrid:
    """cond(G_l), cond(G_s), cond(G~) at plate poses (x, y, theta) over the grid xs x ys.

    Each pose is placed by :func:`~mami_drake.mechanisms.parallel.inverse.inverse_kinematics` (small joints
    at ``phi_s``, nominal by default) and evaluated by :meth:`MamiModel.step`; unreachable
    poses (a leg too short or too long, or a closure that fails) are NaN.
    """
    from mami_drake.mechanisms.parallel.inverse import inverse_closure

    xs = np.asarray(xs, dtype=float)
    ys = np.asarray(ys, dtype=float)
    shape = (len(ys), len(xs))
    c_l, c_s, c_t = np.full(shape, np.nan), np.full(shape, np.nan), np.full(shape, np.nan)
    worst = 0.0
    zero = np.zeros(6)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            try:
                # The closed form places the plate (and the elbows) on the home assembly mode.
                sol = inverse_closure(model.kinematics, [x, y, theta], phi_s)
                step = model.step(sol.phi, zero, hint=sol)
            except ClosureError:
                continue  # outside the workspace: a leg too short or too long
            if not np.allclose(step.actual.u, [x, y, theta], atol=1e-6):
                continue  # the closure found another assembly mode: not this pose
            c_l[i, j] = np.linalg.cond(step.actual.G_l)
            c_s[i, j] = np.linalg.cond(step.actual.G_s)
            c_t[i, j] = np.linalg.cond(step.G_tilde)
            worst = max(worst, step.actual.solution.residual)
    return ConditioningGrid(xs, ys, float(theta), c_l, c_s, c_t, worst)


def mechanism_outline(model: MamiModel, phi, guess=None) -> dict:
    """Points of the assembled mechanism at ``phi``, in the plane [m].

    Returns ``{"legs": [array (5, 2) per leg: base, elbow, small joint, small-link tip,
    plate vertex], "plate": array (4, 2) (closed triangle), "pose": u, "residual": r}``.
    The tip and the vertex coincide when the loop is closed (legs 2 and 3 are closed by
    constraints, leg 1 by the tree).
    """
    mami = model.mami
    plant = model.plant
    sol = model.solve_closure(phi, guess)
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, sol.q)
    world = plant.world_frame()

    def at(frame):
        return frame.CalcPoseInWorld(ctx).translation()[:2] if frame is not world else np.zeros(2)

    legs = []
    for k in range(len(mami.large_joints)):
        legs.append(np.array([
            at(mami.large_joints[k].frame_on_child()),
            at(mami.elbow_joints[k].frame_on_child()),
            at(mami.small_joints[k].frame_on_child()),
            at(mami.tip_frames[k]),
            at(mami.vertex_frames[k]),
        ]))
    verts = np.array([at(f) for f in mami.vertex_frames])
    return {"legs": legs, "plate": np.vstack([verts, verts[:1]]), "pose": sol.pose.copy(),
            "residual": sol.residual}
