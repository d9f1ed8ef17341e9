"""Each control law against an independent statement of its equation.

tests/test_one_text.py runs each compiled kernel against its own text interpreted, so a wrong
formula passes there. Here every law's torque is compared with the paper's equation written
out again in plain NumPy from the paper's text (its printed errata as the project reads them,
docs/paper-errata.md), at seeded random states, on two mechanisms (the paper's parallel one and
the serial one, which the laws were not written on). The transcriptions take only the
mechanism's public model quantities: the reduced inertia I* and bias N (the closed chain's M
and C through the closure), the task Jacobians G and their velocity products Gdot phidot, the
task pose f(phi) and the virtual pose f(phi_l, phi_s0). They assemble G~ (Eqs. 38, 40), the
gains (Eqs. 110-111), Q and P (Eqs. 113, 85) themselves, and take the payload sensitivity from
two models of different payload masses, not from the mechanism's ``payload_sensitivity``.

Where the paper gives no closed form (the paper-form robust term with interval bounds, the
payload estimator), a property that defines the quantity is checked instead: the bounds hold
for every mass of the declared set (Assumptions 1-2), the Lyapunov function's derivative obeys
the inequality of the Appendix, and least squares recovers the payload exactly from data the
model generates.

Tolerances (see :func:`agree`): a backward-stable solve of a system of condition number kappa
is exact to about n eps kappa relative to the solution; the law and the transcription reach the
same torque by different algebra (normal equations against an SVD pseudo-inverse, a Cholesky
factor against a general solve), so they agree to c n eps kappa of the torque's size, kappa
the largest condition number among the matrices the equation solves, with c = 100 for the few
solves in sequence.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from mami_drake.control.estimation import (
    EstimatorSettings,
    estimator_constants,
    estimator_memory_size,
    estimator_midpoint,
    estimator_torque_slot,
    estimator_update,
)
from mami_drake.control.laws import (
    Adaptive,
    MamiDecomposition,
    MinimumTorque,
    ResolvedAcceleration,
    Robust,
    Stabilizing,
)
from mami_drake.control.laws.task_space import task_error_law
from mami_drake.mechanisms import load_mechanism

EPS = np.finfo(float).eps
MECHANISMS = ("parallel", "serial")
STATES = 4
"""Random states per mechanism and law."""
R = 0.2
"""The declared relative payload uncertainty (section 3.4: 20 %)."""


# ------------------------------------------------------------------------- the plant side
class Plant:
    """One mechanism: its nominal model, and I*, N at any payload mass by the affine law
    I*(m) = I~ + (m - m~) I_m (checked below against a third model, not assumed)."""

    def __init__(self, name: str):
        self.name = name
        self.nominal = load_mechanism(name)
        self.m_nom = float(self.nominal.payload_mass)
        self.heavier = self.nominal.with_payload_mass(self.m_nom * (1.0 + R))
        self.lighter = self.nominal.with_payload_mass(self.m_nom * (1.0 - R))

    def dynamics(self, model, phi, phidot):
        rs = model.reduced_state(phi, phidot)
        return np.asarray(rs.inertia, dtype=float), np.asarray(rs.bias, dtype=float)

    def sensitivity(self, phi, phidot):
        """(I_m, N_m): the derivatives of I*, N in the payload mass, from the set's two ends."""
        I_hi, N_hi = self.dynamics(self.heavier, phi, phidot)
        I_lo, N_lo = self.dynamics(self.lighter, phi, phidot)
        span = 2.0 * R * self.m_nom
        return (I_hi - I_lo) / span, (N_hi - N_lo) / span

    def at_mass(self, phi, phidot, mass):
        I0, N0 = self.dynamics(self.nominal, phi, phidot)
        I_m, N_m = self.sensitivity(phi, phidot)
        return I0 + (mass - self.m_nom) * I_m, N0 + (mass - self.m_nom) * N_m


@functools.cache
def plant(name: str) -> Plant:
    return Plant(name)


