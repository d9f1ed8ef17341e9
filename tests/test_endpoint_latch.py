"""When the law's torque reaches the plant through the end-point loops (control/micro_loop.py, "Timing").

Drake's discrete updates at one instant all read the inputs as they were before that instant's
events. A loop that latched the law's torque with its correction passed the law's sample of
t_k to the plant one loop sample late per loop (0.2 ms through the centring and micro loops of
the micro-stage pipeline), and nothing over the run's first 0.1 ms. The loops now latch only
their correction and pass the law's current torque through: the plant receives the law's sample
of t_k over [t_k, t_k + 1 ms), as on the pipeline without the stage, plus the loops' own.
"""

import dataclasses

import numpy as np
import pytest

from mami_drake.control.endpoint_config import centering_defaults
from mami_drake.control.endpoint_sensor import EndpointSensorSettings
from mami_drake.control.micro_loop import EndpointLoop, EndpointLoopSettings, diagnostics_slices
from mami_drake.mechanisms import load_mechanism
from mami_drake.simulation import Scenario

DURATION = 0.02  # 20 law samples, 200 loop samples: enough to see every hold start


def _column(diag, name, n):
    return np.asarray(diag)[:, diagnostics_slices(n)[name]]


@pytest.fixture(scope="module")
def rigid_log():
    """The micro-stage pipeline with both loops (the centring loop before the micro loop) on the
    idealized rigid plant: the raw pipeline log."""
    from mami_drake.control.endpoint_stage import EndpointStage
    from mami_drake.run import simulate

    s = Scenario(plant={"kind": "exact", "actuation": "ideal"}, control={"law": "adaptive"}, payload={"error": 0.2},
                 motion={"duration": DURATION})
    stage = EndpointStage(loop=EndpointLoopSettings(), centering=centering_defaults().settings())
    return s, simulate(s, endpoint=stage).log


@pytest.fixture(scope="module")
def model():
    return load_mechanism("parallel")


def _held_over(law_t, t):
    """Index of the law's sample in force over each interval [t_i-1, t_i) (at its middle: the
    1 kHz and 10 kHz event times are computed apart, j T and k h, and at about a fifth of the
    law's instants k h rounds an ulp above j T, e.g. 110 x 1e-4 > 11 x 1e-3)."""
    return np.searchsorted(law_t, 0.5 * (t[1:] + t[:-1]), side="right") - 1


