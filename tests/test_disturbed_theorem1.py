"""Theorem 1 as a bounded-disturbance bound (verification/disturbed_theorem1.py, docs/micro_stage.md §4).

A synthetic linear error system with a known disturbance (the bound holds with the true c and
a smaller c is caught), the disturbance w computed on the idealized rigid plant (where the law's
model with the true payload is the plant: w is what the loops and the hold add, nothing else),
and a short run on the compliant macro (the bound holds; with c too small it does not).
"""

import math

import numpy as np
import pytest

from mami_drake.analysis import lyapunov_constants
from mami_drake.control.gains import FeedbackGains
from mami_drake.simulation import Scenario
from mami_drake.studies.microstage import MicrostageCase, run_case, study_cases, theorem1_disturbed_check
from mami_drake.verification.disturbed_theorem1 import (
    PARTS,
    check_disturbed_theorem1,
    disturbance_gain,
    disturbed_v_bound,
    law_disturbance,
)

DURATION = 0.3
TORQUE_PARTS = [p for p in PARTS if p != "position"]


# ------------------------------------------------------------------ a linear system with a known disturbance
def _linear_run(gains: FeedbackGains, D: np.ndarray, *, duration: float = 8.0, dt: float = 1e-3):
    """x_dot = A_hat x + D from x = 0 (classical RK4: for a constant D its error is
    (|lambda| dt)^5 / 120 ~ 1e-12 of the state per step at lambda = 10 1/s, far below the margins)."""
    A = gains.A_hat
    x = np.zeros(A.shape[0])
    t = np.arange(0.0, duration + 0.5 * dt, dt)
    xs = [x]

    def f(v):
        return A @ v + D

    for _ in t[1:]:
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt * (k1 + 2 * k2 + 2 * k3 + k4) / 6
        xs.append(x)
    xs = np.array(xs)
    n = A.shape[0] // 2
    dist = {"t": t, "D": np.tile(D, (t.size, 1)), "Iinv_w": np.zeros((t.size, n))}
    return t, xs[:, :n], xs[:, n:], dist


def _worst_constant_disturbance(gains: FeedbackGains) -> tuple[np.ndarray, float]:
    """The constant D whose steady state V* = x*^T P x* / 2 (x* = -A_hat^-1 D) is the largest
    fraction of c^2 / delta_m^2 (the generalized eigenvector), and that fraction."""
    c = lyapunov_constants(gains)
    P = np.asarray(c.P)
    Ai = np.linalg.inv(gains.A_hat)
    L = np.linalg.cholesky(P)
    Li = np.linalg.inv(L)
    lam, vec = np.linalg.eigh(Li @ (Ai.T @ P @ Ai) @ Li.T)
    D = Li.T @ vec[:, -1]
    # V* / (c^2 / delta_m^2) = (lam / 2) / (2 / delta_m^2) with D^T P D = 1.
    return D, float(lam[-1]) * c.delta_m**2 / 4.0


def test_the_bound_holds_on_a_linear_system_with_its_true_c_and_a_smaller_c_is_caught():
    gains = FeedbackGains(q_scale=1.0)
    D, fraction = _worst_constant_disturbance(gains)
    # Large enough that the robust term's 1/(2 delta_m) = 0.25 is negligible beside c^2 / delta_m^2.
    D = D * 300.0
    t, eps, eps_dot, dist = _linear_run(gains, D)
    good = check_disturbed_theorem1(t=t, eps=eps, eps_dot=eps_dot, gains=gains, disturbance=dist)
    assert good["holds"]
    # The steady state uses `fraction` (0.17 on the paper's gains) of the disturbance's part of V_inf:
    # after 8 s (16 time constants of the error's slowest mode) V is within 1e-3 of it.
    dm = good["delta_m"]
    assert good["V_max"] == pytest.approx(fraction * good["c"] ** 2 / dm**2, rel=1e-3)
    assert 0.1 < fraction < 1.0
    # c too small by more than sqrt(fraction): V_inf drops below the steady state, which is caught.
    scale = 0.9 * math.sqrt(fraction)
    bad = check_disturbed_theorem1(t=t, eps=eps, eps_dot=eps_dot, gains=gains, disturbance=dist, c_scale=scale)
    assert not bad["holds"]
    assert bad["worst_ratio"] > 1.0