class State:
    """The model quantities at one state, and a desired motion near it (mm and mm/s off, so
    that the robust term's bounds are tight: see the Lyapunov test)."""

    def __init__(self, p: Plant, rng, *, near: float = 1.0):
        model = p.nominal
        nm, ns, m = model.n_macro, model.n_micro, model.task_dim
        # near < 1: the small joints that much nearer nominal and slower, and the desired motion
        # that much nearer the state, so that the augmented error x is small in both channels.
        self.phi = model.phi0 + np.concatenate([rng.uniform(-0.1, 0.1, nm), near * rng.uniform(-0.02, 0.02, ns)])
        self.phidot = np.concatenate([rng.normal(scale=0.5, size=nm), near * rng.normal(scale=0.5, size=ns)])
        self.step = model.step(self.phi, self.phidot)
        a, v = self.step.actual, self.step.virtual
        self.nm, self.m = nm, m
        self.I, self.N = np.asarray(self.step.inertia, dtype=float), np.asarray(self.step.bias, dtype=float)
        self.u, self.u_dot, self.G, self.h = a.u, a.u_dot, np.asarray(a.G), np.asarray(a.Gdot_phidot)
        self.u_hat, self.u_hat_dot, self.h_hat = v.u, v.u_dot, np.asarray(v.Gdot_phidot)
        self.G_l, self.G_s = self.G[:, :nm], self.G[:, nm:]
        self.G_hat_l = np.asarray(v.G)[:, :nm]
        # G~ = [[G_l, G_s], [G_hat_l, 0]] (Eqs. 38, 40); H~ phidot stacks both velocity products (Eq. 39).
        self.G_tilde = np.block([[self.G_l, self.G_s], [self.G_hat_l, np.zeros((m, ns))]])
        self.H_tilde = np.concatenate([self.h, self.h_hat])
        # The large-joint velocity product h_ll: Gdot phidot with phidot_s = 0 (Eq. 8).
        phidot_l = self.phidot.copy()
        phidot_l[nm:] = 0.0
        self.h_ll = np.asarray(model.task_bias(self.step, phidot_l), dtype=float)
        self.desired = np.concatenate([self.u + near * rng.normal(scale=1e-3, size=m),
                                       self.u_dot + near * rng.normal(scale=1e-2, size=m), rng.normal(size=m)])
        self.u_d, self.ud_d, self.udd_d = self.desired[:m], self.desired[m : 2 * m], self.desired[2 * m :]
        self.e, self.e_dot = self.u - self.u_d, self.u_dot - self.ud_d
        self.e_bar, self.e_bar_dot = self.u_hat - self.u_d, self.u_hat_dot - self.ud_d
        eps = np.concatenate([self.e, self.e_bar])
        eps_dot = np.concatenate([self.e_dot, self.e_bar_dot])
        self.x = np.concatenate([eps, eps_dot])  # x = (eps, eps_dot) (Eqs. 33, 35)


def states(name: str, seed: int, near: float = 1.0) -> list[State]:
    rng = np.random.default_rng(seed)
    return [State(plant(name), rng, near=near) for _ in range(STATES)]


def agree(got, want, kappa: float):
    """|got - want| <= 100 n eps kappa max|want| (module docstring)."""
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    scale = float(np.max(np.abs(want)))
    err = float(np.max(np.abs(got - want)))
    assert err <= 100 * want.size * EPS * kappa * scale, (err, scale, kappa)


def agree_robust(out, T_s, T_r, bounds, kappa: float):
    """The robust law's output against T^s + T^r and its bounds, each as :func:`agree`."""
    agree(out.diagnostics["torque_robust"], T_r, kappa)
    agree(out.torque, T_s + T_r, kappa)
    for key, value in bounds.items():
        agree(out.diagnostics[key], value, kappa)


def cond(*matrices) -> float:
    return max(float(np.linalg.cond(A)) for A in matrices)


# ------------------------------------------------------------------------- the paper's equations
def gains(lambdas):
    """K_p = diag(-lambda^2) (Eq. 110), K_v = diag(-2 lambda) (Eq. 111 with the sign of its text:
    double eigenvalues -lambda of A_hat = [[0, I], [K_p, K_v]], Eqs. 60, 84; errata §3.1)."""
    lam = np.asarray(lambdas, dtype=float)
    return np.diag(-(lam**2)), np.diag(-2.0 * lam)


