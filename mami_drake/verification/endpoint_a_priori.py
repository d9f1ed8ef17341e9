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
at z = 1 (the double integrator and the observer's constant-d model), so S * r = S3 * (Delta^3 r)
with S3 = S / (1 - z^-1)^3 a stable response, and Delta^3 r_k = h^3 r'''(xi) (mean value,
r smooth): the displacement enters through its jerk. The certificate, per axis (x, y):

    |e_k - (T * n)_k| <= sum_j |S3_j| h^3 J_(k-j) + sum_j |Q_j| A_(k-j) + ||T||_1 q_max + tail_k,   (E.3)

with the bounds

- J = J_te + J_macro: the transmission error's kinematic part at the plate from the actuation
  file (Eq. (E.4)) and the rest of the macro side's jerk, declared (``macro_jerk``: the law's
  error enters here, with the unseen deflection and the friction);
- A: the cancellation's acceleration, from the same amplitudes and the loop's response R;
- q_max = resolution / 2 (the reading is rounded to its resolution);
- tail_k: the part of the convolution older than ``memory``, from the loop's decay, verified
  exactly (:func:`decay_certificate`) and the declared ``startup_jerk``;

and the noise part, Gaussian with per-axis variance sigma^2 sum_j T_j^2, bounded by the union
bound over the samples after the settle time: P(max_k ||(T * n)_k|| > rho) <= N exp(-rho^2 /
(2 sigma^2 ||T||_2^2)) =: delta, rho = sigma ||T||_2 sqrt(2 ln(N / delta)) (``noise_risk``
= delta). The envelope is ||(b_x, b_y)|| + rho.

The transmission error at the plate (Eq. (E.4)): joint j's error te_j = sum_i a_i sin(psi_ij),
psi_ij = h_i N theta_j, reaches the plate kinematically as G_xy,j te_j, whose jerk is at most
|G_xy,j| sum_i a_i (psi'^3 + 3 psi' |psi''| + |psi'''|), with psi' = h_i N theta_dot_j and the
motor rates bounded by the plan's link rates (``rate_margin``, ``rate_floor``, a hypothesis
checked on the run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

__all__ = ["EndpointAPriori", "EndpointAPrioriSettings", "check_endpoint_a_priori_on_run", "decay_certificate",
           "endpoint_a_priori_certificate", "endpoint_a_priori_lines", "impulse_responses", "micro_channel",
           "endpoint_a_priori_for_log_file", "reference_impulse_responses"]

SETTLE = 0.2
"""[s] The (b) figures count the plate error after the start's transient
(:data:`mami_drake.endpoint_metrics.SETTLE_TIME`)."""

