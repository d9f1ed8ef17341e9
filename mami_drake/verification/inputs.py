"""Bounds on the input of the plate's error channel, hold by hold (docs/certificate.md §2).

Over hold j the torque T_j = T^s_j + T^r_j is held. T^s_j was computed on the controller's
model at the payload mass m_hat_j (m~ for the robust law), T^r_j is the robust term. On a plant
of payload mass m the actuated acceleration is

    phi'' = I(m)^-1 (T_j - N(m)) = a + I(m)^-1 (T^r_j - (m - m_hat) v),
    a = I(m_hat)^-1 (T^s_j - N(m_hat)),   v = I_m a + N_m,

(I(m) = I~ + (m - m~) I_m, N likewise: the payload sensitivity). So the channel's input
w = eps'' - K x splits into

- p(m) = G~ I(m)^-1 (T^r_j - (m - m_hat) v): the payload residual and the robust term. Its
  bound P_j takes the worst m allowed: |m - m_hat| <= rho_j, as the estimator states it (the
  adaptive law's radius), or r m~ (the robust law's declared set), or the true mass (oracle);
- the hold remainder G~ a + H~ phidot - u_dd_d - K x, what T^s does on its own model over
  the hold. It is bounded a priori (:func:`hold_remainder_bound`).

P_j is evaluated at both ends of the hold (the states x_j and x_(j+1), with the torque of
hold j) and the larger taken: p varies smoothly over a hold (at the plan's rates, ~1e-3
relative per hold), and ``SMOOTH_MARGIN`` covers its curvature between the ends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["InputBounds", "payload_bounds", "hold_remainder_bound", "SUBINTERVALS", "SMOOTH_MARGIN"]

SUBINTERVALS = 8
"""The mass interval is split into this many pieces; on a piece of half-width rho_c about m_c
the unknown inertia is I(m)^-1 = L_c^-T S L_c^-1 with ||S - Id|| <= (rho_c / m_c) / (1 - rho_c / m_c)
(docs/theorem1.md §6.1 step 4, about m_c). Eight pieces of the paper's +-20 % make that 2.6 %."""

PIECE_HALF_WIDTH = 0.0125
"""Largest relative half-width of one piece (8 pieces for the paper's +-20 %, one for a radius
of 1.25 % or less)."""

SMOOTH_MARGIN = 1e-3
"""Relative margin on the larger of p's two end values for its supremum over the hold: p moves at
the plan's rate (2 pi f ~ 3 /s, 3e-3 per 1 ms hold) and its curvature over a hold is O(h^2)
of that (~1e-5 relative); 1e-3 covers both with a factor > 10 to spare."""

@dataclass(frozen=True)
class InputBounds:
    """Per hold j (n of them): P_j (payload residual and robust term, m/s^2), the hold's
    remainder H (a constant, m/s^2), the total W_j = P_j (1 + c_pred) + c_pred R_j + H with R_j the
    robust term's effect on the model (:func:`robust_term_effect`), and the spread D_j
    (bound on sup |w - wbar| over the hold, m/s^2), with the a-priori constants used."""

    P: np.ndarray
    H: float
    W: np.ndarray
    R: np.ndarray
    D: np.ndarray
    jerk_bound: float
    snap_bound: float
    prediction_factor: float
    accel_bound: float = 0.0
    """sup |e''| over the holds, the midpoint term's lambda^2 e'' (:func:`hold_remainder_bound`)."""
    drift: float = 0.0
    """sup ||u^(3)_held||: the model's drift under the held torque, in jerk_bound beside the plan's."""


def _xy_norm(G, u, rows=slice(0, 2)):
    """||[G u]_rows|| for batched G (N, n, n), u (N, n) (rows: the plate's xy by default)."""
    return np.linalg.norm(np.einsum("kij,kj->ki", G[:, rows, :], u), axis=1)


def payload_input(steps: dict, T_s: np.ndarray, T_r: np.ndarray, m_nominal: float, m_hat: np.ndarray,
                  m: float) -> np.ndarray:
    """p(m) = G~ I(m)^-1 (T^r - (m - m_hat) v), all components (N, n), for one payload mass m."""
    G, I_m, N_m = steps["G_tilde"], steps["I_m"], steps["N_m"]
    dm_hat = (m_hat - m_nominal)[:, None, None]
    N_hat = steps["bias"] + dm_hat[:, :, 0] * N_m
    a = np.linalg.solve(steps["inertia"] + dm_hat * I_m, (T_s - N_hat)[..., None])[..., 0]
    v = np.einsum("kij,kj->ki", I_m, a) + N_m
    u = T_r - (m - m_hat)[:, None] * v
    x = np.linalg.solve(steps["inertia"] + (m - m_nominal) * I_m, u[..., None])[..., 0]
    return np.einsum("kij,kj->ki", G, x)


