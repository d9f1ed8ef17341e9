"""Drake's discrete SAP plant of the SDF model against the exact reduced dynamics.

docs/paper-errata.md §4: SAP enforces the ball constraints with a small compliance, so the loops
open by an amount shrinking as time_step^2, and its trajectories converge to the exact
constrained motion to first order in time_step. Both claims are measured here.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import constant_torque, drake_loop_gaps, simulate_reduced, simulate_sap
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Sine

from mami_drake import AddMamiPlant, ModelParameters


def test_default_configuration_is_assembled_home():
    builder = DiagramBuilder()
    mami = AddMamiPlant(builder, ModelParameters(time_step=1e-3))
    plant = mami.plant
    ctx = plant.CreateDefaultContext()
    np.testing.assert_array_equal(plant.GetPositions(ctx), np.zeros(10))
    np.testing.assert_array_equal(plant.GetVelocities(ctx), np.zeros(10))
    # The SDF's link poses are the solved home pose written with 15 significant
    # digits, so the loops close to ~1e-15 m; 1e-12 is the library's closure standard.
    gaps = drake_loop_gaps(mami, plant, ctx)
    assert gaps.max() < 1e-12, f"loop gaps at home {gaps}"
    for joint in mami.small_joints:
        assert joint.get_angle(ctx) == 0.0  # nominal phi_s0
    assert plant.time_step() == 1e-3


def test_small_joint_limit_is_enforced(model):
    """5 N m on small joint 1 alone: without the limit it would pass 0.5 rad in ~0.07 s."""
    T = 0.5
    torque = np.array([0, 0, 0, 5.0, 0, 0])
    # Unconstrained, the initial acceleration alone would carry it far past the limit.
    a0 = model.forward_dynamics(model.phi0, np.zeros(6), torque)[3]
    assert 0.5 * a0 * T**2 > 10.0
    peak = [0.0]

    def monitor(mami, ctx):
        peak[0] = max(peak[0], mami.small_joints[0].get_angle(ctx))

    mami, ctx = simulate_sap(constant_torque(torque), T, 1e-3, monitor)
    final = mami.small_joints[0].get_angle(ctx)
    # SAP's limit constraint is compliant like its ball constraints: the overshoot is
    # O(torque * h^2 / inertia) ~ 1e-10 rad here; 1e-3 rad is the brief's tolerance.
    assert peak[0] <= 0.5 + 1e-3, f"small joint 1 reached {peak[0]:.6f} rad"
    assert abs(final - 0.5) < 1e-3, f"small joint 1 rests at {final:.6f} rad, not at its 0.5 rad stop"
    # The other small joints, dragged by the coupling, stay inside their range too.
    for joint in mami.small_joints[1:]:
        assert abs(joint.get_angle(ctx)) <= 0.5 + 1e-3


# ------------------------------------------------- convergence to the exact motion
T_CONV = 0.5
A_LARGE = np.array([1.0, -0.5, 0.7])  # initial large-joint accelerations [rad/s^2]


@pytest.fixture(scope="module")
def convergence_torque(model):
    """Constant torques giving the large joints A_LARGE and the small joints zero
    acceleration at the start (T = I*(0) [A_LARGE; 0]): 28-43 N m on the large joints,
    0.5-1.2 N m on the small ones. Without the small-joint feed-forward the coupling to
    the 1000 times heavier large joints drives the small joints into their stops within
    0.3 s (and the reduced plant has no stops), so the comparison would measure the
    limit contact, not the constraint compliance. With it, |phi_s| <= 0.24 rad up to T.
    """
    I, _ = model.reduced_dynamics(model.phi0, np.zeros(6))
    return I @ np.concatenate([A_LARGE, np.zeros(3)])


@pytest.fixture(scope="module")
def exact_phi(model, convergence_torque):
    # Accuracy 1e-8: measured difference to a 1e-10 run is 9e-10 rad, six hundred
    # times below the smallest SAP error measured below (6.7e-4 rad at h = 5e-4).
    plant, ctx, sim = simulate_reduced(model, constant_torque(convergence_torque), T_CONV, 1e-8)
    return plant.get_output_port(1).Eval(ctx)[:6]


def test_sap_converges_to_exact_motion_first_order(model, convergence_torque, exact_phi):
    steps = [4e-3, 2e-3, 1e-3, 5e-4]
    errors = []
    for h in steps:
        peak_small = [0.0]

        def monitor(mami, ctx, peak_small=peak_small):
            q = mami.plant.GetPositions(ctx)
            peak_small[0] = max(peak_small[0], float(np.max(np.abs(q[mami.phi_position_indices()[3:]]))))

        mami, ctx = simulate_sap(constant_torque(convergence_torque), T_CONV, h, monitor)
        phi_sap = mami.plant.GetPositions(ctx)[mami.phi_position_indices()]
        errors.append(float(np.max(np.abs(phi_sap - exact_phi))))
        # Inside the micro range: the stops never act, both plants model the same thing.
        assert peak_small[0] < 0.4, f"h = {h}: a small joint reached {peak_small[0]:.3f} rad"
    orders = [np.log2(errors[i] / errors[i + 1]) for i in range(len(errors) - 1)]
    table = "\n".join(
        f"  h = {h:.1e}  max|phi_SAP - phi_exact| = {e:.3e} rad" + (f"  order {o:.3f}" if o else "")
        for h, e, o in zip(steps, errors, [None] + orders, strict=True)
    )
    # Measured: 5.26e-3, 2.67e-3, 1.34e-3, 6.73e-4 rad: orders 0.98, 0.99, 0.995.
    for o in orders:
        assert 0.7 < o < 1.5, f"SAP is not first order in h:\n{table}"
    # The motion is large compared with the errors: the comparison is not vacuous.
    assert np.max(np.abs(exact_phi[:3])) > 0.1
    assert errors[-1] < 2e-3, table


# ---------------------------------------------------- closure error under paper load
def _paper_sine(builder, actuator_phi):
    """100 N m, 1 Hz sines on the large joints (phases 0, 2, 4 rad), no small torque."""
    amp = np.array([100.0, 100.0, 100.0, 0, 0, 0])[actuator_phi]
    phase = np.array([0.0, 2.0, 4.0, 0, 0, 0])[actuator_phi]
    src = builder.AddSystem(Sine(amp, np.full(6, 2 * np.pi), phase))
    return src.get_output_port(0)


def _max_closure_error(h: float, T: float = 1.0) -> float:
    worst = [0.0]

    def monitor(mami, ctx):
        worst[0] = max(worst[0], float(drake_loop_gaps(mami, mami.plant, ctx).max()))

    simulate_sap(_paper_sine, T, h, monitor)
    return worst[0]


@pytest.fixture(scope="module")
def closure_errors():
    return {h: _max_closure_error(h) for h in (2e-3, 1e-3, 5e-4)}


def test_sap_closure_error_at_paper_scale(closure_errors):
    # Measured max over 1 s: 9.6e-6 m at h = 1e-3 (3.6e-5 at 2e-3, 2.5e-6 at 5e-4). The
    # small joints reach their stops in this run, which is part of what a controller
    # will see. Bound: 1.5e-5 m (the measurement with 50 % margin; notes 4 quote ~1e-6 m
    # for gentler loads, and the error grows with the constraint force).
    err = closure_errors[1e-3]
    assert err < 1.5e-5, f"max closure error {err:.3e} m at h = 1e-3"
    assert err > 1e-8  # SAP is compliant: the measurement is not of an exact solver


def test_sap_closure_error_shrinks_as_h_squared(closure_errors):
    hs = sorted(closure_errors, reverse=True)
    orders = [np.log2(closure_errors[a] / closure_errors[b]) for a, b in zip(hs, hs[1:], strict=False)]
    table = ", ".join(f"h={h:.0e}: {closure_errors[h]:.3e} m" for h in hs)
    # Measured orders 1.91 and 1.95.
    for o in orders:
        assert 1.7 < o < 2.3, f"closure error is not O(h^2): {table}; orders {orders}"


@pytest.mark.parametrize("time_step", [1e-3, 1e-4])
def test_sap_reports_the_mean_rate_of_the_step_before_the_sample(time_step):
    """SAP's step q_(k+1) = q_k + h v_(k+1): the logged rate is (phi_k - phi_(k-1)) / h, half a
    step older than the angles (docs/comparison.md: why SAP at 1 ms adds 0.19-0.27 mm). The exact plant's
    rate is the one at the sample, and differs from that difference by the acceleration's h/2."""
    from mami_drake.simulation import Scenario, simulate

    log = simulate(Scenario(plant={"kind": "sap", "time_step": time_step}, control={"law": "stabilizing"},
                            payload={"error": 0.0}, motion={"duration": 0.3})).log
    phi, phidot, t = log["phi"], log["phidot"], log["t"]
    mean_rate = (phi[1:] - phi[:-1]) / (t[1] - t[0])
    if time_step == 1e-3:
        # Logged at every plant step: equal to rounding (q's magnitude 0.1 rad over h = 1e-3).
        np.testing.assert_allclose(phidot[1:], mean_rate, rtol=0, atol=1e-12)
    else:
        # Logged every 10th step: the rate is the last 0.1 ms step's, not the 1 ms mean.
        assert np.max(np.abs(phidot[1:] - mean_rate)) > 1e-4
    exact = simulate(Scenario(plant={"kind": "exact"}, control={"law": "stabilizing"}, payload={"error": 0.0},
                              motion={"duration": 0.3})).log
    exact_mean = (exact["phi"][1:] - exact["phi"][:-1]) / 1e-3
    assert np.max(np.abs(exact["phidot"][1:] - exact_mean)) > 1e-4