def lyapunov(lambdas, q_scale):
    """(A_hat, Q, P): Q = s blockdiag(diag(lambda), I) (Eq. 113) and P solving
    P A_hat + A_hat^T P = -Q (Eq. 85), by its Kronecker form (not the closed form of Eq. 114,
    which does not solve it: errata §3.2)."""
    k = len(lambdas)
    Kp, Kv = gains(lambdas)
    A = np.block([[np.zeros((k, k)), np.eye(k)], [Kp, Kv]])
    Q = q_scale * np.block([[np.diag(lambdas), np.zeros((k, k))], [np.zeros((k, k)), np.eye(k)]])
    n = 2 * k
    # vec(P A + A^T P) = (A^T kron I + I kron A^T) vec(P) (column-major vec).
    K = np.kron(A.T, np.eye(n)) + np.kron(np.eye(n), A.T)
    P = np.linalg.solve(K, -Q.reshape(-1, order="F")).reshape(n, n, order="F")
    return A, Q, 0.5 * (P + P.T)


def task_law(s: State, lambda_e: float):
    """eta = u_dd_d + K_v e_dot + K_p e, K_v = -2 lambda_e, K_p = -lambda_e^2 (the resolved
    acceleration task law; errata §3.7)."""
    return s.udd_d - 2.0 * lambda_e * s.e_dot - lambda_e**2 * s.e


def sigma(s: State, lambdas):
    """Sigma = G~^-1 (K_v eps_dot + K_p eps - H~ phidot + (u_dd_d, u_dd_d)) (Eq. 74)."""
    Kp, Kv = gains(lambdas)
    k = len(lambdas)
    rhs = Kv @ s.x[k:] + Kp @ s.x[:k] - s.H_tilde + np.concatenate([s.udd_d, s.udd_d])
    return np.linalg.solve(s.G_tilde, rhs)


def stabilizing(s: State, lambdas, I, N):
    """T^s = N + I Sigma (Eq. 87) on the model (I, N)."""
    S = sigma(s, lambdas)
    return N + I @ S, S


def sat(z):
    """Eq. 90."""
    nz = np.linalg.norm(z)
    return z if nz <= 1.0 else z / nz


def gerschgorin(A) -> float:
    """inf of the union of the Gerschgorin discs of A (Eq. 107)."""
    d = np.diag(A)
    return float(np.min(d - (np.sum(np.abs(A), axis=1) - np.abs(d))))


def robust_paper(s: State, lambdas, q_scale, I_true, N_true):
    """T^r of Theorem 1 as printed, oracle bounds: Gamma (Eq. 70), alpha (Eq. 107), gamma (Eq.
    105), delta (Eq. 96), beta (Eq. 79), z (Eq. 91, alpha_o = alpha as section 3.3 closes),
    T^r = -beta I~ sat(z) (Eq. 89)."""
    _, _, P = lyapunov(lambdas, q_scale)
    k = len(lambdas)
    Sig = sigma(s, lambdas)
    dI, dN = I_true - s.I, N_true - s.N
    IinvdI = np.linalg.solve(I_true, dI)
    Gamma = -0.5 * (IinvdI + IinvdI.T)
    alpha = gerschgorin(np.eye(len(Sig)) + Gamma)
    gamma = np.linalg.norm(IinvdI, "fro")
    delta = np.linalg.norm(np.linalg.solve(I_true, dN))
    beta = (gamma * np.linalg.norm(Sig) + delta) / alpha
    z = alpha * beta * s.G_tilde.T @ (P @ s.x)[k:]  # [B]^T [P] x: the rows of eps_dot
    return -beta * s.I @ sat(z), dict(alpha=alpha, beta=beta, gamma=gamma, delta=delta, z_norm=np.linalg.norm(z))