def payload_bounds(steps: dict, T_s: np.ndarray, T_r: np.ndarray, m_nominal: float, m_hat: np.ndarray,
                   radius: np.ndarray, m_true: float | None = None, *, rows=slice(0, 2)) -> np.ndarray:
    """P for each (state, torque) pair: sup over the admitted masses of ||p_xy(m)||.

    Args:
        steps: batched model terms at the states, arrays (N, ...): ``G_tilde``, ``inertia``,
            ``bias``, ``I_m``, ``N_m`` (the nominal model, payload m~).
        T_s, T_r: (N, n) the held stabilizing torque and robust term.
        m_nominal: m~; m_hat: (N,) the mass T^s was computed with.
        radius: (N,) rho: the admitted masses are |m - m_hat| <= rho (ignored with m_true).
        m_true: the true mass (oracle bounds): P is then ||p_xy(m_true)|| exactly.
        rows: the task components bounded (the plate's xy by default; ``slice(None)`` for all,
            as :mod:`.sampled_theorem1` needs).
    """
    G = steps["G_tilde"]
    I_m, N_m = steps["I_m"], steps["N_m"]
    dm_hat = (m_hat - m_nominal)[:, None, None]
    I_hat = steps["inertia"] + dm_hat * I_m
    N_hat = steps["bias"] + dm_hat[:, :, 0] * N_m
    a = np.linalg.solve(I_hat, (T_s - N_hat)[..., None])[..., 0]
    v = np.einsum("kij,kj->ki", I_m, a) + N_m
    if m_true is not None:
        I_t = steps["inertia"] + (m_true - m_nominal) * I_m
        u = T_r - (m_true - m_hat)[:, None] * v
        return _xy_norm(G, np.linalg.solve(I_t, u[..., None])[..., 0], rows)
    out = np.zeros(m_hat.shape[0])
    # Pieces per sample: enough that each has a relative half-width <= PIECE_HALF_WIDTH (a narrow
    # interval, the adaptive law's after excitation, is one piece).
    pieces = np.clip(np.ceil(radius / (m_hat * PIECE_HALF_WIDTH)), 1, SUBINTERVALS).astype(int)
    for count in np.unique(pieces):
        sel = np.flatnonzero(pieces == count)
        sub = {k: steps[k][sel] for k in ("G_tilde", "inertia", "I_m")}
        out[sel] = _interval_bound(sub, T_r[sel], v[sel], m_nominal, m_hat[sel], radius[sel], int(count), rows)
    return out


def _interval_bound(steps, T_r, v, m_nominal, m_hat, radius, count: int, rows=slice(0, 2)) -> np.ndarray:
    """sup of ||p_xy(m)|| over |m - m_hat| <= radius, on ``count`` pieces (module docstring)."""
    G, I_m = steps["G_tilde"], steps["I_m"]
    out = np.zeros(m_hat.shape[0])
    lo = m_hat - radius
    width = 2.0 * radius / count
    for c in range(count):
        a_c, b_c = lo + c * width, lo + (c + 1) * width
        m_c = 0.5 * (a_c + b_c)
        rel = 0.5 * width / m_c
        if np.any(rel >= 1.0):
            raise ValueError("a mass interval reaches zero payload mass")
        I_c = steps["inertia"] + (m_c - m_nominal)[:, None, None] * I_m
        L = np.linalg.cholesky(I_c)
        # L^-1 of [T_r, v, G~^T] in one batched solve.
        rhs = np.concatenate([T_r[..., None], v[..., None], np.swapaxes(G[:, rows, :], -1, -2)], axis=2)
        sol = np.linalg.solve(L, rhs)
        LTr, Lv, LG = sol[..., 0], sol[..., 1], sol[..., 2:]  # LG = L^-1 G~_xy^T = (G~_xy L^-T)^T
        main = np.zeros_like(out)
        for delta in (a_c - m_hat, b_c - m_hat):
            # [G~ I_c^-1 u]_xy = (G~_xy L^-T)(L^-1 u)
            y = np.einsum("kij,ki->kj", LG, LTr - delta[:, None] * Lv)
            main = np.maximum(main, np.linalg.norm(y, axis=1))
        gram = np.einsum("kia,kib->kab", LG, LG)
        if gram.shape[1] == 2:
            # ||G~_xy L^-T||_2 from its 2x2 Gram matrix (closed-form largest eigenvalue).
            tr, det = gram[:, 0, 0] + gram[:, 1, 1], gram[:, 0, 0] * gram[:, 1, 1] - gram[:, 0, 1] ** 2
            g_xy = np.sqrt(0.5 * tr + np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0)))
        else:
            g_xy = np.sqrt(np.linalg.eigvalsh(gram)[:, -1])
        dmax = np.maximum(np.abs(a_c - m_hat), np.abs(b_c - m_hat))
        corr = g_xy * (rel / (1.0 - rel)) * (np.linalg.norm(LTr, axis=1) + dmax * np.linalg.norm(Lv, axis=1))
        out = np.maximum(out, main + corr)
    return out


