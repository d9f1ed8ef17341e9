"""ReducedPlant: the exact reduced dynamics as a Drake system with a MultibodyPlant's ports."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import (
    constant_torque,
    drake_closure_jacobian,
    drake_context,
    drake_loop_gaps,
    simulate_reduced,
)
from pydrake.systems.analysis import RungeKutta3Integrator, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Adder, ConstantVectorSource, MatrixGain

from mami_drake import AddMamiPlant, ClosureError, MamiModel, ModelParameters
from mami_drake.plants.exact import ReducedPlant


@pytest.fixture
def plant(model):
    return ReducedPlant(model)


def test_ports_mirror_the_multibody_plant(plant):
    sap = AddMamiPlant(DiagramBuilder(), ModelParameters()).plant
    assert plant.num_input_ports() == 1 and plant.num_output_ports() == 2
    assert plant.GetInputPort("actuation").size() == sap.get_actuation_input_port().size() == 6
    assert plant.GetOutputPort("state").size() == sap.get_state_output_port().size() == 20
    assert plant.GetOutputPort("phi_state").size() == 12
    ctx = plant.CreateDefaultContext()
    assert ctx.num_continuous_states() == 12
    # One discrete state: the plant q the next closure solve starts from (updated per step).
    assert ctx.num_discrete_state_groups() == 1 and ctx.num_abstract_states() == 0
    assert plant.get_actuation_input_port().get_index() == plant.GetInputPort("actuation").get_index()


def test_default_state_is_home_at_rest(plant):
    ctx = plant.CreateDefaultContext()
    np.testing.assert_array_equal(plant.GetOutputPort("phi_state").Eval(ctx), np.zeros(12))
    np.testing.assert_allclose(plant.GetOutputPort("state").Eval(ctx), np.zeros(20), atol=1e-12)


def test_state_output_is_the_closed_tree_state(model, plant, reachable):
    rng = np.random.default_rng(11)
    mami = model.mami
    ctx = plant.CreateDefaultContext()
    for sol in reachable[:8]:
        phidot = rng.normal(size=6)
        plant.SetPhiState(ctx, sol.phi, phidot)
        x = plant.GetOutputPort("state").Eval(ctx)
        q, v = x[:10], x[10:]
        np.testing.assert_allclose(q, sol.q, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(q[mami.phi_position_indices()], sol.phi)
        np.testing.assert_array_equal(v[mami.phi_velocity_indices()], phidot)
        # Drake's tree at the output state: loops closed, velocity in the null space
        # of the closure Jacobian (the tolerances of test_kinematics).
        dctx = drake_context(model, q, v)
        assert drake_loop_gaps(mami, model.plant, dctx).max() < 1e-12
        assert np.max(np.abs(drake_closure_jacobian(mami, model.plant, dctx) @ v)) < 1e-11 * np.linalg.norm(v)
        np.testing.assert_array_equal(plant.GetOutputPort("phi_state").Eval(ctx), np.r_[sol.phi, phidot])


def test_derivatives_use_the_actuator_order(model, plant, reachable):
    """The actuation input is in the plant's order (l1, s1, l2, s2, l3, s3)."""
    sol = reachable[3]
    rng = np.random.default_rng(12)
    phidot = rng.normal(size=6)
    torque_phi = np.array([30.0, -20.0, 10.0, 0.5, -0.2, 0.1])
    u = torque_phi[model.mami.actuator_phi_indices()]
    ctx = plant.CreateDefaultContext()
    plant.SetPhiState(ctx, sol.phi, phidot)
    plant.get_input_port(0).FixValue(ctx, u)
    xdot = plant.EvalTimeDerivatives(ctx).CopyToVector()
    np.testing.assert_array_equal(xdot[:6], phidot)
    expected = model.forward_dynamics(sol.phi, phidot, torque_phi, sol)
    # Same model calls in the same order: equal to round-off of one 6x6 solve.
    np.testing.assert_allclose(xdot[6:], expected, rtol=1e-12, atol=1e-12)
    # Reading u in phi's order instead would be a different motion.
    wrong = model.forward_dynamics(sol.phi, phidot, u, sol)
    assert np.max(np.abs(wrong - expected)) > 1.0


