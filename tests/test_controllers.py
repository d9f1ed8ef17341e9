"""The paper's controllers: ports, hand-computed torques, tracking floors and claims."""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake import MamiModel, ModelParameters
from mami_drake.control.common import AssumptionViolation, SingularJacobianError
from mami_drake.control.gains import FeedbackGains, TaskGains
from mami_drake.control.laws import LAWS, Robust, law_settings_class
from mami_drake.control.system import MamiController
from mami_drake.mechanisms.base import ClosureError
from mami_drake.mechanisms.parallel.inverse import inverse_kinematics
from mami_drake.simulation import Scenario, simulate
from mami_drake.trajectories import TrajectoryParameters

NOMINAL = 30.0
CONTROLLER_NAMES = tuple(LAWS)


def make_controller(name, *, model, true_model=None, gains=None):
    """A controller by law name with its default settings (``gains``: lambdas and q_scale)."""
    cls = law_settings_class(name)
    kw = {} if gains is None else dict(lambdas=tuple(gains.lambdas), q_scale=gains.q_scale)
    return MamiController(settings=cls(**kw), model=model, true_model=true_model)


@pytest.fixture(scope="module")
def models():
    nominal = MamiModel(ModelParameters(plate_mass=NOMINAL))
    true = MamiModel(ModelParameters(plate_mass=NOMINAL, payload_error=0.2))
    return nominal, true


def _state(model, phi, phidot):
    """Full plant state (q, v) of a closed configuration, as the SAP plant emits it."""
    tk = model.kinematics.task_kinematics(phi, phidot)
    S, _ = model.kinematics.generalized_velocity_map(tk)
    return np.concatenate([tk.solution.q, S @ phidot])


def _random_state(model, rng):
    u = np.array([rng.uniform(-0.1, 0.25), rng.uniform(-0.1, 0.25), rng.uniform(-0.05, 0.05)])
    phi = inverse_kinematics(model.kinematics, u, phi_s=rng.uniform(-0.2, 0.2, 3))
    phidot = rng.normal(scale=0.5, size=6)
    return phi, phidot


def _desired(rng):
    return np.concatenate([rng.uniform(-0.05, 0.2, 3), rng.normal(size=3) * 0.3, rng.normal(size=3)])


COMMON_PORTS = {
    "inputs": {"state": 20, "desired": 9},
    "outputs": {
        "actuation": 6,
        "torque": 6,
        "pose": 3,
        "virtual_pose": 3,
        "augmented_error": 12,
        "lyapunov": 1,
        # torque 6, u 3, u_hat 3, eps 6, eps_dot 6, V 1
        "diagnostics": 25,
    },
}
ROBUST_PORTS = {"torque_robust": 6, "alpha": 1, "beta": 1, "gamma": 1, "delta": 1, "z_norm": 1}
ADAPTIVE_PORTS = {"torque_robust": 6, "m_hat": 1, "radius": 1, "alpha": 1, "beta": 1, "z_norm": 1}


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_port_names_and_sizes(models, name):
    nominal, true = models
    c = make_controller(name, model=nominal, true_model=true)
    inputs = {c.get_input_port(i).get_name(): c.get_input_port(i).size() for i in range(c.num_input_ports())}
    outputs = {
        c.get_output_port(i).get_name(): c.get_output_port(i).size() for i in range(c.num_output_ports())
    }
    expected_inputs = dict(COMMON_PORTS["inputs"])
    expected = dict(COMMON_PORTS["outputs"])
    law_ports = {"robust": ROBUST_PORTS, "adaptive": ADAPTIVE_PORTS}.get(name, {})
    # The law's own diagnostics: one port each, and in the diagnostics vector.
    expected.update(law_ports)
    expected["diagnostics"] += sum(law_ports.values())
    if name == "adaptive":
        expected_inputs["payload_estimate"] = 2  # (m_hat, radius) from the estimator
    assert inputs == expected_inputs
    assert outputs == expected


def _evaluate(controller, state, desired, t=0.0):
    context = controller.CreateDefaultContext()
    context.SetTime(t)
    controller.GetInputPort("state").FixValue(context, state)
    controller.GetInputPort("desired").FixValue(context, desired)
    names = [controller.get_output_port(i).get_name() for i in range(controller.num_output_ports())]
    return {name: controller.GetOutputPort(name).Eval(context) for name in names}


