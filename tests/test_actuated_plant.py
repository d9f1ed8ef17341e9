"""The macro robot as it is built on the exact plant (plants/transmission.py, plants/actuated.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from mami_drake.mechanisms import load_mechanism
from mami_drake.plants.actuated import ActuatedPlant, actuated_xdot, error_weights_for
from mami_drake.plants.exact import ReducedPlant
from mami_drake.plants.transmission import (
    Actuation,
    ActuationError,
    Compliance,
    CurrentLoop,
    Friction,
    JointActuation,
    Motor,
    TransmissionError,
    actuation_from_mapping,
    actuation_tables,
    load_actuation,
    strain_wave_32_path,
)


@pytest.fixture(scope="module")
def model():
    return load_mechanism("parallel")


@pytest.fixture(scope="module")
def datasheet(model):
    return load_actuation(strain_wave_32_path(), model)


def _context(plant, phi, phidot, u):
    ctx = plant.CreateDefaultContext()
    plant.SetPhiState(ctx, phi, phidot)
    plant.get_actuation_input_port().FixValue(ctx, u)
    return ctx


def _random_state(model, seed):
    rng = np.random.default_rng(seed)
    n = model.n_phi
    return model.phi0 + 0.02 * rng.standard_normal(n), rng.standard_normal(n), 60 * rng.standard_normal(n)


@pytest.mark.parametrize("compiled", [False, True])
def test_ideal_actuation_is_the_reduced_plant(model, compiled):
    phi, phidot, u = _random_state(model, 1)
    a = ActuatedPlant(model, Actuation.ideal_for(model), compiled=compiled)
    r = ReducedPlant(model, compiled=compiled)
    da = a.EvalTimeDerivatives(_context(a, phi, phidot, u)).CopyToVector()
    dr = r.EvalTimeDerivatives(_context(r, phi, phidot, u)).CopyToVector()
    # Cholesky (here) against LU (ReducedPlant) of the same I*: rounding only.
    np.testing.assert_allclose(da, dr, rtol=0, atol=1e-12 * np.max(np.abs(dr)))


def test_compiled_derivative_equals_interpreted(model, datasheet):
    t = actuation_tables(datasheet)
    rng = np.random.default_rng(2)
    n = model.n_phi
    for _ in range(5):
        phi, phidot, u = _random_state(model, int(rng.integers(1000)))
        r = model.reduced_state(phi, phidot)
        theta = phi[:3] + 1e-3 * rng.standard_normal(3)
        thetadot = phidot[:3] + 0.1 * rng.standard_normal(3)
        x = np.concatenate([phi, phidot, theta, thetadot])
        ok_c, xc = actuated_xdot(x, u, r.inertia, r.bias, t.params, t.te, t.compliant_index)
        ok_p, xp = actuated_xdot.py_func(x, u, r.inertia, r.bias, t.params, t.te, t.compliant_index)
        assert ok_c and ok_p
        assert xc.shape == (2 * n + 6,)
        np.testing.assert_allclose(xc, xp, rtol=0, atol=1e-12 * np.max(np.abs(xp)))


def test_rigid_rotor_adds_reflected_inertia(model):
    motor = Motor(rotor_inertia=2.0e-4, gear_ratio=100.0)
    act = Actuation.ideal_for(model).replace_parts([0, 1, 2], motor=motor)
    phi, phidot, u = _random_state(model, 3)
    plant = ActuatedPlant(model, act)
    xdot = plant.EvalTimeDerivatives(_context(plant, phi, phidot, u)).CopyToVector()
    r = model.reduced_state(phi, phidot)
    B = np.diag([2.0, 2.0, 2.0, 0, 0, 0])  # J_m N^2 = 2e-4 * 1e4
    torque = np.empty(6)
    torque[model.actuator_phi_indices] = u
    expected = np.linalg.solve(r.inertia + B, torque - r.bias)
    np.testing.assert_allclose(xdot[6:], expected, rtol=0, atol=1e-12 * np.max(np.abs(expected)))


def _energy(plant, model, x):
    n = model.n_phi
    phi, phidot = x[:n], x[n : 2 * n]
    r = model.reduced_state(phi, phidot)
    e = 0.5 * phidot @ r.inertia @ phidot
    for c, j in enumerate(plant.compliant_joints):
        joint = plant.actuation.joints[j]
        theta, thetadot = x[2 * n + c], x[2 * n + len(plant.compliant_joints) + c]
        err, _ = joint.transmission_error.error(joint.motor.gear_ratio * theta)
        delta = theta + float(err) - phi[j]
        # U(delta) = the integral of the elastic torque (piecewise quadratic), by quadrature.
        s = np.linspace(0.0, delta, 2001)
        U = float(np.trapezoid(joint.compliance.torque(s), s))
        e += 0.5 * joint.motor.reflected_inertia * thetadot**2 + U
    return e


def test_energy_is_conserved_without_losses(model, datasheet):
    # Compliance (three slopes) and transmission error, no damping, friction or torque: the
    # link's kinetic energy, the rotors' and the gears' elastic energy sum to a constant.
    act = datasheet.without("friction", "current_loop").replace_parts(
        [0, 1, 2], compliance=Compliance(stiffness=(6.7e4, 1.1e5, 1.2e5), limit_torques=(29.0, 108.0))
    )
    plant = ActuatedPlant(model, act, compiled=True, joint_ranges=False)
    sim = Simulator(plant)
    ctx = sim.get_mutable_context()
    plant.get_actuation_input_port().FixValue(ctx, np.zeros(6))
    plant.SetPhiState(ctx, model.phi0, np.zeros(6))
    # Motors wound up 2 mrad (past T1 = 29 N m: the second slope is used) and spinning.
    plant.SetActuatorState(ctx, theta=model.phi0[:3] + np.array([2e-3, -1.5e-3, 1e-3]), thetadot=[0.3, -0.2, 0.1])
    sim.get_mutable_integrator().set_target_accuracy(1e-11)
    sim.Initialize()
    e0 = _energy(plant, model, ctx.get_continuous_state_vector().CopyToVector())
    sim.AdvanceTo(0.05)
    e1 = _energy(plant, model, ctx.get_continuous_state_vector().CopyToVector())
    # The quadrature of U is exact to ~1e-7 relative on 2000 panels (kinks between nodes); the
    # integrator's drift at 1e-11 accuracy is far below.
    assert e0 > 0.1
    assert abs(e1 - e0) < 1e-6 * e0


def test_current_loop_is_an_exact_first_order_lag(model):
    f_c = 1000.0
    act = Actuation.ideal_for(model).replace_parts([0, 1, 2], current_loop=CurrentLoop(bandwidth=f_c))
    plant = ActuatedPlant(model, act, compiled=True, joint_ranges=False)
    sim = Simulator(plant)
    ctx = sim.get_mutable_context()
    u = np.array([10.0, -20.0, 30.0, 0.5, 0.0, -0.5])
    plant.get_actuation_input_port().FixValue(ctx, u)
    plant.SetPhiState(ctx, model.phi0)
    sim.Initialize()
    sim.AdvanceTo(7.3e-4)  # many integrator steps, each chaining the exact exponential
    assert sim.get_num_steps_taken() > 3
    t = ctx.get_time()
    tau = plant.DriveTorque(ctx)
    cmd = np.empty(6)
    cmd[model.actuator_phi_indices] = u
    expected = cmd.copy()
    expected[:3] = cmd[:3] * (1.0 - math.exp(-2 * math.pi * f_c * t))
    np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-12 * 30)


def test_motor_state_hides_the_deflection(model, datasheet):
    plant = ActuatedPlant(model, datasheet)
    ctx = _context(plant, model.phi0, np.zeros(6), np.zeros(6))
    theta = model.phi0[:3] + np.array([1e-3, 2e-3, -1e-3])
    plant.SetActuatorState(ctx, theta=theta, thetadot=[0.1, 0.2, 0.3])
    seen = model.measured(plant.GetOutputPort("motor_state").Eval(ctx))
    true = model.measured(plant.GetOutputPort("state").Eval(ctx))
    np.testing.assert_array_equal(seen.phi[:3], theta)
    np.testing.assert_array_equal(seen.phidot[:3], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(seen.phi[3:], true.phi[3:])
    np.testing.assert_allclose(true.phi, model.phi0, atol=1e-12)


def test_set_phi_state_unloads_the_gears_with_transmission_error(model, datasheet):
    plant = ActuatedPlant(model, datasheet)
    ctx = _context(plant, model.phi0 + 0.01, np.full(6, 0.2), np.zeros(6))
    x = ctx.get_continuous_state_vector().CopyToVector()
    tau_t = plant.transmission_torque(x)
    # theta + e(N theta) = phi to Newton's 1e-16 step: the elastic torque is K1 times that.
    assert np.max(np.abs(tau_t[:3])) < 1e-9


def test_strain_wave_curve_matches_the_catalogue():
    c = Compliance(stiffness=(6.7e4, 1.1e5, 1.2e5), limit_torques=(29.0, 108.0))
    # The catalogue's worked example: 60 N m on this gear twists it 7.15e-4 rad (2.5 arcmin).
    assert c.deflection(60.0) == pytest.approx(29 / 6.7e4 + 31 / 1.1e5, rel=1e-15)
    assert c.deflection(60.0) == pytest.approx(7.15e-4, abs=5e-7)
    for torque in (-150.0, -60.0, -10.0, 0.0, 20.0, 29.0, 100.0, 108.0, 250.0):
        assert float(c.torque(c.deflection(torque))) == pytest.approx(torque, abs=1e-12 * 250)


def test_friction_is_regularized_and_odd():
    f = Friction(coulomb=10.0, static=13.0, stribeck_velocity=0.01, viscous=2.0, regularization_velocity=1e-3)
    assert float(f.torque(0.0)) == 0.0
    v = np.array([1e-4, 5e-3, 0.05, 1.0])
    np.testing.assert_array_equal(f.torque(-v), -f.torque(v))
    # Far above v_reg and v_s: Coulomb plus viscous (tanh(1000) = 1, exp(-1e4) = 0).
    assert float(f.torque(1.0)) == pytest.approx(12.0, rel=1e-12)
    # Near v_s the Stribeck peak exceeds the running level.
    assert float(f.torque(3e-3)) > 10.0 + 2.0 * 3e-3


def test_actuation_yaml_groups_and_overrides(model, tmp_path):
    raw = {
        "macro": {"motor": {"rotor_inertia": 1e-4, "gear_ratio": 100}, "friction": {"coulomb": 2.0}},
        "leg2_large_joint": {"friction": {"coulomb": 5.0}},
        "micro": {"current_loop": {"bandwidth": 2000.0}},
    }
    a = actuation_from_mapping(raw, model)
    assert [j.friction.coulomb for j in a.joints] == [2.0, 5.0, 2.0, 0.0, 0.0, 0.0]
    assert a.joints[1].motor.gear_ratio == 100.0  # the group's motor kept under the override
    assert a.current_loop_joints == (3, 4, 5)
    assert a.compliant_joints == ()
    assert actuation_from_mapping(None, model).ideal
    d = load_actuation(strain_wave_32_path(), model)
    assert d.compliant_joints == (0, 1, 2) and all(j.ideal for j in d.joints[3:])
    assert d.joints[0].motor.reflected_inertia == pytest.approx(6.1, rel=1e-12)


@pytest.mark.parametrize(
    "raw, match",
    [
        ({"elbow": {}}, "unknown joint or group 'elbow'"),
        ({"macro": {"gearbox": {}}}, "unknown part 'gearbox'"),
        ({"macro": {"motor": {"inertia": 1.0}}}, "unknown field 'inertia'"),
        ({"macro": {"motor": {"gear_ratio": 0}}}, "motor.gear_ratio must be positive"),
        ({"macro": {"compliance": {"stiffness": [1e5]}}}, "needs motor.rotor_inertia > 0"),
        ({"macro": {"compliance": {"stiffness": [1e5, 2e5]}, "motor": {"rotor_inertia": 1e-4}}}, "got 2 values"),
        (
            {"macro": {"compliance": {"stiffness": [1e5, 2e5, 3e5], "limit_torques": [30, 10]},
                       "motor": {"rotor_inertia": 1e-4}}},
            "T1 < T2",
        ),
        ({"macro": {"transmission_error": {"amplitudes": [1e-4], "harmonics": [2]}}}, "needs a compliance"),
        ({"macro": {"friction": {"coulomb": 5.0, "static": 4.0}}}, "below friction.coulomb"),
        ({"macro": {"friction": {"coulomb": float("nan")}}}, "must be finite"),
        ({"macro": {"current_loop": {"bandwidth": -1}}}, "must be positive"),
    ],
)
def test_bad_actuation_is_refused_by_name(model, raw, match):
    with pytest.raises(ActuationError, match=match):
        actuation_from_mapping(raw, model)


def test_transmission_error_harmonics():
    te = TransmissionError(amplitudes=(1e-4, 2e-4), harmonics=(2.0, 0.01))
    e, de = te.error(np.array([0.0, math.pi / 4]))
    np.testing.assert_allclose(e, [0.0, 1e-4 + 2e-4 * math.sin(0.01 * math.pi / 4)], rtol=1e-15)
    np.testing.assert_allclose(de[0], 2e-4 + 2e-6, rtol=1e-15)
    assert JointActuation().ideal


def _run(**changes):
    from mami_drake.simulation import Scenario, simulate

    s = Scenario(plant={"kind": "exact", "actuation": str(strain_wave_32_path())}, control={"law": "adaptive"},
                 motion={"duration": 0.03}, **changes)
    return s, simulate(s)


def test_a_run_reads_the_motor_side_and_logs_the_true_link_side():
    from mami_drake.control.sensors import Sensors
    from mami_drake.studies.macro import true_task_error

    s, motor = _run()
    model = s.models()[0]
    log = motor.log
    assert log["theta"].shape == log["phi"].shape
    np.testing.assert_array_equal(log["compliant_joints"], [0, 1, 2])
    deflection = np.abs(log["phi"][:, :3] - log["theta"][:, :3])
    assert deflection.max() > 1e-5  # the gears wind up under the run's torques
    true = true_task_error(log, model)
    # With motor-side encoders the controller's error is not the plate's; with link-side encoders
    # it is (both from the same logged state, on the closure: to Newton's tolerance).
    assert np.max(np.abs(true[:, :2] - log["e"][:, :2])) > 1e-6
    _, link = _run(sensors=Sensors(encoders="link"))
    true_link = true_task_error(link.log, model)
    np.testing.assert_allclose(link.log["e"][:, :2], true_link[:, :2], rtol=0, atol=1e-9)


def test_sap_run_with_actuation_logs_the_mechanism_layout():
    from mami_drake.simulation import Scenario, simulate

    s = Scenario(plant={"kind": "sap", "actuation": str(strain_wave_32_path())}, control={"law": "adaptive"},
                 motion={"duration": 0.02})
    r = simulate(s)
    model = s.models()[0]
    assert r.log["q"].shape == (len(r.log["t"]), model.num_positions)
    assert np.all(np.isfinite(r.log["e"]))


def test_current_loop_needs_a_sampled_controller():
    from mami_drake.simulation import Scenario, build_diagram

    s = Scenario(plant={"kind": "exact", "actuation": str(strain_wave_32_path())}, control={"law": "adaptive",
        "sampling": "continuous", "backend": "reference"}, motion={"duration": 0.01})
    with pytest.raises(ActuationError, match="needs a sampled controller"):
        build_diagram(s)


def test_cli_refuses_a_missing_actuation_file_with_one_line(tmp_path, capsys):
    from mami_drake.cli import main

    missing = tmp_path / "none.actuation.yaml"
    code = main(["simulate", "--plant", "exact", "--actuation", str(missing), "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "actuation file not found" in err[0]


def test_locked_micro_joints_are_welded(model, datasheet):
    """The macro-alone baseline's plant: the micro joints held by a mechanical lock."""
    from mami_drake.mechanisms.base import joint_group

    micro, macro = joint_group(model, "micro"), joint_group(model, "macro")
    plant = ActuatedPlant(model, datasheet, locked_joints=micro)
    np.testing.assert_array_equal(plant.locked_joints, micro)
    phi, phidot, u = _random_state(model, 3)
    phidot[micro] = 0.0
    u[micro] = 50.0  # taken by the lock, whatever it is
    xdot = plant.EvalTimeDerivatives(_context(plant, phi, phidot, u)).CopyToVector()
    n = model.n_phi
    # Exactly held: the lock is not a stiff servo, nothing moves it.
    assert np.all(xdot[micro] == 0.0) and np.all(xdot[n + micro] == 0.0)
    # The free joints move as the robot with those joints welded: I*_ll phiddot_l + N_l =
    # tau_t (the gears unloaded at SetPhiState, so tau_t = D (0 - phidot), the gear's damping).
    r = model.reduced_state(phi, phidot)
    tau_t = plant.transmission_torque(_context(plant, phi, phidot, u).get_continuous_state_vector().CopyToVector())
    a_l = np.linalg.solve(r.inertia[np.ix_(macro, macro)], tau_t[macro] - r.bias[macro])
    # Cholesky of the bordered matrix against LU of the block: rounding only.
    np.testing.assert_allclose(xdot[n + macro], a_l, rtol=0, atol=1e-12 * np.max(np.abs(a_l)))
    with pytest.raises(ValueError, match="locked joints"):
        plant.SetPhiState(plant.CreateDefaultContext(), phi, np.ones(n))