def test_unconnected_actuation_is_zero_torque(model, plant, reachable):
    sol = reachable[0]
    ctx = plant.CreateDefaultContext()
    plant.SetPhiState(ctx, sol.phi, np.ones(6))
    xdot = plant.EvalTimeDerivatives(ctx).CopyToVector()
    np.testing.assert_allclose(
        xdot[6:], model.forward_dynamics(sol.phi, np.ones(6), np.zeros(6), sol), rtol=1e-12, atol=1e-12
    )


def test_closure_cache_warm_starts_from_previous_solution(model, plant, reachable):
    sol = reachable[5]
    ctx = plant.CreateDefaultContext()
    plant.SetPhiState(ctx, sol.phi)
    cold = plant.EvalReducedState(ctx).solution
    assert cold.iterations >= 3  # from home, Newton needs several steps
    ctx = plant.CreateDefaultContext()
    plant.SetPhiState(ctx, sol.phi + 1e-7)
    plant.SetWarmStart(ctx, cold.q)  # what the per-step update installs after a step
    warm = plant.EvalReducedState(ctx).solution
    # A 1e-7 rad change from the cached solution: one or two Newton steps, not 3+.
    assert warm.iterations <= 2, warm.iterations
    assert warm.residual <= 1e-12
    np.testing.assert_allclose(warm.q, model.solve_closure(sol.phi + 1e-7).q, rtol=0, atol=1e-12)


def test_closure_cache_falls_back_to_home(monkeypatch, reachable):
    """When the warm start fails, the closure is re-solved from the home pose."""
    model = MamiModel()  # private: its kinematics is patched below
    kin = model.kinematics
    real = kin.task_kinematics
    calls = []

    def warm_start_fails(phi, phidot, guess=None):
        calls.append(guess is None)
        if guess is not None:
            raise ClosureError("warm start lost (test): residual 1 m", loop=2, residual=1.0, phi=phi)
        return real(phi, phidot, guess)

    plant = ReducedPlant(model)
    ctx = plant.CreateDefaultContext()
    home = plant.EvalReducedState(ctx).solution  # the default warm start: the home configuration
    monkeypatch.setattr(kin, "task_kinematics", warm_start_fails)
    sol = reachable[2]
    plant.SetPhiState(ctx, sol.phi)
    plant.SetWarmStart(ctx, home.q)
    tk = plant.EvalReducedState(ctx)
    assert calls == [False, True]  # warm start tried first, then home
    np.testing.assert_allclose(tk.solution.q, sol.q, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("phi", "phidot", "name"),
    [
        (np.zeros(5), None, "phi"),
        (np.zeros(6), np.zeros(7), "phidot"),
        (np.r_[np.nan, np.zeros(5)], None, "phi"),
        (np.zeros(6), np.r_[np.zeros(5), np.inf], "phidot"),
    ],
)
def test_set_phi_state_validates(plant, phi, phidot, name):
    ctx = plant.CreateDefaultContext()
    with pytest.raises(ValueError, match=rf"^{name} must"):
        plant.SetPhiState(ctx, phi, phidot)


def test_requires_a_model():
    with pytest.raises(TypeError, match="MacroMicroMechanism"):
        ReducedPlant(None)


