"""The model report: degrees of freedom, home pose, Jacobian conditioning, inertia."""

from __future__ import annotations

import numpy as np

from .dynamics import MamiModel

__all__ = ["model_report"]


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