@pytest.mark.parametrize("bad, match", [([7], r"in \[0, 6\)"), ([3, 3], "repeated"), ([0], "rigid transmission"),
                                        (["a"], "phi indices")])
def test_bad_locked_joints_are_refused(model, datasheet, bad, match):
    with pytest.raises(ActuationError, match=match):
        ActuatedPlant(model, datasheet, locked_joints=bad)


# ----------------------------------------------------------------------------- the run's cost
def _held_run(plant, duration, accuracy, *, fixed_step=None):
    """The plant under a command held by a 1 kHz zero-order hold (as a sampled controller holds
    it), a different sine per joint; returns the true continuous state at ``duration``."""
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import Sine, ZeroOrderHold

    n = plant.get_actuation_input_port().size()
    b = DiagramBuilder()
    p = b.AddSystem(plant)
    sine = b.AddSystem(Sine(np.linspace(40.0, 90.0, n), np.linspace(150.0, 400.0, n), np.linspace(0.0, 2.0, n)))
    hold = b.AddSystem(ZeroOrderHold(1e-3, n))
    b.Connect(sine.get_output_port(0), hold.get_input_port())
    b.Connect(hold.get_output_port(), p.get_actuation_input_port())
    diagram = b.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    integrator = sim.get_mutable_integrator()
    integrator.set_target_accuracy(accuracy)
    if fixed_step is not None:
        integrator.set_fixed_step_mode(True)
        integrator.set_maximum_step_size(fixed_step)
    sim.Initialize()
    sim.AdvanceTo(duration)
    return p.true_state(p.GetMyContextFromRoot(ctx)), sim.get_num_steps_taken()