DECAY_MARGIN = 0.2
"""The decay rate certified is the spectral radius moved this share of the way to 1: the
Lyapunov inequality then has room for the rounding of P (:func:`decay_certificate`; it charges
only the part of the convolution older than the window, about 1e-9 m)."""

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
    macro_jerk: float = 40.0
    """J_macro [m/s^3]: the jerk of what the macro side leaves at the plate (per axis), beyond the
    transmission error's kinematic part: the law's error (the law's input to this certificate),
    the gears' unseen deflection and ringing, the friction's share, the law's micro torques.
    Declared; checked on the run from r = e - s (Eq. (E.1)) rebuilt from the log."""
    rate_margin: float = 0.15
    """The motors' rates stay within (1 + this) |phidot_plan| + ``rate_floor`` (per joint), the
    gears' deflection rate and ringing on top of the plan's; checked on the run (encoders)."""
    rate_floor: float = 0.02
    """[rad/s] (see ``rate_margin``)."""
    acceleration_floor: float = 5.0
    """[rad/s^2] |theta_ddot| <= 3 |phiddot_plan| + this (the ringing at the gears' mode); its
    share of the jerk bound (Eq. (E.4), the 3 psi' psi'' term) is a few per cent of psi'^3."""
    jerk_floor: float = 500.0
    """[rad/s^3] |theta_dddot| <= 3 |phidddot_plan| + this (the same ringing, one more rate)."""
    cancellation_margin: float = 1.0
    """The cancellation's learnt displacement per harmonic stays within (1 + this) times the
    transmission error's amplitude at the plate."""
    memory: float = 0.1
    """[s] The convolution's window; older inputs are charged through the loop's certified decay
    and ``startup_jerk``."""
    startup_jerk: float = 1e5
    """[m/s^3] A bound on |r'''| over the whole run, the start's transient included (the
    tail's charge; at the loop's decay over ``memory`` it weighs about 1e-12 m)."""
    payload_gain_points: int = 3
    """The acceleration gain g (Eq. (E.1)) of the payload's set is taken at this many points
    across it (its ends and centre at 3); the envelope is the largest over them."""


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
        jerk_bound: (2, n) J_te + J_macro per axis on the loop's whole grid k h [m/s^3], the
            bound on |Delta^3 r| / h^3 the run is checked against; accel_bound: (2, n) the cancellation's bound A (same grid);
        rate_bound: (n_macro, n) the motors' rate bound [rad/s] on the same grid;
        l1_jerk, l1_cancel, noise_l2, noise_l1: the channel's norms (S3 h^3 [m per m/s^3],
            Q [m per m/s^2], T's l2 and l1 [m per m]); decay: the loop's certified decay rate per
            sample; peak: max of the envelope; tier: "a priori".
    """

    t: np.ndarray = field(repr=False)
    envelope: np.ndarray = field(repr=False)
    noise_radius: float
    deterministic: np.ndarray = field(repr=False)
    parts: dict
    jerk_bound: np.ndarray = field(repr=False)
    accel_bound: np.ndarray = field(repr=False)
    rate_bound: np.ndarray = field(repr=False)
    te_amplitudes: dict
    l1_jerk: float
    l1_cancel: float
    noise_l2: float
    noise_l1: float
    decay: float
    peak: float
    mechanism: str
    settings: EndpointAPrioriSettings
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
                "noise_radius": self.noise_radius, "parts": self.parts, "l1_jerk": self.l1_jerk,
                "l1_cancel": self.l1_cancel, "noise_l2": self.noise_l2, "decay": self.decay,
                "noise_risk": self.settings.noise_risk, "macro_jerk": self.settings.macro_jerk}


def _plan(model, cs, n: int, h: float):
    """The plan at the law's n samples, the small joints at nominal (the construction of
    :func:`~.a_priori.plan_states`), with the macro columns of G_xy there:
    (t, phidot_l, phiddot_l, phidddot_l, G_xy,l (n, 2, n_macro))."""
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
    G = np.zeros((n, 2, nm))
    hint = None
    zero = np.zeros(nphi)
    for k in range(n):
        hint = model.inverse(ud[k], hint=hint)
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
    return t, phid, phidd, phiddd, G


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
    t_law, phid, phidd, phiddd, G = _plan(model, cs, n_law, h_law)
    nm = model.n_macro
    s = settings
    # The motors' rates, accelerations and jerks on the law's grid (the hypotheses), each held as
    # the larger of the two neighbouring plan samples over the law period between them.
    def hold_max(v):
        return np.maximum(v, np.concatenate([v[1:], v[-1:]]))

    rate = hold_max((1.0 + s.rate_margin) * np.abs(phid) + s.rate_floor)
    acc = hold_max(3.0 * np.abs(phidd) + s.acceleration_floor)
    jrk = hold_max(3.0 * np.abs(phiddd) + s.jerk_floor)
    Gabs = hold_max(np.abs(G))  # (n, 2, nm)
    # G's own rates along the plan (central differences), for the product rule of (G te)'''.
    G1 = hold_max(np.abs(np.gradient(G, h_law, axis=0)))
    G2 = hold_max(np.abs(np.gradient(np.gradient(G, h_law, axis=0), h_law, axis=0)))
    G3 = hold_max(np.abs(np.gradient(np.gradient(np.gradient(G, h_law, axis=0), h_law, axis=0), h_law, axis=0)))
    te = _te_of(nominal, nm)
    J_te = np.zeros((n_law, 2))
    A_h = np.zeros((n_law, 2))
    for j, harm in te.items():
        e0 = sum(a for a, _ in harm)
        e1 = sum(a * c * rate[:, j] for a, c in harm)
        e2 = sum(a * (c * c * rate[:, j] ** 2 + c * acc[:, j]) for a, c in harm)
        e3 = sum(a * ((c * rate[:, j]) ** 3 + 3 * c * rate[:, j] * c * acc[:, j] + c * jrk[:, j]) for a, c in harm)
        J_te += (Gabs[:, :, j] * e3[:, None] + 3 * G1[:, :, j] * e2[:, None] + 3 * G2[:, :, j] * e1[:, None]
                 + G3[:, :, j] * e0)
    # The cancellation's acceleration: per harmonic the loop learns, |R| (psi'^2 + |psi''|) times
    # its learnt displacement, at most (1 + margin) the error's amplitude at the plate (a
    # harmonic the file does not name: the largest amplitude the file gives that joint).
    for j, c in loop.harmonics:
        if j >= nm or j not in te:
            continue
        amp = next((a for a, cc in te[j] if abs(cc - c) <= 1e-9 * c), max(a for a, _ in te[j]))
        w = c * rate[:, j]
        A_h += (Gabs[:, :, j] * (amp * (1.0 + s.cancellation_margin) * _response_ratio(loop, w)
                                 * (w * w + c * acc[:, j]))[:, None])
    J = J_te + s.macro_jerk
    # To the loop's grid: each 10 kHz sample takes its law period's bound.
    per = int(round(h_law / h))
    n = (n_law - 1) * per + 1
    idx = np.minimum(np.arange(n) // per, n_law - 1)
    J_f, A_f = J[idx].T, A_h[idx].T  # (2, n)
    rate_f = rate[idx].T
    # The channel, its responses over the memory and its certified decay.
    M, B, C, Dd = micro_channel(loop, sensor)
    mem = int(round(s.memory / h))
    resp = impulse_responses(M, B, C, Dd, mem + 1)
    dec = decay_certificate(M, C)
    S1 = np.cumsum(resp[0])
    S2 = np.cumsum(S1)
    S3 = np.cumsum(S2)
    k_s = int(round(SETTLE / h))
    if k_s < mem:
        raise ValueError(f"memory {s.memory:g} s must be within the settle time {SETTLE:g} s")
    absS3 = np.abs(S3[:mem]) * h**3
    absQ = np.abs(resp[2][:mem])
    fp = mem * np.finfo(float).eps  # the sums' floating-point error (relative, n eps)
    # Convolutions over the window, for the samples k >= k_s: sum_j |S3_j| h^3 J_(k-j).
    ks = np.arange(k_s, n)
    conv_J = np.stack([np.convolve(J_f[a], absS3)[ks] for a in range(2)]) * (1.0 + fp)
    conv_A = np.stack([np.convolve(A_f[a], absQ)[ks] for a in range(2)]) * (1.0 + fp)
    t_noise = resp[1]
    l1_T = float(np.sum(np.abs(t_noise))) + dec.scale(B[:, 1]) * dec.rate**(mem + 1) / (1.0 - dec.rate)
    l2_T = math.sqrt(float(np.sum(t_noise**2)) + (dec.scale(B[:, 1]) * dec.rate**(mem + 1)) ** 2
                     / (1.0 - dec.rate**2))
    quant = l1_T * 0.5 * np.asarray(sensor.resolution[:2])
    # Older than the window: the summation by parts leaves S1, S2, S3 at the window's edge times
    # r and its differences there, and the state's response decays as rate^mem.
    edge = (abs(S1[mem - 1]) + abs(S2[mem - 1]) + abs(S3[mem - 1])) * s.startup_jerk * h**3 * 1e6
    older = dec.scale(B[:, 0]) * dec.rate**mem / (1.0 - dec.rate) * s.startup_jerk * h**3 / (1.0 - dec.rate)**3
    tail = edge + older
    b = conv_J + conv_A + quant[:, None] + tail
    det = np.hypot(b[0], b[1])
    sigma = max(float(sensor.noise[0]), float(sensor.noise[1]))
    count = n - k_s
    rho = sigma * l2_T * math.sqrt(2.0 * math.log(count / s.noise_risk))
    env = det + rho
    parts = {"transmission error (kinematic)": [float(np.max(np.stack(
                 [np.convolve(J_te[idx].T[a], absS3)[ks] for a in range(2)])[a])) for a in range(2)],
             "macro side (declared jerk)": [float(s.macro_jerk * absS3.sum())] * 2,
             "cancellation": [float(v) for v in conv_A.max(axis=1)],
             "quantization": [float(v) for v in quant],
             "older than the window": [float(tail)] * 2,
             "noise (radius, both axes)": [float(rho)] * 2}
    return EndpointAPriori(
        t=ks * h, envelope=env, noise_radius=float(rho), deterministic=det, parts=parts,
        jerk_bound=J_f, accel_bound=A_f, rate_bound=rate_f, te_amplitudes={int(k): v for k, v in te.items()},
        l1_jerk=float(absS3.sum()), l1_cancel=float(absQ.sum()), noise_l2=float(l2_T), noise_l1=float(l1_T),
        decay=float(dec.rate), peak=float(env.max()), mechanism=str(scenario.mechanism), settings=s)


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


def _loop_accelerations(rows, scenario, stage, model) -> np.ndarray | None:
    """a_k (rows, 3): the task acceleration of the loop's logged correction on the micro joints,
    through its mobility B = G I*^-1 S at the logged encoders, refreshed every model period (as
    :meth:`EndpointLoop._refresh_model`); None without the encoders' rows."""
    from mami_drake.control.endpoint_sensor import PoseKinematics

    if "endpoint_encoders" not in rows or "loop_correction" not in rows:
        return None
    kin = PoseKinematics(model)
    enc = rows["endpoint_encoders"]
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
    and |Delta^3 r| / h^3 inside the jerk bound, r = e - s rebuilt from the loop's logged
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
        use = np.max(rate / ap.rate_bound[:, k].T, initial=0.0)
        hyp["motor rates inside the plan's bound"] = (bool(use <= 1.0), f"largest use {use:.3g}")
    a = _loop_accelerations(rows, scenario, _stage_of(scenario, model), model)
    if a is not None:
        sp = np.zeros((t.size, 2))
        sd = np.zeros(2)
        for k in range(t.size - 1):
            sp[k + 1] = sp[k] + h * sd + 0.5 * h * h * a[k, :2]
            sd = sd + h * a[k, :2]
        r = e - sp
        d3 = np.abs(r[3:] - 3.0 * r[2:-1] + 3.0 * r[1:-2] - r[:-3]) / h**3
        k = np.clip(np.rint(t[3:] / h).astype(int), 0, ap.jerk_bound.shape[1] - 1)
        sel = window[3:]
        use = float(np.max(d3[sel] / ap.jerk_bound[:, k[sel]].T, initial=0.0))
        out["jerk_peak"] = float(np.max(d3[sel], initial=0.0))
        hyp["macro side's jerk inside its bound"] = (bool(use <= 1.0), f"largest use {use:.3g}")
    out["hypotheses"] = {k: {"holds": v[0], "detail": v[1]} for k, v in hyp.items()}
    out["hypotheses_hold"] = all(v[0] for v in hyp.values())
    return out


