"""The paper's controllers as Drake LeafSystems (sections 2 and 3).

Every controller reads the plant's full state (q, v) and the desired task trajectory
(u_d, u_d_dot, u_d_ddot), and writes the actuation in the plant's actuator order. The
control laws themselves are plain functions of one :class:`~mami_drake.dynamics.ModelStep`
of the *controller's* model (the nominal payload, the paper's "~" quantities), so they
can be evaluated and checked by hand outside a diagram.

Laws (the ``name`` accepted by :func:`make_controller`):

``resolved_acceleration``
    Luh et al. (1980), the paper's baseline: eta = u_dd_d - K_v e_dot - K_p e in task
    space, xi the minimum-norm solution of Eq. 5 (Proposition 1), T = I~ xi + N~ (Eq. 4).
``minimum_torque``
    Proposition 2: the minimum-norm T solving Eq. 7 for the same eta.
``mami_decomposition``
    Propositions 3-4 (Eqs. 8-12) in a well-defined form, see :func:`mami_decomposition_law`.
``stabilizing``
    The augmented-error feedback linearization T^s alone (Eqs. 29-60, 86-87).
``robust``
    Theorem 1: T = T^s + T^r (Eqs. 88-91), in the "weighted" form (paper-notes 3.9,
    the default) or the "paper" form (Eqs. 88-91, 96, 105, 107 as printed), with
    "oracle" or "interval" bounds, see :class:`RobustSettings`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RealContinuousLyapunovEquation
from pydrake.systems.framework import LeafSystem, ValueProducer

from .dynamics import MamiModel, ModelStep
from .kinematics import ClosureError
from .parameters import FeedbackGains, TaskGains

__all__ = [
    "AssumptionViolation",
    "SingularJacobianError",
    "ControlOutput",
    "RobustSettings",
    "CONTROLLER_NAMES",
    "MamiController",
    "augmented_error",
    "stabilizing_torque",
    "resolved_acceleration_law",
    "minimum_torque_law",
    "mami_decomposition_law",
    "robust_torque",
    "make_controller",
]

CONTROLLER_NAMES = (
    "resolved_acceleration",
    "minimum_torque",
    "mami_decomposition",
    "stabilizing",
    "robust",
)
ROBUST_FORMS = ("weighted", "paper")
BOUND_MODES = ("oracle", "interval")


class AssumptionViolation(RuntimeError):
    """An assumption of Theorem 1 fails at a state (e.g. Assumption 1: alpha <= 0)."""


class SingularJacobianError(RuntimeError):
    """G~ (Eq. 38) or a task Jacobian is singular at the current state."""


@dataclass
class ControlOutput:
    """One evaluation of a control law (all in phi's order unless said otherwise).

    Attributes:
        torque: T_phi (6) [N m]; torque_s, torque_r: T^s and T^r (zeros where a law has none).
        u, u_hat: actual and virtual end-effector poses; eps, eps_dot: augmented error
        (Eq. 33, 35); V = x^T P x / 2 (Eq. 141) with x = (eps, eps_dot);
        alpha, beta, gamma, delta: the bound functions (Eqs. 79, 96, 105, 107, or their
        weighted / interval forms), z_norm = ||z|| (Eq. 91). Zero for laws without T^r.
    """

    torque: np.ndarray
    torque_s: np.ndarray
    torque_r: np.ndarray
    u: np.ndarray
    u_hat: np.ndarray
    eps: np.ndarray
    eps_dot: np.ndarray
    V: float = 0.0
    alpha: float = 0.0
    beta: float = 0.0
    gamma: float = 0.0
    delta: float = 0.0
    z_norm: float = 0.0
    sigma: np.ndarray | None = None


SINGULARITY_RATIO = 1e-12
"""A Jacobian counts as singular when |det A| / prod_i ||row_i(A)|| (Hadamard's ratio, 1
for orthogonal rows, 0 for dependent ones) falls below this. At home G~ has ratio ~2e-4;
1e-12 is where a double-precision solve has lost all but ~4 significant digits."""


def _solve(A, b, what: str, t: float | None):
    try:
        ratio = abs(np.linalg.det(A)) / np.prod(np.linalg.norm(A, axis=1))
        if not ratio >= SINGULARITY_RATIO:  # also catches NaN
            raise np.linalg.LinAlgError
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        when = "" if t is None else f" at t={t:.4g} s"
        raise SingularJacobianError(
            f"{what} is singular{when} (condition number {np.linalg.cond(A):.3g})"
        ) from None


def augmented_error(step: ModelStep, desired: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """eps = (f(phi) - u_d, f(phi_l, phi_s0) - u_d) and its rate (Eqs. 33, 35)."""
    u_d, u_d_dot = desired[0:3], desired[3:6]
    eps = np.concatenate([step.actual.u - u_d, step.virtual.u - u_d])
    eps_dot = np.concatenate([step.actual.u_dot - u_d_dot, step.virtual.u_dot - u_d_dot])
    return eps, eps_dot


def commanded_acceleration(
    step: ModelStep, desired: np.ndarray, gains: FeedbackGains, t: float | None = None, *, error=None
) -> np.ndarray:
    """Sigma = G~^-1 (K_v eps_dot + K_p eps - H~ phidot + (u_dd_d, u_dd_d)) (Eq. 74).

    ``error`` = (eps, eps_dot) if already computed. K_p, K_v are diagonal (Eqs. 110-111).
    """
    eps, eps_dot = augmented_error(step, desired) if error is None else error
    u_dd_d = desired[6:9]
    rhs = gains.kv_diagonal * eps_dot + gains.kp_diagonal * eps - step.H_tilde_phidot
    rhs[:3] += u_dd_d
    rhs[3:] += u_dd_d
    return _solve(step.G_tilde, rhs, "G~ (Eq. 38)", t)


def stabilizing_torque(
    step: ModelStep, desired: np.ndarray, gains: FeedbackGains, t: float | None = None, *, error=None
) -> tuple[np.ndarray, np.ndarray]:
    """(T^s, Sigma) with T^s = N~ + I~ Sigma (Eqs. 86-87)."""
    sigma = commanded_acceleration(step, desired, gains, t, error=error)
    return step.bias + step.inertia @ sigma, sigma


def _task_eta(step: ModelStep, desired: np.ndarray, gains: TaskGains) -> np.ndarray:
    """eta = u_dd_d - 2 lambda e_dot - lambda^2 e (the resolved-acceleration task law)."""
    lam = gains.lambda_e
    e = step.actual.u - desired[0:3]
    e_dot = step.actual.u_dot - desired[3:6]
    return desired[6:9] - 2.0 * lam * e_dot - lam**2 * e


def resolved_acceleration_law(
    step: ModelStep, desired: np.ndarray, gains: TaskGains, t: float | None = None
) -> np.ndarray:
    """Proposition 1 with the minimum-norm xi: xi = G^+ (eta - Gdot phidot), T = I~ xi + N~."""
    G = step.actual.G
    rhs = _task_eta(step, desired, gains) - step.actual.Gdot_phidot
    GGt = G @ G.T
    xi = G.T @ _solve(GGt, rhs, "G G^T (Eq. 5)", t)
    return step.inertia @ xi + step.bias


def minimum_torque_law(
    step: ModelStep, desired: np.ndarray, gains: TaskGains, t: float | None = None
) -> np.ndarray:
    """Proposition 2: the minimum-norm T with G I~^-1 T = eta - Gdot phidot + G I~^-1 N~ (Eq. 7)."""
    G = step.actual.G
    A = G @ np.linalg.solve(step.inertia, np.eye(6))
    rhs = _task_eta(step, desired, gains) - step.actual.Gdot_phidot + A @ step.bias
    return A.T @ _solve(A @ A.T, rhs, "G I~^-1 G^T... (Eq. 7)", t)


def mami_decomposition_law(
    step: ModelStep,
    desired: np.ndarray,
    gains: TaskGains,
    model: MamiModel,
    phidot: np.ndarray,
    t: float | None = None,
) -> np.ndarray:
    """Propositions 3-4 (Eqs. 8-12), read so that the closed loop is well defined.

    Our reading (paper-notes 3.4):

    * Eq. 8 and 9 split the velocity-product term: xi_l takes only the large-joint
      term h_ll = Gdot phidot evaluated with phidot_s = 0; xi_s takes the rest.
    * Eq. 12 uses the actual error e (as the left side of Eq. 15 requires), with
      positive gains: eta_s = -K_v,s e_dot - K_p,s e.
    * Eq. 11 is implicit: u_hat_dd = G_hat_l xi_l + G_hat_dot phidot depends on xi_l.
      With b = 2 u_dd_d - K_v,l e_bar_dot - K_p,l e_bar - h_ll it reads
      xi_l = G_l^-1 (b - u_hat_dd), and substituting u_hat_dd gives the linear equation
      (I + G_hat_l G_l^-1) u_hat_dd = G_hat_l G_l^-1 b + G_hat_dot phidot,
      solved exactly here (the matrix is ~2 I near nominal, where G_hat_l ~ G_l).
    * Then xi_s = G_s^-1 (eta_s - (Gdot phidot - h_ll)) and T = I~ xi + N~ (Eq. 4).

    With G_hat_l = G_l the closed loop is e_bar_dd = -(K_v,l e_bar_dot + K_p,l e_bar)/2
    and e_dd + K_v,s e_dot + K_p,s e = e_bar_dd: a stable cascade.
    """
    lam_s, lam_l = gains.lambda_e, gains.lambda_virtual
    G_l, G_s = step.actual.G_l, step.actual.G_s
    Gh_l = step.virtual.G_l
    e = step.actual.u - desired[0:3]
    e_dot = step.actual.u_dot - desired[3:6]
    eb = step.virtual.u - desired[0:3]
    eb_dot = step.virtual.u_dot - desired[3:6]
    u_dd_d = desired[6:9]
    phidot_l_only = phidot.copy()
    phidot_l_only[3:] = 0.0
    h_ll = model.kinematics.task_kinematics(
        step.actual.solution.phi, phidot_l_only, step.actual.solution
    ).Gdot_phidot
    b = 2.0 * u_dd_d - 2.0 * lam_l * eb_dot - lam_l**2 * eb - h_ll
    M = Gh_l @ _solve(G_l, np.eye(3), "G_l (Eq. 8)", t)
    u_hat_dd = _solve(
        np.eye(3) + M, M @ b + step.virtual.Gdot_phidot, "I + G_hat_l G_l^-1 (Eq. 11)", t
    )
    xi_l = _solve(G_l, b - u_hat_dd, "G_l (Eq. 8)", t)
    eta_s = -2.0 * lam_s * e_dot - lam_s**2 * e
    xi_s = _solve(G_s, eta_s - (step.actual.Gdot_phidot - h_ll), "G_s (Eq. 9)", t)
    xi = np.concatenate([xi_l, xi_s])
    return step.inertia @ xi + step.bias


@dataclass(frozen=True)
class RobustSettings:
    """Settings of the robust term T^r of Theorem 1.

    Attributes:
        form: "weighted" (paper-notes 3.9: z = alpha_o beta L^-1 w, T^r = -beta L sat(z),
            I~ = L L^T) or "paper" (Eqs. 88-91 as printed: z = alpha_o beta w,
            T^r = -beta I~ sat(z)); w = G~^T B^T P x in both.
        bounds: "oracle" (the true plant's I*, N*, as the paper's simulation) or
            "interval" (every plate mass m with |m - m~| <= r m~, from the nominal model
            alone; deployable).
        relative_mass_uncertainty: r of the interval set (0 < r < 1).
    """

    form: str = "weighted"
    bounds: str = "oracle"
    relative_mass_uncertainty: float = 0.2

    def __post_init__(self):
        if self.form not in ROBUST_FORMS:
            raise ValueError(f"robust form must be one of {ROBUST_FORMS}, got {self.form!r}")
        if self.bounds not in BOUND_MODES:
            raise ValueError(f"bounds must be one of {BOUND_MODES}, got {self.bounds!r}")
        r = self.relative_mass_uncertainty
        if not (math.isfinite(r) and 0 < r < 1):
            raise ValueError(f"relative_mass_uncertainty must be in (0, 1), got {r!r}")


def _gerschgorin_lower(A: np.ndarray) -> float:
    """inf of the union of Gerschgorin discs of a real matrix (Eqs. 106-108)."""
    radii = np.sum(np.abs(A), axis=1) - np.abs(np.diag(A))
    return float(np.min(np.diag(A) - radii))


@dataclass
class RobustTerms:
    """T^r (phi's order) with the bound functions it used (Eqs. 79, 91, 96, 105, 107)."""

    torque: np.ndarray
    alpha: float
    beta: float
    gamma: float
    delta: float
    z_norm: float


def robust_torque(
    step: ModelStep,
    sigma: np.ndarray,
    x: np.ndarray,
    P: np.ndarray,
    settings: RobustSettings,
    *,
    true_step: ModelStep | None = None,
    mass_derivative: tuple[np.ndarray, np.ndarray] | None = None,
    nominal_plate_mass: float | None = None,
    t: float | None = None,
) -> RobustTerms:
    """T^r and its bound functions (Eqs. 79, 88-91, 96, 105, 107; paper-notes 3.9).

    Args:
        step: the controller's model at the state (I~ = step.inertia, N~ = step.bias).
        sigma: Sigma of Eq. 74; x: (eps, eps_dot); P: Lyapunov matrix of Eq. 85.
        true_step: the true plant's model at the state (oracle bounds).
        mass_derivative: (I_m, N_m), the derivatives of I* and N w.r.t. the plate mass
            (interval bounds; I* and N are affine in it).
        nominal_plate_mass: m~ (interval bounds).

    Raises:
        AssumptionViolation: alpha <= 0 (Assumption 1 fails); the message names the time
            and the value.
    """
    n = 6
    I_nom = step.inertia
    w = step.G_tilde.T @ (P @ x)[n:]  # G~^T B^T P x, the vector of Eq. 91
    beta = gamma = delta = 0.0
    weighted = settings.form == "weighted"
    L = np.linalg.cholesky(I_nom) if weighted else None
    if settings.bounds == "oracle":
        if true_step is None:
            raise ValueError("oracle bounds need the true plant's model (true_step)")
        I_true = true_step.inertia
        dI = I_true - I_nom
        dN = true_step.bias - step.bias
        if weighted:
            # S = L^T I^-1 L; gamma_w = ||L^T I^-1 dI||_F, delta_w = ||L^T I^-1 dN||.
            Iinv_L = np.linalg.solve(I_true, L)
            S = L.T @ Iinv_L
            alpha = _gerschgorin_lower(S)
            LtIinv = Iinv_L.T  # (I^-1 L)^T = L^T I^-1 (I symmetric)
            gamma = float(np.linalg.norm(LtIinv @ dI, "fro"))
            delta = float(np.linalg.norm(LtIinv @ dN))
        else:
            IinvdI = np.linalg.solve(I_true, dI)
            Gamma = -0.5 * (IinvdI + IinvdI.T)  # Eq. 70
            alpha = _gerschgorin_lower(np.eye(n) + Gamma)  # Eq. 107
            gamma = float(np.linalg.norm(IinvdI, "fro"))  # Eq. 105
            delta = float(np.linalg.norm(np.linalg.solve(I_true, dN)))  # Eq. 96
        if alpha > 0:
            beta = (gamma * np.linalg.norm(sigma) + delta) / alpha  # Eq. 79
    else:
        if mass_derivative is None or nominal_plate_mass is None:
            raise ValueError("interval bounds need (I_m, N_m) and the nominal plate mass")
        I_m, N_m = mass_derivative
        r = settings.relative_mass_uncertainty
        m_nom = nominal_plate_mass
        if weighted:
            # eig(S) in [1/(1+r), 1/(1-r)] for every m in the set (docs/theorem1.md).
            alpha = 1.0 / (1.0 + r)
            v = np.linalg.solve(L, I_m @ sigma + N_m)
            # ||L^T Omega|| <= r m~ ||L^-1 (I_m Sigma + N_m)|| / (1 - r) = alpha beta.
            gamma = r * m_nom * float(np.linalg.norm(np.linalg.solve(L, I_m), "fro")) / (1.0 - r)
            delta = r * m_nom * float(np.linalg.norm(np.linalg.solve(L, N_m))) / (1.0 - r)
            beta = r * m_nom * float(np.linalg.norm(v)) / ((1.0 - r) * alpha)
        else:
            # I^-1 dI = (m - m~) (I + (m - m~) K)^-1 K with K = I~^-1 I_m; for the whole
            # set ||I^-1 dI||_2 <= g = r m~ ||K|| / (1 - r m~ ||K||) when r m~ ||K|| < 1,
            # and sigma_min(I + Gamma) >= 1 - g.
            K = np.linalg.solve(I_nom, I_m)
            k = r * m_nom * float(np.linalg.norm(K, 2))
            if k >= 1.0:
                when = "" if t is None else f" at t={t:.4g} s"
                raise AssumptionViolation(
                    f"Assumption 1 of Theorem 1 fails{when}: no positive alpha holds for the whole set "
                    f"(paper form, interval bounds: r m~ ||I~^-1 I_m|| = {k:.3g} >= 1, so "
                    "sigma_min(I + Gamma) has no positive lower bound; paper-notes 3.8)"
                )
            else:
                g = k / (1.0 - k)
                alpha = 1.0 - g
                gamma = g
                delta = r * m_nom * float(np.linalg.norm(np.linalg.solve(I_nom, N_m))) / (1.0 - k)
                if alpha > 0:
                    beta = (gamma * np.linalg.norm(sigma) + delta) / alpha
    if not alpha > 0:
        when = "" if t is None else f" at t={t:.4g} s"
        raise AssumptionViolation(
            f"Assumption 1 of Theorem 1 fails{when}: alpha = {alpha:.4g} <= 0 "
            f"({settings.form} form, {settings.bounds} bounds); beta would be negative and "
            "T^r positive feedback (paper-notes 3.8)"
        )
    alpha_o = alpha
    if weighted:
        z = alpha_o * beta * np.linalg.solve(L, w)
        torque_dir = L
    else:
        z = alpha_o * beta * w  # Eq. 91
        torque_dir = I_nom  # Eq. 89
    z_norm = float(np.linalg.norm(z))
    sat = z if z_norm <= 1.0 else z / z_norm  # Eq. 90
    torque = -beta * (torque_dir @ sat)  # Eqs. 89 / paper-notes 3.9
    return RobustTerms(torque, float(alpha), float(beta), float(gamma), float(delta), z_norm)



DIAGNOSTICS_LAYOUT = (
    ("torque", 6),
    ("torque_robust", 6),
    ("u", 3),
    ("u_hat", 3),
    ("eps", 6),
    ("eps_dot", 6),
    ("V", 1),
    ("alpha", 1),
    ("beta", 1),
    ("gamma", 1),
    ("delta", 1),
    ("z_norm", 1),
)
"""Layout of the ``diagnostics`` output: every logged quantity, in one vector, so that
one logger records a run (one publish per step instead of one per quantity)."""
DIAGNOSTICS_LAYOUT_NAMES = tuple(
    f"{name}[{i}]" if size > 1 else name for name, size in DIAGNOSTICS_LAYOUT for i in range(size)
)


def diagnostics_slices() -> dict[str, slice]:
    """Name -> slice of the ``diagnostics`` vector (DIAGNOSTICS_LAYOUT)."""
    out, start = {}, 0
    for name, size in DIAGNOSTICS_LAYOUT:
        out[name] = slice(start, start + size)
        start += size
    return out


def _diagnostics_vector(o: ControlOutput) -> np.ndarray:
    return np.concatenate(
        [
            o.torque, o.torque_r, o.u, o.u_hat, o.eps, o.eps_dot,
            [o.V, o.alpha, o.beta, o.gamma, o.delta, o.z_norm],
        ]
    )


class MamiController(LeafSystem):
    """One of the paper's controllers, wired between trajectory source and plant.

    .. pydrake_system::

        name: MamiController
        input_ports:
        - state
        - desired
        output_ports:
        - actuation
        - torque
        - torque_robust
        - pose
        - virtual_pose
        - augmented_error
        - lyapunov
        - bounds
        - diagnostics

    Ports:
        state: the plant's full state (q, v) (20), the SAP MultibodyPlant's layout (or
            :class:`~mami_drake.exact_plant.ReducedPlant`'s "state" output).
        desired: (u_d, u_d_dot, u_d_ddot) (9).
        actuation: T_phi in the plant's actuator order (paper phi_1..phi_6) (6).
        torque: T_phi in phi's order (phi_l, phi_s) (6); torque_robust: T^r (6).
        pose: u = f(phi) (3); virtual_pose: u_hat = f(phi_l, phi_s0) (3).
        augmented_error: (eps, eps_dot) (12), Eqs. 33, 35.
        lyapunov: V = x^T P x / 2 (1), Eq. 141.
        bounds: (alpha, beta, gamma, delta, ||z||) (5); zeros for laws without T^r.
        diagnostics: all of the above but actuation in one vector (36), DIAGNOSTICS_LAYOUT.

    Only the actuated angles and rates are read from ``state`` (a real robot measures
    its actuated joints); the passive coordinates are used only to warm-start the
    closure solve. All outputs come from one evaluation per context, held in a cache
    entry. The models' cached plant contexts are overwritten whole on each evaluation.

    Args:
        law: one of CONTROLLER_NAMES.
        model: the controller's model (nominal payload: the paper's "~").
        gains: augmented-error gains (Eqs. 110-116, corrected signs).
        task_gains: gains of the 3-dof laws (resolved acceleration, Propositions 1-4).
        robust: settings of T^r (law "robust" only).
        true_model: the plant's true model, for oracle bounds.
    """

    def __init__(
        self,
        *,
        law: str,
        model: MamiModel,
        gains: FeedbackGains = FeedbackGains(),
        task_gains: TaskGains = TaskGains(),
        robust: RobustSettings = RobustSettings(),
        true_model: MamiModel | None = None,
    ):
        super().__init__()
        if law not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {law!r}; choose from {', '.join(CONTROLLER_NAMES)}")
        if law == "robust" and robust.bounds == "oracle" and true_model is None:
            raise ValueError("the robust controller with oracle bounds needs true_model")
        self.law = law
        self.model = model
        self.gains = gains
        self.task_gains = task_gains
        self.robust = robust
        self.true_model = true_model
        self.P = RealContinuousLyapunovEquation(gains.A_hat, gains.Q)  # Eq. 85
        # The oracle's true plant differs from the model only in the plate mass, and
        # I*, N are affine in it (MamiModel.mass_derivative): I = I~ + dm I_m.
        self._oracle_dm = None if true_model is None else true_model.plate_mass - model.plate_mass
        kin = model.kinematics
        self._phi_q = np.concatenate([kin._q_index_l, kin._q_index_s])
        self._phi_v = kin.num_positions + np.concatenate([kin._v_index_l, kin._v_index_s])
        self._nq = kin.num_positions
        self._actuator_phi = model.mami.actuator_phi_indices()
        nx = kin.num_positions + kin.num_velocities
        self.state_input = self.DeclareVectorInputPort("state", nx)
        self.desired_input = self.DeclareVectorInputPort("desired", 9)
        self._cache = self.DeclareCacheEntry(
            "control_output",
            ValueProducer(allocate=lambda: AbstractValue.Make(None), calc=self._calc_cache),
            {self.all_input_ports_ticket()},
        )

        def vec_out(name, size, getter):
            return self.DeclareVectorOutputPort(
                name,
                size,
                lambda context, output: output.SetFromVector(getter(self._output(context))),
                prerequisites_of_calc={self._cache.ticket()},
            )

        self.actuation_output = vec_out("actuation", 6, lambda o: o.torque[self._actuator_phi])
        self.torque_output = vec_out("torque", 6, lambda o: o.torque)
        self.torque_robust_output = vec_out("torque_robust", 6, lambda o: o.torque_r)
        self.pose_output = vec_out("pose", 3, lambda o: o.u)
        self.virtual_pose_output = vec_out("virtual_pose", 3, lambda o: o.u_hat)
        self.augmented_error_output = vec_out(
            "augmented_error", 12, lambda o: np.concatenate([o.eps, o.eps_dot])
        )
        self.lyapunov_output = vec_out("lyapunov", 1, lambda o: np.array([o.V]))
        self.bounds_output = vec_out(
            "bounds", 5, lambda o: np.array([o.alpha, o.beta, o.gamma, o.delta, o.z_norm])
        )
        self.diagnostics_output = vec_out("diagnostics", len(DIAGNOSTICS_LAYOUT_NAMES), _diagnostics_vector)

    def _output(self, context) -> ControlOutput:
        return self._cache.Eval(context)

    def _calc_cache(self, context, abstract_value):
        xs = self.state_input.Eval(context)
        desired = self.desired_input.Eval(context)
        abstract_value.set_value(self.compute(context.get_time(), xs, desired))

    def compute(self, t: float, plant_state: np.ndarray, desired: np.ndarray) -> ControlOutput:
        """The control law at one state: the same numbers the output ports give."""
        xs = np.asarray(plant_state, dtype=float)
        desired = np.asarray(desired, dtype=float)
        if not math.isfinite(xs.sum() + desired.sum()):  # any NaN or inf makes the sum non-finite
            raise ValueError(f"non-finite state or desired trajectory at t={t:.4g} s")
        q = xs[: self._nq]
        phi = xs[self._phi_q]
        phidot = xs[self._phi_v]
        try:
            step = self.model.step(phi, phidot, guess=q)
        except ClosureError as exc:
            raise exc.prefixed(f"at t={t:.4g} s: ") from exc
        eps, eps_dot = augmented_error(step, desired)
        x = np.concatenate([eps, eps_dot])
        V = 0.5 * float(x @ self.P @ x)
        zeros = np.zeros(6)
        out = dict(u=step.actual.u, u_hat=step.virtual.u, eps=eps, eps_dot=eps_dot, V=V)
        law = self.law
        if law == "resolved_acceleration":
            T = resolved_acceleration_law(step, desired, self.task_gains, t)
            return ControlOutput(torque=T, torque_s=T, torque_r=zeros, **out)
        if law == "minimum_torque":
            T = minimum_torque_law(step, desired, self.task_gains, t)
            return ControlOutput(torque=T, torque_s=T, torque_r=zeros, **out)
        if law == "mami_decomposition":
            T = mami_decomposition_law(step, desired, self.task_gains, self.model, phidot, t)
            return ControlOutput(torque=T, torque_s=T, torque_r=zeros, **out)
        T_s, sigma = stabilizing_torque(step, desired, self.gains, t, error=(eps, eps_dot))
        if law == "stabilizing":
            return ControlOutput(torque=T_s, torque_s=T_s, torque_r=zeros, sigma=sigma, **out)
        true_step = None
        mass_derivative = None
        I_m, N_m = self.model.mass_derivative(step.actual)
        if self.robust.bounds == "oracle":
            dm = self._oracle_dm
            true_step = ModelStep(step.actual, step.virtual, step.inertia + dm * I_m, step.bias + dm * N_m)
        else:
            mass_derivative = (I_m, N_m)
        rt = robust_torque(
            step,
            sigma,
            x,
            self.P,
            self.robust,
            true_step=true_step,
            mass_derivative=mass_derivative,
            nominal_plate_mass=self.model.plate_mass,
            t=t,
        )
        return ControlOutput(
            torque=T_s + rt.torque,
            torque_s=T_s,
            torque_r=rt.torque,
            sigma=sigma,
            alpha=rt.alpha,
            beta=rt.beta,
            gamma=rt.gamma,
            delta=rt.delta,
            z_norm=rt.z_norm,
            **out,
        )


def make_controller(
    name: str,
    *,
    model: MamiModel,
    gains: FeedbackGains = FeedbackGains(),
    task_gains: TaskGains = TaskGains(),
    robust: RobustSettings = RobustSettings(),
    true_model: MamiModel | None = None,
) -> MamiController:
    """A controller by name (one of CONTROLLER_NAMES); see :class:`MamiController`."""
    controller = MamiController(
        law=name, model=model, gains=gains, task_gains=task_gains, robust=robust, true_model=true_model
    )
    controller.set_name(f"{name}_controller")
    return controller