def _hand_stabilizing(step, desired, gains):
    """T^s = N~ + I~ Sigma, Sigma of Eq. 74, written out independently of the library."""
    lam = np.array(gains.lambdas)
    Kp, Kv = np.diag(-(lam**2)), np.diag(-2 * lam)  # Eqs. 110-111, corrected sign
    u_d, ud_d, udd_d = desired[:3], desired[3:6], desired[6:]
    eps = np.concatenate([step.actual.u - u_d, step.virtual.u - u_d])
    G = np.vstack([step.actual.G, np.hstack([step.virtual.G[:, :3], np.zeros((3, 3))])])
    phidot_eps = np.concatenate([step.actual.u_dot - ud_d, step.virtual.u_dot - ud_d])
    H = np.concatenate([step.actual.Gdot_phidot, step.virtual.Gdot_phidot])
    sigma = np.linalg.solve(G, Kv @ phidot_eps + Kp @ eps - H + np.concatenate([udd_d, udd_d]))
    return step.bias + step.inertia @ sigma, sigma, np.concatenate([eps, phidot_eps]), G


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stabilizing_torque_by_hand(models, seed):
    nominal, _ = models
    rng = np.random.default_rng(seed)
    phi, phidot = _random_state(nominal, rng)
    desired = _desired(rng)
    c = make_controller("stabilizing", model=nominal)
    out = _evaluate(c, _state(nominal, phi, phidot), desired)
    step = nominal.step(phi, phidot)
    T, _, _, _ = _hand_stabilizing(step, desired, FeedbackGains())
    # The same arithmetic in another order: agreement to rounding (|T| ~ 1e2 N m).
    np.testing.assert_allclose(out["torque"], T, rtol=0, atol=1e-9)
    # Actuators follow the paper's numbering phi_1..phi_6 = (l1, s1, l2, s2, l3, s3).
    np.testing.assert_array_equal(out["actuation"], out["torque"][[0, 3, 1, 4, 2, 5]])
    assert "alpha" not in out  # T^s alone declares no robust diagnostics


@pytest.mark.parametrize("seed", [3, 4])
def test_weighted_robust_oracle_torque_by_hand(models, seed):
    nominal, true = models
    rng = np.random.default_rng(seed)
    phi, phidot = _random_state(nominal, rng)
    desired = _desired(rng)
    gains = FeedbackGains(q_scale=2e4)
    c = make_controller("robust", model=nominal, true_model=true, gains=gains)
    out = _evaluate(c, _state(nominal, phi, phidot), desired, t=0.25)
    step = nominal.step(phi, phidot)
    T_s, sigma, x, G = _hand_stabilizing(step, desired, gains)
    from pydrake.math import RealContinuousLyapunovEquation

    P = RealContinuousLyapunovEquation(gains.A_hat, gains.Q)
    I_true, N_true = true.reduced_dynamics(phi, phidot)
    L = np.linalg.cholesky(step.inertia)
    S = L.T @ np.linalg.inv(I_true) @ L
    off = np.sum(np.abs(S), axis=1) - np.abs(np.diag(S))
    alpha = np.min(np.diag(S) - off)  # Gerschgorin (Eq. 107) on S
    LtIinv = L.T @ np.linalg.inv(I_true)
    gamma = np.linalg.norm(LtIinv @ (I_true - step.inertia), "fro")
    delta = np.linalg.norm(LtIinv @ (N_true - step.bias))
    beta = (gamma * np.linalg.norm(sigma) + delta) / alpha
    w = G.T @ (P @ x)[6:]
    z = alpha * beta * np.linalg.solve(L, w)
    sat = z if np.linalg.norm(z) <= 1 else z / np.linalg.norm(z)
    T_r = -beta * L @ sat
    np.testing.assert_allclose(out["torque_robust"], T_r, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out["torque"], T_s + T_r, rtol=0, atol=1e-8)
    bounds = [out[k][0] for k in ("alpha", "beta", "gamma", "delta", "z_norm")]
    np.testing.assert_allclose(bounds, [alpha, beta, gamma, delta, np.linalg.norm(z)], rtol=1e-9)
    np.testing.assert_allclose(out["lyapunov"][0], 0.5 * x @ P @ x, rtol=1e-12)
    # The controller's oracle alpha is a valid lower bound of lambda_min(S) of the true plant
    # (Assumption 1 in weighted form), and positive; rtol 1e-9 as above (both from the same
    # matrices, cond(I*) ~ 3e3).
    alpha_law = out["alpha"][0]
    assert 0.0 < alpha_law <= np.linalg.eigvalsh(0.5 * (S + S.T)).min() * (1.0 + 1e-9)


