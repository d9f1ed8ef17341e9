"""Closure kinematics (paper Eqs. 2-3, 13-14, 40-41) against Drake and finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import (
    drake_closure_bias,
    drake_closure_jacobian,
    drake_context,
    drake_loop_gaps,
    sample_phi,
    solve_by_continuation,
)

from mami_drake import ClosureError

# Newton stops at max |r| <= 1e-13 m (MamiKinematics.tolerance); a closed loop must
# therefore show a residual far below 1e-12 m, which leaves a decade for round-off in
# Drake's own forward kinematics of 2 m chains (~10 eps * 2 m = 4e-15 m).
CLOSURE_TOL = 1e-12


# ------------------------------------------------------------------- loop closure
def test_closure_residual_on_random_walk(model):
    """300 random configurations, each warm-started from the previous one."""
    rng = np.random.default_rng(7)
    sol = model.solve_closure(model.phi0)
    worst = 0.0
    for phi in sample_phi(rng, 300):
        # Warm start from the previous (random, up to 0.3/0.6 rad away) configuration.
        sol = model.solve_closure(phi, sol)
        r = model.kinematics.residual(phi, sol.y)
        worst = max(worst, float(np.max(np.abs(r))), sol.residual)
    assert worst <= CLOSURE_TOL, f"closure residual {worst:.3g} m"


def test_closure_is_independent_of_warm_start(model, reachable):
    """From home or from a neighbour, Newton lands on the same assembly mode."""
    for sol in reachable:
        cold = model.solve_closure(sol.phi)
        # 1e-10: two Newton solutions that both satisfy |r| <= 1e-13 m differ by at most
        # cond(dr/dy) * 1e-13, and cond(dr/dy) is ~10 near home.
        np.testing.assert_allclose(cold.q, sol.q, rtol=0, atol=1e-10)


def test_drake_agrees_tip_on_vertex(model, reachable):
    """At the solved q, Drake's tree puts every small-link tip on its plate vertex."""
    mami, plant = model.mami, model.plant
    worst = 0.0
    for sol in reachable:
        gaps = drake_loop_gaps(mami, plant, drake_context(model, sol.q))
        worst = max(worst, float(gaps.max()))
    assert worst <= CLOSURE_TOL, f"Drake sees an open loop: {worst:.3g} m"


def test_round_trip_pose_and_configuration(model, reachable):
    """phi -> q -> u agrees with Drake's plate pose, and q -> phi -> q reproduces q."""
    kin = model.kinematics
    plant = model.plant
    yaw0 = kin.plate_home_yaw
    for sol in reachable:
        ctx = drake_context(model, sol.q)
        X_WP = plant.EvalBodyPoseInWorld(ctx, model.mami.plate)
        R = X_WP.rotation().matrix()
        yaw = math.atan2(R[1, 0], R[0, 0]) - yaw0
        u_drake = np.array([X_WP.translation()[0], X_WP.translation()[1], yaw])
        u = model.end_effector_pose(sol.phi, sol)
        # 1e-12: u and Drake's pose are the same point computed by two chains (leg 1
        # in Drake, all legs in Newton); they differ only by the closure tolerance.
        np.testing.assert_allclose(u, u_drake, rtol=0, atol=1e-12)
        assert X_WP.translation()[2] == pytest.approx(0.0, abs=1e-15)  # planar
        # Recover phi from q, re-solve from home: the same configuration.
        phi_back = kin.phi_from_positions(sol.q)
        np.testing.assert_array_equal(phi_back, sol.phi)
        np.testing.assert_allclose(kin.y_from_positions(sol.q), sol.y, rtol=0, atol=1e-12)
        again = model.solve_closure(phi_back, sol.q)  # a (10,) q as the guess
        np.testing.assert_allclose(again.q, sol.q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.end_effector_pose(phi_back), u, rtol=0, atol=1e-10)


def test_home_pose_is_centred(model):
    """Home (phi = 0): the plate is centred at the origin at its home yaw (docs/paper-errata.md §1)."""
    sol = model.solve_closure(model.phi0)
    assert sol.iterations == 0  # the SDF's zero configuration is already assembled
    np.testing.assert_allclose(sol.pose, [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sol.q, np.zeros(10), atol=1e-12)


def test_virtual_pose_uses_nominal_small_joints(model, reachable):
    for sol in reachable[:10]:
        u_hat = model.virtual_end_effector_pose(sol.phi, sol)
        phi_v = np.concatenate([sol.phi[:3], np.zeros(3)])
        np.testing.assert_allclose(u_hat, model.end_effector_pose(phi_v), rtol=0, atol=1e-11)


# ---------------------------------------------------------- finite differences
# G by central differences of u = f(phi) with step H_G: truncation error H^2/6 |f'''|
# with |f'''| <= ~10 (measured 3-5) gives <= 1.5e-9; each pose carries Newton's stopping
# error delta <= ~1e-13, contributing delta/H = 3.3e-9. Hence 1e-8.
H_G = 3e-5
TOL_G = 1e-8
# Gdot phidot by the second difference (f(+t) - 2 f(0) + f(-t)) / t^2 along a unit
# phidot: truncation t^2/12 |f''''| with |f''''| <= ~70 (measured) is 1.5e-6 at
# t = 5e-4, Newton's error adds 4 delta / t^2 = 1.6e-6; the optimum step for these two
# is ~5e-4. Hence 1e-5 (for a unit phidot; the term scales with |phidot|^2).
H_H = 5e-4
TOL_H = 1e-5


def _fd_jacobian(f, x, h):
    return np.column_stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(len(x))])


