"""The a-priori certificate of the macro-micro pair (b): a bound on ||e_xy(t_k)|| of the plate
from the scenario alone, before any run (docs/certificate.md §11).

The micro loop (:class:`~mami_drake.control.micro_loop.EndpointLoop`, ``joints="micro"``) is,
per task axis and between its model refreshes, a linear sampled system: the extended state
observer (e, e_dot, d) of :func:`~mami_drake.control.micro_loop._eso_matrices` with the gain of
:func:`~mami_drake.control.micro_loop.observer_gain`, the Smith predictor over the sensor's D
samples of latency, the command a = -omega_c^2 e_hat - 2 zeta omega_c e_dot_hat - d_hat and the
harmonics' cancellation a_h added to it. Write the plate's error as

    e_k = r_k + s_k,   s_(k+1) = s_k + h s_dot_k + (h^2 / 2) g a_k,   s_dot_(k+1) = s_dot_k + h g a_k,   (E.1)

s the plate's displacement the loop's own accelerations make (g: the plant's acceleration per
unit commanded, 1 when the loop's mobility B = G I*^-1 S is the plant's; the payload's set
moves it), r everything else: what the macro side leaves at the plate (the law's error, the
gears' unseen deflection and transmission error, the friction's share, the law's micro
torques). The loop reads m_k = e_(k-D) + n_k + q_k (n the sensor's Gaussian noise, q its
quantization) and records a_k in its ring (anti-windup: exactly a_k while nothing clips). So,
exactly,

    e = S * r + Q * a_h + T * (n + q),                                                        (E.2)

three impulse responses of one closed-loop matrix (:func:`micro_channel`). S has a triple zero
at z = 1 (the double integrator and the observer's constant-d model), so over a window of
``memory`` samples S * r = S2 * (Delta^2 r) plus two edge terms (summation by parts), with
S2 = S / (1 - z^-1)^2 a stable response and Delta^2 r_k = h^2 r''(xi): the displacement enters
through its acceleration. (Through its jerk and S3 = S / (1 - z^-1)^3 it is no better: on the
runs r's jerk is dominated by small content above 300 Hz, 400 m/s^3 against 0.2 m/s^2.) The
certificate, per axis (x, y):

    |e_k - (T * n)_k| <= sum_j |S2_j| h^2 A_r,(k-j) + sum_j |Q_j| A_h,(k-j) + ||T||_1 q_max + tail_k,  (E.3)

with the bounds

- A_r = A_te + A_macro: the transmission error's kinematic part at the plate from the
  actuation file (Eq. (E.4)) and the rest of the macro side's acceleration, declared
  (``macro_acceleration``: the law's error enters here, with the unseen deflection and the
  friction);
- A_h: the cancellation's acceleration, from the same amplitudes and the loop's response R;
- q_max = resolution / 2 (the reading is rounded to its resolution);
- tail_k: the part of the convolution older than ``memory``, from the loop's decay, verified
  exactly (:func:`decay_certificate`) and the declared ``displacement_bound``;

and the noise part, Gaussian with per-axis variance sigma^2 sum_j T_j^2, bounded by the union
bound over the samples after the settle time: P(max_k ||(T * n)_k|| > rho) <= N exp(-rho^2 /
(2 sigma^2 ||T||_2^2)) =: delta, rho = sigma ||T||_2 sqrt(2 ln(N / delta)) (``noise_risk``
= delta). The envelope is ||(b_x, b_y)|| + rho, the largest over the plant gains g of the
declared payload set (:func:`payload_gain_range`).

The transmission error at the plate (Eq. (E.4)): joint j's error te_j = sum_i a_i sin(psi_ij),
psi_ij = h_i N theta_j, reaches the plate kinematically as G_xy,j te_j, whose acceleration
is at most |G_xy,j| sum_i a_i (psi'^2 + |psi''|) + 2 |G_xy,j'| sum_i a_i psi' + |G_xy,j''| sum_i a_i,
with psi' = h_i N theta_dot_j and the motor rates bounded by the plan's link rates
(``rate_margin``, ``rate_floor``, a hypothesis checked on the run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

__all__ = ["EndpointAPriori", "EndpointAPrioriSettings", "check_endpoint_a_priori_on_run", "decay_certificate",
           "endpoint_a_priori_certificate", "endpoint_a_priori_lines", "impulse_responses", "micro_channel",
           "endpoint_a_priori_for_log_file", "pair_exit", "reference_impulse_responses", "verdict"]

SETTLE = 0.2
"""[s] The (b) figures count the plate error after the start's transient
(:data:`mami_drake.endpoint_metrics.SETTLE_TIME`)."""

DECAY_MARGIN = 0.2
"""The decay rate certified is the spectral radius moved this share of the way to 1: the
Lyapunov inequality then has room for the rounding of P (:func:`decay_certificate`; it charges
only the part of the convolution older than the window, about 1e-9 m)."""

PAYLOAD_GAIN_EVERY = 50
"""The payload's gain range (:func:`payload_gain_range`) is taken at every 50th plan sample
(20 poses per second of the plan: B varies with the pose on the motion's 0.5 Hz scale)."""

RECONSTRUCTION_TOLERANCE = 2e-3
"""The cancellation's acceleration rebuilt from a log (the loop's applied a_k less its feedback
command) carries the mobility's refresh alignment, about 1e-3 of the largest |a_k| (0.009 m/s^2
where the industrial run's bound, and the loop's cancellation, are 0, against |a_k| up to 10
m/s^2); it is compared with its bound to within this share of the run's largest |a_k| per axis."""

JERK_RESOLVED_BELOW = 1e-9
"""[s] Sample times are compared with this slack (event times carry rounding)."""


@dataclass(frozen=True)
class EndpointAPrioriSettings:
    """What the (b) a-priori certificate assumes beyond the scenario (module docstring); each is
    checked on a run by :func:`check_endpoint_a_priori_on_run`."""

    noise_risk: float = 1e-3
    """delta: the probability, over the sensor's noise, that the noise part exceeds its bound at
    some sample after the settle time of one run. The statement is per run and holds for every
    seed: at most a fraction delta of noise draws (seeds) can see it exceeded."""
    macro_acceleration: float = 0.3
    """A_macro [m/s^2]: the acceleration of what the macro side leaves at the plate (per axis,
    |Delta^2 r| / h^2), beyond the transmission error's kinematic part: the law's error (the
    law's input to this certificate), the gears' unseen deflection and ringing, the friction's
    share, the law's micro torques, the mobility's cross-coupling. Declared, not derived: the
    largest |Delta^2 r| / h^2 measured on the shipped (b) of both mechanisms, everything
    included, is 0.21 / 0.24 m/s^2, and nowhere above the transmission error's kinematic bound
    A_te (0.29 m/s^2 and 0.07 above A_te with the gears 30 % softer; docs/certificate.md §11):
    so this is a margin for what the file does not describe, not a measured level. Checked on
    every run from r = e - s (Eq. (E.1)) rebuilt from the log."""
    rate_margin: float = 0.15
    """The motors' rates stay within (1 + this) |phidot_plan| + ``rate_floor`` (per joint), the
    gears' deflection rate and ringing on top of the plan's; checked on the run (encoders)."""
    rate_floor: float = 0.02
    """[rad/s] (see ``rate_margin``)."""
    acceleration_factor: float = 3.0
    """|theta_ddot| <= this x |phiddot_plan| + ``acceleration_floor`` (the motors' acceleration
    carries the gears' ringing on top of the plan's)."""
    acceleration_floor: float = 5.0
    """[rad/s^2] (see ``acceleration_factor``: the ringing at the gears' mode); its
    share of the bound (Eq. (E.4), the psi'' term) is a few per cent of psi'^2."""
    cancellation_margin: float = 1.0
    """The cancellation's learnt displacement per harmonic stays within (1 + this) times the
    transmission error's amplitude at the plate."""
    memory: float = 0.1
    """[s] The convolution's window; older inputs are charged through the loop's certified decay
    and ``displacement_bound``."""
    displacement_bound: float = 0.02
    """[m] |r| (Eq. (E.1)): the plate displacement the macro side leaves, over the whole run (the
    law's error at the plate is millimetres). At the loop's decay over ``memory`` its charge is
    below a nanometre; checked on the run."""
    payload_gain_points: int = 5
    """The acceleration gain g (Eq. (E.1)) of the payload's set is taken at this many points
    evenly across it, and at 1; the envelope is the largest over them (a grid, not a proof
    between its points: the channel's norms vary smoothly with g, 9.5e-6 to 8.1e-6 m per m/s^2
    from g = 0.88 to 1)."""


def micro_channel(loop, sensor, g: float = 1.0):
    """(M, B, C, D) of the per-axis closed loop of Eq. (E.1-E.2): state
    (s, s_dot, x (3), the acceleration ring a_(k-1-D) .. a_(k-1), r_(k-1) .. r_(k-D),
    s_(k-1) .. s_(k-D)); inputs (r_k, n_k, a_h,k); output e_k = r_k + s_k. Built column by
    column from one step of the loop's recursion (:meth:`EndpointLoop.compute` at count >= 1,
    nothing clipped, the reading valid)."""
    from mami_drake.control.micro_loop import _eso_matrices, observer_gain

    h, D = float(loop.period), int(sensor.delay_samples)
    if abs(float(sensor.period) - h) > 1e-12 * h:
        raise ValueError(f"the micro loop's period {h:g} s is not the sensor's {sensor.period:g} s")
    w = loop.omega
    kp, kd = w * w, 2.0 * loop.damping * w
    A, Bu, _ = _eso_matrices(h)
    L = observer_gain(h, loop.observer_ratio * w)
    n = 5 + (D + 1) + 2 * D
    iA, iR, iS = 5, 5 + D + 1, 5 + 2 * D + 1

    def step(z, r, nz, ah):
        s, sd, x = z[0], z[1], z[2:5]
        ar, rr, ss = z[iA:iA + D + 1], z[iR:iR + D], z[iS:iS + D]
        em = rr[D - 1] + ss[D - 1] + nz
        x = A @ x + Bu * ar[0]
        x = x + L * (em - x[0])
        xp = x.copy()
        for j in range(1, D + 1):
            xp = A @ xp + Bu * ar[j]
        a = -kp * xp[0] - kd * xp[1] - xp[2] + ah
        out = np.empty(n)
        out[0], out[1], out[2:5] = s + h * sd + 0.5 * h * h * g * a, sd + h * g * a, x
        out[iA:iA + D + 1] = np.concatenate([ar[1:], [a]])
        out[iR:iR + D] = np.concatenate([[r], rr[:-1]])
        out[iS:iS + D] = np.concatenate([[s], ss[:-1]])
        return out

    M = np.column_stack([step(np.eye(n)[i], 0.0, 0.0, 0.0) for i in range(n)])
    B = np.column_stack([step(np.zeros(n), *np.eye(3)[i]) for i in range(3)])
    C = np.zeros(n)
    C[0] = 1.0
    return M, B, C, np.array([1.0, 0.0, 0.0])


def impulse_responses(M, B, C, Dd, count: int) -> np.ndarray:
    """(3, count): the responses of e_k to a unit r, n and a_h at k = 0 (fast path: the
    state-space recursion)."""
    out = np.zeros((3, count))
    out[:, 0] = Dd
    x = B.copy()
    for k in range(1, count):
        out[:, k] = C @ x
        x = M @ x
    return out


def reference_impulse_responses(loop, sensor, g: float, count: int) -> np.ndarray:
    """The same as :func:`impulse_responses`, by running the loop's recursion per sample in its
    own terms (the observer's predict / correct / predict-over-the-latency of
    :meth:`EndpointLoop.compute`, the plate as the double integral of g a), one input at a time:
    the reference the state-space form is compared with at 1e-12."""
    from mami_drake.control.micro_loop import _eso_matrices, observer_gain

    h, D = float(loop.period), int(sensor.delay_samples)
    w = loop.omega
    A, Bu, _ = _eso_matrices(h)
    L = observer_gain(h, loop.observer_ratio * w)
    out = np.zeros((3, count))
    for which in range(3):
        s = sd = 0.0
        x = np.zeros(3)
        a_hist = [0.0] * (D + 1)  # a_(k-1-D) .. a_(k-1)
        e_hist = [0.0] * (count + D + 1)
        for k in range(count):
            r = 1.0 if (which == 0 and k == 0) else 0.0
            nz = 1.0 if (which == 1 and k == 0) else 0.0
            ah = 1.0 if (which == 2 and k == 0) else 0.0
            e_hist[k + D] = r + s
            out[which, k] = r + s
            em = e_hist[k] + nz  # e_(k-D): zero before the start
            x = A @ x + Bu * a_hist[0]
            x = x + L * (em - x[0])
            xp = x.copy()
            for j in range(1, D + 1):
                xp = A @ xp + Bu * a_hist[j]
            a = -(w * w) * xp[0] - 2.0 * loop.damping * w * xp[1] - xp[2] + ah
            s, sd = s + h * sd + 0.5 * h * h * g * a, sd + h * g * a
            a_hist = a_hist[1:] + [a]
    return out


@dataclass(frozen=True)
class Decay:
    """||C M^k b|| <= scale(b) rate^k (Lyapunov: M^T P M <= rate^2 P, verified exactly)."""

    rate: float
    P: np.ndarray = field(repr=False)
    c_bound: float
    """C P^-1 C^T <= this (verified exactly through the Schur complement)."""

    def scale(self, b) -> float:
        b = np.asarray(b, dtype=float)
        return math.sqrt(self.c_bound * float(b @ self.P @ b)) * (1.0 + 1e-12)


def decay_certificate(M, C) -> Decay:
    """A quadratic Lyapunov function of the closed loop, verified in rational arithmetic: P > 0,
    rate^2 P - M^T P M > 0 and [[P, C^T], [C, c]] > 0 (so C P^-1 C^T < c), each decided by
    :func:`~mami_drake.verification.sdp.exact_positive_definite` on the floats as stored.

    Raises:
        ValueError: the loop is not stable, or the verification fails (one line)."""
    from mami_drake.verification.sdp import _fr, _mm, _tr, exact_positive_definite

    rad = float(np.max(np.abs(np.linalg.eigvals(M))))
    if rad >= 1.0:
        raise ValueError(f"the micro loop's per-axis model is not stable (spectral radius {rad:.6g})")
    rate = rad + DECAY_MARGIN * (1.0 - rad)
    # A^T P A - P = -I for A = M / rate, by its Kronecker form (n = 9: an 81 x 81 solve).
    Ar = M / rate
    n = M.shape[0]
    P = np.linalg.solve(np.eye(n * n) - np.kron(Ar.T, Ar.T), np.eye(n).ravel()).reshape(n, n)
    P = 0.5 * (P + P.T)
    P = P / np.max(np.abs(P))
    c = float(C @ np.linalg.solve(P, C)) * (1.0 + 1e-6)
    FP, FM, Fr2 = _fr(P), _fr(M), Fraction(rate) ** 2
    lmi = _mm(_mm(_tr(FM), FP), FM)
    diff = [[Fr2 * FP[i][j] - lmi[i][j] for j in range(len(FP))] for i in range(len(FP))]
    ok = exact_positive_definite(P) and _exact_pd(diff)
    S = np.zeros((n + 1, n + 1))
    S[:n, :n], S[:n, n], S[n, :n], S[n, n] = P, C, C, c
    ok = ok and exact_positive_definite(S)
    if not ok:
        raise ValueError("the micro loop's decay certificate failed its exact verification")
    return Decay(rate=rate, P=P, c_bound=c)


def _exact_pd(F) -> bool:
    from mami_drake.verification.sdp import _ldl_pivots

    return all(p > 0 for p in _ldl_pivots([row[:] for row in F]))


@dataclass(frozen=True)
class EndpointAPriori:
    """The (b) a-priori certificate of a scenario (module docstring).

    Attributes:
        t: the loop's sample times [s] (its period), from the settle time on; envelope: the
            bound on ||e_xy(t_k)|| there; noise_radius: its noise part rho; deterministic: the
            rest, ||(b_x, b_y)||; parts: each term's largest value [m] per axis (x, y);
        accel_bound: (2, n) A_r = A_te + A_macro per axis on the loop's whole grid k h
            [m/s^2], the bound on |Delta^2 r| / h^2 the run is checked against; cancel_bound:
            (2, n) the cancellation's bound A_h (same grid);
        rate_bound: (n_macro, n) the motors' rate bound [rad/s] on the same grid;
        l1_accel, l1_cancel, noise_l2, noise_l1: the channel's norms (S2 h^2 [m per m/s^2],
            Q [m per m/s^2], T's l2 and l1 [m per m]); decay: the loop's certified decay rate per
            sample; peak: max of the envelope; tier: "a priori".
    """

    t: np.ndarray = field(repr=False)
    envelope: np.ndarray = field(repr=False)
    noise_radius: float
    deterministic: np.ndarray = field(repr=False)
    parts: dict
    accel_bound: np.ndarray = field(repr=False)
    cancel_bound: np.ndarray = field(repr=False)
    rate_bound: np.ndarray = field(repr=False)
    te_amplitudes: dict
    l1_accel: float
    l1_cancel: float
    noise_l2: float
    noise_l1: float
    decay: float
    peak: float
    mechanism: str
    settings: EndpointAPrioriSettings
    gain_range: tuple = (1.0, 1.0)
    """(g_lo, g_hi) of the declared payload set (:func:`payload_gain_range`)."""
    gain: float = 1.0
    """The gain whose channel gave the largest envelope (the one reported)."""
    tier: str = "a priori"

    def at(self, times) -> np.ndarray:
        """The envelope at sample times (each the nearest sample's; NaN before the settle time)."""
        times = np.asarray(times, dtype=float)
        h = float(self.t[1] - self.t[0])
        idx = np.rint((times - self.t[0]) / h).astype(int)
        ok = (idx >= 0) & (idx < self.t.size)
        out = np.full(times.shape, np.nan)
        out[ok] = self.envelope[idx[ok]]
        return out

    def as_dict(self) -> dict:
        return {"tier": self.tier, "mechanism": self.mechanism, "peak": self.peak,
                "noise_radius": self.noise_radius, "parts": self.parts, "l1_accel": self.l1_accel,
                "l1_cancel": self.l1_cancel, "noise_l2": self.noise_l2, "decay": self.decay,
                "noise_risk": self.settings.noise_risk, "macro_acceleration": self.settings.macro_acceleration,
                "gain_range": list(self.gain_range)}


def _plan(model, cs, n: int, h: float):
    """The plan at the law's n samples, the small joints at nominal (the construction of
    :func:`~.a_priori.plan_states`), with the macro columns of G_xy there:
    (t, phi, phidot_l, phiddot_l, phidddot_l, G_xy,l (n, 2, n_macro))."""
    t = np.arange(n) * h
    w = 2.0 * math.pi * cs.frequency
    d = np.asarray(cs.direction, dtype=float)
    A = cs.amplitude
    u0 = np.asarray(model.home_pose, dtype=float)
    ud = u0 + A * d * (1.0 - np.cos(w * t))[:, None]
    ud1 = A * w * d * np.sin(w * t)[:, None]
    ud2 = A * w * w * d * np.cos(w * t)[:, None]
    nm, nphi = model.n_macro, model.n_phi
    phid, phidd, phiddd = (np.zeros((n, nm)) for _ in range(3))
    phi = np.zeros((n, nphi))
    G = np.zeros((n, 2, nm))
    hint = None
    zero = np.zeros(nphi)
    for k in range(n):
        hint = model.inverse(ud[k], hint=hint)
        phi[k] = hint.phi
        G_l = np.asarray(model.step(hint.phi, zero, hint).actual.G_l)
        G[k] = G_l[:2]
        phid[k] = np.linalg.solve(G_l, ud1[k])
        v = np.zeros(nphi)
        v[:nm] = phid[k]
        st = model.step(hint.phi, v, hint)
        phidd[k] = np.linalg.solve(G_l, ud2[k] - st.actual.Gdot_phidot)
    # The third derivative by central differences along the plan (smooth: a cosine through the
    # inverse kinematics); the hypothesis on theta_dddot carries a floor far above their error.
    phiddd = np.gradient(phidd, h, axis=0)
    return t, phi, phid, phidd, phiddd, G


def _response_ratio(loop, rate) -> np.ndarray:
    """|R| at s = j rate: the share of a disturbance at that frequency the observer leaves (the
    cancellation's gain, :meth:`EndpointLoop._displacement_response`)."""
    wo = loop.observer_ratio * loop.omega
    kp, kd = loop.omega**2, 2.0 * loop.damping * loop.omega
    sj = 1j * np.asarray(rate, dtype=float)
    l1, l2 = 3.0 * wo, 3.0 * wo * wo
    return np.abs(sj * (sj * sj + (l1 + kd) * sj + l2 + kd * l1 + kp) / (sj + wo) ** 3)


def _stage(scenario):
    """(nominal model, the stage's loop and sensor settings, the controller's nominal actuation)."""
    from mami_drake.control.endpoint_stage import nominal_actuation, stage_from_scenario

    model = scenario.models()[0]
    stage = stage_from_scenario(scenario, model)
    if stage is None or stage.loop is None or stage.loop.joints != "micro" or not stage.loop.enabled:
        raise ValueError("the (b) a-priori certificate is of a macro-micro pair: an end-point sensor and the micro "
                         "loop (endpoint.sensor, endpoint.loop with joints: micro)")
    if stage.loop.command_filter:
        raise ValueError("the (b) a-priori certificate's channel has no command filter on the micro loop")
    if stage.sensor.dropouts:
        raise ValueError("the (b) a-priori certificate assumes the sensor's reading valid throughout (no dropouts)")
    nominal = nominal_actuation(scenario, model)
    return model, stage.loop, stage.sensor, nominal


def payload_gain_range(model, scenario, t_phi, every: int) -> tuple[float, float]:
    """(g_lo, g_hi): the plant's plate acceleration per unit the loop commands (Eq. (E.1)), the
    diagonal x, y entries of B(m) B(m~)^-1 with B = G I*(m)^-1 S the mobility of the micro joints,
    over the declared payload set m in m~ (1 +- r), taken at its two ends (B(m) is a rational
    function of m through I*(m) = I* + (m - m~) I_m; the ends are not proven to be its extremes),
    at every ``every``-th plan sample, the small joints at nominal."""
    from mami_drake.verification.certificate import model_terms

    law = scenario.control.law
    r = float(getattr(law, "relative_mass_uncertainty", None) or 0.0)
    m_nom = float(model.payload_mass)
    phi = t_phi[::every]
    terms = model_terms(model, phi, np.zeros_like(phi))
    n, m = model.n_phi, model.task_dim
    S = np.zeros((n, m))
    S[np.arange(model.n_macro, n), np.arange(m)] = 1.0
    lo, hi = 1.0, 1.0
    for k in range(phi.shape[0]):
        G = terms["G_tilde"][k][:m]
        B0 = G @ np.linalg.solve(terms["inertia"][k], S)
        for mass in (m_nom * (1.0 - r), m_nom * (1.0 + r)):
            Bm = G @ np.linalg.solve(terms["inertia"][k] + (mass - m_nom) * terms["I_m"][k], S)
            d = np.diag(Bm @ np.linalg.inv(B0))[:2]
            lo, hi = min(lo, float(d.min())), max(hi, float(d.max()))
    return lo, hi


def _te_of(nominal, nm):
    """Per macro joint: [(a_i, h_i N)] of the nominal file's transmission error (the gear's
    kinematic error, link side, per radian of the encoder angle)."""
    out = {}
    if nominal is None:
        return out
    for j, joint in enumerate(nominal.joints[:nm]):
        te = joint.transmission_error
        if te.active and joint.compliance.active:
            n = float(joint.motor.gear_ratio)
            out[j] = [(float(a), float(hh) * n) for a, hh in zip(te.amplitudes, te.harmonics, strict=True) if a > 0]
    return out


def endpoint_a_priori_certificate(scenario, settings: EndpointAPrioriSettings = EndpointAPrioriSettings()
                                  ) -> EndpointAPriori:
    """The (b) a-priori certificate of ``scenario`` (module docstring); no simulation.

    Raises:
        ValueError: a scenario this certificate does not cover, or a failed verification (one line).
    """
    from mami_drake.verification.certificate import settings_from_scenario

    model, loop, sensor, nominal = _stage(scenario)
    cs = settings_from_scenario(scenario)
    h_law = float(scenario.control.period)
    h = float(loop.period)
    duration = float(scenario.motion.duration)
    if duration <= SETTLE:
        raise ValueError(f"the (b) certificate counts the error after {SETTLE:g} s; the motion lasts {duration:g} s")
    n_law = int(round(duration / h_law)) + 1
    t_law, phi_plan, phid, phidd, phiddd, G = _plan(model, cs, n_law, h_law)
    nm = model.n_macro
    s = settings
    # The motors' rates and accelerations on the law's grid (the hypotheses), each held as the
    # larger of the two neighbouring plan samples over the law period between them.
    def hold_max(v):  # also the period before: |Delta^2 r_k| spans the two samples before t_k
        return np.maximum(np.maximum(v, np.concatenate([v[1:], v[-1:]])), np.concatenate([v[:1], v[:-1]]))

    rate = hold_max((1.0 + s.rate_margin) * np.abs(phid) + s.rate_floor)
    acc = hold_max(s.acceleration_factor * np.abs(phidd) + s.acceleration_floor)
    Gabs = hold_max(np.abs(G))  # (n, 2, nm)
    # G's own rates along the plan (central differences), for the product rule of (G te)''.
    G1 = hold_max(np.abs(np.gradient(G, h_law, axis=0)))
    G2 = hold_max(np.abs(np.gradient(np.gradient(G, h_law, axis=0), h_law, axis=0)))
    te = _te_of(nominal, nm)
    A_te = np.zeros((n_law, 2))
    A_h = np.zeros((n_law, 2))
    for j, harm in te.items():
        e0 = sum(a for a, _ in harm)
        e1 = sum(a * c * rate[:, j] for a, c in harm)
        e2 = sum(a * ((c * rate[:, j]) ** 2 + c * acc[:, j]) for a, c in harm)
        A_te += Gabs[:, :, j] * e2[:, None] + 2.0 * G1[:, :, j] * e1[:, None] + G2[:, :, j] * e0
    # The cancellation's acceleration, per harmonic the loop learns (step 4b of micro_loop): with
    # harmonic_displacement, R (psi'^2 - j psi'') times the learnt displacement, which stays within
    # (1 + margin) the error's amplitude at the plate; otherwise the learnt acceleration itself,
    # gated in above f_min, which may hold what it learnt at the plan's fastest (its sup over the
    # plan). A harmonic the file does not name: the largest amplitude the file gives that joint.
    for j, c in loop.harmonics:
        if j >= nm or j not in te:
            continue
        amp = next((a for a, cc in te[j] if abs(cc - c) <= 1e-9 * c), max(a for a, _ in te[j]))
        w = c * rate[:, j]
        level = (Gabs[:, :, j] * (amp * (1.0 + s.cancellation_margin) * _response_ratio(loop, w)
                                  * (w * w + c * acc[:, j]))[:, None])
        if loop.harmonic_displacement:
            A_h += level
        else:
            gate = np.clip(w / (2.0 * math.pi * loop.harmonic_min_frequency) - 1.0, 0.0, 1.0)
            A_h += gate[:, None] * level.max(axis=0)[None, :]
    A_r = A_te + s.macro_acceleration
    # To the loop's grid: each 10 kHz sample takes its law period's bound.
    per = int(round(h_law / h))
    n = (n_law - 1) * per + 1
    idx = np.minimum(np.arange(n) // per, n_law - 1)
    J_f, A_f = A_r[idx].T, A_h[idx].T  # (2, n)
    rate_f = rate[idx].T
    k_s = int(round(SETTLE / h))
    mem = int(round(s.memory / h))
    if k_s < mem:
        raise ValueError(f"memory {s.memory:g} s must be within the settle time {SETTLE:g} s")
    g_lo, g_hi = payload_gain_range(model, scenario, phi_plan, PAYLOAD_GAIN_EVERY)
    gains = np.unique(np.concatenate([np.linspace(g_lo, g_hi, max(2, s.payload_gain_points)), [1.0]]))
    best = None
    for g in gains:
        res = _envelope_at_gain(loop, sensor, float(g), J_f, A_f, A_te[idx].T, n, k_s, mem, h, s)
        if best is None or np.max(res["env"]) > np.max(best["env"]):
            best = res
    env, det, rho, parts, norms, dec = (best[k] for k in ("env", "det", "rho", "parts", "norms", "decay"))
    ks = np.arange(k_s, n)
    return EndpointAPriori(
        t=ks * h, envelope=env, noise_radius=float(rho), deterministic=det, parts=parts,
        accel_bound=J_f, cancel_bound=A_f, rate_bound=rate_f, te_amplitudes={int(k): v for k, v in te.items()},
        l1_accel=norms[0], l1_cancel=norms[1], noise_l2=norms[2], noise_l1=norms[3], decay=float(dec.rate),
        peak=float(env.max()), mechanism=str(scenario.mechanism), settings=s, gain_range=(g_lo, g_hi),
        gain=float(best["g"]))


def _envelope_at_gain(loop, sensor, g, J_f, A_f, Jte_f, n, k_s, mem, h, s) -> dict:
    """The envelope of Eq. (E.3) on the channel of gain g (:func:`endpoint_a_priori_certificate`)."""
    # The channel, its responses over the memory and its certified decay.
    M, B, C, Dd = micro_channel(loop, sensor, g)
    resp = impulse_responses(M, B, C, Dd, mem + 1)
    dec = decay_certificate(M, C)
    S1 = np.cumsum(resp[0])
    S2 = np.cumsum(S1)
    absS2 = np.abs(S2[:mem]) * h**2
    absQ = np.abs(resp[2][:mem])
    fp = mem * np.finfo(float).eps  # the sums' floating-point error (relative, n eps)
    # Convolutions over the window, for the samples k >= k_s: sum_j |S2_j| h^2 A_r,(k-j).
    ks = np.arange(k_s, n)
    conv_J = np.stack([np.convolve(J_f[a], absS2)[ks] for a in range(2)]) * (1.0 + fp)
    conv_A = np.stack([np.convolve(A_f[a], absQ)[ks] for a in range(2)]) * (1.0 + fp)
    t_noise = resp[1]
    # The responses beyond index mem: the j-th is C M^(j-1) b, at most scale(b) rate^(j-1).
    l1_T = float(np.sum(np.abs(t_noise))) + dec.scale(B[:, 1]) * dec.rate**mem / (1.0 - dec.rate)
    l2_T = math.sqrt(float(np.sum(t_noise**2)) + (dec.scale(B[:, 1]) * dec.rate**mem) ** 2
                     / (1.0 - dec.rate**2))
    quant = l1_T * 0.5 * np.asarray(sensor.resolution[:2])
    # Older than the window (Eq. (E.3)'s tail): the summation by parts over j < mem leaves
    # S1_(mem-1) r_(k-mem) + S2_(mem-1) Delta r_(k-mem), and the
    # inputs before the window (and the loop's start, x = (e_meas, 0, 0)) reach e_k through
    # C M^j, j >= mem, at most scale rate^j: both charged with |r| <= displacement_bound.
    R = s.displacement_bound
    edge = (abs(S1[mem - 1]) + 2.0 * abs(S2[mem - 1])) * R
    x0 = np.zeros(M.shape[0])
    x0[2] = 1.0  # the observer's first estimate: the first reading
    older = (max(dec.scale(B[:, 0]), dec.scale(x0)) * dec.rate**(mem - 1) / (1.0 - dec.rate)) * R
    # The cancellation's inputs older than the window, at its largest bound.
    older_h = dec.scale(B[:, 2]) * dec.rate**(mem - 1) / (1.0 - dec.rate) * np.max(A_f, axis=1)
    tail = edge + older
    b = conv_J + conv_A + quant[:, None] + tail + older_h[:, None]
    det = np.hypot(b[0], b[1])
    sigma = max(float(sensor.noise[0]), float(sensor.noise[1]))
    count = n - k_s
    rho = sigma * l2_T * math.sqrt(2.0 * math.log(count / s.noise_risk))
    env = det + rho
    parts = {"transmission error (kinematic)": [float(np.max(np.stack(
                 [np.convolve(Jte_f[a], absS2)[ks] for a in range(2)])[a])) for a in range(2)],
             "macro side (declared acceleration)": [float(s.macro_acceleration * absS2.sum())] * 2,
             "cancellation": [float(v) for v in conv_A.max(axis=1)],
             "quantization": [float(v) for v in quant],
             "older than the window": [float(tail + v) for v in older_h],
             "noise (radius, both axes)": [float(rho)] * 2}
    norms = (float(absS2.sum()), float(absQ.sum()), float(l2_T), float(l1_T))
    return {"env": env, "det": det, "rho": rho, "parts": parts, "norms": norms, "decay": dec, "g": g}


def _plant_te_inside(scenario, ap: EndpointAPriori) -> tuple[bool, str]:
    """Whether the run's plant has no transmission error beyond the file's (per joint and
    harmonic, the amplitude; phases are free), and the worst excess in words."""
    from mami_drake.plants.actuated import scenario_actuation

    model = scenario.models()[0]
    plant = scenario_actuation(scenario, model)
    worst, where = 0.0, ""
    for j, joint in enumerate(plant.joints[: model.n_macro]):
        te = joint.transmission_error
        if not te.active:
            continue
        n = float(joint.motor.gear_ratio)
        declared = ap.te_amplitudes.get(j, [])
        for a, hh in zip(te.amplitudes, te.harmonics, strict=True):
            bound = next((b for b, c in declared if abs(c - hh * n) <= 1e-9 * c), 0.0)
            if a > bound * (1.0 + 1e-12) and a - bound > worst:
                worst, where = a - bound, f"joint {j}, {hh:g} per motor turn: {a:.3g} rad against {bound:.3g}"
    return worst == 0.0, where


def _loop_accelerations(rows, scenario, stage, model, key: str = "endpoint_state") -> np.ndarray | None:
    """g a_k (rows, 3): the plate acceleration the loop's logged correction on the micro joints
    gives the plant, through the plant's own mobility B = G I*^-1 S (``model``: the true plant's,
    its payload the true one) at the plant's logged state (``endpoint_state``), refreshed every
    model period as the loop refreshes its own (:meth:`EndpointLoop._refresh_model`); with the
    nominal model and ``key="endpoint_encoders"``, the loop's own a_k. None without those rows."""
    from mami_drake.control.endpoint_sensor import PoseKinematics

    if key not in rows or "loop_correction" not in rows:
        return None
    kin = PoseKinematics(model)
    enc = rows[key]
    corr = np.asarray(rows["loop_correction"], dtype=float)
    micro = np.arange(model.n_macro, model.n_phi)
    every = stage.loop.model_every
    out = np.zeros((corr.shape[0], model.task_dim))
    B = None
    for i in range(corr.shape[0]):
        if i % every == 0 or B is None:
            _, G, inertia = kin.evaluate(np.asarray(enc[i], dtype=float))
            S = np.zeros((model.n_phi, model.task_dim))
            S[micro, np.arange(model.task_dim)] = 1.0
            B = G @ np.linalg.solve(inertia, S)
        out[i] = B @ corr[i, micro]
    return out


def check_endpoint_a_priori_on_run(ap: EndpointAPriori, scenario, rows) -> dict:
    """The (b) a-priori certificate against a run (``rows``: :func:`~mami_drake.endpoint_metrics.
    endpoint_rows` of its log, with ``endpoint_encoders`` when logged): the envelope against
    ||e_xy|| at every sample after the settle time, and each hypothesis on the run with its own
    verdict: the plant's transmission error within the file's, the loop linear (no clipping,
    no stroke limit, the reading valid) over the window, the motors' rates inside their bound,
    and |Delta^2 r| / h^2 inside its bound, r = e - s rebuilt from the loop's logged
    correction (Eq. (E.1))."""
    from mami_drake.verification.a_priori import window_ratio

    s = ap.settings
    model, loop, sensor, _ = _stage(scenario)
    h = float(loop.period)
    t = np.asarray(rows["t_pose"], dtype=float)
    e = np.asarray(rows["e_true"], dtype=float)[:, :2]
    measured = np.linalg.norm(e, axis=1)
    bound = ap.at(t)
    after = np.isfinite(bound)
    out = {"holds": bool(np.all(measured[after] <= bound[after]))}
    gap = bound[after] - measured[after]
    i = int(np.argmin(gap)) if gap.size else 0
    out["margin"] = float(gap[i]) if gap.size else float("nan")
    out["margin_t"] = float(t[after][i]) if gap.size else float("nan")
    out["ratio"], out["ratio_t0"] = (window_ratio(t[after], bound[after], measured[after], t_end=float(t[-1]))
                                     if np.any(after) and t[-1] >= 1.5 else
                                     (float(np.max(bound[after]) / np.max(measured[after])), SETTLE))
    out["peak_measured"] = float(np.max(measured[after])) if np.any(after) else float("nan")
    hyp = {}
    ok, where = _plant_te_inside(scenario, ap)
    hyp["transmission error within the file's"] = (ok, where)
    window = t >= SETTLE - s.memory - JERK_RESOLVED_BELOW
    lin = True
    for name, good in (("loop_saturated", 0.0), ("loop_at_stroke_limit", 0.0), ("loop_valid", 1.0)):
        if name in rows:
            lin = lin and bool(np.all(np.asarray(rows[name])[window] == good))
    hyp["loop linear (no clipping, no stroke limit, reading valid)"] = (lin, "")
    if "phi_encoders" in rows:
        th = np.asarray(rows["phi_encoders"], dtype=float)[:, : model.n_macro]
        rate = np.abs(np.diff(th, axis=0)) / h
        k = np.clip(np.rint(t[1:] / h).astype(int), 0, ap.rate_bound.shape[1] - 1)
        use = np.max((rate / ap.rate_bound[:, k].T)[window[1:]], initial=0.0)
        hyp["motor rates inside the plan's bound"] = (bool(use <= 1.0), f"largest use {use:.3g}")
    a = _loop_accelerations(rows, scenario, _stage_of(scenario, model), scenario.models()[1])
    if a is not None:
        sp = np.zeros((t.size, 2))
        sd = np.zeros(2)
        for k in range(t.size - 1):
            sp[k + 1] = sp[k] + h * sd + 0.5 * h * h * a[k, :2]
            sd = sd + h * a[k, :2]
        r = e - sp
        d2 = np.abs(r[2:] - 2.0 * r[1:-1] + r[:-2]) / h**2
        k = np.clip(np.rint(t[2:] / h).astype(int), 0, ap.accel_bound.shape[1] - 1)
        sel = window[2:]
        use = float(np.max(d2[sel] / ap.accel_bound[:, k[sel]].T, initial=0.0))
        out["accel_peak"] = float(np.max(d2[sel], initial=0.0))
        out["accel_excess"] = float(np.max((d2 - (ap.accel_bound[:, k].T - s.macro_acceleration))[sel],
                                           initial=0.0))
        hyp["macro side's acceleration inside its bound"] = (bool(use <= 1.0), f"largest use {use:.3g}")
        # The cancellation: a_h = a (the loop's own, its model at the encoders) less the feedback
        # command -kp e_hat - kd e_dot_hat - d_hat of its logged estimates (step 4 of micro_loop).
        own = _loop_accelerations(rows, scenario, _stage_of(scenario, model), model, key="endpoint_encoders")
        if own is not None and "loop_e_estimate" in rows:
            kp, kd = loop.omega**2, 2.0 * loop.damping * loop.omega
            a_fb = -kp * rows["loop_e_estimate"] - kd * rows["loop_e_dot_estimate"] - rows["loop_disturbance"]
            a_h = np.abs(own - a_fb)[:, :2]
            kk = np.clip(np.rint(t / h).astype(int), 0, ap.cancel_bound.shape[1] - 1)
            room = ap.cancel_bound[:, kk].T + RECONSTRUCTION_TOLERANCE * np.max(np.abs(own[:, :2])[window], axis=0)
            use_h = float(np.max((a_h / np.maximum(room, 1e-300))[window], initial=0.0))
            out["cancellation_peak"] = float(np.max(a_h[window], initial=0.0))
            hyp["the cancellation's acceleration inside its bound"] = (bool(use_h <= 1.0), f"largest use {use_h:.3g}")
        r_max = float(np.max(np.abs(r)[window], initial=0.0))
        hyp["macro side's displacement inside its bound"] = (bool(r_max <= s.displacement_bound),
                                                             f"largest {1e3 * r_max:.3g} mm")
    out["hypotheses"] = {k: {"holds": v[0], "detail": v[1]} for k, v in hyp.items()}
    out["hypotheses_hold"] = all(v[0] for v in hyp.values())
    return out


def _stage_of(scenario, model):
    from mami_drake.control.endpoint_stage import stage_from_scenario

    return stage_from_scenario(scenario, model)


PAIR_EXIT = {"holds": 0, "VIOLATED": 3, "HYPOTHESIS FAILED": 4}
"""``mami-drake check``'s exit code for the (b) tier's verdict (the CLI's CHECK_VIOLATED_EXIT,
CHECK_NOT_CERTIFIED_EXIT)."""


def verdict(result: dict) -> str:
    """The (b) tier's verdict on a run (:func:`check_endpoint_a_priori_on_run`'s dict): a failed
    hypothesis first (the envelope does not apply), then the envelope's."""
    if not result["hypotheses_hold"]:
        return "HYPOTHESIS FAILED"
    return "holds" if result["holds"] else "VIOLATED"


def pair_exit(lines: list[str] | None) -> int:
    """The exit code of :func:`endpoint_a_priori_for_log_file`'s lines (0 without them)."""
    if not lines:
        return 0
    last = lines[-1].split("(b)): ", 1)[-1]
    return next((code for word, code in PAIR_EXIT.items() if last.startswith(word)), 0)


def endpoint_a_priori_lines(ap: EndpointAPriori) -> list[str]:
    """What ``mami-drake certify`` prints for a macro-micro pair."""
    s = ap.settings
    um = 1e6
    parts = "; ".join(f"{k} {um * max(v):.3g}" for k, v in ap.parts.items())
    return [
        f"certificate (a priori, the macro-micro pair (b): from the scenario alone, before any run): envelope on "
        f"||e_xy|| after {SETTLE:g} s {um * ap.envelope.min():.3g}-{um * ap.peak:.3g} um (peak {um * ap.peak:.4g} um)",
        f"  its terms, largest per axis [um]: {parts}",
        f"  the micro loop's channel: decay {ap.decay:.6g} per sample (verified exactly), acceleration gain "
        f"{ap.l1_accel:.4g} m per m/s^2, cancellation gain {ap.l1_cancel:.4g} m per m/s^2, noise gain (l2) "
        f"{ap.noise_l2:.4g}",
        f"  noise: Gaussian, unbounded; bounded with probability >= {1 - s.noise_risk:g} per run over every sample "
        f"after {SETTLE:g} s (union bound, for any seed: at most a fraction {s.noise_risk:g} of noise draws can "
        f"exceed it)",
        f"  hypotheses (checked on a run by `mami-drake check`): the plant's transmission error within the file's; "
        f"the loop linear (no clipping, no stroke limit, the reading valid); the motors' rates within "
        f"{1 + s.rate_margin:g} x the plan's + {s.rate_floor:g} rad/s; the macro side's acceleration at the plate "
        f"within the transmission error's + {s.macro_acceleration:g} m/s^2 (the law's error enters here); "
        f"the payload in its declared set (plant gain {ap.gain_range[0]:.3g}-{ap.gain_range[1]:.3g})",
        "  certified at the loop's samples only; the motion between samples is not bounded",
    ]


def endpoint_a_priori_for_log_file(log, metrics) -> list[str] | None:
    """``mami-drake check``'s (b) a-priori lines for a log read from disk (None when its scenario
    is not a macro-micro pair); the last line's verdict word is "holds", "VIOLATED" or
    "HYPOTHESIS FAILED"."""
    from mami_drake.endpoint_metrics import endpoint_rows
    from mami_drake.verification.a_priori import scenario_of_record

    if not metrics or "scenario" not in metrics or not metrics["scenario"].get("endpoint"):
        return None
    # The law does not enter this certificate (its error is the macro side's input, declared):
    # the record's law is left out, so that any law's run is read.
    record = dict(metrics["scenario"])
    record["control"] = {k: v for k, v in record.get("control", {}).items() if k != "law"}
    try:
        scenario = scenario_of_record(record)
        _stage(scenario)
    except (ValueError, KeyError, TypeError):
        return None
    try:
        ap = endpoint_a_priori_certificate(scenario)
        model = scenario.models()[0]
        stage = _stage_of(scenario, model)
        rows = endpoint_rows(log, scenario, stage)
        for key in ("endpoint_state", "endpoint_encoders"):  # on the rows endpoint_rows keeps
            if key in log:
                rows[key] = np.asarray(log[key])[-rows["t"].size:]
        r = check_endpoint_a_priori_on_run(ap, scenario, rows)
    except (ValueError, KeyError, TypeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return [f"  certificate (a priori, (b)): not computed ({msg})"]
    hyp = r["hypotheses_hold"]
    word = verdict(r)
    lines = [f"  certificate (a priori, (b): from the scenario alone): envelope after {SETTLE:g} s "
             f"{1e6 * ap.envelope.min():.3g}-{1e6 * ap.peak:.3g} um, measured peak {1e6 * r['peak_measured']:.3g} um; "
             f"smallest margin {1e6 * r['margin']:.3g} um at t = {r['margin_t']:.4g} s; largest window ratio "
             f"{r['ratio']:.3g}x (t0 = {r['ratio_t0']:g} s)"]
    for name, v in r["hypotheses"].items():
        lines.append(f"  certificate (a priori, (b)): hypothesis: {name}: {'held' if v['holds'] else 'FAILED'}"
                     + (f" ({v['detail']})" if v["detail"] else ""))
    lines.append(f"  certificate (a priori, (b)): {word}"
                 + ("" if hyp else " (the a-priori envelope does not apply to this run)"))
    return lines