@pytest.mark.parametrize("seed", [5, 6])
def test_resolved_acceleration_and_minimum_torque_solve_their_equations(models, seed):
    nominal, _ = models
    rng = np.random.default_rng(seed)
    phi, phidot = _random_state(nominal, rng)
    desired = _desired(rng)
    state = _state(nominal, phi, phidot)
    step = nominal.step(phi, phidot)
    lam = TaskGains().lambda_e
    e = step.actual.u - desired[:3]
    e_dot = step.actual.u_dot - desired[3:6]
    eta = desired[6:] - 2 * lam * e_dot - lam**2 * e
    G = step.actual.G
    for name in ("resolved_acceleration", "minimum_torque"):
        T = _evaluate(make_controller(name, model=nominal), state, desired)["torque"]
        xi = np.linalg.solve(step.inertia, T - step.bias)  # exact model: phiddot = xi
        # Eq. 6: the task acceleration is eta (to rounding of ~1e2-sized torques).
        np.testing.assert_allclose(G @ xi + step.actual.Gdot_phidot, eta, atol=1e-8)
        if name == "resolved_acceleration":
            # Minimum-norm xi (Prop. 1): xi lies in the row space of G.
            np.testing.assert_allclose(xi, np.linalg.pinv(G) @ (G @ xi), atol=1e-9)
        else:
            # Minimum-norm T (Prop. 2): T lies in the row space of A = G I~^-1.
            A = G @ np.linalg.inv(step.inertia)
            np.testing.assert_allclose(T, np.linalg.pinv(A) @ (A @ T), atol=1e-8)


def test_mami_decomposition_satisfies_eqs_10_to_12(models):
    nominal, _ = models
    rng = np.random.default_rng(7)
    phi, phidot = _random_state(nominal, rng)
    desired = _desired(rng)
    out = _evaluate(
        make_controller("mami_decomposition", model=nominal), _state(nominal, phi, phidot), desired
    )
    step = nominal.step(phi, phidot)
    g = TaskGains()
    phiddot = np.linalg.solve(step.inertia, out["torque"] - step.bias)  # exact model
    u_dd = step.actual.G @ phiddot + step.actual.Gdot_phidot
    u_hat_dd = step.virtual.G[:, :3] @ phiddot[:3] + step.virtual.Gdot_phidot
    e = step.actual.u - desired[:3]
    e_dot = step.actual.u_dot - desired[3:6]
    eb = step.virtual.u - desired[:3]
    eb_dot = step.virtual.u_dot - desired[3:6]
    udd_d = desired[6:]
    eta_l = udd_d + (udd_d - u_hat_dd) - 2 * g.lambda_virtual * eb_dot - g.lambda_virtual**2 * eb  # Eq. 11
    eta_s = -2 * g.lambda_e * e_dot - g.lambda_e**2 * e  # Eq. 12 on the actual error
    np.testing.assert_allclose(u_dd, eta_l + eta_s, atol=1e-8)  # Eq. 10


def test_unknown_controller_and_missing_oracle(models):
    nominal, _ = models
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        make_controller("pid", model=nominal)
    with pytest.raises(ValueError, match="oracle bounds needs the true plant's model"):
        make_controller("robust", model=nominal)
    with pytest.raises(ValueError, match="robust form must be one of"):
        Robust(form="literal")
    with pytest.raises(ValueError, match="relative_mass_uncertainty"):
        Robust(bounds="interval", relative_mass_uncertainty=1.5)


def test_singular_G_tilde_is_a_clear_error(models):
    nominal, _ = models
    # Small link 1 collinear with its distal link (home angle between them is +90 deg):
    # G_s loses rank, so G~ = [[G_l, G_s], [G_hat_l, 0]] is singular (Eq. 38).
    phi = np.array([0.0, 0.0, 0.0, -np.pi / 2, 0.0, 0.0])
    c = make_controller("stabilizing", model=nominal)
    with pytest.raises(SingularJacobianError, match=r"G~ \(Eq. 38\) is singular at t=0.3 s"):
        c.compute(0.3, _state(nominal, phi, np.zeros(6)), np.zeros(9))


def test_loop_that_cannot_close_during_a_run_names_time_and_leg(models):
    nominal, _ = models
    # A state whose actuated angles admit no assembly (every proximal link turned far
    # from home): the controller's closure solve fails; the error names time and leg.
    state = np.zeros(20)
    state[nominal.mami.phi_position_indices()[:3]] = [1.2, 1.2, 1.2]
    c = make_controller("stabilizing", model=nominal)
    with pytest.raises(ClosureError, match=r"at t=1.25 s: loop of leg \d cannot close .* residual") as info:
        c.compute(1.25, state, np.zeros(9))
    assert info.value.leg in (1, 2, 3)
    assert info.value.residual > 1e-3


def test_nan_state_is_refused(models):
    nominal, _ = models
    c = make_controller("stabilizing", model=nominal)
    state = _state(nominal, np.zeros(6), np.zeros(6))
    state[3] = np.nan
    with pytest.raises(ValueError, match="non-finite state"):
        c.compute(0.0, state, np.zeros(9))


# --------------------------------------------------------------- closed-loop runs
def _peak_speed(traj: TrajectoryParameters) -> float:
    """max ||(x_d_dot, y_d_dot)|| of Eqs. 117-118: sqrt(2) A 2 pi f."""
    return np.sqrt(2.0) * traj.amplitude * 2 * np.pi * traj.frequency


