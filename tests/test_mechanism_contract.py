"""The mechanism interface as one contract, checked on every mechanism the library ships.

Each test reads only the interface (the members of the ``MacroMicroMechanism`` Protocol:
``step``, ``payload_sensitivity``, ``with_payload_mass``, the sizes, ``plant`` and
``ball_constraints``) and Drake's own tree quantities, so a new mechanism passes or fails the same
checks: G and Gdot phidot against finite differences through the closure, the closure's
velocity in the null space of the constraint Jacobian, I* symmetric positive definite,
the kinetic energy equal to Drake's, the reduced accelerations equal to the constrained
tree's (Lagrange multipliers), and I*, N affine in the payload mass.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.multibody.tree import JacobianWrtVariable, MultibodyForces

from mami_drake.mechanisms import MacroMicroMechanism, load_mechanism

MECHANISMS = ("parallel", "parallel-drake", "serial", "industrial")


@pytest.fixture(scope="module", params=MECHANISMS)
def mechanism(request) -> MacroMicroMechanism:
    return load_mechanism(request.param)


def _states(mech, seed: int, n: int = 5):
    """n states near phi0: large joints within +-0.1 rad, small within +-0.2 rad, rates within +-1 rad/s."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = np.concatenate([rng.uniform(-0.1, 0.1, mech.n_macro), rng.uniform(-0.2, 0.2, mech.n_micro)])
        out.append((mech.phi0 + d, rng.uniform(-1.0, 1.0, mech.n_phi)))
    return out


def _closure(mech, phi):
    """The step at phi, reached from phi0 by warm-started continuation (stays on the home assembly)."""
    hint = None
    for s in np.linspace(0.0, 1.0, 5)[1:]:
        hint = mech.step(mech.phi0 + s * (phi - mech.phi0), np.zeros(mech.n_phi), hint).actual.solution
    return hint


def _constraints(mech):
    """(body_A, p_AP, body_B, p_BQ) of each loop closure, from the mechanism's model."""
    plant = mech.plant
    return [
        (plant.GetBodyByName(c.body_A), np.asarray(c.p_AP), plant.GetBodyByName(c.body_B), np.asarray(c.p_BQ))
        for c in mech.ball_constraints
    ]


def _constraint_jacobian(mech, ctx):
    """J_c (3 per loop x nv) and Jdot_c v: the velocity of P on A relative to Q on B."""
    plant = mech.plant
    W = plant.world_frame()
    rows, bias = [], []
    for A, p_AP, B, p_BQ in _constraints(mech):
        JA = plant.CalcJacobianTranslationalVelocity(ctx, JacobianWrtVariable.kV, A.body_frame(), p_AP, W, W)
        JB = plant.CalcJacobianTranslationalVelocity(ctx, JacobianWrtVariable.kV, B.body_frame(), p_BQ, W, W)
        bA = plant.CalcBiasTranslationalAcceleration(ctx, JacobianWrtVariable.kV, A.body_frame(), p_AP, W, W)
        bB = plant.CalcBiasTranslationalAcceleration(ctx, JacobianWrtVariable.kV, B.body_frame(), p_BQ, W, W)
        rows.append(JA - JB)
        bias.append((bA - bB)[:, 0])
    nv = plant.num_velocities()
    if not rows:
        return np.zeros((0, nv)), np.zeros(0)
    return np.vstack(rows), np.concatenate(bias)


def _drake_context(mech, step):
    ctx = mech.plant.CreateDefaultContext()
    mech.plant.SetPositions(ctx, step.q)
    mech.plant.SetVelocities(ctx, step.v)
    return ctx


def _protocol_members() -> tuple[set[str], set[str]]:
    """(data members, methods) the Protocol declares (annotations, and functions and properties)."""
    data = set(MacroMicroMechanism.__annotations__)
    methods = {
        name for name, value in vars(MacroMicroMechanism).items()
        if not name.startswith("_") and (callable(value) or isinstance(value, property))
    }
    return data, methods


def test_the_protocol_is_the_whole_contract():
    """The members every consumer reads are declared (a missing declaration would let a probe back in)."""
    data, methods = _protocol_members()
    for name in ("payload_body_name", "default_torque_limits", "effort_limits", "phi_labels", "actuator_names",
                 "phi_lower", "phi_upper", "phi_position_indices", "phi_velocity_indices", "prismatic_joints",
                 "has_joint_forces", "source", "plant", "ball_constraints"):
        assert name in data, name
    for name in ("n_phi", "measured", "step", "reduced_state", "compiled_kernel", "joint_spring_force",
                 "solve_closure", "closure_residual", "inverse", "with_payload_mass", "AddToBuilder"):
        assert name in methods, name