def robust_weighted(s: State, lambdas, q_scale, I, N, *, I_true=None, N_true=None, interval=None):
    """The inertia-weighted T^r (errata §3.9): I~ = L L^T, S = L^T I^-1 L, alpha the Gerschgorin
    bound of S, gamma_w = ||L^T I^-1 dI||_F, delta_w = ||L^T I^-1 dN||, beta = (gamma_w ||Sigma||
    + delta_w) / alpha (oracle); or, for every m with |m - m_c| <= r m_c (``interval`` = (r,
    m_c, I_m, N_m)), alpha = 1 / (1 + r), beta = r m_c ||L^-1 (I_m Sigma + N_m)|| / ((1 - r)
    alpha). z = alpha beta L^-1 G~^T B^T P x, T^r = -beta L sat(z). (I, N): the model the law
    is centred on (I~, N~; the adaptive law's model at m_hat)."""
    _, _, P = lyapunov(lambdas, q_scale)
    k = len(lambdas)
    Sig = sigma(s, lambdas)
    L = np.linalg.cholesky(I)
    if interval is None:
        LtIinv = L.T @ np.linalg.inv(I_true)
        alpha = gerschgorin(LtIinv @ L)
        gamma = np.linalg.norm(LtIinv @ (I_true - I), "fro")
        delta = np.linalg.norm(LtIinv @ (N_true - N))
        beta = (gamma * np.linalg.norm(Sig) + delta) / alpha
    else:
        r, m_c, I_m, N_m = interval
        alpha = 1.0 / (1.0 + r)
        beta = r * m_c * np.linalg.norm(np.linalg.solve(L, I_m @ Sig + N_m)) / ((1.0 - r) * alpha)
    w = s.G_tilde.T @ (P @ s.x)[k:]
    z = alpha * beta * np.linalg.solve(L, w)
    return -beta * L @ sat(z), dict(alpha=alpha, beta=beta, z_norm=np.linalg.norm(z))


# ------------------------------------------------------------------------- the fixtures
@pytest.fixture(scope="module", params=MECHANISMS)
def name(request):
    return request.param


def test_the_dynamics_are_affine_in_the_payload_mass(name):
    """The premise of the sensitivity used below (errata §3.9): a third model, 7 % heavier,
    lies on the line through the set's two ends, to rounding (cond(I*) eps of its size)."""
    p = plant(name)
    other = p.nominal.with_payload_mass(1.07 * p.m_nom)
    for s in states(name, 11):
        I_want, N_want = p.dynamics(other, s.phi, s.phidot)
        I_got, N_got = p.at_mass(s.phi, s.phidot, 1.07 * p.m_nom)
        agree(I_got, I_want, cond(I_want))
        agree(N_got, N_want, cond(I_want))
        # The nominal model's step and its reduced state are the same I~, N~.
        I0, N0 = p.dynamics(p.nominal, s.phi, s.phidot)
        agree(s.I, I0, 1.0)
        agree(s.N, N0, 1.0)


def test_the_model_quantities_read_as_the_paper_defines_them(name):
    """u_dot = G phidot (Eq. 2) and u_hat_dot = G_hat_l phidot_l (Eq. 14), to rounding."""
    for s in states(name, 12):
        agree(s.u_dot, s.G @ s.phidot, 1.0)
        agree(s.u_hat_dot, s.G_hat_l @ s.phidot[: s.nm], 1.0)


# ------------------------------------------------------------------------- the task-space laws
def test_the_task_space_error_law_is_the_resolved_acceleration_law(name):
    lam = 7.5
    for s in states(name, 1):
        U, Ud = np.concatenate([s.u, s.u_hat]), np.concatenate([s.u_dot, s.u_hat_dot])
        e, e_dot, eta = task_error_law(U, Ud, s.desired, lam, s.m)
        agree(e, s.e, 1.0)
        agree(e_dot, s.e_dot, 1.0)
        agree(eta, task_law(s, lam), 1.0)


def test_resolved_acceleration_is_proposition_1_with_the_minimum_norm_xi(name):
    """T = I~ xi + N~ (Eq. 4), xi = G^+ (eta - Gdot phidot), the minimum-norm solution of Eq. 5
    (an SVD pseudo-inverse here; the law solves the normal equations G G^T)."""
    settings = ResolvedAcceleration(lambda_e=8.0)
    law = settings.build(plant(name).nominal)
    for s in states(name, 2):
        xi = np.linalg.pinv(s.G) @ (task_law(s, settings.lambda_e) - s.h)
        want = s.I @ xi + s.N
        agree(law(s.step, s.desired, 0.0).torque, want, cond(s.G @ s.G.T, s.I))


def test_minimum_torque_is_proposition_2_with_the_minimum_norm_torque(name):
    """T = A^+ (eta + A N~ - Gdot phidot), A = G I~^-1: the minimum-norm solution of Eq. 7."""
    settings = MinimumTorque(lambda_e=12.0)
    law = settings.build(plant(name).nominal)
    for s in states(name, 3):
        A = s.G @ np.linalg.inv(s.I)
        want = np.linalg.pinv(A) @ (task_law(s, settings.lambda_e) + A @ s.N - s.h)
        agree(law(s.step, s.desired, 0.0).torque, want, cond(A @ A.T, s.I))