@pytest.mark.parametrize(
    "controller", ["stabilizing", "robust", "resolved_acceleration", "mami_decomposition"]
)
def test_exact_model_tracks_to_the_time_step_floor(controller):
    s = Scenario(control={"law": controller}, payload={"error": 0.0}, motion={"duration": 1.0})
    r = simulate(s)
    # The floor: SAP's semi-implicit Euler lags the position by about half a step of
    # motion, so a linearizing law with an exact model keeps ||e_xy|| <= h v_max / 2
    # (h v_max / 2 = 0.33 mm at 1 kHz; measured 0.19 mm, first order in h).
    floor = 0.5 * s.plant.time_step * _peak_speed(s.trajectory)
    assert r.metrics["peak_position_error"] <= floor, r.metrics
    # With an exact model the robust term vanishes (beta = 0, Eq. 79).
    if controller == "robust":
        assert np.max(r.log["beta"]) < 1e-9


def test_exact_model_floor_is_first_order_in_the_time_step():
    # The controller at every plant step (control_period = time_step): SAP's own floor.
    runs = [Scenario(control={"law": "stabilizing", "period": h}, payload={"error": 0.0}, motion={"duration": 1.0},
                     plant={"time_step": h})
            for h in (1e-3, 5e-4)]
    errors = [simulate(s).metrics["peak_position_error"] for s in runs]
    ratio = errors[0] / errors[1]
    # First order: halving h halves the floor (a floor of modelling error would not move).
    assert 1.8 < ratio < 2.2, (errors, ratio)


@pytest.fixture(scope="module")
def payload_runs():
    runs = {}
    for pe in (0.2, -0.2):
        base = Scenario(payload={"error": pe})
        for key, scenario in {
            "resolved_acceleration": base.with_law("resolved_acceleration"),
            "stabilizing": base.with_law("stabilizing"),
            "mami_decomposition": base.with_law("mami_decomposition"),
            "robust": base.with_law("robust"),
            "robust_interval": base.with_law("robust", bounds="interval"),
        }.items():
            runs[pe, key] = simulate(scenario).metrics
    return runs


@pytest.mark.slow
@pytest.mark.parametrize("payload_error", [0.2, -0.2])
def test_robust_tracks_better_than_stabilizing_and_baseline(payload_runs, payload_error):
    m = {k: v for (pe, k), v in payload_runs.items() if pe == payload_error}
    robust = m["robust"]["peak_position_error"]
    # The paper's first claim (section 3.4, Figs. 3-5). Measured at s = 2e4: 0.32 mm
    # (+20 %) and 0.65 mm (-20 %) against ~2.6-2.9 mm for T^s and the baseline.
    assert robust < 0.5 * m["stabilizing"]["peak_position_error"]
    assert robust < 0.5 * m["resolved_acceleration"]["peak_position_error"]
    # The deployable interval bounds also beat both.
    assert m["robust_interval"]["peak_position_error"] < m["stabilizing"]["peak_position_error"]


@pytest.mark.slow
@pytest.mark.parametrize("payload_error", [0.2, -0.2])
def test_augmented_error_keeps_small_joints_near_nominal(payload_runs, payload_error):
    m = {k: v for (pe, k), v in payload_runs.items() if pe == payload_error}
    baseline = m["resolved_acceleration"]["peak_small_joint_excursion"]
    # The paper's second claim (Figs. 6-8): the baseline's null-space drift reaches the
    # micro range (0.5 rad, where the plant's limit stops it).
    assert baseline > 0.45
    for key in ("stabilizing", "mami_decomposition", "robust", "robust_interval"):
        assert m[key]["peak_small_joint_excursion"] < 0.25 * baseline, key


def test_paper_form_refuses_with_assumption_1():
    with pytest.raises(
        AssumptionViolation, match=r"Assumption 1 of Theorem 1 fails at t=0 s: alpha = -0\.\d+"
    ):
        simulate(Scenario(motion={"duration": 0.01}).with_law(form="paper"))


def test_runs_are_reproducible():
    s = Scenario(motion={"duration": 0.2})
    a, b = simulate(s).log, simulate(s).log
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_paper_form_with_interval_bounds_refuses_naming_the_set():
    # r m~ ||I~^-1 I_m||_2 >= 1 on this mechanism: the interval bound of the paper's
    # form is void for the +-20 % set (its small-joint rows amplify the payload's share).
    message = r"interval bounds: r m~ \|\|I~\^-1 I_m\|\| = \d+\.\d+ >= 1"
    with pytest.raises(AssumptionViolation, match=message):
        simulate(Scenario(motion={"duration": 0.01}).with_law(form="paper", bounds="interval"))