def robust_term_effect(steps: dict, T_r: np.ndarray, m_nominal: float, m_hat: np.ndarray) -> np.ndarray:
    """||[G~ I(m_hat)^-1 T^r]_xy||: what the robust term does on the controller's own model. The
    mid-hold prediction uses the model's acceleration of the whole torque, so the plant's differs
    from it by p - G~ I(m_hat)^-1 T^r in the task; this bounds the second part."""
    I_hat = steps["inertia"] + (m_hat - m_nominal)[:, None, None] * steps["I_m"]
    return _xy_norm(steps["G_tilde"], np.linalg.solve(I_hat, T_r[..., None])[..., 0])


def hold_remainder_bound(*, lambdas_xy, h: float, compensated: bool, jerk: float, snap: float,
                         accel: float = 0.0) -> float:
    """A-priori bound on the hold-mean of the hold remainder (docs/certificate.md §2.2), from bounds
    on the error's rates over a hold: ``jerk`` >= |e^(3)|, ``snap`` >= |e^(4)|, ``accel`` >= |e''|.

    Under a held torque e^(3) = u^(3)_held - u_d^(3): the plan's jerk plus the model's own drift
    under the held torque (:func:`~.certificate.held_torque_drift`); not a factor of the plan's
    jerk. With compensation the law is evaluated at the state predicted for the hold's middle
    t_m = t_j + h/2 from (x_j, the model's acceleration a_j); at the true middle state, T^s
    makes the remainder vanish (Eq. (74)). What is left:

    - the prediction's error from the acceleration's drift over tau = h/2: <= jerk tau^2 / 2 in
      eps' and jerk tau^3 / 6 in eps, which the gains turn into 2 lambda jerk tau^2 / 2 +
      lambda^2 jerk tau^3 / 6;
    - the hold-mean against the middle value (midpoint rule): <= sup |w''| h^2 / 24, with
      w'' = e^(4) + 2 lambda e^(3) + lambda^2 e'' (w = e'' + 2 lambda e' + lambda^2 e, Eqs. (110-111)):
      (snap + 2 lambda jerk + lambda^2 accel) h^2 / 24. The gains' part 2 lambda jerk is 6x the
      plan's snap on the paper's run at lambda = 10; the bound that charged the snap alone (times
      an empirical factor of 3) was short of the logged remainder by 3-9 % with the factor 1.

    Without compensation the law is evaluated at t_j, and the remainder's mean is first order:
    jerk h / 2 (docs/hold_compensation.md §1), plus the same second-order terms.
    """
    lam = max(float(v) for v in lambdas_xy)
    tau = h / 2.0
    second = (2.0 * lam * jerk * tau**2 / 2.0 + lam**2 * jerk * tau**3 / 6.0
              + (snap + 2.0 * lam * jerk + lam**2 * accel) * h * h / 24.0)
    return second + (0.0 if compensated else jerk * h / 2.0)


def prediction_factor(lambdas_xy, h: float, compensated: bool) -> float:
    """c_pred: the mid-hold prediction uses the model's acceleration, which misses the plant's by
    d = p - G~ I(m_hat)^-1 T^r in the task (:func:`robust_term_effect`); over tau = h/2 that moves
    the predicted eps' by tau |d| and eps by tau^2 |d| / 2, and the held torque's effect by
    (2 lambda tau + lambda^2 tau^2 / 2) |d| <= c_pred (P + ||G~ I(m_hat)^-1 T^r||)."""
    if not compensated:
        return 0.0
    lam = max(float(v) for v in lambdas_xy)
    tau = h / 2.0
    return 2.0 * lam * tau + lam**2 * tau**2 / 2.0


def plan_rates(amplitude: float, frequency: float, direction) -> tuple[float, float]:
    """(jerk, snap) bounds of the plan's plate position: ||d^3 u_xy / dt^3|| <= A w^3 ||d_xy||
    and ||d^4 u_xy / dt^4|| <= A w^4 ||d_xy|| (x_d = A (1 - cos w t) d, Eqs. 117-119)."""
    w = 2.0 * math.pi * frequency
    d = math.hypot(float(direction[0]), float(direction[1]))
    return amplitude * w**3 * d, amplitude * w**4 * d