@pytest.mark.parametrize("compiled", [False, True])
def test_analytic_drive_transient_is_exact(model, datasheet, compiled):
    # Mid-step (t - t_s = 0.13 ms, tau_s != T) at the same true state, the analytic plant's
    # theta~ = theta - psi(t) obeys d theta~/dt + psi' = theta_dot and d theta~_dot/dt + psi'' =
    # theta_ddot of the reference, with psi'' = (tau_s - T) exp(-r s) / B: rounding only.
    rng = np.random.default_rng(4)
    u = 60 * rng.standard_normal(6)
    runs = []
    for mode in ("analytic", "integrated"):
        plant = ActuatedPlant(model, datasheet, compiled=compiled, joint_ranges=False, drive_transient=mode)
        ctx = _context(plant, model.phi0 + 0.01, np.full(6, 0.2), u)
        plant.SetActuatorState(ctx, torque=[30.0, -40.0, 50.0])
        ctx.SetTime(1.3e-4)
        plant.SetActuatorState(ctx, theta=model.phi0[:3] + 0.01 + np.array([1e-4, -2e-4, 3e-4]),
                               thetadot=[0.3, 0.1, -0.2])
        runs.append((plant, ctx, plant.true_state(ctx), plant.EvalTimeDerivatives(ctx).CopyToVector()))
    (pa, ca, xa, da), (pr, cr, xr, dr) = runs
    np.testing.assert_array_equal(pa.shifted_joints, [0, 1, 2])
    assert len(pr.shifted_joints) == 0
    np.testing.assert_array_equal(xa, xr)
    raw = ca.get_continuous_state_vector().CopyToVector()
    assert np.max(np.abs(raw[12:15] - xa[12:15])) > 1e-8  # the shift is in the state: psi != 0
    cmd = np.empty(6)
    cmd[model.actuator_phi_indices] = u
    rate = 2 * math.pi * 1000.0
    B = datasheet.joints[0].motor.reflected_inertia
    psi_ddot = (np.array([30.0, -40.0, 50.0]) - cmd[:3]) * math.exp(-rate * 1.3e-4) / B
    shift = xa - raw
    d_true = da.copy()
    d_true[12:15] += shift[15:18]
    d_true[15:18] += psi_ddot
    np.testing.assert_allclose(d_true, dr, rtol=0, atol=1e-13 * np.max(np.abs(dr)))
    # motor_state and motor_phi_state report the true motor sides
    np.testing.assert_array_equal(pa.GetOutputPort("motor_phi_state").Eval(ca)[:3], xr[12:15])