def test_c_is_the_largest_p_weighted_disturbance_and_the_bound_starts_at_v0():
    gains = FeedbackGains()
    P = np.asarray(lyapunov_constants(gains).P)
    rng = np.random.default_rng(7)
    D = rng.normal(size=(50, 12))
    c, k = disturbance_gain(D, P)
    norms = np.sqrt(np.einsum("ki,ij,kj->k", D, P, D))
    assert c == pytest.approx(math.sqrt(2.0) * norms.max(), rel=1e-12)
    assert k == int(np.argmax(norms))
    bound, v_inf = disturbed_v_bound([0.0, 1e9], 3.0, 0.0, 2.0, c)
    assert bound[0] == pytest.approx(3.0, rel=1e-12)
    assert v_inf == pytest.approx(1.0 / 4.0 + c**2 / 4.0, rel=1e-12)
    assert bound[1] == pytest.approx(v_inf, rel=1e-12)


@pytest.mark.parametrize(("call", "match"), [
    (lambda: disturbance_gain(np.full((2, 12), np.nan), np.eye(12)), "NaN"),
    (lambda: disturbance_gain(np.zeros((2, 3)), np.eye(12)), r"\(K, 12\)"),
    (lambda: disturbed_v_bound([0.0], 1.0, 0.0, 0.0, 1.0), "delta_m"),
    (lambda: disturbed_v_bound([0.0], 1.0, 0.0, 1.0, -1.0), "c and the robust level"),
    (lambda: check_disturbed_theorem1(t=[0.0, 1.0], eps=np.zeros((2, 6)), eps_dot=np.zeros((2, 6)),
                                      gains=FeedbackGains(), disturbance={"t": [0.0], "D": np.zeros((1, 12)),
                                                                          "Iinv_w": np.zeros((1, 6))},
                                      c_scale=-1.0), "c_scale"),
])
def test_bad_input_is_refused_with_its_name(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_law_disturbance_refuses_rows_that_do_not_match():
    model = Scenario().models()[1]
    nx = model.num_positions + model.num_velocities
    t = np.arange(4) * 1e-4
    args = dict(model=model, t=t, reading=np.zeros((4, nx)), law_t=[0.0, 1e-3], law_torque=np.zeros((2, 6)))
    with pytest.raises(ValueError, match="received must be"):
        law_disturbance(**args, received=np.zeros((3, 6)))
    with pytest.raises(ValueError, match="feedforward has NaN"):
        law_disturbance(**args, feedforward=np.full((4, 6), np.nan))
    with pytest.raises(ValueError, match="strictly increasing"):
        law_disturbance(**{**args, "t": t[::-1]})


# ------------------------------------------------------------------ the idealized rigid plant
@pytest.fixture(scope="module")
def rigid_run():
    base = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, payload={"error": 0.2},
                    motion={"duration": 0.25}, endpoint={"sensor": {"enabled": True}, "loop": {"enabled": True}})
    return run_case(MicrostageCase("macro_micro", base))


def test_on_the_rigid_plant_w_is_what_the_loop_and_the_hold_add(rigid_run):
    """The law's model at the true payload IS the rigid plant, so of w only the torques added to
    the law's (the micro loop, the loop's latching of the law's torque, the hold) remain; the rest
    is the plant's own equation on the logs, zero up to the integrator and the midpoint rule."""
    log = rigid_run.log
    parts = dict(zip(TORQUE_PARTS, np.moveaxis(log["thm_part_torque"], 1, 0), strict=True))
    w = log["thm_w"]
    scale = float(np.abs(log["law_torque"]).max())
    # The rigid plant has no rotor, friction or feed-forward: those parts are exactly 0.
    for name in ("rotor", "friction", "centering_loop"):
        assert np.all(parts[name] == 0.0), name
    # The residual of I* phiddot + N = T_received on the 10 kHz rows. The torque is constant over
    # each row's interval, so the difference quotient of the rate is the exact mean acceleration
    # and the only errors are the integrator's (the exact plant's error control, relative 1e-8
    # here) and the midpoint rule's, (omega h)^2 / 24 of the variation of I*, N over 0.1 ms at the
    # motion's few-Hz frequencies (< 1e-8): measured 3e-9 of the peak torque. 1e-6 leaves room for
    # the error control's local excursions, and is 1e-4 of the smallest part that must appear
    # (the micro loop's ~2.4 N m).
    assert np.abs(parts["deflection_and_rest"]).max() <= 1e-6 * scale
    assert np.abs(parts["endpoint_loop"]).max() > 1.0
    # w is the loop's torque + the latch + the hold, to the same accuracy.
    added = parts["endpoint_loop"] + parts["latch_and_clip"] + parts["hold"]
    assert np.abs(w - added).max() <= 1e-6 * scale