def _second_difference(f, h):
    return (f(h) - 2.0 * f(0.0) + f(-h)) / h**2


@pytest.mark.parametrize("index", range(8))
def test_task_jacobians_match_finite_differences(model, reachable, index):
    sol = reachable[index]
    G_l, G_s = model.task_jacobians(sol.phi, sol)
    G_fd = _fd_jacobian(lambda p: model.end_effector_pose(p, sol), sol.phi, H_G)
    np.testing.assert_allclose(G_l, G_fd[:, :3], rtol=0, atol=TOL_G)
    np.testing.assert_allclose(G_s, G_fd[:, 3:], rtol=0, atol=TOL_G)
    # docs/paper-errata.md §1: G_s is square, invertible and ~1/17 of G_l (the micro resolution).
    assert np.linalg.cond(G_s) < 3.0  # ~1.5 measured (docs/paper-errata.md §1: ~1.4 at home)
    ratio = np.linalg.norm(G_s, 2) / np.linalg.norm(G_l, 2)
    assert 1 / 40 < ratio < 1 / 8, f"|G_s|/|G_l| = {ratio:.3g}"


@pytest.mark.parametrize("index", range(8))
def test_velocity_product_matches_second_difference(model, reachable, index):
    sol = reachable[index]
    rng = np.random.default_rng(100 + index)
    phidot = rng.normal(size=6)
    phidot /= np.linalg.norm(phidot)
    Hpd = model.velocity_product(sol.phi, phidot, sol)
    fd = _second_difference(lambda t: model.end_effector_pose(sol.phi + t * phidot, sol), H_H)
    np.testing.assert_allclose(Hpd, fd, rtol=0, atol=TOL_H)
    # The term is not trivially small, so the comparison means something.
    assert np.linalg.norm(Hpd) > 100 * TOL_H


@pytest.mark.parametrize("index", range(8))
def test_virtual_jacobian_and_velocity_product(model, reachable, index):
    sol = reachable[index]
    rng = np.random.default_rng(200 + index)
    G_hat = model.virtual_task_jacobian(sol.phi, sol)

    def f_hat(phi_l):
        return model.virtual_end_effector_pose(np.concatenate([phi_l, sol.phi[3:]]), sol)

    np.testing.assert_allclose(G_hat, _fd_jacobian(f_hat, sol.phi[:3], H_G), rtol=0, atol=TOL_G)
    # The virtual pose ignores phi_s: changing them does not move u_hat.
    np.testing.assert_allclose(
        model.virtual_end_effector_pose(sol.phi + np.r_[0, 0, 0, 0.1, -0.1, 0.1], sol),
        model.virtual_end_effector_pose(sol.phi, sol),
        rtol=0,
        atol=1e-12,
    )
    phidot = rng.normal(size=6)
    phidot /= np.linalg.norm(phidot[:3])  # unit large-joint rate; small rates must be ignored
    Hpd = model.virtual_velocity_product(sol.phi, phidot, sol)
    fd = _second_difference(lambda t: f_hat(sol.phi[:3] + t * phidot[:3]), H_H)
    np.testing.assert_allclose(Hpd, fd, rtol=0, atol=TOL_H)
    assert np.linalg.norm(Hpd) > 100 * TOL_H


# ----------------------------------------------------- generalized velocity map
# J_c S and J_c s + Jdot_c v are sums of O(1) products (link lengths 1 m, rates O(1)):
# exact zero up to the Newton residual and round-off, ~1e-14. 1e-11 leaves margin for
# the conditioning of the 6x6 closure solve (cond ~10-100 near home).
TOL_NULL = 1e-11