def test_shifted_kernel_compiled_equals_interpreted(model, datasheet):
    from mami_drake.plants.actuated import actuated_xdot_shifted

    t = actuation_tables(datasheet)
    rng = np.random.default_rng(5)
    phi, phidot, u = _random_state(model, 6)
    r = model.reduced_state(phi, phidot)
    x = np.concatenate([phi, phidot, phi[:3] + 1e-3 * rng.standard_normal(3), phidot[:3]])
    shift = np.concatenate([1e-7 * rng.standard_normal(3), 1e-3 * rng.standard_normal(3)])
    ok_c, xc = actuated_xdot_shifted(x, shift, u, r.inertia, r.bias, t.params, t.te, t.compliant_index)
    ok_p, xp = actuated_xdot_shifted.py_func(x, shift, u, r.inertia, r.bias, t.params, t.te, t.compliant_index)
    assert ok_c and ok_p
    np.testing.assert_allclose(xc, xp, rtol=0, atol=1e-12 * np.max(np.abs(xp)))
    # with the shift folded into x, the unshifted kernel gives the same forces (the motor angle's
    # own rate row differs by psi' by construction)
    x_true = x.copy()
    x_true[12:] += shift
    _, x0 = actuated_xdot(x_true, u, r.inertia, r.bias, t.params, t.te, t.compliant_index)
    np.testing.assert_allclose(x0[[*range(12), *range(15, 18)]], xc[[*range(12), *range(15, 18)]], rtol=0,
                               atol=1e-12 * np.max(np.abs(xp)))
    np.testing.assert_array_equal(xc[12:15], x[15:18])  # d theta~ / dt = theta~_dot
    np.testing.assert_array_equal(x0[12:15], x_true[15:18])


