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

__all__ = [
    "CONTROLLER_STYLES",
    "envelope_ensemble_figure",
    "error_norm_figure",
    "label_of",
    "paper_figures",
    "run_figure",
    "style_of",
    "tradeoff_figure",
]

CONTROLLER_STYLES = {
    "resolved_acceleration": dict(color="#d62728", label="resolved acceleration (Luh 1980)", ls="-"),
    "minimum_torque": dict(color="#8c564b", label="min-norm torque (Prop. 2)", ls="-."),
    "mami_decomposition": dict(color="#9467bd", label="MAMI decomposition (Prop. 4)", ls="--"),
    "stabilizing": dict(color="#ff7f0e", label="$T^s$ alone (Eq. 86)", ls="--"),
    "robust": dict(color="#1f77b4", label="robust $T^s+T^r$ (Thm. 1)", ls="-"),
    "robust_interval": dict(color="#2ca02c", label="robust, interval bounds", ls=":"),
    "robust_paper": dict(color="#7f7f7f", label="robust, paper form", ls=":"),
    "adaptive": dict(color="#000000", label="adaptive (estimate + robust)", ls="-"),
}


def style_of(key: str) -> dict:
    """Colour and line style of a controller key; a law without a style of its own gets
    its registered label in a fallback colour."""
    if key in CONTROLLER_STYLES:
        return CONTROLLER_STYLES[key]
    from mami_drake.control.laws import LAWS

    label = LAWS[key].label if key in LAWS else key
    return dict(color="#17becf", label=label, ls="-")


def label_of(key: str) -> str:
    return style_of(key)["label"]


def _joint_tex(label: str) -> str:
    """LaTeX of a joint label: "phi_2" -> $\\phi_2$, any other name as text."""
    if label.startswith("phi_"):
        return rf"$\phi_{{{label[4:]}}}$"
    return label.replace("_", " ")


def _n_macro(log) -> int:
    return int(log["n_macro"]) if "n_macro" in log else log["phi"].shape[1] // 2


def _prismatic(log) -> np.ndarray:
    """Which of phi's entries slide (phi in m, effort in N); a log without the field: none."""
    from mami_drake.metrics import joint_kinds

    return joint_kinds(log)


def _small_joint_labels(log) -> list[str]:
    n_macro = _n_macro(log)
    if "phi_labels" in log:
        return [str(x) for x in np.asarray(log["phi_labels"])[n_macro:]]
    return [f"small joint {k + 1}" for k in range(log["phi"].shape[1] - n_macro)]


def _paper_figs(log) -> list:
    """(paper figure number, title, file name, function of a log, y label) of Figs. 3-12.

    Figs. 6-11 are one per small joint (the paper's three: phi_2, phi_4, phi_6), numbered
    on from 6; the torque norm is the last figure (the paper's 12).
    """
    figs = [
        (3, "X-direction error at end effector", "fig03_x_error.png", lambda L: 1e3 * L["e"][:, 0], "$e_x$ [mm]"),
        (4, "Y-direction error at end effector", "fig04_y_error.png", lambda L: 1e3 * L["e"][:, 1], "$e_y$ [mm]"),
        (5, "Orientation error at end effector", "fig05_theta_error.png", lambda L: 1e3 * L["e"][:, 2],
         r"$e_\theta$ [mrad]"),
    ]
    n_macro = _n_macro(log)
    labels = _small_joint_labels(log)
    n_s = len(labels)
    for k, label in enumerate(labels):
        col = n_macro + k
        tex, slug = _joint_tex(label), label.replace("_", "")
        figs.append((6 + k, f"Motion of small joint {tex}", f"fig{6 + k:02d}_{slug}.png",
                     lambda L, c=col: L["phi"][:, c], f"{tex} [rad]"))
    for k, label in enumerate(labels):
        col = n_macro + k
        tex, slug = _joint_tex(label), label.replace("_", "")
        figs.append((6 + n_s + k, f"Required torque at {tex}", f"fig{6 + n_s + k:02d}_torque_{slug}.png",
                     lambda L, c=col: L["torque"][:, c], f"$T$ at {tex} [N m]"))
    figs.append((6 + 2 * n_s, r"Norm of the total torque $\|T_\phi\|_2$",
                 f"fig{6 + 2 * n_s:02d}_torque_norm.png",
                 lambda L: np.linalg.norm(L["torque"], axis=1), r"$\|T_\phi\|_2$ [N m]"))
    return figs


