"""Theorem 1 under compliance and friction: the bounded-disturbance bound, measured on a run.

The law believes its plant is I*(x) x_ddot + N(x, x_dot) = T, in its own coordinates x (what it
reads: on the compliant macro the motor-side encoders corrected for the deflection it predicts,
``MacroCompensation``). The run's plant is not that; along the run

    I*(x) x_ddot + N(x, x_dot) = T_law(t) + w(t)                                   (1)

with I*, N at the TRUE payload (the payload mismatch is Theorem 1's Omega, which the robust
term covers) and T_law(t) the law's continuous-time torque. The error x_e = (eps, eps_dot) then
obeys x_e_dot = A_hat x_e + B G~ (Omega + I*^-1 T^r) + D(t), with

    D = (d, G~ I*^-1 w),    d = G~ (d phi/dt - phidot) (the reading's angle is not the integral
                            of its rate: the deflection estimate moves it),

and V = x_e^T P x_e / 2 satisfies (docs/micro_stage.md section 4)

    V_dot <= -delta_m V + 1/4 + c sqrt(V),   c = sqrt(2) max_t ||P^1/2 D(t)||,
    V_dot <= -(delta_m / 2) V + 1/4 + c^2 / (2 delta_m)                 (Young's inequality),
    V(t) <= V_inf + (V(t0) - V_inf) exp(-delta_m (t - t0) / 2),
    V_inf = 1 / (2 delta_m) + c^2 / delta_m^2.

:func:`law_disturbance` computes w and D from a run's logs at the end-point loop's 10 kHz,
from the law's reading (its angles and rates), the torque the plant received and the law's
logged torque, split into the terms the law's model omits (the parts add up to w exactly);
:func:`check_disturbed_theorem1` computes c, V_inf and the bound, and checks the law's V
against it.
"""

from __future__ import annotations

import math

import numpy as np

from mami_drake.analysis import V_FACTOR, Z_TERM_MAX, lyapunov_constants

__all__ = [
    "PARTS",
    "check_disturbed_theorem1",
    "disturbance_gain",
    "disturbed_v_bound",
    "law_disturbance",
    "logged_disturbance",
    "part_gains",
]

PARTS = ("rotor", "friction", "deflection_and_rest", "endpoint_loop", "centering_loop", "latch_and_clip", "hold",
         "payload_uncovered", "position")
"""The terms of D, in order (:func:`law_disturbance`):

- ``rotor``: -B (x_ddot - phiddot_d), the rotors' inertial torque less its feed-forward;
- ``friction``: -(F(x_dot) - F_nominal(x_dot)), the plant's friction less the nominal
  feed-forward (held by the 10 kHz loop: its value at the interval's start);
- ``deflection_and_rest``: what is left of I* x_ddot + N - T_received once the rotor and the
  friction are taken out: the link lagging the motor by the deflection (the law's I*, N at the
  reading, not at the link), the gears' damping and transmission error, the current loop's lag,
  a welded joint's reaction, and the integration and differencing error;
- ``endpoint_loop``, ``centering_loop``: the end-point loops' corrections added to the law's
  torque (the last loop's and the centring loop's), which the law's model does not hold;
- ``latch_and_clip``: the law's held torque less what of it reached the plant: the loops'
  clipping of the sum at the torque limits, and any delay of the law's torque on its way through
  the 10 kHz loops (none since the loops pass the law's current torque through: rounding alone on
  the rigid plant, tests/test_endpoint_latch.py; before that fix it reached the plant two loop
  samples, 0.2 ms, late, and not at all over the run's first 0.1 ms);
- ``hold``: the law's held torque less its continuous-time counterpart (the law's samples
  interpolated linearly, placed at the middle of the hold when the law compensates it);
- ``payload_uncovered``: the payload the robust term does not cover. The adaptive law's robust
  term covers the masses within its radius rho of its estimate m_hat; where the true mass m is
  outside [m_hat - rho, m_hat + rho], the law's plant is written at the covered mass m_c nearest
  m (its Omega is then covered) and (m_c - m) (I_m x_ddot + N_m) joins w (I*, N are affine in m);
- ``position``: the position row d (the others act through B G~ I*^-1)."""