def test_analytic_drive_transient_run_matches_the_integrated_one(model, datasheet):
    # 6 ms of the gears under a held, changing command (6 jumps of the drives' transient): the two
    # formulations of the same equations agree to what the integrator at 1e-12 leaves (measured
    # 3e-13 on rates of up to 15 rad/s over ~9 000 steps; at 1e-8 the reference itself is 6e-9 off).
    act = datasheet.without("friction")
    xa, na = _held_run(ActuatedPlant(model, act, compiled=True, joint_ranges=False), 6e-3, 1e-12)
    xr, nr = _held_run(ActuatedPlant(model, act, compiled=True, joint_ranges=False, drive_transient="integrated"),
                       6e-3, 1e-12)
    assert nr > na  # the reference resolves the transient with steps
    scale = np.maximum(1.0, np.abs(xr))
    np.testing.assert_allclose(xa / scale, xr / scale, rtol=0, atol=1e-11)


def test_error_weights_are_an_exact_change_of_units(model, datasheet):
    # On the same steps (fixed-step mode) the weighted plant's trajectory is bit for bit the
    # unweighted one's: a power of two scales every stage exactly.
    act = datasheet.without("friction")
    x1, _ = _held_run(ActuatedPlant(model, act, compiled=True, joint_ranges=False), 3e-3, 1e-8, fixed_step=1e-4)
    w = error_weights_for(act)
    w[12:15] = 0.5  # the motor angles too
    x2, _ = _held_run(ActuatedPlant(model, act, compiled=True, joint_ranges=False, error_weights=w),
                      3e-3, 1e-8, fixed_step=1e-4)
    np.testing.assert_array_equal(x1, x2)