TITLE_CHARS_PER_INCH = 11.5
"""How many characters of a 9 pt title fit in one inch of figure width (DejaVu Sans, measured
with margin): titles are wrapped to the figure's width with it, so none is clipped."""


def _wrapped(title: str, fig, fontsize: float = 9.0) -> str:
    """``title`` wrapped, line by line, to the width of ``fig`` (see :data:`TITLE_CHARS_PER_INCH`)."""
    import textwrap

    width = max(20, int(fig.get_figwidth() * TITLE_CHARS_PER_INCH * 9.0 / fontsize))
    out = []
    for line in title.split("\n"):
        # break between the comma-separated settings ("SAP plant h = 0.001 s" stays whole)
        current = ""
        for part in line.split(", "):
            joined = f"{current}, {part}" if current else part
            if len(joined) <= width or not current:
                current = joined
            else:
                out.append(current + ",")
                current = part
        out.extend(textwrap.wrap(current, width) or [""])
    return "\n".join(out)


def _finish(fig, ax, path: Path, title: str):
    ax.set_xlabel("time $t$ [s]")
    # A figure title, centred on the page and wrapped to its width: an axes title over an axes
    # that shares the page with its legend is clipped at both edges once it is long.
    fig.suptitle(_wrapped(title, fig, 9.0), fontsize=9.0)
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
    first = next(iter(logs.values()))
    n_s = first["phi"].shape[1] - _n_macro(first)
    for number, title, fname, fn, ylabel in _paper_figs(first):
        fig, ax = plt.subplots(figsize=(8.6, 3.6))
        for key, log in logs.items():
            st = style_of(key)
            ax.plot(log["t"], fn(log), color=st["color"], ls=st["ls"], lw=1.4, label=st["label"])
        ax.set_ylabel(ylabel)
        if 6 <= number < 6 + n_s:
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
    adaptive = "m_hat" in log
    rows = 3 if adaptive else 2
    fig, axes = plt.subplots(rows, 2, figsize=(10, 3.25 * rows), sharex=True)
    t = log["t"]
    ax = axes[0, 0]
    for i, (name, ls) in enumerate(zip(("x", "y"), ("-", "--"), strict=True)):
        ax.plot(t, 1e3 * log["e"][:, i], color=st["color"], ls=ls, label=f"$e_{name}$ [mm]")
    ax.plot(t, 1e3 * log["e"][:, 2], color="k", ls=":", label=r"$e_\theta$ [mrad]")
    ax.set_ylabel("end-effector error [mm, mrad]")
    ax = axes[0, 1]
    n_macro = _n_macro(log)
    slides = _prismatic(log)
    micro_slides = slides[n_macro:]
    if not micro_slides.any():
        for i, label in enumerate(_small_joint_labels(log)):
            ax.plot(t, log["phi"][:, n_macro + i], color=st["color"], ls=("-", "--", ":", "-.")[i % 4],
                    label=_joint_tex(label))
        ax.set_ylabel("small joints [rad]")
    else:  # slides in mm, rotations in mrad: each joint's line names its unit
        for i, label in enumerate(_small_joint_labels(log)):
            unit = "mm" if micro_slides[i] else "mrad"
            ax.plot(t, 1e3 * log["phi"][:, n_macro + i], color=st["color"], ls=("-", "--", ":", "-.")[i % 4],
                    label=f"{_joint_tex(label)} [{unit}]")
        units = sorted({"mm" if p else "mrad" for p in micro_slides}, key=("mm", "mrad").index)
        ax.set_ylabel(f"small joints [{', '.join(units)}]")
    ax = axes[1, 0]
    if not slides.any():
        ax.plot(t, np.linalg.norm(log["torque"], axis=1), color=st["color"], label=r"$\|T_\phi\|$")
        if "torque_robust" in log:
            ax.plot(t, np.linalg.norm(log["torque_robust"], axis=1), color="k", ls="--", label=r"$\|T^r\|$")
        ax.set_ylabel("torque [N m]")
    else:  # the revolute joints' torques [N m] and the prismatic joints' forces [N] apart
        torque = np.asarray(log["torque"])
        robust = np.asarray(log["torque_robust"]) if "torque_robust" in log else None
        for sel, name, unit, ls in ((~slides, "T", "N m", "-"), (slides, "F", "N", "-.")):
            if not sel.any():
                continue
            ax.plot(t, np.linalg.norm(torque[:, sel], axis=1), color=st["color"], ls=ls,
                    label=rf"$\|{name}_\phi\|$ [{unit}]")
            if robust is not None:
                ax.plot(t, np.linalg.norm(robust[:, sel], axis=1), color="k", ls="--" if ls == "-" else ":",
                        label=rf"$\|{name}^r\|$ [{unit}]")
        ax.set_ylabel("torque [N m], force [N]" if (~slides).any() else "force [N]")
    ax = axes[1, 1]
    ax.semilogy(t, np.maximum(log["V"], 1e-16), color=st["color"], label="$V$")
    if gains is not None:
        from mami_drake.analysis import lyapunov_constants, v_bound

        c = lyapunov_constants(gains)
        ax.semilogy(
            t, v_bound(t, log["V"][0], t[0], c.delta_m), color="k", lw=1.0, label="bound on $V$ (Eq. 94)"
        )
        # Corollary 1 on the same axes: ||eps|| [m, rad] under sqrt(2 V_bound / lambda_min(P)).
        from mami_drake.analysis import eps_envelope

        eps_norm = np.linalg.norm(log["eps"], axis=1)
        ax.semilogy(t, np.maximum(eps_norm, 1e-16), color="#2ca02c", lw=1.0, label=r"$\|\varepsilon\|$")
        ax.semilogy(
            t, eps_envelope(t, log["V"][0], t[0], c), color="#2ca02c", ls="-.", lw=1.0,
            label=r"envelope of $\|\varepsilon\|$ (Cor. 1)",
        )
    if "beta" in log and np.any(log["beta"] > 0):
        ax.semilogy(t, np.maximum(log["beta"], 1e-16), color="k", ls="--", label=r"$\beta$")
        ax.semilogy(t, np.maximum(log["z_norm"], 1e-16), color="gray", ls=":", label=r"$\|z\|$")
    ax.set_ylabel(r"V, bounds [-]; $\|\varepsilon\|$ [m, rad]" if gains is not None else "V, bounds [-]")
    # Runs start on the trajectory (V(0) ~ 1e-27): show eight decades below the top only.
    top = max(line.get_ydata().max() for line in ax.get_lines())
    ax.set_ylim(bottom=1e-8 * top)
    if adaptive:
        _estimate_panels(axes[2, 0], axes[2, 1], log, color=st["color"])
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        if ax.get_legend() is None:
            ax.legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time $t$ [s]")
    fig.suptitle(_wrapped(title or st["label"], fig, 9.0), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


ESTIMATE_ZOOM_FROM = 0.1
"""The zoomed inset of the payload estimate starts at this fraction of the run: past the first
hold, where the estimate jumps from the nominal mass (Figs. of ``run.png``)."""


def _estimate_panels(ax_mass, ax_rel, log: dict, *, color: str) -> None:
    """The payload estimate m_hat +- rho (with an inset where the band is visible) and its
    relative error, where an exactly zero error is a gap, said in the legend, not a floor."""
    t = np.asarray(log["t"])
    m_hat, radius = np.asarray(log["m_hat"]), np.asarray(log["radius"])
    m_true = float(log["payload_mass_true"]) if "payload_mass_true" in log else None

    def draw(ax, labels: bool):
        ax.fill_between(t, m_hat - radius, m_hat + radius, color=color, alpha=0.25, lw=0,
                        label=r"$\hat m \pm \rho$" if labels else None)
        ax.plot(t, m_hat, color=color, lw=1.2, label=r"$\hat m$" if labels else None)
        if m_true is not None:
            ax.axhline(m_true, color="k", ls="--", lw=1.0, label="true mass" if labels else None)

    draw(ax_mass, True)
    ax_mass.set_ylabel("payload estimate [kg]")
    ax_mass.legend(fontsize=8, loc="lower left")  # the inset takes the lower right
    # rho is ~1e-3 of m_hat once the motion excites the estimate: invisible next to the first
    # hold's jump, so the later part is drawn again, zoomed to a few rho about the estimate.
    late = t >= t[0] + ESTIMATE_ZOOM_FROM * (t[-1] - t[0])
    if np.count_nonzero(late) > 1:
        lo = np.min(m_hat[late] - radius[late])
        hi = np.max(m_hat[late] + radius[late])
        if m_true is not None:
            lo, hi = min(lo, m_true), max(hi, m_true)
        pad = 0.5 * max(hi - lo, 1e-9 * max(abs(hi), 1.0))
        inset = ax_mass.inset_axes([0.45, 0.1, 0.52, 0.5])
        draw(inset, False)
        inset.set_xlim(t[late][0], t[-1])
        inset.set_ylim(lo - pad, hi + pad)
        inset.tick_params(labelsize=6)
        inset.ticklabel_format(axis="y", useOffset=False)
        inset.set_title(f"from t = {t[late][0]:.2g} s", fontsize=6)
        inset.grid(True, alpha=0.3)
    if m_true is not None:
        rel = np.abs(m_hat - m_true) / m_true
        exact = rel == 0.0
        label = r"$|\hat m - m| / m$"
        if np.any(exact):
            label += f" (gaps: exactly 0, {np.mean(exact):.0%} of samples)"
        ax_rel.semilogy(t, np.where(exact, np.nan, rel), color=color, label=label)
    ax_rel.semilogy(t, np.where(radius > 0, radius / m_hat, np.nan), color="k", ls="--",
                    label=r"$\rho / \hat m$")
    ax_rel.set_ylabel("relative [-]")


def error_norm_figure(logs: dict[str, dict], path: str | Path, *, title: str = "",
                      missing: dict[str, str] | None = None) -> Path:
    """||e_xy(t)|| of every controller on a log scale (``logs``: key -> dict with t, e).

    ``missing``: controller key -> why it has no curve ("refused: ...", "not run"); each gets
    a legend entry saying so, so that no controller is silently absent.
    """
    path = Path(path)
    fig, ax = plt.subplots(figsize=(8.6, 4.2))
    for key, log in logs.items():
        st = style_of(key)
        e = np.linalg.norm(np.asarray(log["e"])[:, :2], axis=1)
        # an exactly zero error (the start, on the trajectory) is a gap, not a floor that looks like data
        ax.semilogy(log["t"], np.where(e > 0.0, 1e6 * e, np.nan), color=st["color"], ls=st["ls"], lw=1.3,
                    label=st["label"])
    # The first samples start from 0 (1e-10 um and less): four decades below the smallest
    # curve's peak is what is worth seeing; lower values leave the axes, with no floor drawn.
    peaks = [np.nanmax(line.get_ydata()) for line in ax.get_lines() if len(line.get_ydata())]
    if peaks:
        ax.set_ylim(bottom=1e-4 * min(peaks))
    for key, why in (missing or {}).items():
        st = style_of(key)
        ax.plot([], [], color=st["color"], ls=st["ls"], lw=1.3, alpha=0.35,
                label=_wrapped_legend(f"{st['label']}: {why}"))
    ax.set_ylabel(r"$\|e_{xy}\|$ [um]")
    _finish(fig, ax, path, title or "plate position error")
    return path


def _wrapped_legend(text: str, width: int = 44) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def envelope_ensemble_figure(runs: list[dict], path: str | Path, *, title: str = "") -> Path:
    """Every run's ||eps(t)|| under its own Corollary 1 envelope (log scale).

    ``runs``: dicts with ``t``, ``eps_norm``, ``envelope`` (arrays) and ``inside`` (bool).
    Runs that leave their envelope are drawn in red; the envelopes are thin grey.
    """
    path = Path(path)
    fig, ax = plt.subplots(figsize=(8.6, 4.6))
    n_out = 0
    for k, r in enumerate(runs):
        first = k == 0
        ax.semilogy(r["t"], r["envelope"], color="0.55", lw=0.6, alpha=0.7,
                    label=r"envelope $\sqrt{2 V_b(t) / \lambda_{min}(P)}$" if first else None)
        inside = bool(r["inside"])
        n_out += not inside
        ax.semilogy(r["t"], np.maximum(r["eps_norm"], 1e-12), color="#1f77b4" if inside else "#d62728",
                    lw=0.8, alpha=0.8, label=r"$\|\varepsilon(t)\|$ of a run" if first else None)
    if n_out:
        ax.plot([], [], color="#d62728", label=f"outside its envelope ({n_out})")
    ax.set_ylabel(r"$\|\varepsilon\|$ [m, rad]")
    _finish(fig, ax, path, title or f"{len(runs)} runs under their Corollary 1 envelopes")
    return path


def tradeoff_figure(rows: list[dict], path: str | Path, *, title: str = "") -> Path:
    """The scale s of Q against the guaranteed bound, peak error, peak torque and TV(T).

    ``rows``: dicts with ``q_scale``, ``time_step``, ``payload_error``, ``eps_bound_projected``,
    ``peak_position_error``, ``peak_torque_norm``, ``torque_total_variation``,
    ``saturated_fraction`` and ``v_bound_holds``. One line per (rate, payload error); a
    large open marker where the V bound was violated.
    """
    path = Path(path)
    fig, axes = plt.subplots(2, 2, figsize=(10.5, 7.0), sharex=True)
    keys = sorted({(r["time_step"], r["payload_error"]) for r in rows}, key=lambda k: (-k[0], -k[1]))
    rates = sorted({k[0] for k in keys}, reverse=True)
    styles = {k: dict(color=f"C{rates.index(k[0])}", ls="-" if k[1] >= 0 else "--") for k in keys}
    panels = [
        (axes[0, 0], "peak_position_error", 1e3, "peak position error [mm]"),
        (axes[0, 1], "peak_torque_norm", 1.0, r"peak $\|T\|$ [N m]"),
        (axes[1, 0], "torque_total_variation", 1.0, r"total variation of $T$ [N m]"),
        (axes[1, 1], "saturated_fraction", 1.0, r"fraction of steps with $\|z\| > 1$"),
    ]
    for ax, name, scale, ylabel in panels:
        for key in keys:
            sel = sorted((r for r in rows if (r["time_step"], r["payload_error"]) == key),
                         key=lambda r: r["q_scale"])
            s = np.array([r["q_scale"] for r in sel])
            y = np.array([r[name] for r in sel]) * scale
            ok = np.array([bool(r["v_bound_holds"]) for r in sel])
            ax.plot(s, y, marker="o", ms=4, label=f"{1 / key[0]:g} Hz, payload {key[1]:+.0%}", **styles[key])
            if np.any(~ok):
                ax.plot(s[~ok], y[~ok], ls="none", marker="o", ms=9, mfc="none", mec="k")
        ax.set_xscale("log")
        if name != "saturated_fraction":
            ax.set_yscale("log")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    guaranteed = sorted({(r["q_scale"], r["eps_bound_projected"]) for r in rows})
    axes[0, 0].plot([g[0] for g in guaranteed], [1e3 * g[1] for g in guaranteed], color="k", lw=1.0,
                    label=r"guaranteed ultimate $\|\varepsilon\|$ (projected)")
    axes[0, 0].plot([], [], ls="none", marker="o", ms=9, mfc="none", mec="k", label="V bound violated")
    axes[0, 0].legend(fontsize=7)
    axes[1, 1].legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("scale $s$ of $Q$ (Eq. 113)")
    fig.suptitle(title or "The scale of Q: guarantee, error, torque, chattering", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path