def law_disturbance(*, model, t, reading, law_t, law_torque, received=None, loops=None, feedforward=None,
                    actuation=None, nominal=None, torque_limit=None, hold_middle: bool = False,
                    covered=None) -> dict:
    """w of Eq. (1) and the disturbance D of the error dynamics, per interval of the logs.

    Over each interval [t_k, t_k+1] of the end-point rows the torque the plant receives is
    constant (the 10 kHz loop's zero-order hold), so (phidot_k+1 - phidot_k) / h is the exact
    mean acceleration of the reading over it and the equation, evaluated at the interval's
    midpoint (the mean of its two ends), holds to O(h^2 x''') (second order; on the gears' 20-50 Hz
    mode (omega h)^2 / 24 < 1e-4 of the acceleration).

    Args:
        model: the mechanism's model with the TRUE payload (the plant's).
        t: (K+1,) the rows' times (uniform period h).
        reading: (K+1, nx) what the law reads (plant-state layout) at t_k.
        law_t, law_torque: the law's rows (its torque, unclipped, phi order) at its samples.
        received: (K+1, n_phi) the torque the plant received, logged at t_k for the interval
            before it (the loggers publish before the updates of t_k); None: the law's held
            torque, clipped at ``torque_limit``.
        loops: {"endpoint_loop": (K+1, n_phi), "centering_loop": ...} the loops' torques, logged as
            ``received``.
        feedforward: (K+1, n_phi) the compensation's feed-forward (nominal friction + rotor
            B phiddot_d) at t_k, which the loop adds over [t_k, t_k+1]; None: none.
        actuation: the plant's :class:`~mami_drake.plants.transmission.Actuation` (rotor B and
            friction); None: ideal actuators.
        nominal: the compensation's nominal actuation (its friction feed-forward); None: none.
        hold_middle: the law's torque stands for the middle of its hold (hold compensation).
        covered: (m_hat, radius) rows of the law (at ``law_t``): the masses its robust term
            covers; None: every mass of the declared set, which holds the true one.

    Returns:
        {"t": (K,) midpoints, "w": (K, n), "Iinv_w": (K, n), "D": (K, 4 m), "parts": {name: (K, 4 m)},
        "part_torques": {name: (K, n)} (every part but ``position``)}.
    """
    t = np.asarray(t, dtype=float)
    reading = np.asarray(reading, dtype=float)
    law_t = np.asarray(law_t, dtype=float)
    law_torque = np.asarray(law_torque, dtype=float)
    if t.ndim != 1 or t.size < 3 or reading.shape[0] != t.size:
        raise ValueError(f"law_disturbance: t ({t.shape}) and reading ({reading.shape}) need the same >= 3 rows")
    if law_t.size < 2 or law_torque.shape[0] != law_t.size:
        raise ValueError(f"law_disturbance: law_t ({law_t.shape}) and law_torque ({law_torque.shape}) disagree")
    for name, a in (("reading", reading), ("law_torque", law_torque)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"law_disturbance: {name} has NaN or infinite entries")
    h = np.diff(t)
    if not np.all(h > 0):
        raise ValueError("law_disturbance: t must be strictly increasing")
    n = model.n_phi
    rows = {"received": received, "feedforward": feedforward, **{f"loops[{k!r}]": v for k, v in (loops or {}).items()}}
    for name, a in rows.items():
        if a is not None and np.shape(a) != (t.size, n):
            raise ValueError(f"law_disturbance: {name} must be ({t.size}, {n}) like the rows, got {np.shape(a)}")
        if a is not None and not np.all(np.isfinite(a)):
            raise ValueError(f"law_disturbance: {name} has NaN or infinite entries")
    meas = [model.measured(x) for x in reading]
    phi = np.array([mm.phi for mm in meas], dtype=float)
    phidot = np.array([mm.phidot for mm in meas], dtype=float)
    k_count = t.size - 1
    t_mid = 0.5 * (t[1:] + t[:-1])
    phi_mid = 0.5 * (phi[1:] + phi[:-1])
    rate_mid = 0.5 * (phidot[1:] + phidot[:-1])
    acc = np.diff(phidot, axis=0) / h[:, None]
    angle_rate = np.diff(phi, axis=0) / h[:, None]
    # The law's torque: held (the sample in force) and continuous (linear between its samples).
    held_at = np.clip(np.searchsorted(law_t, t_mid, side="right") - 1, 0, law_t.size - 1)
    t_held = law_torque[held_at]
    stamp = law_t + (0.5 * np.median(np.diff(law_t)) if hold_middle else 0.0)
    t_cont = np.column_stack([np.interp(t_mid, stamp, law_torque[:, j]) for j in range(n)])
    if received is None:
        lim = np.full(n, np.inf) if torque_limit is None else np.asarray(torque_limit, dtype=float)
        rec = np.clip(t_held, -lim, lim)
    else:
        rec = np.asarray(received, dtype=float)[1:]
    loop_torques = {name: np.asarray(v, dtype=float)[1:] for name, v in (loops or {}).items()}
    loop_sum = sum(loop_torques.values(), np.zeros((k_count, n)))
    ff = np.zeros((k_count, n)) if feedforward is None else np.asarray(feedforward, dtype=float)[:-1]
    latch = rec - loop_sum - ff - t_held  # what of the law's held torque the plant did not get
    B = np.zeros(n)
    friction = np.zeros((k_count, n))
    if actuation is not None:
        for j, joint in enumerate(actuation.joints):
            B[j] = joint.motor.reflected_inertia
            if joint.friction.active:
                friction[:, j] = joint.friction.torque(rate_mid[:, j])
    f_nominal = np.zeros((k_count, n))  # the feed-forward's friction, at the interval's start
    if nominal is not None and feedforward is not None:
        for j, joint in enumerate(nominal.joints):
            if joint.friction.active:
                f_nominal[:, j] = joint.friction.torque(phidot[:-1, j])
    m2 = 2 * model.task_dim
    w = np.empty((k_count, n))
    iinv = np.empty((k_count, n, n))
    gt = np.empty((k_count, m2, n))
    scratch = model.make_scratch()
    hint = None
    payload = np.zeros((k_count, n))
    dm = np.zeros(k_count)  # m_c - m: the covered mass nearest the true one, less it
    if covered is not None:
        m_hat, radius = (np.asarray(v, dtype=float)[held_at] for v in covered)
        m = float(model.payload_mass)
        dm = np.clip(m, m_hat - radius, m_hat + radius) - m
    for k in range(k_count):
        step = model.step(phi_mid[k], rate_mid[k], hint, scratch=scratch)
        hint = step.actual.solution
        inertia, bias = step.inertia, step.bias
        if dm[k] != 0.0:
            I_m, N_m = model.payload_sensitivity(step)
            payload[k] = dm[k] * (I_m @ acc[k] + N_m)
            inertia, bias = inertia + dm[k] * I_m, bias + dm[k] * N_m
        w[k] = inertia @ acc[k] + bias - t_cont[k]
        iinv[k] = np.linalg.inv(inertia)
        gt[k] = step.G_tilde
    torques = {
        "rotor": -B * acc + (ff - f_nominal),
        "friction": -(friction - f_nominal),
        "endpoint_loop": loop_torques.get("endpoint_loop", np.zeros((k_count, n))),
        "centering_loop": loop_torques.get("centering_loop", np.zeros((k_count, n))),
        "latch_and_clip": latch,
        "hold": t_held - t_cont,
        "payload_uncovered": payload,
    }
    known = sum(torques.values(), np.zeros((k_count, n)))
    torques["deflection_and_rest"] = w - known

    def through_b(tau):
        return np.concatenate([np.zeros((k_count, m2)), np.einsum("kij,kjl,kl->ki", gt, iinv, tau)], axis=1)

    parts = {name: through_b(torques[name]) for name in PARTS if name != "position"}
    d = np.einsum("kij,kj->ki", gt, angle_rate - rate_mid)
    parts["position"] = np.concatenate([d, np.zeros((k_count, m2))], axis=1)
    iinv_w = np.einsum("kij,kj->ki", iinv, w)
    D = np.concatenate([d, np.einsum("kij,kj->ki", gt, iinv_w)], axis=1)
    return {"t": t_mid, "w": w, "Iinv_w": iinv_w, "D": D, "parts": {p: parts[p] for p in PARTS}, "mass_gap": -dm,
            "part_torques": {p: torques[p] for p in PARTS if p != "position"},
            "G_tilde_norm": np.linalg.norm(gt, ord=2, axis=(1, 2))}