@pytest.mark.parametrize("index", range(10))
def test_S_spans_null_space_of_drake_closure_jacobian(model, reachable, index):
    sol = reachable[index]
    mami, plant = model.mami, model.plant
    tk = model.kinematics.task_kinematics(sol.phi, np.zeros(6), sol)
    S, _ = model.kinematics.generalized_velocity_map(tk)
    ctx = drake_context(model, sol.q)
    J_c = drake_closure_jacobian(mami, plant, ctx)  # legs 2 and 3, x-y rows: 4 x 10
    assert J_c.shape == (4, 10)
    assert np.max(np.abs(J_c @ S)) < TOL_NULL
    # Leg 1 is closed by the tree (the vertex joint): its tip and vertex coincide and
    # move together for every v, so its rows of the closure Jacobian vanish identically.
    assert drake_loop_gaps(mami, plant, ctx)[0] < CLOSURE_TOL
    assert np.max(np.abs(drake_closure_jacobian(mami, plant, ctx, legs=(0,)))) < 1e-14
    # S has full rank 6 = mobility, and its actuated rows are the identity.
    assert np.linalg.matrix_rank(S) == 6
    np.testing.assert_array_equal(S[mami.phi_velocity_indices()], np.eye(6))
    # 10 - rank(J_c) = 6: J_c has full row rank, so S spans the whole null space.
    assert np.linalg.matrix_rank(J_c) == 4


@pytest.mark.parametrize("index", range(10))
def test_s_matches_drake_bias_acceleration(model, reachable, index):
    sol = reachable[index]
    mami, plant = model.mami, model.plant
    rng = np.random.default_rng(300 + index)
    phidot = rng.normal(size=6)
    tk = model.kinematics.task_kinematics(sol.phi, phidot, sol)
    S, s = model.kinematics.generalized_velocity_map(tk)
    v = S @ phidot
    ctx = drake_context(model, sol.q, v)
    J_c = drake_closure_jacobian(mami, plant, ctx)
    bias = drake_closure_bias(mami, plant, ctx)
    # d/dt (J_c v) = J_c vdot + Jdot_c v = 0 with vdot = S phiddot + s and J_c S = 0.
    assert np.max(np.abs(bias)) > 1e-2  # a real centripetal term, not zero vs zero
    scale = max(1.0, float(np.linalg.norm(phidot)) ** 2)
    assert np.max(np.abs(J_c @ s + bias)) < TOL_NULL * scale


# ------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "phi_l",
    [
        (1.2, 0.0, 0.0),  # leg 1 swung far: cannot reach the plate
        (0.0, -1.5, 0.0),
        (0.0, 0.0, 2.5),
    ],
)
def test_unreachable_configuration_raises_closure_error(model, phi_l):
    phi = np.concatenate([phi_l, np.zeros(3)])
    with pytest.raises(ClosureError) as info:
        model.solve_closure(phi)
    err = info.value
    assert 1 <= err.leg <= 3
    assert err.residual > 1e-6  # a real gap, not a tolerance hair
    msg = str(err)
    assert f"leg {err.leg}" in msg
    assert "residual" in msg
    np.testing.assert_array_equal(err.phi, phi)


@pytest.mark.parametrize(
    "call",
    [
        lambda m: m.solve_closure(np.zeros(5)),
        lambda m: m.end_effector_pose(np.zeros((2, 3))),
        lambda m: m.task_jacobians(np.zeros(7)),
    ],
)
def test_wrong_shape_raises_value_error_naming_phi(model, call):
    with pytest.raises(ValueError, match="phi"):
        call(model)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_phi_raises_value_error(model, bad):
    phi = np.zeros(6)
    phi[2] = bad
    with pytest.raises(ValueError, match="phi must be finite"):
        model.solve_closure(phi)


def test_bad_phidot_and_guess(model):
    with pytest.raises(ValueError, match="phidot"):
        model.velocity_product(np.zeros(6), np.zeros(4))
    with pytest.raises(ValueError, match="phidot must be finite"):
        model.velocity_product(np.zeros(6), np.full(6, np.nan))
    with pytest.raises(ValueError, match="guess"):
        model.solve_closure(np.zeros(6), np.zeros(3))


def test_continuation_reaches_edge_of_sampling_box(model):
    """The corners of the sampling box are reachable (the box is inside the workspace)."""
    for sign in (+1, -1):
        phi = sign * np.array([0.15, -0.15, 0.15, 0.3, -0.3, 0.3])
        sol = solve_by_continuation(model, phi)
        assert sol.residual <= CLOSURE_TOL


@pytest.mark.parametrize("u", [(0.45, 0.55, 0.0), (0.5, 0.5, 0.0), (-0.65, 0.2, 0.0), (0.1, -0.3, 0.08)])
def test_inverse_closure_is_exact_where_newton_from_home_fails(model, u):
    """The closed-form inverse (plate pose -> phi and elbows) assembles any reachable pose.

    Newton's method from the home pose fails at the first three poses (the elbows are far
    from home); the closed form needs no Newton step at all (0 iterations): the residual is
    rounding of ~1 m lengths.
    """
    from mami_drake.mechanisms.parallel.inverse import inverse_closure

    sol = inverse_closure(model.kinematics, u)
    assert sol.iterations == 0
    assert sol.residual <= 1e-12
    np.testing.assert_allclose(sol.pose, u, atol=1e-12)
    if u != (0.1, -0.3, 0.08):
        with pytest.raises(ClosureError):
            model.kinematics.solve_closure(sol.phi, np.array([0.0, 0.0, 0.0, *u]))
