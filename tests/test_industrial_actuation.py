"""The SCARA's own actuation file, the study's choice of it, and the rotor-inertia feed-forward
of the macro compensation (docs/industrial_mechanism.md, "The SCARA's actuation")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mami_drake.control.macro_compensation import MacroCompensation
from mami_drake.mechanisms import load_mechanism, mechanism_description_path
from mami_drake.mechanisms.base import MechanismError
from mami_drake.mechanisms.description import load_mechanism_description
from mami_drake.plants.transmission import ARCMIN, load_actuation, strain_wave_32_path
from mami_drake.studies.microstage import macro_micro_scenario, study_cases

CONTROL_PERIOD = 1e-3
RK3_STABILITY = 2.5
"""Explicit RK3's real stability interval h lambda < 2.5 (docs/macro_actuation.md)."""


@pytest.fixture(scope="module")
def industrial():
    return load_mechanism("industrial")


@pytest.fixture(scope="module")
def scara_actuation(industrial):
    return load_actuation(macro_micro_scenario("industrial").plant.actuation, industrial)


def test_each_mechanisms_macro_micro_scenario_names_its_actuation_file():
    """The SCARA's file is its shipped (b) scenario's; the paper's mechanism's is the size-32 file;
    the study runs each mechanism on its own file, never on one hard-coded for a mechanism."""
    from pathlib import Path

    path = Path(macro_micro_scenario("industrial").plant.actuation)
    assert path.name == "scara_strain_wave.actuation.yaml" and path.is_file()
    assert Path(macro_micro_scenario("parallel").plant.actuation) == strain_wave_32_path().resolve()
    for mechanism, expected in (("industrial", path), ("parallel", strain_wave_32_path().resolve())):
        assert {Path(c.scenario.plant.actuation) for c in study_cases(duration=0.25, mechanism=mechanism)} == {
            expected}


def test_a_description_with_the_previous_releases_study_fields_is_refused_naming_where_they_live(tmp_path):
    src = mechanism_description_path("industrial")
    sdf = src.parent / "industrial_scara_stage.sdf"
    text = src.read_text().replace("model: industrial_scara_stage.sdf", f"model: {sdf}")
    for field, where in (("study_actuation: scara_strain_wave.actuation.yaml", "plant.actuation"),
                         ("study_loops:\n  micro_bandwidth: 60.0", "endpoint.loop")):
        bad = tmp_path / "m.yaml"
        bad.write_text(text + field + "\n")
        with pytest.raises(MechanismError, match=f"no longer holds study settings.*{where}"):
            load_mechanism_description(bad)


def test_each_scara_joint_has_a_catalogue_sized_actuator(industrial, scara_actuation):
    a = scara_actuation
    macro = a.joints[: industrial.n_macro]
    # The stage keeps ideal actuators (voice coils on flexures).
    assert all(j.ideal for j in a.joints[industrial.n_macro:])
    # Reflected rotor inertias B = J_m N^2 [kg m^2]: the shoulder's 4.4, the elbow's 0.58, the quill's
    # 0.087 (CHA-25A at 100, CHA-20A and CHA-14A at 50): decreasing outward, as the joints' own inertia.
    B = [j.motor.reflected_inertia for j in macro]
    np.testing.assert_allclose(B, [4.4, 0.58, 0.087], rtol=1e-12)
    assert [j.motor.gear_ratio for j in macro] == [100.0, 50.0, 50.0]
    for j, b in zip(macro, B, strict=True):
        c, f, te = j.compliance, j.friction, j.transmission_error
        k1, k2, k3 = c.stiffness
        t1, t2 = c.limit_torques
        # The catalogue's curve: stiffening slopes of 1e3-1e6 N m/rad, limit torques increasing.
        assert 1e3 < k1 < k2 < k3 < 1e6 and 0 < t1 < t2
        # Damping ratio 0.05 on K2 and B (no datasheet value), to the rounding of the file.
        assert c.damping == pytest.approx(2 * 0.05 * math.sqrt(k2 * b), rel=0.02)
        # The motor side's first mode sqrt(K2 / B) is 12-40 Hz (the size-32 file's: 21 Hz).
        assert 10.0 < math.sqrt(k2 / b) / (2 * math.pi) < 40.0
        # Breakaway 1.3 x running friction; friction's stiffest eigenvalue inside RK3's interval at
        # the control period, so the integrator is not forced below it.
        assert f.static_torque == pytest.approx(1.3 * f.coulomb, rel=0.01)
        assert f.static_torque / (f.regularization_velocity * b) * CONTROL_PERIOD < RK3_STABILITY
        # The Stribeck velocity: 1 rad/s at the motor.
        assert f.stribeck_velocity * j.motor.gear_ratio == pytest.approx(1.0)
        # Transmission error: a fraction of an arcminute, twice per wave-generator turn and once
        # per output turn.
        assert all(0 < amp < 0.5 * ARCMIN for amp in te.amplitudes)
        assert te.harmonics == (2.0, pytest.approx(1.0 / j.motor.gear_ratio))
        assert 1e3 <= j.current_loop.bandwidth <= 3e3