def test_the_law_sample_reaches_the_plant_at_its_instant_through_both_loops(rigid_log):
    """Row i of the loop's log (published at t_i, before that instant's updates) is the torque
    the plant received over [t_i-1, t_i). Less the two loops' corrections (latched at t_i-1) it
    is the law's sample in force there, from the first interval [0, 0.1 ms) on: the law's
    sample of t_k over [t_k, t_k + 1 ms). Exact up to the rounding of clip(law + c) - c (a few
    ulps of the ~130 N m peak torque: 1e-12 of it)."""
    s, log = rigid_log
    n = s.models()[0].n_phi
    t = np.asarray(log["endpoint_t"])
    h, period = 1e-4, s.control.period
    received = _column(log["endpoint_loop"], "actuation_total", n)
    loops = _column(log["endpoint_loop"], "correction", n) + _column(log["endpoint_centering"], "correction", n)
    assert not np.any(_column(log["endpoint_loop"], "saturated", n)), "the check needs unclipped torques"
    law_t, law = np.asarray(log["t"]), np.asarray(log["torque"])  # the law's samples, unclipped (phi order)
    np.testing.assert_allclose(t[:5], h * np.arange(5), rtol=0, atol=1e-15)
    np.testing.assert_allclose(law_t[:3], period * np.arange(3), rtol=0, atol=1e-15)
    held = _held_over(law_t, t)
    np.testing.assert_array_equal(held[: 3 * 10], np.repeat(np.arange(3), 10))  # ten rows per law sample
    scale = float(np.abs(law).max())
    np.testing.assert_allclose(received[1:] - loops[1:], law[held], rtol=0, atol=1e-12 * scale)
    # The first 0.1 ms is no longer torque-free: the plant gets the law's first sample (over
    # 100 N m on the macro joints), not 0.
    assert np.abs(received[1] - loops[1]).max() > 100.0
    # Some law instants were computed an ulp before the loop's (the check covered them).
    k = np.arange(10, t.size, 10)
    assert np.any(t[k] > law_t[k // 10])


def test_on_the_rigid_plant_nothing_of_the_law_torque_is_lost(rigid_log):
    """The disturbed Theorem 1's latch_and_clip term (the law's held torque less what of it the
    plant received; it was the law's step over 0.2 ms of every hold, over 100 N m on the first
    interval) is rounding alone on the rigid plant without clipping."""
    from mami_drake.verification.disturbed_theorem1 import PARTS, logged_disturbance

    s, log = rigid_log
    d = logged_disturbance(log, s)
    parts = dict(zip([p for p in PARTS if p != "position"], np.moveaxis(d["thm_part_torque"], 1, 0), strict=True))
    scale = float(np.abs(log["torque"]).max())
    # float32 storage of the per-part torques: 6e-8 of their size; 1e-6 leaves room.
    assert np.abs(parts["latch_and_clip"]).max() <= 1e-6 * scale


# ------------------------------------------------------------------ the loop's bookkeeping, sample by sample
def _home_state(model):
    sol = model.inverse(model.home_pose)
    q = sol.q.copy()
    q[np.asarray(model.phi_position_indices)] = model.phi0
    return np.concatenate([q, np.zeros(model.num_velocities)])


def test_what_the_plant_received_is_what_the_loop_accounts_for(model):
    """A law torque that steps at each model period (its sample instants) and drives the micro
    torques into their limit: the loop's anti-windup acceleration of each interval and the model
    period's mean torque are those of the torque the plant received over it (the law's new
    sample from its instant on, clipped), at 1e-12."""
    limits = np.array([250.0] * 3 + [8.0] * 3)
    loop = EndpointLoop(settings=EndpointLoopSettings(), sensor=EndpointSensorSettings(), model=model,
                        torque_limits=limits)
    lay, act = loop._lay, np.asarray(model.actuator_phi_indices)
    xs = _home_state(model)
    mem = np.zeros(loop.memory_size)
    loop._refresh_model(xs, mem, None)
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    pose = model.home_pose + np.array([3e-6, -2e-6, 0.0])
    rng = np.random.default_rng(7)
    every = loop.settings.model_every
    laws = [rng.uniform(-1, 1, 6) * np.array([100.0] * 3 + [9.0] * 3) for _ in range(4)]  # micro: past 8 N m
    ff = rng.uniform(-1, 1, 6)
    law_prev = np.zeros(6)  # the law's torque before the first sample (input order = actuator order)
    received, clipped = [], 0
    for k in range(4 * every):
        law_now = laws[k // every]
        # The update of t_k sees the law's torque of the interval that ends at t_k.
        _, _, mem = loop.compute(k * 1e-4, xs, law_prev, desired, pose, 1.0, mem, feedforward=ff)
        # ... and the plant receives, over [t_k, t_k+1), the law's current torque + the latch.
        phi_law = np.empty(6)
        phi_law[act] = law_now
        applied, total = loop.received(phi_law, mem)
        clipped += int(np.any(applied != total))
        received.append((applied, phi_law))
        if k % every == every - 1:
            # At the next law instant the law reads the mean of this model period's received torque.
            phi_ff = np.empty(6)
            phi_ff[act] = ff
            mean = np.mean([a for a, _ in received[-every:]], axis=0) - phi_ff
            np.testing.assert_allclose(loop.period_torque(phi_law, mem), mean, rtol=0, atol=1e-12)
        if k >= 1:
            # The ring's newest entry: the previous interval's added torque through W^-1.
            a_prev, law_phi_prev = received[-2]
            W = mem[lay["W"]].reshape(3, 3)
            phi_ff = np.empty(6)
            phi_ff[act] = ff
            added = (a_prev - law_phi_prev - phi_ff)[3:]
            newest = mem[lay["a_ring"]].reshape(-1, 3)[-1]
            np.testing.assert_allclose(newest, np.linalg.solve(W, added), rtol=0, atol=1e-12)
        law_prev = law_now
    assert clipped > 0  # the check covered the clipping


def test_a_loop_that_is_off_passes_the_law_torque_through_unlatched(model):
    """enabled=False: the plant receives the law's current torque, whatever the law's torque was
    at the loop's last sample."""
    loop = EndpointLoop(settings=dataclasses.replace(EndpointLoopSettings(), enabled=False),
                        sensor=EndpointSensorSettings(), model=model)
    xs = _home_state(model)
    mem = np.zeros(loop.memory_size)
    loop._refresh_model(xs, mem, None)
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    _, _, mem = loop.compute(0.0, xs, np.full(6, 3.0), desired, model.home_pose, 1.0, mem)
    now = np.arange(6.0)
    applied, _ = loop.received(now, mem)
    np.testing.assert_array_equal(applied, now)