def test_error_weights_are_the_argued_times(model, datasheet):
    # A rate's weight is the time its error lasts, rounded up to a power of two: the law's
    # slowest loop for a rate it reads (1 / 5 1/s = 0.2 s -> 2^-2), the gear's slowest mode for one
    # it does not (sqrt(6.7e4 / 6.1) = 104.8 rad/s, 9.5 ms -> 2^-6); angles 1.
    assert math.sqrt(6.7e4 / datasheet.joints[0].motor.reflected_inertia) == pytest.approx(104.8, abs=0.05)
    w = error_weights_for(datasheet, encoders="motor", law_rate=5.0)
    np.testing.assert_array_equal(w[:6], 1.0)
    np.testing.assert_array_equal(w[6:9], 2.0**-6)  # the compliant joints' link rates: not read
    np.testing.assert_array_equal(w[9:12], 2.0**-2)  # the rigid micro joints' rates: read
    np.testing.assert_array_equal(w[12:15], 1.0)
    np.testing.assert_array_equal(w[15:18], 2.0**-2)  # the motor rates: read by the encoders
    link = error_weights_for(datasheet, encoders="link", law_rate=5.0)
    np.testing.assert_array_equal(link[6:12], 2.0**-2)
    np.testing.assert_array_equal(link[15:18], 2.0**-6)
    # a faster law reads its rates for a shorter time: 1 / 10 1/s -> 2^-3
    np.testing.assert_array_equal(error_weights_for(datasheet, law_rate=10.0)[15:18], 2.0**-3)
    assert error_weights_for(datasheet.without("compliance", "transmission_error")) is None
    # what a run's plant gets (the scenario's law: lambda_min = 5 1/s)
    from mami_drake.simulation import Scenario, build_diagram

    s = Scenario(plant={"kind": "exact", "actuation": str(strain_wave_32_path())}, control={"law": "adaptive"},
                 motion={"duration": 0.01})
    np.testing.assert_array_equal(build_diagram(s).exact_plant.error_weights, w)