# ---------------------------------------------------------- under an integrator
def test_energy_conserved_under_error_controlled_integration(model, reachable):
    """No torque, no gravity in the plane, no damping: kinetic energy is constant."""
    sol = reachable[7]
    rng = np.random.default_rng(13)
    phidot = 0.5 * rng.normal(size=6)
    builder = DiagramBuilder()
    plant = builder.AddSystem(ReducedPlant(model, joint_ranges=False))  # free motion: no stops to hit
    diagram = builder.Build()
    simulator = Simulator(diagram)
    # The simulator's default integrator is the error-controlled RK3.
    assert isinstance(simulator.get_integrator(), RungeKutta3Integrator)
    integrator = simulator.get_mutable_integrator()
    assert not integrator.get_fixed_step_mode()  # error-controlled, variable step
    integrator.set_target_accuracy(1e-8)
    assert integrator.get_target_accuracy() == 1e-8
    ctx = plant.GetMyContextFromRoot(simulator.get_mutable_context())
    plant.SetPhiState(ctx, sol.phi, phidot)

    def energy(context):
        x = plant.GetOutputPort("state").Eval(context)
        return model.dynamics.kinetic_energy(x[:10], x[10:])

    e0 = energy(ctx)
    simulator.AdvanceTo(0.25)
    e1 = energy(ctx)
    x = plant.GetOutputPort("state").Eval(ctx)
    # Error control at accuracy 1e-8 (a relative local-error target): the measured
    # relative energy drift is ~3e-10 over 0.5 s; 1e-8 is the accuracy asked for.
    assert e1 == pytest.approx(e0, rel=1e-8), (e0, e1)
    assert e0 > 0.1  # the mechanism really moves
    assert integrator.get_num_steps_taken() > 10
    assert drake_loop_gaps(model.mami, model.plant, drake_context(model, x[:10])).max() < 1e-12
    # It moved away from where it started.
    assert np.max(np.abs(plant.GetOutputPort("phi_state").Eval(ctx)[:6] - sol.phi)) > 0.05


def test_integration_converges_with_accuracy(model):
    """Results at accuracy 1e-6 and 1e-9 differ by about the looser accuracy."""
    torque = np.array([20.0, -10.0, 15.0, 0.3, -0.2, 0.1])
    runs, steps = {}, {}
    for acc in (1e-6, 1e-9):
        plant, ctx, sim = simulate_reduced(model, constant_torque(torque), 0.2, acc)
        runs[acc] = plant.GetOutputPort("phi_state").Eval(ctx)
        steps[acc] = sim.get_integrator().get_num_steps_taken()
    # RK3's error is O(h^3) per step: 1000x the accuracy needs ~10x the steps.
    assert steps[1e-9] > 4 * steps[1e-6], steps
    diff = np.max(np.abs(runs[1e-6] - runs[1e-9]))
    # Drake's accuracy is a relative local-error target; on a state of size ~1 over
    # 0.2 s the global error at 1e-6 is of that order (measured 3e-8), and the 1e-9 run
    # is ~1000x better. 1e-5 allows ten times the target.
    assert diff < 1e-5, diff


def test_payload_differs_from_controller_model(model):
    heavy = MamiModel(ModelParameters(payload_error=0.2))
    torque = np.array([40.0, -30.0, 20.0, 0.5, -0.5, 0.2])
    phi = {}
    for name, m in (("nominal", model), ("heavy", heavy)):
        plant, ctx, _ = simulate_reduced(m, constant_torque(torque), 0.2, 1e-8)
        phi[name] = plant.GetOutputPort("phi_state").Eval(ctx)[:6]
    # 20 % more plate mass under the same torques: a visibly different motion.
    assert np.max(np.abs(phi["heavy"] - phi["nominal"])) > 1e-3
    # The shared nominal model is unaffected by the other plant (no state in the model).
    I_before, _ = model.reduced_dynamics(model.phi0, np.zeros(6))
    I_heavy, _ = heavy.reduced_dynamics(model.phi0, np.zeros(6))
    assert np.max(np.abs(I_heavy - I_before)) > 0.1


