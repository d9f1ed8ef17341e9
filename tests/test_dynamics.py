"""Reduced dynamics I* phiddot + N = T (paper Eq. 1) against Drake's constrained tree."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import drake_closure_bias, drake_closure_jacobian, drake_context

from mami_drake import MamiModel, ModelParameters


def test_inertia_symmetric_positive_definite(model, reachable):
    worst_asym = 0.0
    eig_min = np.inf
    for sol in reachable:
        I, _ = model.reduced_dynamics(sol.phi, np.zeros(6), sol)
        worst_asym = max(worst_asym, float(np.max(np.abs(I - I.T))))
        eig_min = min(eig_min, float(np.linalg.eigvalsh(I).min()))
        np.linalg.cholesky(I)  # raises if not positive definite
    assert worst_asym == 0.0  # evaluate() symmetrizes exactly
    # The small joints' inertia is ~1e-2 kg m^2 (5 kg, 5 cm links plus the plate seen
    # through G_s); positive by a margin far above round-off (eps * 60 kg m^2 ~ 1e-14).
    assert eig_min > 1e-3, f"smallest eigenvalue of I* {eig_min:.3g}"


def test_inertia_spread_of_macro_and_micro(model):
    """docs/paper-errata.md §3.8: the small joints' inertia is ~1000 times the large joints'."""
    I, _ = model.reduced_dynamics(model.phi0, np.zeros(6))
    large = np.diag(I)[:3]
    small = np.diag(I)[3:]
    assert 100 < large.min() / small.max() < 10_000, f"diag I* = {np.diag(I)}"


@pytest.mark.parametrize("index", range(20))
def test_kinetic_energy_matches_drake(model, reachable, index):
    sol = reachable[index]
    rng = np.random.default_rng(400 + index)
    phidot = rng.normal(size=6)
    I, _ = model.reduced_dynamics(sol.phi, phidot, sol)
    tk = model.kinematics.task_kinematics(sol.phi, phidot, sol)
    S, _ = model.kinematics.generalized_velocity_map(tk)
    ctx = drake_context(model, sol.q, S @ phidot)
    ke_drake = model.plant.CalcKineticEnergy(ctx)
    ke = 0.5 * phidot @ I @ phidot
    # Same quadratic form summed two ways (S^T M S vs Drake's body sums): round-off
    # of a few hundred flops on O(100) J numbers, ~1e-14 relative. 1e-12 allowed.
    assert ke == pytest.approx(ke_drake, rel=1e-12, abs=0)


def test_no_gravity_in_plane(model, reachable):
    """Horizontal plane (paper Eq. 1 has no gravity): N(phi, 0) = 0."""
    for sol in reachable[:10]:
        _, N = model.reduced_dynamics(sol.phi, np.zeros(6), sol)
        # Gravity along -z does no work on +z revolute joints: exact zero up to round-off.
        assert np.max(np.abs(N)) < 1e-10


def _lagrange_solution(model, sol, phidot, torque_phi):
    """vdot and lambda of the constrained tree, from Drake quantities only.

    [[M, J_c^T], [J_c, 0]] [vdot; -lambda] = [B u - C v + tau_g; -Jdot_c v], with J_c the
    x-y rows of (tip - vertex) of legs 2 and 3 (leg 1 is closed by the tree itself).
    """
    mami, plant = model.mami, model.plant
    tk = model.kinematics.task_kinematics(sol.phi, phidot, sol)
    S, s = model.kinematics.generalized_velocity_map(tk)
    v = S @ phidot
    ctx = drake_context(model, sol.q, v)
    M = plant.CalcMassMatrix(ctx)
    Cv = plant.CalcBiasTerm(ctx)
    tau_g = plant.CalcGravityGeneralizedForces(ctx)
    B = plant.MakeActuationMatrix()
    u = torque_phi[mami.actuator_phi_indices()]  # phi order -> plant actuator order
    J_c = drake_closure_jacobian(mami, plant, ctx)
    Jdot_v = drake_closure_bias(mami, plant, ctx)
    n, m = M.shape[0], J_c.shape[0]
    K = np.block([[M, J_c.T], [J_c, np.zeros((m, m))]])
    rhs = np.concatenate([B @ u - Cv + tau_g, -Jdot_v])
    x = np.linalg.solve(K, rhs)
    return x[:n], -x[n:], S, s, K


@pytest.mark.parametrize("index", range(12))
def test_forward_dynamics_equals_lagrange_multiplier_solution(model, reachable, index):
    sol = reachable[index]
    rng = np.random.default_rng(500 + index)
    phidot = rng.normal(size=6)
    # Paper-scale torques: ~100 N m on the large joints, ~1 N m on the small ones.
    torque = np.concatenate([rng.uniform(-100, 100, 3), rng.uniform(-1, 1, 3)])
    vdot, lam, S, s, K = _lagrange_solution(model, sol, phidot, torque)
    phiddot = model.forward_dynamics(sol.phi, phidot, torque, sol)
    idx = model.mami.phi_velocity_indices()
    # Both are solves of well-posed linear systems built from the same Drake M, C v.
    # Relative error <= cond(K) * eps: cond(K) is ~1.5e4 (measured; the ~1e-3 kg m^2
    # small-link inertias against ~50 kg m^2 large ones), i.e. ~4e-12, so 1e-10 of
    # max |vdot| is a bound with a 25x margin (measured errors 1e-15-1e-13).
    scale = float(np.max(np.abs(vdot)))
    assert np.linalg.cond(K) < 1e5
    np.testing.assert_allclose(phiddot, vdot[idx], rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(S @ phiddot + s, vdot, rtol=0, atol=1e-10 * scale)
    # The multipliers are real forces (the loops carry load), not a degenerate zero.
    assert np.linalg.norm(lam) > 1.0


def test_reduced_dynamics_affine_in_plate_mass(model, reachable):
    """docs/paper-errata.md §3.9: I* and N are affine in the plate mass m."""
    heavy = MamiModel(ModelParameters(plate_mass=45.0))
    light = MamiModel(ModelParameters(plate_mass=15.0))
    rng = np.random.default_rng(600)
    assert heavy.plate_mass == 45.0 and light.plate_mass == 15.0
    for sol in reachable[:5]:
        phidot = rng.normal(size=6)
        I_m, N_m = model.reduced_dynamics(sol.phi, phidot, sol)  # 30 kg: the midpoint
        I_h, N_h = heavy.reduced_dynamics(sol.phi, phidot, sol)
        I_l, N_l = light.reduced_dynamics(sol.phi, phidot, sol)
        # Affine: the midpoint's value is the mean, up to round-off on O(60) entries.
        np.testing.assert_allclose(I_m, 0.5 * (I_h + I_l), rtol=0, atol=1e-11)
        np.testing.assert_allclose(N_m, 0.5 * (N_h + N_l), rtol=0, atol=1e-11)
        assert np.max(np.abs(I_h - I_l)) > 1e-2  # the plate mass matters


def test_payload_error_scales_plate_mass():
    assert MamiModel(ModelParameters(payload_error=0.2)).plate_mass == pytest.approx(36.0, rel=1e-15)


def test_step_bundles_consistent_quantities(model, reachable):
    sol = reachable[0]
    phidot = np.linspace(-1, 1, 6)
    st = model.step(sol.phi, phidot, sol.q)
    I, N = model.reduced_dynamics(sol.phi, phidot, sol)
    np.testing.assert_allclose(st.inertia, I, rtol=0, atol=1e-12)
    np.testing.assert_allclose(st.bias, N, rtol=0, atol=1e-12)
    G_l, G_s = model.task_jacobians(sol.phi, sol)
    G_hat = model.virtual_task_jacobian(sol.phi, sol)
    np.testing.assert_allclose(
        st.G_tilde, np.block([[G_l, G_s], [G_hat, np.zeros((3, 3))]]), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(
        st.H_tilde_phidot,
        np.concatenate(
            [
                model.velocity_product(sol.phi, phidot, sol),
                model.virtual_velocity_product(sol.phi, phidot, sol),
            ]
        ),
        rtol=0,
        atol=1e-12,
    )
    assert np.linalg.cond(st.G_tilde) < 1e3  # Eq. 38's G~ is invertible near home


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mass_derivative_matches_two_tree_evaluations(seed):
    """I*, N are affine in the plate mass; MamiModel.mass_derivative is their slope.

    The analytic slope (G^T W G, G^T W Gdot phidot) must equal the finite difference of
    two full Drake evaluations at different plate masses. Affine means the difference
    quotient is exact up to rounding of ~1e2-sized entries: tolerance 1e-11.
    """
    from mami_drake import MamiModel, ModelParameters

    rng = np.random.default_rng(seed)
    light, heavy = MamiModel(ModelParameters(plate_mass=24.0)), MamiModel(ModelParameters(plate_mass=36.0))
    phi = np.concatenate([rng.uniform(-0.15, 0.15, 3), rng.uniform(-0.3, 0.3, 3)])
    phidot = rng.normal(size=6)
    step = light.step(phi, phidot)
    I_h, N_h = heavy.reduced_dynamics(phi, phidot)
    I_m, N_m = light.mass_derivative(step.actual)
    np.testing.assert_allclose((I_h - step.inertia) / 12.0, I_m, atol=1e-11)
    np.testing.assert_allclose((N_h - step.bias) / 12.0, N_m, atol=1e-11)
    # I_0 = I* - m I_m is positive semidefinite (the links alone), as the interval
    # bounds of docs/paper-errata.md §3.9 require.
    assert np.linalg.eigvalsh(step.inertia - 24.0 * I_m).min() > 0