@pytest.mark.parametrize("change", [{"size": 17}, {12: 0.01}, {12: 0.0}, {15: -0.5}, {0: 0.5}, {6: math.nan}])
def test_bad_error_weights_are_refused(model, datasheet, change):
    w = np.ones(18)
    for k, v in change.items():
        w = np.ones(v) if k == "size" else w
        if k != "size":
            w[k] = v
    with pytest.raises(ActuationError, match="error_weights"):
        ActuatedPlant(model, datasheet, error_weights=w)


def test_bad_drive_transient_is_refused(model, datasheet):
    with pytest.raises(ActuationError, match="drive_transient"):
        ActuatedPlant(model, datasheet, drive_transient="exact")


def test_compiled_plant_derivative_equals_the_reference(model, datasheet):
    # The compiled plant's one fused call against the interpreted reference path, mid-step with
    # every part, the drives' transient shifted and error weights: rounding only.
    rng = np.random.default_rng(7)
    u = 60 * rng.standard_normal(6)
    out = []
    for compiled in (True, False):
        plant = ActuatedPlant(model, datasheet, compiled=compiled, joint_ranges=False,
                              error_weights=error_weights_for(datasheet))
        ctx = _context(plant, model.phi0 + 0.01, np.full(6, 0.2), u)
        plant.SetActuatorState(ctx, torque=[30.0, -40.0, 50.0])
        ctx.SetTime(2.1e-4)
        plant.SetActuatorState(ctx, theta=model.phi0[:3] + 0.01 + np.array([1e-4, -2e-4, 3e-4]),
                               thetadot=[0.3, 0.1, -0.2])
        out.append(plant.EvalTimeDerivatives(ctx).CopyToVector())
    np.testing.assert_allclose(out[0], out[1], rtol=0, atol=1e-12 * np.max(np.abs(out[1])))