def test_the_rotor_feedforward_is_b_times_the_desired_joint_acceleration(industrial, scara_actuation):
    """B phiddot_d with phiddot_d solving G~ phiddot_d + H~ phidot = (u_dd, u_dd) (Eqs. 38-41), the
    compiled and the Python model step alike, and the deflection estimate taking it out of the
    applied torque."""
    model = industrial
    comp = MacroCompensation(model=model, actuation=scara_actuation, rotor_feedback=False)
    rng = np.random.default_rng(3)
    home = model.home
    nx = model.num_positions + model.num_velocities
    xs = np.zeros(nx)
    xs[: model.num_positions] = home.q
    meas = model.measured(xs)
    phidot = rng.normal(scale=0.3, size=model.n_phi)
    phidot[model.n_macro:] *= 1e-3  # the stage moves microns
    sol = model.solve_closure(meas.phi)
    step = model.step(meas.phi, phidot, meas.hint)
    xs[: model.num_positions] = sol.q
    xs[model.num_positions:] = step.v
    desired = np.concatenate([np.zeros(3), np.zeros(3), [1.5, -0.7, 0.2]])
    acc = comp.desired_acceleration(xs, desired)
    u_dd = desired[6:]
    np.testing.assert_allclose(step.G_tilde @ acc + step.H_tilde_phidot, np.concatenate([u_dd, u_dd]), atol=1e-12)
    # The compiled path and the Python path give the same acceleration.
    assert comp._kin is not None
    kin = comp._kin
    comp._kin = None
    np.testing.assert_allclose(comp.desired_acceleration(xs, desired), acc, rtol=1e-12, atol=1e-12)
    comp._kin = kin
    B = np.array([j.motor.reflected_inertia for j in scara_actuation.joints])
    np.testing.assert_allclose(comp.rotor_torque(xs, desired), B * acc, rtol=1e-15)
    # Through the system's ports: feedforward = F(theta_dot) + B phiddot_d (actuator order).
    ctx = comp.CreateDefaultContext()
    comp.motor_state_input.FixValue(ctx, xs)
    comp.applied_input.FixValue(ctx, np.zeros(model.n_phi))
    comp.desired_input.FixValue(ctx, desired)
    ff = comp.feedforward_output.Eval(ctx)
    mphidot = model.measured(xs).phidot
    expect = comp.friction_torque(mphidot) + B * acc
    np.testing.assert_allclose(ff, expect[np.asarray(model.actuator_phi_indices)], rtol=1e-12, atol=1e-12)
    # The deflection estimate: tau_t = applied - F - B phiddot_d (here applied = 0).
    theta = model.measured(xs).phi
    link = comp.link_angles(theta, mphidot, np.zeros(model.n_phi), comp.rotor_torque(xs, desired))
    for j in range(model.n_macro):
        tau_t = -expect[j]
        assert link[j] == pytest.approx(theta[j] - scara_actuation.joints[j].compliance.deflection(tau_t), abs=1e-15)
    # Off: no rotor term.
    off = MacroCompensation(model=model, actuation=scara_actuation, inertia=False)
    np.testing.assert_array_equal(off.rotor_torque(xs, desired), np.zeros(model.n_phi))


def _moving_state(model, rng):
    """An encoder state near home with the macro joints moving and the stage still (microns)."""
    nx = model.num_positions + model.num_velocities
    xs = np.zeros(nx)
    xs[: model.num_positions] = model.home.q
    meas = model.measured(xs)
    phidot = rng.normal(scale=0.3, size=model.n_phi)
    phidot[model.n_macro:] *= 1e-3
    sol = model.solve_closure(meas.phi)
    step = model.step(meas.phi, phidot, meas.hint)
    xs[: model.num_positions] = sol.q
    xs[model.num_positions:] = step.v
    return xs, step