def test_on_the_rigid_plant_the_readings_angle_is_the_integral_of_its_rate(rigid_run):
    """The rigid plant's state is consistent: the position row d = G~ (d phi/dt - phidot) is the
    trapezoid rule's error over 0.1 ms, h^2 / 12 |phi'''| |G~| (~1e-9 m/s), far below the
    compliant reading's (the deflection estimate moves its angle: ~1e-2 m/s)."""
    D = rigid_run.log["thm_D"]
    d = np.linalg.norm(D[:, :6], axis=1)
    v = np.linalg.norm(rigid_run.log["thm_D"][:, 6:], axis=1)
    assert d.max() < 1e-6
    assert v.max() > 1.0


# ------------------------------------------------------------------ the compliant macro
@pytest.fixture(scope="module")
def compliant_run():
    cases = {c.name: c for c in study_cases(duration=DURATION, payload_errors=(0.2,), paper_laws=False)}
    return run_case(cases["macro_micro+20%"])


def test_on_the_compliant_macro_the_disturbed_bound_holds_and_a_smaller_c_is_caught(compliant_run):
    r = compliant_run
    chk = r.metrics["theorem1_disturbed"]
    assert chk["holds"]
    assert chk["worst_ratio"] <= 1.0
    assert chk["samples"] == round(DURATION / 1e-4)  # one row per 10 kHz interval
    # The undisturbed Theorem 1 (c = 0: V_inf = 1/(2 delta_m)) does not hold on this plant.
    s = r.case.scenario
    assert not theorem1_disturbed_check(r.log, s, c_scale=0.0)["holds"]
    assert not r.metrics["theorem1"]["v_bound_holds"]
    # c so small that V_inf is half the run's V_max: the bound never exceeds max(V0, V_inf) and
    # V0 < V_max / 2 here, so the logged V must exceed it.
    assert chk["V0"] < 0.5 * chk["V_max"]
    v_r = chk["V_inf_robust_part"]
    scale = math.sqrt(max(0.5 * chk["V_max"] - v_r, 0.0) / (chk["V_inf"] - v_r))
    bad = theorem1_disturbed_check(r.log, s, c_scale=scale)
    assert not bad["holds"]
    assert bad["worst_ratio"] > 1.0


def test_on_the_compliant_macro_the_omitted_terms_are_there(compliant_run):
    """The rotor (B = 6.1 kg m^2 per macro joint, partly fed forward), the deflection, the micro
    loop's torque and the reading's angle moving with the deflection estimate all appear; the
    friction mismatch is zero on the macro joints up to the feed-forward's 0.1 ms hold, since the
    compensation's friction model is the plant's."""
    log = compliant_run.log
    parts = dict(zip(TORQUE_PARTS, np.moveaxis(log["thm_part_torque"], 1, 0), strict=True))
    for name in ("rotor", "deflection_and_rest", "endpoint_loop", "centering_loop"):
        assert np.abs(parts[name]).max() > 1.0, name
    nm = int(log["n_macro"])
    assert np.all(parts["rotor"][:, nm:] == 0.0)  # the micro joints have no rotor
    # The friction part is F(rate at the interval's middle) - F(rate at its start): at most the
    # viscous 10.5 N m s/rad times the rate's change over 0.05 ms, or the Coulomb level's swing
    # when the rate crosses zero (regularized over 1e-3 rad/s); far below the rotor part.
    assert np.abs(parts["friction"]).max() < 0.1 * np.abs(parts["rotor"]).max()
    d = np.linalg.norm(log["thm_D"][:, :6], axis=1)
    assert d.max() > 1e-3
    gains = compliant_run.metrics["theorem1_disturbed"]["c_parts"]
    assert set(gains) == set(PARTS)
    # c is at most the sum of its parts' (the triangle inequality; a part may exceed c where
    # parts cancel).
    c = compliant_run.metrics["theorem1_disturbed"]["c"]
    assert c <= sum(gains.values()) * (1 + 1e-12)
