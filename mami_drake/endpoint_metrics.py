"""The figures of a run with an end-point sensor: the plate's true error and what the stage did.

:func:`endpoint_rows` turns a run's ``endpoint_*`` log rows (sampled at the sensor's period)
into the arrays the figures are computed from, and :func:`endpoint_metrics` computes them:
what the micro-stage study tabulates and what ``mami-drake simulate`` reports for a scenario
with an ``endpoint`` group (its ``metrics.json`` ``endpoint`` entry). The targets count the
error after :data:`SETTLE_TIME`. Theorem 1's checks on the same rows are a layer above
(:mod:`mami_drake.verification.endpoint_theorem1`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["RECOVERY_LEVEL", "SETTLE_TIME", "endpoint_metrics", "endpoint_rows", "stroke_limit_recoveries"]

SETTLE_TIME = 0.2
"""[s] The targets count the plate error after the first 0.2 s (the start's transient)."""

RECOVERY_LEVEL = 2e-6
"""[m] The plate error that counts as recovered after the stage leaves its stroke limit: (b)'s
target (Deliver 6), so "recovered" means back to the precision the pair is there for."""


def endpoint_rows(run_log: dict, scenario, stage) -> dict:
    """The end-point stage's arrays from a run's log (its ``endpoint_*`` rows at the sensor's
    period): the true plate error, the joints, the loop's diagnostics and the law's own rows
    (:func:`mami_drake.verification.endpoint_theorem1.with_theorem1` adds what the law's model
    omits, the ``thm_*`` rows, and Theorem 1's checks)."""
    from mami_drake.control.micro_loop import diagnostics_slices

    model = scenario.models()[0]
    m = model.task_dim
    n = model.n_phi
    h = stage.sensor.period
    t = run_log["endpoint_t"]
    # The sensor's true_pose logged at t_k is that of its last sample, t_k - h (the loggers
    # publish before the updates of t_k); the desired motion is compared at the same time.
    pose = run_log["endpoint_true_pose"]
    t_pose = t - h
    origin = model.home_pose
    traj = scenario.trajectory
    u_d = np.array([traj.evaluate(tt, origin)[:m] for tt in t_pose])
    keep = t_pose >= 0.0
    e_true = (pose - u_d)[keep]
    state = run_log["endpoint_state"][keep]
    phi = np.array([model.measured(x).phi for x in state])
    log = {"t": t[keep], "t_pose": t_pose[keep], "e_true": e_true, "u_d": u_d[keep], "pose": pose[keep], "phi": phi}
    if "endpoint_encoders" in run_log:
        enc = run_log["endpoint_encoders"][keep]
        log["phi_encoders"] = np.array([model.measured(x).phi for x in enc])
    if "endpoint_loop" in run_log:
        diag = run_log["endpoint_loop"][keep]
        for name, at in diagnostics_slices(n).items():
            col = diag[:, at]
            log[f"loop_{name}"] = col[:, 0] if col.shape[1] == 1 else col
        f = stage.loop.stroke_fraction
        nm = model.n_macro
        lo, hi, s0 = (np.asarray(v, dtype=float)[nm:] for v in (model.phi_lower, model.phi_upper, model.phi0))
        log["stroke_lower"] = np.where(np.isfinite(lo), s0 + f * (lo - s0), -np.inf)
        log["stroke_upper"] = np.where(np.isfinite(hi), s0 + f * (hi - s0), np.inf)
    log["n_macro"] = np.array(model.n_macro)
    # Each joint's kind: a prismatic joint's phi is in m and its effort in N, a revolute one's in
    # rad and N m (the metrics report each unit apart, never a max over both).
    prismatic = set(model.prismatic_joints)
    log["prismatic"] = np.array([name in prismatic for name in model.actuator_names], dtype=bool)
    log["joint_names"] = np.array(model.actuator_names)
    log["phi0"] = np.asarray(model.phi0)
    log["phi_lower"] = np.asarray(model.phi_lower)
    log["phi_upper"] = np.asarray(model.phi_upper)
    # The 1 kHz law's own diagnostics, realigned by collect_log (row k: its evaluation at t_k).
    log["law_t"] = run_log["t"]
    for name in ("eps", "eps_dot", "V", "torque"):
        if name in run_log:
            log[f"law_{name}"] = run_log[name]
    if "m_hat" in run_log:
        mh = np.asarray(run_log["m_hat"])
        log["law_m_hat"] = mh[:, 0] if mh.ndim == 2 else mh
    return log


def stroke_limit_recoveries(t, e, at_limit) -> list[list[float | None]]:
    """Per exit from the stroke limit: [the exit's time, the time from it until ||e_xy|| is below
    :data:`RECOVERY_LEVEL`] [s], the second None when the stage is back at the limit (or the run
    ends) first. A loop that wound up at the limit would keep pushing after it: a slow or no
    recovery."""
    t, e, at_limit = np.asarray(t), np.asarray(e), np.asarray(at_limit, dtype=bool)
    out = []
    for i in np.flatnonzero(at_limit[:-1] & ~at_limit[1:]) + 1:
        back = np.flatnonzero(at_limit[i:])
        end = i + back[0] if back.size else t.size
        below = np.flatnonzero(e[i:end] < RECOVERY_LEVEL)
        out.append([float(t[i]), float(t[i + below[0]] - t[i]) if below.size else None])
    return out


def endpoint_metrics(log: dict, s) -> dict:
    """The figures of an end-point stage's run from :func:`endpoint_rows`: the plate's peak and RMS
    error (after :data:`SETTLE_TIME`), the micro stroke used [rad; m for a prismatic joint, the
    ``_m`` keys], the peak torques, the time at the stroke limit and saturated, the unseen
    deflection and the final payload estimate."""
    e = np.linalg.norm(log["e_true"][:, :2], axis=1)
    t = log["t_pose"]
    after = t >= SETTLE_TIME - 1e-12
    nm = int(log["n_macro"])
    phi_s = log["phi"][:, nm:] - log["phi0"][nm:]
    rng = np.minimum(log["phi0"][nm:] - log["phi_lower"][nm:], log["phi_upper"][nm:] - log["phi0"][nm:])
    prismatic = np.asarray(log.get("prismatic", np.zeros(len(log["phi0"]), dtype=bool)), dtype=bool)
    groups = {"": ~prismatic[nm:], "_m": prismatic[nm:]}  # revolute [rad, N m], prismatic [m, N]
    out = {
        "peak_position_error": float(e.max()),
        # None for a run that ends before SETTLE_TIME (nothing to count yet).
        "peak_position_error_after_settle": float(e[after].max()) if np.any(after) else None,
        "rms_position_error_after_settle": float(np.sqrt(np.mean(e[after] ** 2))) if np.any(after) else None,
        "peak_theta_error": float(np.abs(log["e_true"][:, 2]).max()),
    }
    for suffix, sel in groups.items():
        if np.any(sel):
            out[f"micro_stroke_used{suffix}"] = float(np.max(np.abs(phi_s[:, sel])))
            out[f"micro_stroke_available{suffix}"] = float(np.min(rng[sel]))
    if "loop_actuation_total" in log:
        tot = log["loop_actuation_total"]
        for key, sel in (("peak_micro_torque", groups[""]), ("peak_micro_force", groups["_m"])):
            if np.any(sel):
                out[key] = float(np.max(np.abs(tot[:, nm:][:, sel])))
        out["peak_macro_torque"] = float(np.max(np.abs(tot[:, :nm])))
        dt = float(np.median(np.diff(t)))
        at_limit = log["loop_at_stroke_limit"] > 0.5
        out["time_at_stroke_limit_s"] = float(np.count_nonzero(at_limit) * dt)
        out["stroke_limit_recoveries"] = stroke_limit_recoveries(t, e, at_limit)
        out["time_saturated_s"] = float(np.count_nonzero(log["loop_saturated"] > 0.5) * dt)
    elif "law_torque" in log:
        # No end-point loop (the paper's laws alone): the law's torque is the whole actuation.
        tot = np.asarray(log["law_torque"])
        for key, sel in (("peak_micro_torque", groups[""]), ("peak_micro_force", groups["_m"])):
            if np.any(sel):
                out[key] = float(np.max(np.abs(tot[:, nm:][:, sel])))
        out["peak_macro_torque"] = float(np.max(np.abs(tot[:, :nm])))
    if "phi_encoders" in log:
        defl = log["phi_encoders"][:, :nm] - log["phi"][:, :nm]
        out["peak_unseen_deflection"] = float(np.max(np.abs(defl)))
    if "law_m_hat" in log:
        out["m_hat_final"] = float(log["law_m_hat"][-1])
    return out