def test_mami_decomposition_is_propositions_3_and_4_as_read(name):
    """Eqs. 4, 8-12 in the project's reading (errata §3.4, the law's docstring): Eq. 8 takes
    the large-joint velocity product h_ll, Eq. 9 the rest; Eq. 12 acts on the actual error e;
    Eq. 11's u_hat_dd = G_hat_l xi_l + Gdot_hat phidot is substituted, so that
    G_l xi_l = 2 u_dd_d - u_hat_dd - 2 lambda_v e_bar_dot - lambda_v^2 e_bar - h_ll gives
    (G_l + G_hat_l) xi_l = 2 u_dd_d - 2 lambda_v e_bar_dot - lambda_v^2 e_bar - h_ll - Gdot_hat
    phidot (one solve; the law goes through (I + G_hat_l G_l^-1) u_hat_dd instead)."""
    settings = MamiDecomposition(lambda_e=9.0, lambda_virtual=4.0)
    law = settings.build(plant(name).nominal)
    lv, le = settings.lambda_virtual, settings.lambda_e
    for s in states(name, 4):
        b = 2.0 * s.udd_d - 2.0 * lv * s.e_bar_dot - lv**2 * s.e_bar - s.h_ll - s.h_hat
        xi_l = np.linalg.solve(s.G_l + s.G_hat_l, b)
        eta_s = -2.0 * le * s.e_dot - le**2 * s.e  # Eq. 12
        xi_s = np.linalg.solve(s.G_s, eta_s - (s.h - s.h_ll))  # Eq. 9
        want = s.I @ np.concatenate([xi_l, xi_s]) + s.N  # Eq. 4
        agree(law(s.step, s.desired, 0.0).torque, want, cond(s.G_l, s.G_l + s.G_hat_l, s.G_s, s.I))
        # And Eq. 11 holds with the u_hat_dd this xi_l produces.
        u_hat_dd = s.G_hat_l @ xi_l + s.h_hat
        eta_l = 2.0 * s.udd_d - u_hat_dd - 2.0 * lv * s.e_bar_dot - lv**2 * s.e_bar
        agree(s.G_l @ xi_l, eta_l - s.h_ll, cond(s.G_l + s.G_hat_l))


# ------------------------------------------------------------------------- Theorem 1's laws
def test_stabilizing_is_eqs_74_and_87(name):
    lambdas = [12.0, 11.0, 10.0, 6.0, 5.0, 4.0]
    law = Stabilizing(lambdas=lambdas).build(plant(name).nominal)
    for s in states(name, 5):
        want, _ = stabilizing(s, lambdas, s.I, s.N)
        agree(law(s.step, s.desired, 0.0).torque, want, cond(s.G_tilde, s.I))


PAPER_ERROR = 0.01
"""The paper form's true payload error: at the paper's 20 % Assumption 1 fails on this
mechanism in joint coordinates (errata §3.8: the law refuses); at 1 % its Gerschgorin alpha is
positive on both mechanisms, and so is its interval bound's (r m~ ||I~^-1 I_m|| < 1), so the
printed equations can be evaluated."""


@pytest.mark.parametrize("error", [R, -R])
def test_robust_weighted_oracle_is_the_errata_form(name, error):
    p = plant(name)
    true = p.heavier if error > 0 else p.lighter
    settings = Robust(form="weighted", bounds="oracle", q_scale=2e4)
    law = settings.build(p.nominal, true_model=true)
    for s in states(name, 6):
        I_t, N_t = p.dynamics(true, s.phi, s.phidot)
        T_s, _ = stabilizing(s, settings.lambdas, s.I, s.N)
        T_r, bounds = robust_weighted(s, settings.lambdas, settings.q_scale, s.I, s.N, I_true=I_t, N_true=N_t)
        out = law(s.step, s.desired, 0.0)
        kappa = cond(s.G_tilde, s.I, I_t)
        agree_robust(out, T_s, T_r, bounds, kappa)