def test_the_rotor_term_is_b_times_the_acceleration_the_law_commands(industrial, scara_actuation):
    """With ``rotor_feedback`` (not the default) the rotor torque is B a, a = I*^-1 (T_law - N) the
    joint acceleration the law's torque asks of the controller's model: the law as if its inertia
    were I* + diag(B), feedback included. A torque that asks for phiddot_d gives the feed-forward
    of the desired-motion path exactly; one that adds feedback adds B times that feedback's
    acceleration (the term the desired-motion path leaves out: on the quill B = 0.087 kg m^2
    against a link inertia of about a tenth of it). Compiled and Python model steps agree."""
    model = industrial
    comp = MacroCompensation(model=model, actuation=scara_actuation, rotor_feedback=True)
    ref = MacroCompensation(model=model, actuation=scara_actuation)  # the default: B phiddot_d
    assert comp.rotor_feedback and not ref.rotor_feedback
    rng = np.random.default_rng(7)
    xs, step = _moving_state(model, rng)
    act = np.asarray(model.actuator_phi_indices)
    desired = np.concatenate([np.zeros(3), np.zeros(3), [1.5, -0.7, 0.2]])
    acc_d = ref.desired_acceleration(xs, desired)
    B = np.array([j.motor.reflected_inertia for j in scara_actuation.joints])
    # The law's torque for a = phiddot_d + a_fb (computed torque on the controller's model).
    a_fb = rng.normal(scale=2.0, size=model.n_phi)
    tau_phi = step.inertia @ (acc_d + a_fb) + step.bias
    law_act = tau_phi[act]
    a = comp.commanded_acceleration(xs, law_act)
    np.testing.assert_allclose(a, acc_d + a_fb, rtol=1e-9, atol=1e-9)  # one solve of I* (cond ~1e4)
    kin = comp._kin
    assert kin is not None
    comp._kin = None  # the Python model step
    np.testing.assert_allclose(comp.commanded_acceleration(xs, law_act), a, rtol=1e-12, atol=1e-12)
    comp._kin = kin
    # Without feedback (a_fb = 0) the two paths are one feed-forward.
    tau_d = (step.inertia @ acc_d + step.bias)[act]
    np.testing.assert_allclose(comp.rotor_torque(xs, None, law_actuation=tau_d), ref.rotor_torque(xs, desired),
                               rtol=1e-9, atol=1e-9)
    # Through the ports: feedforward = F(theta_dot) + B a, the deflection estimate taking B a out.
    ctx = comp.CreateDefaultContext()
    comp.motor_state_input.FixValue(ctx, xs)
    comp.applied_input.FixValue(ctx, np.zeros(model.n_phi))
    comp.desired_input.FixValue(ctx, desired)
    comp.law_actuation_input.FixValue(ctx, law_act)
    mphidot = model.measured(xs).phidot
    expect = comp.friction_torque(mphidot) + B * a
    np.testing.assert_allclose(comp.feedforward_output.Eval(ctx), expect[act], rtol=1e-12, atol=1e-12)
    # The feedback's share on each macro joint is B_j a_fb_j, not 0: the term this fixes.
    ff_ref = ref.friction_torque(mphidot) + ref.rotor_torque(xs, desired)
    np.testing.assert_allclose((expect - ff_ref)[: model.n_macro], (B * a_fb)[: model.n_macro], rtol=1e-8, atol=1e-9)
    theta = model.measured(xs).phi
    link = comp.link_state_output.Eval(ctx)[comp._iq]
    for j in range(model.n_macro):
        assert link[j] == pytest.approx(theta[j] - scara_actuation.joints[j].compliance.deflection(-expect[j]),
                                        abs=1e-15)


def test_the_industrial_macro_micro_pair_holds_the_plate_within_its_stroke():
    """(b) on the SCARA on its own gears (0.25 s, +20 %, exact plant), with the mechanism's own
    loops (its shipped scenario's: 3 Hz centring, the micro loop at 70 Hz with its observer
    at 5x): the run finishes (the stage stays inside its +-1 mm / +-5 mrad range), never reaches
    its usable stroke (0.8 of the range), no actuator clips (each joint at its own limit: the
    SCARA's 157 / 56 / 18 N m, the stage's 100 N, 100 N, 2 N m), and the plate error after 0.2 s is
    within the issue's 2 um target (the bound the design is argued to: with the rotors fed forward
    the macro alone is within 35 um after 0.2 s; what the micro loop leaves is the 1 um sensor noise
    through its bandwidth (at 60 Hz, 0.49 um RMS of ||e_xy|| on the loop's per-axis model, whose
    peak over a 0.05 s window is 1.1 um on average), and the gears' transmission error it cancels;
    measured 1.16 um over 0.2-0.25 s at 60 Hz, docs/industrial_mechanism.md)."""
    from mami_drake.studies.microstage import run_case

    case = next(c for c in study_cases(duration=0.25, payload_errors=(0.2,), mechanism="industrial")
                if c.name == "macro_micro+20%")
    e = case.scenario.endpoint
    assert (e.loop.bandwidth, e.loop.observer_ratio, e.centering.bandwidth) == (70.0, 5.0, 3.0)
    m = run_case(case).metrics
    assert m["time_at_stroke_limit_s"] == 0.0 and m["time_saturated_s"] == 0.0
    assert m["micro_stroke_used_m"] < 0.8 * m["micro_stroke_available_m"]
    assert m["micro_stroke_used"] < 0.8 * m["micro_stroke_available"]
    assert m["peak_position_error_after_settle"] <= 2e-6