def test_a_class_missing_a_member_is_not_a_mechanism(mechanism):
    """runtime_checkable isinstance sees every member: the same object without one is refused."""
    assert isinstance(mechanism, MacroMicroMechanism)
    data, methods = _protocol_members()

    members = sorted(data | methods)
    values = {name: getattr(mechanism, name) for name in members}
    assert isinstance(type("Whole", (), values)(), MacroMicroMechanism)  # the copy itself passes
    for missing in members:
        without = type("Without", (), {k: v for k, v in values.items() if k != missing})()
        assert not isinstance(without, MacroMicroMechanism), missing


def test_every_member_answers(mechanism):
    """Each data member has its declared shape and meaning; each method runs on this mechanism."""
    m = mechanism
    n = m.n_phi
    assert len(m.actuator_names) == len(m.phi_labels) == n
    assert all(isinstance(x, str) and x for x in (*m.actuator_names, *m.phi_labels))
    assert m.plant.HasBodyNamed(m.payload_body_name)
    assert m.plant.GetBodyByName(m.payload_body_name).default_mass() == pytest.approx(m.payload_mass, rel=1e-12)
    macro, micro = m.default_torque_limits
    assert macro > 0 and micro > 0
    # Each joint's own limit, in phi's order; each group's largest is the group's default.
    effort = np.asarray(m.effort_limits, dtype=float)
    assert effort.shape == (n,) and np.all(effort > 0)
    assert (effort[: m.n_macro].max(), effort[m.n_macro :].max()) == (macro, micro)
    assert set(m.prismatic_joints) <= set(m.actuator_names)
    assert isinstance(m.has_joint_forces, bool)
    assert m.source is None or m.source.is_file()
    # The measured-state mapping has one meaning: phi = q[phi_position_indices], phidot = v[phi_velocity_indices].
    plant = m.plant
    q_index = np.array([plant.GetJointByName(j).position_start() for j in m.actuator_names])
    v_index = np.array([plant.GetJointByName(j).velocity_start() for j in m.actuator_names])
    np.testing.assert_array_equal(m.phi_position_indices, q_index)
    np.testing.assert_array_equal(m.phi_velocity_indices, v_index)
    assert m.num_positions == plant.num_positions() and m.num_velocities == plant.num_velocities()
    x = np.arange(m.num_positions + m.num_velocities, dtype=float)
    meas = m.measured(x)
    np.testing.assert_array_equal(meas.phi, x[m.phi_position_indices])
    np.testing.assert_array_equal(meas.phidot, x[m.num_positions + m.phi_velocity_indices])
    # The closure and its residual; the joint forces (zero unless declared).
    (phi, phidot), = _states(m, seed=8, n=1)
    hint = _closure(m, phi)
    sol = m.solve_closure(phi, hint)
    np.testing.assert_array_equal(sol.q[m.phi_position_indices], phi)
    assert m.closure_residual(sol.q) <= 1e-12  # the Newton tolerance (1e-13 m) with rounding
    force = m.joint_spring_force(phi, phidot, hint)
    assert force.shape == (n,)
    if not m.has_joint_forces:
        np.testing.assert_array_equal(force, np.zeros(n))
    # The compiled kernel: every shipped mechanism packs, prismatic joints and springs included
    # (one it cannot take raises KernelUnavailable naming why: tests/test_kernel_prismatic.py).
    from mami_drake.kernels.mechanism import MechanismKernel

    kernel = m.compiled_kernel()
    assert isinstance(kernel, MechanismKernel) and kernel is m.compiled_kernel()


def test_sizes_and_limits(mechanism):
    m = mechanism
    assert m.n_macro + m.n_micro == m.n_phi and 2 * m.task_dim == m.n_phi  # G~ square (Eq. 38)
    assert sorted(np.asarray(m.actuator_phi_indices).tolist()) == list(range(m.n_phi))
    assert m.phi_lower.shape == m.phi_upper.shape == (m.n_phi,)
    assert np.all(m.phi_lower <= m.phi0) and np.all(m.phi0 <= m.phi_upper)
    # every micro joint has a finite range (the micro robot's), as both models declare
    assert np.all(np.isfinite(m.phi_lower[m.n_macro:])) and np.all(np.isfinite(m.phi_upper[m.n_macro:]))
    step = m.step(m.phi0, np.zeros(m.n_phi))
    np.testing.assert_allclose(step.actual.u, m.home_pose, atol=1e-12)