@pytest.mark.parametrize("error", [PAPER_ERROR, -PAPER_ERROR])
def test_robust_paper_oracle_is_eqs_70_to_107_as_printed(name, error):
    p = plant(name)
    true = p.nominal.with_payload_mass(p.m_nom * (1.0 + error))
    settings = Robust(form="paper", bounds="oracle", q_scale=2e4)
    law = settings.build(p.nominal, true_model=true)
    for s in states(name, 7):
        I_t, N_t = p.dynamics(true, s.phi, s.phidot)
        T_s, _ = stabilizing(s, settings.lambdas, s.I, s.N)
        T_r, bounds = robust_paper(s, settings.lambdas, settings.q_scale, I_t, N_t)
        assert bounds["alpha"] > 0  # Assumption 1 at this state (else the law refuses it)
        out = law(s.step, s.desired, 0.0)
        kappa = cond(s.G_tilde, s.I, I_t)
        agree_robust(out, T_s, T_r, bounds, kappa)


def test_robust_weighted_interval_is_the_errata_form(name):
    p = plant(name)
    settings = Robust(form="weighted", bounds="interval", q_scale=2e4, relative_mass_uncertainty=0.15)
    law = settings.build(p.nominal)
    r = settings.relative_mass_uncertainty
    for s in states(name, 8):
        I_m, N_m = p.sensitivity(s.phi, s.phidot)
        T_s, _ = stabilizing(s, settings.lambdas, s.I, s.N)
        T_r, bounds = robust_weighted(s, settings.lambdas, settings.q_scale, s.I, s.N, interval=(r, p.m_nom, I_m, N_m))
        out = law(s.step, s.desired, 0.0)
        kappa = cond(s.G_tilde, s.I)
        agree_robust(out, T_s, T_r, bounds, kappa)


def test_adaptive_is_the_weighted_interval_law_about_the_estimate(name):
    """T^s on the model at m_hat plus the weighted interval T^r of relative radius rho / m_hat
    about m_hat (docs/adaptive.md): the model at m_hat from the affine law, not the law's own."""
    p = plant(name)
    settings = Adaptive(q_scale=2e4)
    law = settings.build(p.nominal)
    rng = np.random.default_rng(9)
    for s in states(name, 9):
        m_hat = p.m_nom * rng.uniform(1.0 - R, 1.0 + R)
        rho = m_hat * rng.uniform(0.01, 0.1)
        I_hat, N_hat = p.at_mass(s.phi, s.phidot, m_hat)
        I_m, N_m = p.sensitivity(s.phi, s.phidot)
        T_s, _ = stabilizing(s, settings.lambdas, I_hat, N_hat)
        T_r, bounds = robust_weighted(s, settings.lambdas, settings.q_scale, I_hat, N_hat,
                                      interval=(rho / m_hat, m_hat, I_m, N_m))
        out = law(s.step, s.desired, 0.0, payload_estimate=(m_hat, rho))
        kappa = cond(s.G_tilde, I_hat)
        agree(out.diagnostics["torque_robust"], T_r, kappa)
        agree(out.torque, T_s + T_r, kappa)
        for key in ("alpha", "beta", "z_norm"):
            agree(out.diagnostics[key], bounds[key], kappa)
        agree(out.diagnostics["m_hat"], m_hat, 1.0)


# ------------------------------------------------------------------------- properties of T^r
def _lyapunov_terms(s: State, lambdas, q_scale, torque, I_true, N_true):
    """(V_dot, -x^T Q x / 2, w^T Omega) on the true plant (I_true, N_true) under ``torque``, with
    V = x^T P x / 2: x_dot = A_hat x + B G~ (phi_dd - Sigma), phi_dd = I^-1 (T - N), so
    V_dot = -x^T Q x / 2 + w^T (phi_dd - Sigma), w = G~^T B^T P x (the Appendix)."""
    _, Q, P = lyapunov(lambdas, q_scale)
    k = len(lambdas)
    Sig = sigma(s, lambdas)
    phi_dd = np.linalg.solve(I_true, torque - N_true)
    w = s.G_tilde.T @ (P @ s.x)[k:]
    omega = -np.linalg.solve(I_true, (I_true - s.I) @ Sig + (N_true - s.N))  # Eq. 73
    return -0.5 * s.x @ Q @ s.x + w @ (phi_dd - Sig), -0.5 * s.x @ Q @ s.x, w @ omega, np.abs(w) @ np.abs(phi_dd)


@pytest.mark.parametrize("form, bounds", [("weighted", "oracle"), ("weighted", "interval"), ("paper", "oracle"),
                                          ("paper", "interval")])