def _p_half(P: np.ndarray) -> np.ndarray:
    lam, vec = np.linalg.eigh(P)
    return (vec * np.sqrt(lam)) @ vec.T


def disturbance_gain(D, P) -> tuple[float, int]:
    """c = sqrt(2) max_k ||P^1/2 D_k|| and the row k where it peaks.

    |x_e^T P D| <= ||P^1/2 x_e|| ||P^1/2 D|| = sqrt(2 V) ||P^1/2 D|| (Cauchy-Schwarz in P's inner
    product), so the disturbance adds at most c sqrt(V) to V_dot."""
    D = np.asarray(D, dtype=float)
    if D.ndim != 2 or D.shape[1] != P.shape[0] or D.shape[0] < 1:
        raise ValueError(f"D must be (K, {P.shape[0]}), got {D.shape}")
    if not np.all(np.isfinite(D)):
        raise ValueError("D has NaN or infinite entries")
    norms = np.linalg.norm(D @ _p_half(P), axis=1)
    k = int(np.argmax(norms))
    return math.sqrt(2.0) * float(norms[k]), k


def disturbed_v_bound(t, V0: float, t0: float, delta_m: float, c: float, robust_level: float = Z_TERM_MAX):
    """V(t) <= V_inf + (V0 - V_inf) exp(-delta_m (t - t0) / 2), V_inf = 2 r / delta_m + c^2 / delta_m^2.

    From V_dot <= -delta_m V + r + c sqrt(V) and c sqrt(V) <= (delta_m / 2) V + c^2 / (2 delta_m);
    r = 1/4 is the robust term's (Eq. 161), 0 for a linear system without one. Returns (bound, V_inf)."""
    if not (delta_m > 0 and math.isfinite(delta_m)):
        raise ValueError(f"delta_m must be positive and finite, got {delta_m!r}")
    if not (c >= 0 and math.isfinite(c)) or not (robust_level >= 0 and math.isfinite(robust_level)):
        raise ValueError(f"c and the robust level must be finite and >= 0, got {c!r}, {robust_level!r}")
    v_inf = 2.0 * robust_level / delta_m + c**2 / delta_m**2
    t = np.asarray(t, dtype=float)
    return v_inf + (float(V0) - v_inf) * np.exp(-0.5 * delta_m * (t - t0)), v_inf


