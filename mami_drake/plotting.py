"""Figures of a run or a comparison, one colour per controller across all figures.

The paper's Figs. 3-12 (lost in extraction) are: 3-5 the x, y and orientation errors
at the end effector, 6-8 the motion of the small joints phi_2, phi_4, phi_6, 9-11 the
torques at those joints and 12 the norm of the total torque. :func:`paper_figures`
draws their analogues from logs.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["CONTROLLER_STYLES", "label_of", "paper_figures", "run_figure", "style_of"]

CONTROLLER_STYLES = {
    "resolved_acceleration": dict(color="#d62728", label="resolved acceleration (Luh 1980)", ls="-"),
    "minimum_torque": dict(color="#8c564b", label="min-norm torque (Prop. 2)", ls="-."),
    "mami_decomposition": dict(color="#9467bd", label="MAMI decomposition (Prop. 4)", ls="--"),
    "stabilizing": dict(color="#ff7f0e", label="$T^s$ alone (Eq. 86)", ls="--"),
    "robust": dict(color="#1f77b4", label="robust $T^s+T^r$ (Thm. 1)", ls="-"),
    "robust_interval": dict(color="#2ca02c", label="robust, interval bounds", ls=":"),
    "robust_paper": dict(color="#7f7f7f", label="robust, paper form", ls=":"),
}


def style_of(key: str) -> dict:
    """Colour and line style of a controller key (fallback: grey)."""
    return CONTROLLER_STYLES.get(key, dict(color="#17becf", label=key, ls="-"))


def label_of(key: str) -> str:
    return style_of(key)["label"]


# (paper figure number, title, file name, function of a log, y label)
_PAPER_FIGS = [
    (3, "X-direction error at end effector", "fig03_x_error.png", lambda L: 1e3 * L["e"][:, 0], "$e_x$ [mm]"),
    (4, "Y-direction error at end effector", "fig04_y_error.png", lambda L: 1e3 * L["e"][:, 1], "$e_y$ [mm]"),
    (
        5,
        "Orientation error at end effector",
        "fig05_theta_error.png",
        lambda L: 1e3 * L["e"][:, 2],
        r"$e_\theta$ [mrad]",
    ),
    (6, r"Motion of small joint $\phi_2$", "fig06_phi2.png", lambda L: L["phi"][:, 3], r"$\phi_2$ [rad]"),
    (7, r"Motion of small joint $\phi_4$", "fig07_phi4.png", lambda L: L["phi"][:, 4], r"$\phi_4$ [rad]"),
    (8, r"Motion of small joint $\phi_6$", "fig08_phi6.png", lambda L: L["phi"][:, 5], r"$\phi_6$ [rad]"),
    (
        9,
        r"Required torque at $\phi_2$",
        "fig09_torque_phi2.png",
        lambda L: L["torque"][:, 3],
        r"$T_{\phi_2}$ [N m]",
    ),
    (
        10,
        r"Required torque at $\phi_4$",
        "fig10_torque_phi4.png",
        lambda L: L["torque"][:, 4],
        r"$T_{\phi_4}$ [N m]",
    ),
    (
        11,
        r"Required torque at $\phi_6$",
        "fig11_torque_phi6.png",
        lambda L: L["torque"][:, 5],
        r"$T_{\phi_6}$ [N m]",
    ),
    (
        12,
        r"Norm of the total torque $\|T_\phi\|_2$",
        "fig12_torque_norm.png",
        lambda L: np.linalg.norm(L["torque"], axis=1),
        r"$\|T_\phi\|_2$ [N m]",
    ),
]


def _finish(fig, ax, path: Path, title: str):
    ax.set_xlabel("time $t$ [s]")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def paper_figures(logs: dict[str, dict], out_dir: str | Path, *, subtitle: str = "") -> list[Path]:
    """Analogues of Figs. 3-12 from ``{controller key: log}``; returns the PNG paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for number, title, fname, fn, ylabel in _PAPER_FIGS:
        fig, ax = plt.subplots(figsize=(8.6, 3.6))
        for key, log in logs.items():
            st = style_of(key)
            ax.plot(log["t"], fn(log), color=st["color"], ls=st["ls"], lw=1.4, label=st["label"])
        ax.set_ylabel(ylabel)
        if 6 <= number <= 8:
            ax.axhline(0.0, color="k", lw=0.6)
        full = f"Fig. {number} analogue: {title}" + (f"\n{subtitle}" if subtitle else "")
        path = out / fname
        _finish(fig, ax, path, full)
        paths.append(path)
    return paths


def run_figure(log: dict, path: str | Path, *, key: str = "robust", title: str = "", gains=None) -> Path:
    """One run on one page: errors, small joints, torque norm, V and the bounds.

    With ``gains`` (a FeedbackGains), V is drawn under its Theorem 1 bound (Eq. 94).
    """
    path = Path(path)
    st = style_of(key)
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    t = log["t"]
    ax = axes[0, 0]
    for i, (name, ls) in enumerate(zip(("x", "y"), ("-", "--"), strict=True)):
        ax.plot(t, 1e3 * log["e"][:, i], color=st["color"], ls=ls, label=f"$e_{name}$ [mm]")
    ax.plot(t, 1e3 * log["e"][:, 2], color="k", ls=":", label=r"$e_\theta$ [mrad]")
    ax.set_ylabel("end-effector error [mm, mrad]")
    ax = axes[0, 1]
    for i, ls in enumerate(("-", "--", ":")):
        ax.plot(t, log["phi"][:, 3 + i], color=st["color"], ls=ls, label=rf"$\phi_{2 * i + 2}$")
    ax.set_ylabel("small joints [rad]")
    ax = axes[1, 0]
    ax.plot(t, np.linalg.norm(log["torque"], axis=1), color=st["color"], label=r"$\|T_\phi\|$")
    ax.plot(t, np.linalg.norm(log["torque_robust"], axis=1), color="k", ls="--", label=r"$\|T^r\|$")
    ax.set_ylabel("torque [N m]")
    ax = axes[1, 1]
    ax.semilogy(t, np.maximum(log["V"], 1e-16), color=st["color"], label="$V$")
    if gains is not None:
        from .analysis import lyapunov_constants, v_bound

        c = lyapunov_constants(gains)
        ax.semilogy(
            t, v_bound(t, log["V"][0], t[0], c.delta_m), color="k", lw=1.0, label="bound on $V$ (Eq. 94)"
        )
    if np.any(log["beta"] > 0):
        ax.semilogy(t, np.maximum(log["beta"], 1e-16), color="k", ls="--", label=r"$\beta$")
        ax.semilogy(t, np.maximum(log["z_norm"], 1e-16), color="gray", ls=":", label=r"$\|z\|$")
    ax.set_ylabel("V, bounds [-]")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("time $t$ [s]")
    fig.suptitle(title or st["label"])
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
