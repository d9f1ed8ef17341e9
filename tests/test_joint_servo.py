"""The macro drives' motor-side position loop (control/joint_servo.py, ``endpoint.servo``)."""

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from mami_drake.control.joint_servo import JointServo, JointServoSettings
from mami_drake.endpoint_metrics import SETTLE_TIME
from mami_drake.studies.microstage import macro_micro_scenario
from mami_drake.studies.robustness import TARGET, variant_scenario

MACRO = ["scara_joint_1", "scara_joint_2", "scara_joint_3"]


@pytest.fixture(scope="module")
def industrial():
    s = macro_micro_scenario("industrial")
    from mami_drake.control.endpoint_stage import stage_from_scenario

    model = s.models()[0]
    return s, model, stage_from_scenario(s, model).compensation


def _servo(model, actuation, joints, **kw):
    return JointServo(model=model, actuation=actuation, settings=JointServoSettings(joints=tuple(joints), **kw))


def test_the_shipped_industrial_pair_runs_a_loop_on_each_macro_joint(industrial):
    s, _, _ = industrial
    assert s.endpoint.servo.joints == MACRO
    assert s.endpoint.servo.ratio == 0.25


def test_each_loop_is_a_quarter_of_its_joints_own_mode(industrial):
    """omega_j = ratio sqrt(K1 (1/B + 1/I*_jj)): the two-mass mode of rotor and link on the gear's
    softest slope; kp = J omega^2 and kd = 2 zeta J omega with J = I*_jj + B, on the named joints only."""
    _, model, act = industrial
    servo = _servo(model, act, MACRO[1:], ratio=0.25, damping=0.7)
    home = np.diag(model.step(np.asarray(model.phi0, float), np.zeros(model.n_phi)).inertia)
    for p in range(model.n_phi):
        if p in (1, 2):
            B = act.joints[p].motor.reflected_inertia
            w = 0.25 * math.sqrt(act.joints[p].compliance.stiffness[0] * (1 / B + 1 / home[p]))
            assert servo.omega[p] == pytest.approx(w, rel=1e-12)
            assert servo.kp[p] == pytest.approx((home[p] + B) * w * w, rel=1e-12)
            assert servo.kd[p] == pytest.approx(2 * 0.7 * (home[p] + B) * w, rel=1e-12)
        else:
            assert servo.kp[p] == 0 and servo.kd[p] == 0
    # The quill's loop is the fastest (the light joint on a stiff gear): 18.3 Hz, the shoulder's 4.8 Hz.
    full = _servo(model, act, MACRO)
    assert full.omega[2] / (2 * math.pi) == pytest.approx(18.3, abs=0.1)
    assert full.omega[0] / (2 * math.pi) == pytest.approx(4.8, abs=0.1)