def check_disturbed_theorem1(*, t, eps, eps_dot, gains, disturbance: dict, c_scale: float = 1.0,
                             settle_time: float | None = None) -> dict:
    """The disturbed bound on the law's own (eps, eps_dot) at its samples ``t``.

    ``disturbance``: ``t``, ``D`` and ``Iinv_w`` of :func:`law_disturbance` (or the ``thm_``
    fields of :func:`logged_disturbance` without their prefix), optionally ``part_gain``.
    ``c_scale`` multiplies c (a counter-check: below 1 the bound is wrong, and a run that comes
    near its bound must then fail it). With ``settle_time`` the same bound is also restarted there
    (t0 = the first sample at or after it, c from the disturbance after it): ``from_settle``.
    Returns the metrics of ``theorem1_disturbed`` (docs/micro_stage.md section 4)."""
    if not (math.isfinite(c_scale) and c_scale >= 0):
        raise ValueError(f"c_scale must be finite and >= 0, got {c_scale!r}")
    const = lyapunov_constants(gains)
    t = np.asarray(t, dtype=float)
    eps = np.asarray(eps, dtype=float)
    x = np.hstack([eps, np.asarray(eps_dot, dtype=float)])
    V = const.lyapunov_value(x)
    td = np.asarray(disturbance["t"], dtype=float)
    if t.size < 2 or td.size < 1:
        raise ValueError(f"the check needs at least 2 law samples and 1 disturbance row, got {t.size} and {td.size}")
    out = _bound_on(t, V, eps, disturbance, np.ones(td.size, dtype=bool), const, c_scale)
    if settle_time is not None:
        law = t >= settle_time - 1e-12
        rows = td >= settle_time - 1e-12
        if np.count_nonzero(law) >= 2 and np.any(rows):
            out["from_settle"] = _bound_on(t[law], V[law], eps[law], disturbance, rows, const, c_scale)
    return out