def test_realistic_plant_takes_rk5_at_the_default_integrator():
    from mami_drake.run import simulator_config_for
    from mami_drake.simulation import Scenario, build_diagram

    realistic = Scenario(plant={"kind": "exact", "actuation": str(strain_wave_32_path())},
                         control={"law": "adaptive"}, motion={"duration": 0.01})
    ideal = realistic.replace(plant={"actuation": "ideal"})
    explicit = realistic.replace(simulator={"accuracy": 1e-9})
    got = {name: simulator_config_for(build_diagram(s), s) for name, s in
           (("realistic", realistic), ("ideal", ideal), ("explicit", explicit))}
    assert got["realistic"].integration_scheme == "runge_kutta5"
    assert got["realistic"].accuracy == 1e-10 and got["realistic"].max_step_size == 1e-3
    assert got["ideal"].integration_scheme == "runge_kutta3"  # the paper's runs: unchanged
    assert got["explicit"].integration_scheme == "runge_kutta3" and got["explicit"].accuracy == 1e-9


def test_fused_derivative_is_bit_identical_to_the_step_by_step_calls(model, datasheet):
    # What keeps the rigid-gear runs' logs bit-identical: the fused call makes the same
    # compiled calls in the same order (closure, then the gears with psi = 0).
    from mami_drake.kernels.compiled import reduced_state_warm

    act = datasheet.without("compliance", "transmission_error", "current_loop")
    plant = ActuatedPlant(model, act, compiled=True, joint_ranges=False)
    rng = np.random.default_rng(8)
    for _ in range(5):
        phi, phidot, u = _random_state(model, int(rng.integers(1000)))
        ctx = _context(plant, phi, phidot, u)
        fused = plant.EvalTimeDerivatives(ctx).CopyToVector()
        x = ctx.get_continuous_state_vector().CopyToVector()
        warm = ctx.get_discrete_state(plant._warm_start_index).value()
        _, _, _, inertia, bias = reduced_state_warm(plant._kernel.MF, plant._kernel.MI, x[:6], x[6:12], warm, 0.0)
        t = actuation_tables(act)
        cmd = np.empty(6)
        cmd[model.actuator_phi_indices] = u
        ok, xdot = actuated_xdot(x, cmd, inertia, bias, t.params, t.te, t.compliant_index)
        assert ok
        np.testing.assert_array_equal(fused, xdot)