def _stage_of(scenario, model):
    from mami_drake.control.endpoint_stage import stage_from_scenario

    return stage_from_scenario(scenario, model)


def endpoint_a_priori_lines(ap: EndpointAPriori) -> list[str]:
    """What ``mami-drake certify`` prints for a macro-micro pair."""
    s = ap.settings
    um = 1e6
    parts = "; ".join(f"{k} {um * max(v):.3g}" for k, v in ap.parts.items())
    return [
        f"certificate (a priori, the macro-micro pair (b): from the scenario alone, before any run): envelope on "
        f"||e_xy|| after {SETTLE:g} s {um * ap.envelope.min():.3g}-{um * ap.peak:.3g} um (peak {um * ap.peak:.4g} um)",
        f"  its terms, largest per axis [um]: {parts}",
        f"  the micro loop's channel: decay {ap.decay:.6g} per sample (verified exactly), jerk gain "
        f"{ap.l1_jerk:.4g} m per m/s^3, cancellation gain {ap.l1_cancel:.4g} m per m/s^2, noise gain (l2) "
        f"{ap.noise_l2:.4g}",
        f"  noise: Gaussian, unbounded; bounded with probability >= {1 - s.noise_risk:g} per run over every sample "
        f"after {SETTLE:g} s (union bound, for any seed: at most a fraction {s.noise_risk:g} of noise draws can "
        f"exceed it)",
        f"  hypotheses (checked on a run by `mami-drake check`): the plant's transmission error within the file's; "
        f"the loop linear (no clipping, no stroke limit, the reading valid); the motors' rates within "
        f"{1 + s.rate_margin:g} x the plan's + {s.rate_floor:g} rad/s; the macro side's jerk at the plate within "
        f"the transmission error's + {s.macro_jerk:g} m/s^3 (the law's error enters here)",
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
    try:
        scenario = scenario_of_record(metrics["scenario"])
        _stage(scenario)
    except (ValueError, KeyError, TypeError):
        return None
    try:
        ap = endpoint_a_priori_certificate(scenario)
        model = scenario.models()[0]
        stage = _stage_of(scenario, model)
        rows = endpoint_rows(log, scenario, stage)
        if "endpoint_encoders" in log:
            rows["endpoint_encoders"] = np.asarray(log["endpoint_encoders"])[-rows["t"].size:]
        r = check_endpoint_a_priori_on_run(ap, scenario, rows)
    except (ValueError, KeyError, TypeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return [f"  certificate (a priori, (b)): not computed ({msg})"]
    hyp = r["hypotheses_hold"]
    word = ("holds" if r["holds"] else "VIOLATED") if hyp else "HYPOTHESIS FAILED"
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