def _bound_on(t, V, eps, disturbance, rows, const, c_scale) -> dict:
    """The bound from t[0] with c over the disturbance's ``rows``; V against it at t[1:] (at t[0]
    the bound is V itself)."""
    P = np.asarray(const.P)
    D = np.asarray(disturbance["D"], dtype=float)[rows]
    td = np.asarray(disturbance["t"], dtype=float)[rows]
    c, k = disturbance_gain(D, P)
    c *= float(c_scale)
    dm = const.delta_m
    bound, v_inf = disturbed_v_bound(t, V[0], float(t[0]), dm, c)
    # Round-off of the bound (as analysis.v_bound_atol): 8 eps of (V0 + V_inf).
    atol = 8.0 * float(np.finfo(float).eps) * (abs(float(V[0])) + v_inf)
    ratio = V[1:] / np.maximum(bound[1:] + atol, np.finfo(float).tiny)
    worst = int(np.argmax(ratio))
    iw = np.linalg.norm(np.asarray(disturbance["Iinv_w"], dtype=float)[rows], axis=1)
    kw = int(np.argmax(iw))
    parts = {}
    if "part_gain" in disturbance:
        gain = np.asarray(disturbance["part_gain"], dtype=float)[rows]
        parts = {name: float(gain[:, i].max()) * float(c_scale) for i, name in enumerate(PARTS)}
    # Section 4's looser constant: sqrt(2 / lambda_min(P)) (||P B|| ||G~ I*^-1 w|| + ||P E|| ||d||).
    n2 = P.shape[0] // 2
    pb = float(np.linalg.norm(P[:, n2:], 2))
    pe = float(np.linalg.norm(P[:, :n2], 2))
    loose = math.sqrt(2.0 / const.lambda_min_P) * (
        pb * float(np.max(np.linalg.norm(D[:, n2:], axis=1))) + pe * float(np.max(np.linalg.norm(D[:, :n2], axis=1))))
    eps_norm = np.linalg.norm(eps, axis=1)
    gap = np.asarray(disturbance.get("mass_gap", np.zeros(1)), dtype=float)
    gap = gap[rows] if gap.size == rows.size else gap
    return {
        "t0": float(t[0]),
        "payload_uncovered_max_kg": float(np.abs(gap).max()),
        "c": c,
        "c_peak_t": float(td[k]),
        "c_section4_loose": loose * float(c_scale),
        "c_parts": parts,
        "Iinv_w_max": float(iw[kw]),
        "Iinv_w_max_t": float(td[kw]),
        "delta_m": dm,
        "rate": 0.5 * dm,
        "V_inf": v_inf,
        "V_inf_robust_part": 2.0 * Z_TERM_MAX / dm,
        "V0": float(V[0]),
        "V_max": float(V.max()),
        "holds": bool(np.all(V[1:] <= bound[1:] + atol)),
        "worst_ratio": float(ratio[worst]),
        "worst_ratio_t": float(t[1 + worst]),
        "V_max_over_V_inf": float(V.max() / v_inf),
        # What V_inf means in eps: the largest ||eps|| on {V <= V_inf} (analysis: eps_projection_gain).
        "eps_ultimate_bound": math.sqrt(v_inf * const.eps_projection_gain / V_FACTOR),
        "eps_max": float(eps_norm.max()),
        "samples": int(td.size),
        "rate_hz": float(1.0 / np.median(np.diff(td))) if td.size > 1 else float("nan"),
    }