def _reading(model, phi, phidot, hint=None):
    """The model's state (q, v) at the actuated angles and rates (the passive ones closed)."""
    from mami_drake.plants.actuated import state_indices

    sol = model.solve_closure(phi, hint)
    iq, iv = state_indices(model)
    x = np.zeros(model.num_positions + model.num_velocities)
    x[: model.num_positions] = sol.q
    x[iq] = phi
    x[model.num_positions + iv] = phidot
    return x


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_loop_is_the_plans_joint_error_to_second_order(industrial, seed):
    """The loop's torque is kp (phi_d - phi) + kd (phidot_d - phidot) with phi_d the mechanism's
    inverse of u_d (virtual end effector, micro joints at nominal). It takes that error as one
    Newton step, G_hat_l^-1 (u_d - u_hat): against the inverse itself the difference is second
    order, |e|^2 times the closure's curvature over its Jacobian (~1 / link length, 0.3-0.5 m):
    for |e| ~ 1e-3 rad, ~1e-6 rad, i.e. kp x 1e-6 ~ 1e-3 N m; and it vanishes on the plan."""
    _, model, act = industrial
    servo = _servo(model, act, MACRO)
    rng = np.random.default_rng(seed)
    phi0 = np.asarray(model.phi0, float)
    phi = phi0 + np.concatenate([rng.uniform(-0.2, 0.2, 3), np.zeros(model.n_micro)])
    phidot = np.concatenate([rng.uniform(-0.5, 0.5, 3), np.zeros(model.n_micro)])
    planned = model.solve_closure(phi)  # the plan: the virtual end effector where these angles put it
    u_d = model.step(phi, phidot, planned).virtual.u
    u_dot = model.step(phi, phidot, planned).virtual.u_dot
    desired = np.concatenate([u_d, u_dot, np.zeros(3)])
    x = _reading(model, phi, phidot, planned)
    # On the plan: the closure's 1e-12 convergence times kp (~1e3 N m/rad) and kd.
    np.testing.assert_allclose(servo.servo_torque(x, desired), 0.0, atol=1e-8)
    off = phi + np.concatenate([rng.uniform(-1e-3, 1e-3, 3), np.zeros(model.n_micro)])
    offdot = phidot + np.concatenate([rng.uniform(-1e-2, 1e-2, 3), np.zeros(model.n_micro)])
    x = _reading(model, off, offdot, planned)
    e, edot = servo.planned_error(x, desired)
    expected = np.zeros(model.n_phi)
    expected[:3] = servo.kp[:3] * e + servo.kd[:3] * edot
    tau = servo.servo_torque(x, desired)
    order = list(model.actuator_phi_indices)
    np.testing.assert_allclose(tau, expected[order], atol=5e-3 * np.max(np.abs(expected)) + 1e-9)
    assert np.max(np.abs(expected)) > 0.1  # the error is felt (kp 1e-3 ~ 1 N m)


@pytest.mark.parametrize("settings, message", [
    (dict(joints=("nope",)), "no actuator named 'nope'"),
    (dict(joints=("stage_x",)), "is a micro joint"),
    (dict(joints=("scara_joint_1", "scara_joint_1")), "names a joint twice"),
    (dict(joints=("scara_joint_1",), ratio=1.5), "endpoint.servo.ratio must be"),
    (dict(joints=("scara_joint_1",), damping=0.0), "endpoint.servo.damping must be"),
])
def test_a_bad_servo_is_refused_naming_the_field(industrial, settings, message):
    _, model, act = industrial
    with pytest.raises(ValueError, match=message):
        JointServo(model=model, actuation=act, settings=JointServoSettings(**settings))


def test_a_servo_without_the_compensation_is_refused_by_the_scenario():
    s = macro_micro_scenario("industrial")
    with pytest.raises(ValueError, match="endpoint.servo.joints needs endpoint.compensation"):
        s.replace(endpoint={"compensation": {"enabled": False}})


def _peak_after_settle(s):
    from mami_drake.run import simulate

    r = simulate(s)
    e = np.linalg.norm(r.endpoint["e_true"][:, :2], axis=1)
    t = r.endpoint["t_pose"]
    return float(e[t >= SETTLE_TIME - 1e-12].max()), r


def test_the_loops_hold_the_industrial_pair_with_its_friction_doubled(tmp_path):
    """Every friction torque doubled (the robustness study's friction_x2), 0.4 s at +20 %: without
    the drives' loops the elbow and the quill stick behind the plan (the law's task-space stiffness
    is too weak on them) and the stage runs to its stroke, the plate off by a millimetre; with
    them (b) holds its 2 um target. Measured: 1.8 mm against 1.3 um."""
    base = macro_micro_scenario("industrial").replace(motion={"duration": 0.4})
    on = variant_scenario(base, "friction_x2", tmp_path)
    ep = copy.deepcopy(base.endpoint)
    ep.servo.joints = []
    off = variant_scenario(base.replace(endpoint=ep), "friction_x2", Path(tmp_path))
    peak_on, r = _peak_after_settle(on)
    peak_off, _ = _peak_after_settle(off)
    assert peak_on <= TARGET
    assert peak_off > 100 * TARGET