def test_the_disturbance_observer_takes_up_a_stuck_joints_missing_torque(industrial, scara_actuation):
    """The motor-side disturbance observer on each macro joint (a rotor, friction and a compliant
    gear; none on the stage's ideal actuators) at a quarter of the joint's first torsional mode on
    K1, sqrt(K1 (1/B + 1/I*_jj(phi0))). With the joints stuck (theta_dot = 0) and the law asking
    for a, d = -J a, and the observer's forward-Euler recursion z_k+1 = (1 - g h) z_k - g h J a
    gives d_hat_k = -J a (1 - (1 - g h)^k) exactly: the feed-forward gains +J a (1 - (1 - g h)^k),
    the torque the stuck joint needs beyond the model, without any friction model."""
    model = industrial
    comp = MacroCompensation(model=model, actuation=scara_actuation, rotor_feedback=True, observer_ratio=0.25)
    nm = model.n_macro
    assert comp._obs == list(range(nm))
    B = np.array([j.motor.reflected_inertia for j in scara_actuation.joints])
    home = np.diag(model.step(np.asarray(model.phi0), np.zeros(model.n_phi)).inertia)
    K1 = np.array([j.compliance.stiffness[0] for j in scara_actuation.joints[:nm]])
    g = 0.25 * np.sqrt(K1 * (1.0 / B[:nm] + 1.0 / home[:nm]))
    np.testing.assert_allclose(comp._g[:nm], g, rtol=1e-12)
    np.testing.assert_array_equal(comp._g[nm:], 0.0)
    J = home[:nm] + B[:nm]
    # At rest at home, the law asking for a (its torque I* a + N at the encoders).
    nx = model.num_positions + model.num_velocities
    xs = np.zeros(nx)
    xs[: model.num_positions] = model.home.q
    meas = model.measured(xs)
    step = model.step(meas.phi, np.zeros(model.n_phi), meas.hint)
    a = np.array([2.0, -3.0, 5.0, 0.0, 0.0, 0.0])
    act = np.asarray(model.actuator_phi_indices)
    law_act = (step.inertia @ a + step.bias)[act]
    ctx = comp.CreateDefaultContext()
    comp.motor_state_input.FixValue(ctx, xs)
    comp.applied_input.FixValue(ctx, np.zeros(model.n_phi))
    comp.desired_input.FixValue(ctx, np.zeros(3 * model.task_dim))
    comp.law_actuation_input.FixValue(ctx, law_act)
    ff0 = np.asarray(comp.feedforward_output.Eval(ctx)).copy()  # z = 0: F(0) + B a
    # One periodic update every 1 ms (the law's period); its handler, called as the simulator does.
    assert comp.GetUniquePeriodicDiscreteUpdateAttribute().period_sec() == 1e-3
    values = comp.AllocateDiscreteVariables()
    k = 40
    for _ in range(k):
        comp._update_observer(ctx, values)
        ctx.get_mutable_discrete_state().SetFrom(values)
    gh = g * 1e-3
    expect = J * a[:nm] * (1.0 - (1.0 - gh) ** k)
    ff = np.asarray(comp.feedforward_output.Eval(ctx))
    # One solve of I* for a (cond ~1e4) and k Euler steps: 1e-9 relative.
    assert list(act) == list(range(model.n_phi))  # actuator order is phi order on this mechanism
    np.testing.assert_allclose((ff - ff0)[:nm], expect, rtol=1e-9)
    np.testing.assert_array_equal((ff - ff0)[nm:], 0.0)
    # Off: no state, the feed-forward as without it.
    for off in (MacroCompensation(model=model, actuation=scara_actuation),  # the default: off
                MacroCompensation(model=model, actuation=scara_actuation, rotor_feedback=True)):
        assert off._z is None and off.num_discrete_state_groups() == 0
    with pytest.raises(ValueError, match="observer_ratio"):
        MacroCompensation(model=model, actuation=scara_actuation, rotor_feedback=True, observer_ratio=1.5)
    with pytest.raises(ValueError, match="observer_ratio needs rotor_feedback"):  # not silently off
        MacroCompensation(model=model, actuation=scara_actuation, observer_ratio=0.25)