def part_gains(parts: dict, P) -> np.ndarray:
    """(K, len(PARTS)): sqrt(2) ||P^1/2 D_part|| per row, each part's share of c (c <= their sum)."""
    p_half = _p_half(np.asarray(P, dtype=float))
    return np.column_stack([math.sqrt(2.0) * np.linalg.norm(parts[name] @ p_half, axis=1) for name in PARTS])


def logged_disturbance(run_log, scenario, *, plant_actuation=None, nominal=None) -> dict:
    """The ``thm_`` fields of a micro-stage run's log from its pipeline log (its ``endpoint_*``
    rows at 10 kHz and the law's rows): ``thm_t``, ``thm_w``, ``thm_Iinv_w``, ``thm_D``,
    ``thm_part_gain`` (K, len(PARTS)), ``thm_mass_gap`` (K,) and ``thm_part_torque``
    (K, len(PARTS) - 1, n_phi, float32), the torque of every part but ``position`` (in PARTS'
    order)."""
    model = scenario.models()[1]  # the plant's: the true payload
    if "endpoint_law_reading" in run_log:
        reading = run_log["endpoint_law_reading"]
    elif "endpoint_encoders" in run_log:
        reading = run_log["endpoint_encoders"]
    else:
        reading = run_log["endpoint_state"]
    received = loops = None
    n = model.n_phi
    if "endpoint_loop" in run_log:
        from mami_drake.control.micro_loop import diagnostics_slices

        where = diagnostics_slices(n)

        def column(diag, name):
            return np.asarray(diag)[:, where[name]]

        received = column(run_log["endpoint_loop"], "actuation_total")
        loops = {"endpoint_loop": column(run_log["endpoint_loop"], "correction")}
        if "endpoint_centering" in run_log:
            loops["centering_loop"] = column(run_log["endpoint_centering"], "correction")
    feedforward = None
    if "endpoint_feedforward" in run_log:  # actuator order -> phi order
        ff = np.asarray(run_log["endpoint_feedforward"], dtype=float)
        feedforward = np.zeros_like(ff)
        feedforward[:, np.asarray(model.actuator_phi_indices, dtype=int)] = ff
    covered = (run_log["m_hat"], run_log["radius"]) if "m_hat" in run_log and "radius" in run_log else None
    d = law_disturbance(model=model, t=run_log["endpoint_t"], reading=reading, law_t=run_log["t"],
                        law_torque=run_log["torque"], received=received, loops=loops, feedforward=feedforward,
                        actuation=plant_actuation,
                        nominal=nominal, torque_limit=run_log.get("torque_limit"),
                        hold_middle=bool(scenario.compensates_hold), covered=covered)
    P = lyapunov_constants(scenario.gains).P
    return {"thm_t": d["t"], "thm_w": d["w"], "thm_Iinv_w": d["Iinv_w"], "thm_D": d["D"],
            "thm_part_gain": part_gains(d["parts"], P),
            # float32 (7 digits): a diagnostic, and 20 000 rows x 8 parts x n_phi per 2 s run.
            "thm_part_torque": np.stack([d["part_torques"][p] for p in PARTS if p != "position"],
                                        axis=1).astype(np.float32),
            "thm_mass_gap": d["mass_gap"]}