def test_same_controller_drives_both_plants(model):
    """A joint PD law on the 20-state, wired the same way to ReducedPlant and to SAP."""
    mami = model.mami
    target = np.array([0.1, -0.05, 0.08, 0.0, 0.0, 0.0])
    # Large joints (~45 kg m^2): ~9 rad/s, critically damped; small (~0.06): ~9 rad/s.
    kp = np.array([4000.0, 4000.0, 4000.0, 5.0, 5.0, 5.0])
    kd = np.array([850.0, 850.0, 850.0, 1.1, 1.1, 1.1])
    act = mami.actuator_phi_indices()
    # u = K_x x + u0 in plant actuator order: -kp (phi - target) - kd phidot.
    K = np.zeros((6, 20))
    for a, i in enumerate(act):
        K[a, mami.phi_position_indices()[i]] = -kp[i]
        K[a, 10 + mami.phi_velocity_indices()[i]] = -kd[i]
    u0 = (kp * target)[act]

    def wire(builder, actuation_port, state_port):
        """The controller: it sees only a 20-state port and a 6-actuation port."""
        gain = builder.AddSystem(MatrixGain(K))
        bias = builder.AddSystem(ConstantVectorSource(u0))
        add = builder.AddSystem(Adder(2, 6))
        builder.Connect(state_port, gain.get_input_port())
        builder.Connect(gain.get_output_port(), add.get_input_port(0))
        builder.Connect(bias.get_output_port(), add.get_input_port(1))
        builder.Connect(add.get_output_port(), actuation_port)

    T = 0.5
    builder = DiagramBuilder()
    exact = builder.AddSystem(ReducedPlant(model))
    wire(builder, exact.get_actuation_input_port(), exact.get_state_output_port())
    sim = Simulator(builder.Build())
    sim.get_mutable_integrator().set_target_accuracy(1e-8)
    sim.AdvanceTo(T)
    phi_exact = exact.GetOutputPort("phi_state").Eval(exact.GetMyContextFromRoot(sim.get_context()))[:6]

    builder = DiagramBuilder()
    mami_sap = AddMamiPlant(builder, ModelParameters(time_step=1e-3))
    wire(builder, mami_sap.plant.get_actuation_input_port(), mami_sap.plant.get_state_output_port())
    sim = Simulator(builder.Build())
    sim.AdvanceTo(T)
    ctx = mami_sap.plant.GetMyContextFromRoot(sim.get_context())
    phi_sap = mami_sap.plant.GetPositions(ctx)[mami_sap.phi_position_indices()]
    # Both reach the target's neighbourhood (the small joints' weak PD lets them sag).
    assert np.max(np.abs(phi_exact[:3] - target[:3])) < 0.02, phi_exact
    # And agree to SAP's first-order error at h = 1e-3 (~1e-3 rad, test_sap_plant;
    # measured 6.3e-4 rad here).
    diff = np.max(np.abs(phi_sap - phi_exact))
    assert diff < 3e-3, (diff, phi_sap, phi_exact)


# ------------------------------------------------------------ closure failures
def test_unreachable_initial_state_raises_closure_error_at_time_zero(model):
    builder = DiagramBuilder()
    plant = builder.AddSystem(ReducedPlant(model))
    simulator = Simulator(builder.Build())
    ctx = plant.GetMyContextFromRoot(simulator.get_mutable_context())
    plant.SetPhiState(ctx, np.array([1.2, 0, 0, 0, 0, 0]))
    with pytest.raises(ClosureError, match=r"t = 0 s") as info:
        simulator.AdvanceTo(0.1)
    msg = str(info.value)
    assert f"leg {info.value.leg}" in msg and "residual" in msg
    assert info.value.residual > 1e-6


def test_closure_failure_during_integration_names_the_time(monkeypatch):
    """A closure that fails once phi_l1 passes 0.01 rad: the error names when that was."""
    model = MamiModel()  # private: its kinematics is patched below
    kin = model.kinematics
    real = kin.task_kinematics

    def failing(phi, phidot, guess=None):
        if phi[0] > 0.01:
            raise ClosureError(
                "loop of leg 1 cannot close (test): residual 1 m", loop=1, residual=1.0, phi=np.asarray(phi)
            )
        return real(phi, phidot, guess)

    monkeypatch.setattr(kin, "task_kinematics", failing)
    torque = np.array([50.0, 0, 0, 0, 0, 0])
    a0 = model.forward_dynamics(model.phi0, np.zeros(6), torque)[0]
    t_cross = np.sqrt(2 * 0.01 / a0)  # phi_l1 = a0 t^2 / 2 reaches 0.01 rad
    with pytest.raises(ClosureError) as info:
        simulate_reduced(model, constant_torque(torque), 1.0, 1e-8)
    msg = str(info.value)
    t_reported = float(msg.split("t = ")[1].split(" s")[0])
    # The integrator probes states up to one step past the crossing; at accuracy 1e-8
    # its steps here are a few ms, and a0 changes by < 1 % before the crossing.
    assert abs(t_reported - t_cross) < 0.02 * t_cross + 5e-3, (t_reported, t_cross)
    assert t_reported > 0
    assert info.value.leg == 1 and "leg 1" in msg