def test_the_robust_term_keeps_the_appendix_inequality_for_every_mass_of_the_set(name, form, bounds):
    """For each true mass the law covers (the oracle's plant, heavier and lighter; every mass of
    the declared set for interval bounds: both ends and three inside), the law's alpha and beta
    are bounds (Assumption 1: alpha <= the least eigenvalue of S, or of I + Gamma for the
    printed form; Assumption 2: alpha beta >= ||L^T Omega||, or ||Omega||), and the Lyapunov
    derivative V_dot = -x^T Q x / 2 + w^T (Omega + I^-1 T^r) obeys the Appendix's step: the
    cross term w^T (Omega + I^-1 T^r) is <= 0 where z saturates (T^r outweighs the
    uncertainty) and <= ||z|| - ||z||^2 <= 1/4 where it does not, so V_dot <= -x^T Q x / 2 + 1/4
    (Eq. 161 before its last step).

    Omega changes sign with the payload error (Delta I, Delta N are proportional to it), so at
    each state one of a pair of masses m~ (1 +- d) has w^T Omega > 0, where T^s alone would break
    the saturated step: the check counts those and needs T^r there. s = 1e6 and errors of about
    1e-4 m, 1e-3 m/s (``near``) make z saturate at most states. The printed form is evaluated
    where Assumption 1 can hold (``PAPER_ERROR``; its interval bound also needs
    r m~ ||I~^-1 I_m|| < 1: 1.12 at r = 0.1 on the parallel mechanism, 2.98 on the serial one).
    Tolerance: 1e-9 of the largest term's size (cond(I*) ~ 1e3-1e4 times eps, two solves)."""
    p = plant(name)
    error = PAPER_ERROR if form == "paper" else R
    if bounds == "oracle":
        masses = p.m_nom * np.array([1.0 + error, 1.0 - error])
    else:
        masses = p.m_nom * (1.0 + error * np.linspace(-1, 1, 5))
    settings = Robust(form=form, bounds=bounds, q_scale=1e6, relative_mass_uncertainty=error)
    needed = cases = 0
    for s in states(name, 10, near=0.1):
        for mass in masses:
            I_t, N_t = p.at_mass(s.phi, s.phidot, mass)
            true = p.nominal.with_payload_mass(mass) if bounds == "oracle" else None
            out = settings.build(p.nominal, true_model=true)(s.step, s.desired, 0.0)
            alpha, beta, z_norm = (out.diagnostics[k] for k in ("alpha", "beta", "z_norm"))
            Sig = sigma(s, settings.lambdas)
            omega = -np.linalg.solve(I_t, (I_t - s.I) @ Sig + (N_t - s.N))  # Eq. 73
            tol = 1e-9
            if form == "weighted":
                L = np.linalg.cholesky(s.I)
                S = L.T @ np.linalg.solve(I_t, L)
                least, need = np.linalg.eigvalsh(0.5 * (S + S.T)).min(), np.linalg.norm(L.T @ omega)
            else:
                IinvdI = np.linalg.solve(I_t, I_t - s.I)
                least = np.linalg.eigvalsh(np.eye(len(Sig)) - 0.5 * (IinvdI + IinvdI.T)).min()
                need = np.linalg.norm(omega)
            assert 0 < alpha <= least * (1 + tol), (alpha, least)  # Assumption 1
            assert alpha * beta >= need * (1 - tol), (alpha * beta, need)  # Assumption 2
            v_dot, qq, w_omega, size = _lyapunov_terms(s, settings.lambdas, settings.q_scale, out.torque, I_t, N_t)
            cross = v_dot - qq
            allowed = 0.0 if z_norm > 1.0 else z_norm - z_norm**2
            assert cross <= allowed + tol * size, (cross, allowed, z_norm)
            assert v_dot <= qq + 0.25 + tol * size
            cases += mass != p.m_nom
            needed += w_omega > allowed + tol * size  # T^s alone (cross = w^T Omega) would fail here
    assert needed >= cases // 2, (needed, cases)  # one mass of each +- pair at every state