def test_G_and_velocity_product_match_finite_differences(mechanism):
    m = mechanism
    h = 1e-5
    for phi, phidot in _states(m, seed=1, n=3):
        hint = _closure(m, phi)
        step = m.step(phi, phidot, hint)
        G_fd = np.empty_like(step.actual.G)
        for i in range(m.n_phi):
            e = np.zeros(m.n_phi)
            e[i] = h
            up = m.step(phi + e, np.zeros(m.n_phi), hint).actual.u
            dn = m.step(phi - e, np.zeros(m.n_phi), hint).actual.u
            G_fd[:, i] = (up - dn) / (2 * h)
        # Central differences: truncation ~h^2 |f'''| ~ 1e-10, rounding ~1e-13 / h = 1e-8.
        np.testing.assert_allclose(step.actual.G, G_fd, atol=1e-7)
        Gp = m.step(phi + h * phidot, np.zeros(m.n_phi), hint).actual.G
        Gm = m.step(phi - h * phidot, np.zeros(m.n_phi), hint).actual.G
        # d/dt (G) phidot along the motion; the same error budget times |phidot| <= sqrt(n).
        np.testing.assert_allclose(step.actual.Gdot_phidot, (Gp - Gm) / (2 * h) @ phidot, atol=1e-6)
        # The virtual pose: the same closure with the small joints at nominal (Eq. 13).
        virt = np.concatenate([phi[: m.n_macro], m.phi0[m.n_macro:]])
        np.testing.assert_allclose(step.virtual.u, m.step(virt, np.zeros(m.n_phi), hint).actual.u, atol=1e-12)
        np.testing.assert_array_equal(step.virtual.G[:, m.n_macro:], 0.0)  # Eq. 40


def test_closure_velocity_is_in_the_constraint_null_space(mechanism):
    m = mechanism
    for phi, phidot in _states(m, seed=2):
        step = m.step(phi, phidot, _closure(m, phi))
        ctx = _drake_context(m, step)
        J, _ = _constraint_jacobian(m, ctx)
        # J_c S phidot = 0: the Newton tolerance (1e-13 m) times the Jacobian's scale (~1 m).
        np.testing.assert_allclose(J @ step.v, 0.0, atol=1e-11)


def test_inertia_is_spd_and_the_kinetic_energy_is_drakes(mechanism):
    m = mechanism
    for phi, phidot in _states(m, seed=3):
        step = m.step(phi, phidot, _closure(m, phi))
        np.testing.assert_array_equal(step.inertia, step.inertia.T)
        assert np.linalg.eigvalsh(step.inertia).min() > 0.0
        ke = m.plant.CalcKineticEnergy(_drake_context(m, step))
        assert 0.5 * phidot @ step.inertia @ phidot == pytest.approx(ke, rel=1e-12)


def test_reduced_accelerations_are_the_constrained_trees(mechanism):
    m = mechanism
    plant = m.plant
    rng = np.random.default_rng(4)
    for phi, phidot in _states(m, seed=4):
        step = m.step(phi, phidot, _closure(m, phi))
        torque = rng.uniform(-50.0, 50.0, m.n_phi)
        phiddot = np.linalg.solve(step.inertia, torque - step.bias)
        ctx = _drake_context(m, step)
        M = plant.CalcMassMatrix(ctx)
        rhs = plant.MakeActuationMatrix() @ torque[np.asarray(m.actuator_phi_indices)]
        # Every force element of the tree (gravity, any joint spring) with the joints' damping,
        # which Drake's CalcForceElementsContribution includes.
        elements = MultibodyForces(plant)
        plant.CalcForceElementsContribution(ctx, elements)
        rhs = rhs - plant.CalcBiasTerm(ctx) + plant.CalcGeneralizedForces(ctx, elements)
        J, Jdot_v = _constraint_jacobian(m, ctx)
        # Planar loops: the ball constraints' z rows vanish identically; keep the independent rows.
        keep = np.linalg.norm(J, axis=1) > 1e-12
        J, Jdot_v = J[keep], Jdot_v[keep]
        nv, nc = plant.num_velocities(), J.shape[0]
        K = np.block([[M, J.T], [J, np.zeros((nc, nc))]])
        vdot = np.linalg.solve(K, np.concatenate([rhs, -Jdot_v]))[:nv]
        v_phi = np.array([plant.GetJointByName(n).velocity_start() for n in m.actuator_names])
        scale = np.max(np.abs(phiddot))
        np.testing.assert_allclose(vdot[v_phi], phiddot, rtol=0, atol=1e-9 * max(scale, 1.0))