# ------------------------------------------------------------------------- the payload estimator
def _estimator_run(p: Plant, rng, true_mass, torque_noise=0.0, samples=8, h=1e-3):
    """Feeds estimator_update a motion whose held torques satisfy the estimator's regression
    equation exactly at each period's midpoint for ``true_mass`` (T = I*(m) a + N(m), I*(m), N(m)
    from the affine law, a = the period's mean acceleration), plus Gaussian ``torque_noise``
    [N m]. Returns (estimates, the weighted regressors and responses it should have used)."""
    model = p.nominal
    n = model.n_phi
    settings = EstimatorSettings(forgetting_time=0.004)  # lam = exp(-1/4): the weights matter
    EF = estimator_constants(settings, h, n, p.m_nom, R)
    mem = np.zeros(estimator_memory_size(n))
    phi = model.phi0 + rng.uniform(-0.05, 0.05, n)
    phidot = rng.normal(scale=0.5, size=n)
    estimates, rows, held = [], [], np.zeros(n)
    for _ in range(samples):
        seen, a, phi_mid, phidot_mid = estimator_midpoint(EF, mem, phi, phidot)
        if seen:
            step = model.step(phi_mid, phidot_mid)
            I_m, N_m = p.sensitivity(phi_mid, phidot_mid)
            I0, N0 = np.asarray(step.inertia, dtype=float), np.asarray(step.bias, dtype=float)
            terms = (I0, N0, I_m, N_m)
            L = np.linalg.cholesky(I0)
            rows.append((np.linalg.solve(L, I_m @ a + N_m), np.linalg.solve(L, held - I0 @ a - N0)))
        else:
            terms = (np.zeros((n, n)), np.zeros(n), np.zeros((n, n)), np.zeros(n))
        status, mem, m_hat, radius = estimator_update(EF, mem, phi, phidot, a, *terms)
        assert status == 0
        estimates.append((m_hat, radius))
        # The next period: a new state, and the torque held over it, exact for true_mass.
        phidot_next = phidot + h * rng.normal(scale=20.0, size=n)
        phi_next = phi + h * 0.5 * (phidot + phidot_next)
        a_next = (phidot_next - phidot) / h
        I_t, N_t = p.at_mass(0.5 * (phi + phi_next), 0.5 * (phidot + phidot_next), true_mass)
        held = I_t @ a_next + N_t + rng.normal(scale=torque_noise, size=n)
        mem[estimator_torque_slot(n)] = held
        phi, phidot = phi_next, phidot_next
    return estimates, rows, float(np.exp(-h / settings.forgetting_time))


def test_the_estimator_recovers_the_payload_exactly_from_data_the_model_generates(name):
    """Least squares on exact data returns the true parameter (and a zero residual, so the
    radius is its floor): 1e-9 of the mass (the regression's sums carry rounding of cond(I~) eps);
    outside the declared set it stops at the set's edge."""
    p = plant(name)
    floor = EstimatorSettings().radius_floor * p.m_nom
    for k, error in enumerate((0.13, -0.07)):
        estimates, _, _ = _estimator_run(p, np.random.default_rng(20 + k), p.m_nom * (1 + error))
        m_hat, radius = estimates[-1]
        assert abs(m_hat - p.m_nom * (1 + error)) <= 1e-9 * p.m_nom, (m_hat, error)
        assert abs(radius - floor) <= 1e-9 * p.m_nom
    estimates, _, _ = _estimator_run(p, np.random.default_rng(22), p.m_nom * 1.5)
    assert estimates[-1][0] == pytest.approx(p.m_nom * (1 + R), rel=1e-12)  # projected onto the set


def test_the_estimate_is_the_weighted_least_squares_fit_of_its_regression(name):
    """With noisy torques: dm = sum lam^(k-i) phi_i . y_i / sum lam^(k-i) |phi_i|^2 (the
    module's recursive sums written as one weighted fit), phi_i = L^-1 (I_m a + N_m),
    y_i = L^-1 (T - I~ a - N~)."""
    p = plant(name)
    estimates, rows, lam = _estimator_run(p, np.random.default_rng(30), p.m_nom * 1.05, torque_noise=2.0)
    k = len(rows)
    weights = lam ** np.arange(k - 1, -1, -1)
    S = sum(wt * phi @ phi for wt, (phi, _) in zip(weights, rows, strict=True))
    Rs = sum(wt * phi @ y for wt, (phi, y) in zip(weights, rows, strict=True))
    want = np.clip(p.m_nom + Rs / S, p.m_nom * (1 - R), p.m_nom * (1 + R))
    assert estimates[-1][0] == pytest.approx(want, rel=1e-9)
    assert abs(estimates[-1][0] - p.m_nom * 1.05) > 1e-6 * p.m_nom  # the noise moved it: a real fit