def test_reduced_dynamics_are_affine_in_the_payload_mass(mechanism):
    m = mechanism
    heavy = m.with_payload_mass(1.3 * m.payload_mass)
    dm = heavy.payload_mass - m.payload_mass
    for phi, phidot in _states(m, seed=5, n=3):
        hint = _closure(m, phi)
        step = m.step(phi, phidot, hint)
        I_m, N_m = m.payload_sensitivity(step)
        big = heavy.step(phi, phidot, hint)
        # Exact affinity: rounding of ~1e2-sized entries only.
        np.testing.assert_allclose(big.inertia, step.inertia + dm * I_m, rtol=0, atol=1e-10 * np.abs(big.inertia).max())
        np.testing.assert_allclose(big.bias, step.bias + dm * N_m, rtol=0, atol=1e-10 * max(np.abs(big.bias).max(), 1))


def test_scratch_contexts_make_results_independent_of_evaluation_order(mechanism):
    m = mechanism
    (phi_a, v_a), (phi_b, v_b) = _states(m, seed=6, n=2)
    ha, hb = _closure(m, phi_a), _closure(m, phi_b)
    alone_a = m.step(phi_a, v_a, ha, scratch=m.make_scratch())
    alone_b = m.step(phi_b, v_b, hb, scratch=m.make_scratch())
    sa, sb = m.make_scratch(), m.make_scratch()
    for _ in range(2):  # interleaved on two scratches, twice
        a = m.step(phi_a, v_a, ha, scratch=sa)
        b = m.step(phi_b, v_b, hb, scratch=sb)
        np.testing.assert_array_equal(a.inertia, alone_a.inertia)
        np.testing.assert_array_equal(a.bias, alone_a.bias)
        np.testing.assert_array_equal(b.inertia, alone_b.inertia)
        np.testing.assert_array_equal(b.bias, alone_b.bias)


def test_two_controller_contexts_interleaved_equal_each_alone(mechanism):
    """The controller's scratch lives in a cache entry per Context: interleaving contexts
    changes nothing (bit-identical outputs)."""
    from mami_drake.control.laws import Robust
    from mami_drake.control.system import MamiController

    m = mechanism
    c = MamiController(settings=Robust(bounds="interval"), model=m)
    (phi_a, v_a), (phi_b, v_b) = _states(m, seed=7, n=2)

    def plant_state(phi, phidot):
        step = m.step(phi, phidot, _closure(m, phi))
        return np.concatenate([step.q, step.v])

    xa, xb = plant_state(phi_a, v_a), plant_state(phi_b, v_b)
    desired = np.concatenate([m.home_pose, np.zeros(2 * m.task_dim)])

    def context(x):
        ctx = c.CreateDefaultContext()
        c.GetInputPort("state").FixValue(ctx, x)
        c.GetInputPort("desired").FixValue(ctx, desired)
        return ctx

    alone_a = c.GetOutputPort("diagnostics").Eval(context(xa)).copy()
    alone_b = c.GetOutputPort("diagnostics").Eval(context(xb)).copy()
    ca, cb = context(xa), context(xb)
    for k in range(3):
        # Change each context's input (invalidating its cache) between the other's evaluations.
        c.GetInputPort("desired").FixValue(ca, desired + k * 1e-3)
        c.GetInputPort("desired").FixValue(cb, desired + k * 1e-3)
        c.GetInputPort("desired").FixValue(ca, desired)
        out_a = c.GetOutputPort("diagnostics").Eval(ca)
        c.GetInputPort("desired").FixValue(cb, desired)
        out_b = c.GetOutputPort("diagnostics").Eval(cb)
        np.testing.assert_array_equal(out_a, alone_a)
        np.testing.assert_array_equal(out_b, alone_b)
