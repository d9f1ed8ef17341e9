"""The end-point loop: its observer's poles, its settings' checks, stroke awareness and anti-windup."""

import dataclasses
import math

import numpy as np
import pytest

from mami_drake.control.endpoint_sensor import EndpointSensorSettings
from mami_drake.control.micro_loop import EndpointLoop, EndpointLoopSettings, _eso_matrices, observer_gain
from mami_drake.mechanisms import load_mechanism


@pytest.fixture(scope="module")
def model():
    return load_mechanism("parallel")


@pytest.mark.parametrize("h, w", [(1e-4, 2 * math.pi * 120), (1e-3, 30.0)])
def test_observer_poles_are_placed(h, w):
    """(I - L C) A has the characteristic polynomial (z - exp(-w h))^3: its coefficients to
    1e-12 (the eigenvalues of a triple root are only cube-root accurate, so compare these)."""
    A, _, C = _eso_matrices(h)
    L = observer_gain(h, w)
    M = (np.eye(3) - np.outer(L, C)) @ A
    z = math.exp(-w * h)
    np.testing.assert_allclose(np.poly(M), np.poly([z, z, z]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad, match", [
    (dict(joints="both"), "joints"),
    (dict(bandwidth=0.0), "bandwidth"),
    (dict(stroke_fraction=1.5), "stroke_fraction"),
    (dict(model_period=1.5e-4), "whole number"),
    (dict(bandwidth=1000.0), "cannot place"),
    (dict(lock_micro=1), "lock_micro"),
    (dict(track="tip"), "track"),
    (dict(lock_servo=0), "lock_servo"),
    (dict(command_filter=-1.0), "command_filter"),
    (dict(command_filter=float("nan")), "command_filter"),
    (dict(command_filter=2000.0), "cannot place"),
    (dict(harmonics=[(0, 200.0)]), "tuple"),
    (dict(harmonics=((0, -1.0),)), "harmonics"),
    (dict(harmonics=((-1, 200.0),)), "harmonics"),
    (dict(harmonics=((0.5, 200.0),)), "harmonics"),
    (dict(harmonics=((0, float("inf")),)), "harmonics"),
    (dict(harmonic_time=0.0), "harmonic_time"),
    (dict(harmonic_min_frequency=-5.0), "harmonic_min_frequency"),
])
def test_bad_settings_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        EndpointLoopSettings(**bad)


def test_sensor_rate_must_match(model):
    with pytest.raises(ValueError, match="period"):
        EndpointLoop(settings=EndpointLoopSettings(), sensor=EndpointSensorSettings(period=2e-4, latency=2e-4),
                     model=model)


def _home_state(model, dphi=None):
    phi = model.phi0.copy() if dphi is None else model.phi0 + dphi
    sol = model.inverse(model.home_pose)
    q = sol.q.copy()
    meas_q = np.asarray(model.phi_position_indices)
    q[meas_q] = phi
    return np.concatenate([q, np.zeros(model.num_velocities)])


def test_the_loop_drives_the_plate_toward_the_desired_pose(model):
    """With the plate measured 10 um off in x, the first samples' correction is a torque on the
    micro joints only whose task acceleration (through the model's mobility) points back."""
    loop = EndpointLoop(settings=EndpointLoopSettings(), sensor=EndpointSensorSettings(), model=model)
    xs = _home_state(model)
    mem = np.zeros(loop.memory_size)
    loop._refresh_model(xs, mem, None)
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    pose = model.home_pose + np.array([1e-5, 0.0, 0.0])
    for k in range(5):
        act, diag, mem = loop.compute(k * 1e-4, xs, np.zeros(6), desired, pose, 1.0, mem)
    sl = loop.diagnostics_slices()
    corr = diag[sl["correction"]]
    assert np.all(corr[:3] == 0.0)  # the macro joints get nothing
    step = model.step(model.phi0, np.zeros(6))
    a = step.actual.G @ np.linalg.solve(step.inertia, corr)
    assert a[0] < 0 and abs(a[1]) < 0.05 * abs(a[0]) and abs(a[2]) < 0.05 * abs(a[0])


def test_at_the_stroke_limit_it_says_so_and_does_not_wind_up(model):
    """A micro joint beyond its usable stroke: the loop flags it and a barrier pushes it back;
    the observer is fed the acceleration the applied torque gives, so holding the plate away
    for 50 ms leaves its disturbance estimate bounded (no integrator runs away)."""
    st = EndpointLoopSettings(stroke_fraction=0.5)
    loop = EndpointLoop(settings=st, sensor=EndpointSensorSettings(), model=model,
                        torque_limits=np.array([250.0] * 3 + [8.0] * 3))
    assert np.allclose(loop.stroke_upper, 0.25) and np.allclose(loop.stroke_lower, -0.25)
    xs = _home_state(model, np.array([0, 0, 0, 0.3, 0, 0]))
    mem = np.zeros(loop.memory_size)
    loop._refresh_model(xs, mem, None)
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    pose = model.home_pose + np.array([1e-4, 0.0, 0.0])  # held 0.1 mm away: the stage cannot help
    sl = loop.diagnostics_slices()
    d_hist = []
    for k in range(500):
        act, diag, mem = loop.compute(k * 1e-4, xs, np.zeros(6), desired, pose, 1.0, mem)
        d_hist.append(np.abs(diag[sl["disturbance"]]).max())
        assert diag[sl["at_stroke_limit"]][0] == 1.0
    # The barrier on joint 4 pushes it back toward its stroke (negative torque), within the limit.
    assert diag[sl["correction"]][3] < 0 and np.all(np.abs(diag[sl["actuation_total"]]) <= [250] * 3 + [8] * 3)
    # The disturbance estimate settles where it explains what the held plate shows: no motion,
    # so d = -(the task acceleration of the applied torque), a bounded quantity (the applied
    # torque is clipped), to 1 % after 50 ms (the observer's poles at 360 Hz have long decayed).
    corr = diag[sl["actuation_total"]]
    W = mem[loop._lay["W"]].reshape(3, 3)
    a_applied = np.linalg.solve(W, corr[3:])
    np.testing.assert_allclose(diag[sl["disturbance"]], -a_applied, rtol=1e-2)
    assert abs(d_hist[-1] - d_hist[-2]) < 1e-3 * abs(d_hist[2] - d_hist[1])


def test_past_its_usable_stroke_the_loops_outward_push_fades_out(model):
    """Past its usable stroke a joint is held by the barrier, and the loop's own torque on it is
    kept where it points inward and faded out where it points outward, linearly over half the
    margin to the joint's range (a plate error the stage cannot take up grows the loop's command
    without bound, which would overpower the barrier and drive the joint out of its range). The
    other joints keep the loop's torque."""
    import math

    desired = np.concatenate([model.home_pose, np.zeros(6)])
    held = EndpointLoop(settings=EndpointLoopSettings(stroke_fraction=0.5), sensor=EndpointSensorSettings(),
                        model=model)  # usable +-0.25 of +-0.5 rad: the push is gone 0.125 rad past
    free = EndpointLoop(settings=EndpointLoopSettings(stroke_fraction=1.0), sensor=EndpointSensorSettings(),
                        model=model)  # the same loop with the joint inside its stroke: its own push
    sl = held.diagnostics_slices()
    wb = 2.0 * math.pi * held.settings.barrier_bandwidth
    for past in (0.05, 0.2):  # the push kept at 0.6 of itself, and gone
        xs = _home_state(model, np.array([0, 0, 0, 0.25 + past, 0, 0]))
        pen = (model.phi0[3] + 0.25 + past) - held.stroke_upper[0]  # as the loop computes it
        outward = 0
        for offset in ([1e-3, 0, 0], [-1e-3, 0, 0], [0, 1e-3, 0], [0, -1e-3, 0]):
            pose = model.home_pose + np.array(offset)
            mems = []
            for loop in (held, free):
                mem = np.zeros(loop.memory_size)
                loop._refresh_model(xs, mem, None)
                mems.append(mem)
            _, d_held, mem = held.compute(0.0, xs, np.zeros(6), desired, pose, 1.0, mems[0])
            _, d_free, _ = free.compute(0.0, xs, np.zeros(6), desired, pose, 1.0, mems[1])
            own = d_free[sl["correction"]]
            barrier = -mem[held._lay["inertia_diag"]][3] * (wb * wb * pen + 2.0 * wb * 0.0)  # at rest
            kept = own[3] if own[3] < 0 else (1.0 - min(abs(pen) / 0.125, 1.0)) * own[3]
            outward += own[3] > 0
            np.testing.assert_allclose(d_held[sl["correction"]][3], kept + barrier, rtol=1e-12)
            np.testing.assert_array_equal(d_held[sl["correction"]][4:], own[4:])
        assert 0 < outward < 4  # both directions were exercised


def test_the_command_filter_is_a_double_pole_low_pass_on_the_command(model):
    """command_filter: two first-order sections at rest before the first sample, so the first
    correction is beta^2 times the unfiltered one (the same observer state at the first sample;
    beta = 1 - exp(-omega_f h)), and 0 Hz leaves the loop exactly as it was."""
    xs = _home_state(model)
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    pose = model.home_pose + np.array([1e-5, -2e-5, 0.0])

    def first(settings):
        loop = EndpointLoop(settings=settings, sensor=EndpointSensorSettings(), model=model)
        mem = np.zeros(loop.memory_size)
        loop._refresh_model(xs, mem, None)
        _, diag, _ = loop.compute(0.0, xs, np.zeros(6), desired, pose, 1.0, mem)
        return diag[loop.diagnostics_slices()["correction"]]

    base = EndpointLoopSettings(joints="macro", track="virtual", lock_micro=True, lock_servo=False, bandwidth=2.0)
    plain = first(base)
    assert np.abs(plain[:3]).max() > 0  # a correction to filter
    np.testing.assert_array_equal(first(dataclasses.replace(base, command_filter=0.0)), plain)
    fc = 10.0
    beta = 1.0 - math.exp(-2.0 * math.pi * fc * base.period)
    filtered = first(dataclasses.replace(base, command_filter=fc))
    # Exact up to rounding: W (beta^2 a) against beta^2 (W a).
    np.testing.assert_allclose(filtered, beta * beta * plain, rtol=1e-12, atol=0)


def test_a_harmonic_joint_must_be_one_of_the_models(model):
    with pytest.raises(ValueError, match="joint index 6"):
        EndpointLoop(settings=EndpointLoopSettings(harmonics=((6, 200.0),)), sensor=EndpointSensorSettings(),
                     model=model)


def test_the_shipped_gears_transmission_error_harmonics():
    """Twice per wave-generator turn on each macro joint (phase 2 N theta, N = 100); the
    once-per-output-turn term is left to the loop's integral action."""
    from mami_drake.control.macro_compensation import transmission_error_harmonics
    from mami_drake.plants.transmission import load_actuation, strain_wave_32_path

    act = load_actuation(strain_wave_32_path(), load_mechanism("parallel"))
    assert transmission_error_harmonics(act) == ((0, 200.0), (1, 200.0), (2, 200.0))
    assert len(transmission_error_harmonics(act, min_per_motor_turn=0.01)) == 6
    # Once per wave-generator turn besides (not named by the file): its phase N theta, per joint in order;
    # a harmonic the file names already is not doubled.
    assert transmission_error_harmonics(act, per_motor_turn=(1.0,)) == (
        (0, 200.0), (0, 100.0), (1, 200.0), (1, 100.0), (2, 200.0), (2, 100.0))
    assert transmission_error_harmonics(act, per_motor_turn=(2.0,)) == transmission_error_harmonics(act)
    with pytest.raises(ValueError, match="per_motor_turn"):
        transmission_error_harmonics(act, per_motor_turn=(-1.0,))


def _harmonic_run(model, settings, *, samples=3000, amplitude=0.5, frequency=25.0):
    """The loop against a plate that is the loop's own mobility (its task acceleration is W^-1
    times the loop's torque on the micro joints) plus a disturbance a sin(psi + 0.7) in x, psi
    the harmonic's phase of joint 0's encoder angle, which turns at ``frequency``; the reading
    is the plate's pose one sample (the latency) before. The plate's x error per sample."""
    loop = EndpointLoop(settings=settings, sensor=EndpointSensorSettings(), model=model)
    h = settings.period
    c = 2.0e4  # rad per rad: joint 0 moves 2.4 mrad in 0.3 s (the model stays at home)
    rate = 2.0 * math.pi * frequency / c
    mem = np.zeros(loop.memory_size)
    loop._refresh_model(_home_state(model), mem, None)
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    p, pdot = model.home_pose.copy(), np.zeros(3)
    reading = p.copy()
    iq, iv = model.phi_position_indices[0], model.phi_velocity_indices[0]
    ex = np.empty(samples)
    for k in range(samples):
        theta = rate * k * h
        xs = _home_state(model)
        xs[iq] += theta
        xs[model.num_positions + iv] = rate
        _, diag, mem = loop.compute(k * h, xs, np.zeros(6), desired, reading, 1.0, mem)
        W = mem[loop._lay["W"]].reshape(3, 3)
        corr = diag[loop.diagnostics_slices()["correction"]][3:]
        acc = np.linalg.solve(W, corr)
        acc[0] += amplitude * math.sin(c * theta + 0.7)
        reading = p.copy()
        p = p + h * pdot + 0.5 * h * h * acc
        pdot = pdot + h * acc
        ex[k] = p[0] - model.home_pose[0]
    return ex


def test_a_known_harmonic_is_cancelled_and_the_rest_of_the_loop_is_unchanged(model):
    """A 25 Hz disturbance of 0.5 m/s^2 (the band of the macro gears' transmission error through
    their torsional mode): the 40 Hz loop alone leaves it at about a third of what the open plate
    would see (its observer's lag; about 6 um here); with the harmonic known, the loop learns
    its amplitude and phase (tau = 50 ms) and is at least 10x better after 0.2 s. Without the
    disturbance's frequency above harmonic_min_frequency nothing changes (the same numbers)."""
    base = EndpointLoopSettings()
    with_h = dataclasses.replace(base, harmonics=((0, 2.0e4),))
    after = slice(2000, None)  # 0.2 s
    alone = np.abs(_harmonic_run(model, base)[after]).max()
    cancelled = np.abs(_harmonic_run(model, with_h)[after]).max()
    assert alone > 1e-6
    assert cancelled < 0.1 * alone
    # Below f_min (gate 0) the harmonic is neither applied nor learnt: the loop is the plain one.
    slow = dict(samples=400, frequency=4.0)
    np.testing.assert_array_equal(_harmonic_run(model, base, **slow), _harmonic_run(model, with_h, **slow))


def test_during_a_dropout_the_learnt_cancellation_goes_on_frozen(model):
    """valid 0: the coefficients stay as they are (the encoders cannot see the harmonic), and the
    loop still adds W (alpha cos psi + beta sin psi); and for harmonic_time after; valid 1 (no
    dropout before): they learn. The difference of
    the torques with and without the harmonic is exactly that term (1e-12 N m)."""
    # The coefficients as the acceleration itself (the displacement form adds psi'^2 and psi''
    # factors: test_the_learnt_displacement_goes_on_cancelling_below_f_min).
    settings = EndpointLoopSettings(harmonics=((0, 2.0e4),), harmonic_displacement=False)
    loop = EndpointLoop(settings=settings, sensor=EndpointSensorSettings(), model=model)
    plain = EndpointLoop(settings=EndpointLoopSettings(), sensor=EndpointSensorSettings(), model=model)
    xs = _home_state(model)
    rate = 2.0 * math.pi * 30.0 / 2.0e4  # 30 Hz: the gate is fully open
    xs[model.num_positions + model.phi_velocity_indices[0]] = rate
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    pose = model.home_pose + np.array([2e-6, -1e-6, 0.0])
    mem = np.zeros(loop.memory_size)
    loop._refresh_model(xs, mem, None)
    coef = np.array([[0.3, -0.2], [0.1, 0.05], [0.0, 0.02]])
    mem[loop._lay["harmonic"]] = coef.ravel()
    mem[loop._lay["count"]] = 1.0  # not the first sample: the observer runs
    mem[loop._lay["ok"]] = 1.0  # and the previous one (whose interval closes now) was valid,
    mem[loop._lay["learnt"]] = coef.ravel()  # its learning step left the coefficients as they are
    mem_plain = np.zeros(plain.memory_size)
    plain._refresh_model(xs, mem_plain, None)
    mem_plain[plain._lay["count"]] = 1.0
    sl = loop.diagnostics_slices()
    for valid in (0.0, 1.0):
        _, diag, new = loop.compute(0.0, xs, np.zeros(6), desired, pose, valid, mem)
        _, diag_p, _ = plain.compute(0.0, xs, np.zeros(6), desired, pose, valid, mem_plain)
        psi = 2.0e4 * model.phi0[0]
        W = mem[loop._lay["W"]].reshape(3, 3)
        term = W @ (coef[:, 0] * math.cos(psi) + coef[:, 1] * math.sin(psi))
        np.testing.assert_allclose(diag[sl["correction"]][3:] - diag_p[sl["correction"]][3:], term, rtol=0,
                                   atol=1e-12)
        # A sample's learning step is kept or not when its interval closes, at the next sample
        # (whether the torques clipped over it is known then: micro_loop.py, "Timing").
        np.testing.assert_array_equal(new[loop._lay["harmonic"]], coef.ravel())
        _, _, after = loop.compute(1e-4, xs, np.zeros(6), desired, pose, 1.0, new)
        learnt = after[loop._lay["harmonic"]].reshape(3, 1, 2)[:, 0]
        if valid == 0.0:
            np.testing.assert_array_equal(learnt, coef)
            # The readings back: the learning still holds for harmonic_time (the observer is
            # re-converging from the encoders' fallback).
            hold = round(settings.harmonic_time / settings.period)
            assert after[loop._lay["harmonic_hold"]][0] == hold
            _, _, later = loop.compute(2e-4, xs, np.zeros(6), desired, pose, 1.0, after)
            np.testing.assert_array_equal(later[loop._lay["harmonic"]], coef.ravel())
            assert later[loop._lay["harmonic_hold"]][0] == hold - 1
        else:
            np.testing.assert_array_equal(learnt.ravel(), new[loop._lay["learnt"]])
            assert np.all(np.abs(learnt - coef).sum(axis=1)[:2] > 0)


def _sweep_run(model, settings, *, fast=25.0, slow=5.0, amplitude=20e-6, t_fast=0.3, t_ramp=0.05, t_end=0.6):
    """The loop against the plate of :func:`_harmonic_run` disturbed by a transmission error's
    displacement y = a sin(psi + 0.7) in x (its acceleration y'' added to the plate's), psi the
    harmonic's phase of joint 0's encoder angle, whose rate is ``fast`` Hz until ``t_fast``, falls
    smoothly (a cosine ramp over ``t_ramp``) to ``slow`` Hz and stays there until ``t_end``: a
    velocity reversal's slow stretch after a fast one. Returns (t, the plate's x error, the loop)
    and the last memory."""
    loop = EndpointLoop(settings=settings, sensor=EndpointSensorSettings(), model=model)
    h = settings.period
    c = 2.0e4
    n = int(round(t_end / h))
    t = np.arange(n) * h
    # The harmonic's rate [rad/s of psi] and its integral, psi, and psi''.
    w_f, w_s = 2.0 * math.pi * fast, 2.0 * math.pi * slow
    r = np.clip((t - t_fast) / t_ramp, 0.0, 1.0)
    rate = w_f + (w_s - w_f) * 0.5 * (1.0 - np.cos(math.pi * r))
    dr = np.where((r > 0) & (r < 1), (w_s - w_f) * 0.5 * math.pi / t_ramp * np.sin(math.pi * r), 0.0)
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * h)])
    mem = np.zeros(loop.memory_size)
    loop._refresh_model(_home_state(model), mem, None)
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    p, pdot = model.home_pose.copy(), np.zeros(3)
    reading = p.copy()
    iq, iv = model.phi_position_indices[0], model.phi_velocity_indices[0]
    ex = np.empty(n)
    for k in range(n):
        xs = _home_state(model)
        xs[iq] += psi[k] / c
        xs[model.num_positions + iv] = rate[k] / c
        _, diag, mem = loop.compute(k * h, xs, np.zeros(6), desired, reading, 1.0, mem)
        W = mem[loop._lay["W"]].reshape(3, 3)
        acc = np.linalg.solve(W, diag[loop.diagnostics_slices()["correction"]][3:])
        phase = psi[k] + 0.7
        acc[0] += amplitude * (-rate[k] ** 2 * math.sin(phase) + dr[k] * math.cos(phase))  # y''
        reading = p.copy()
        p = p + h * pdot + 0.5 * h * h * acc
        pdot = pdot + h * acc
        ex[k] = p[0] - model.home_pose[0]
    return t, ex, loop, mem


def test_the_learnt_displacement_goes_on_cancelling_below_f_min(model):
    """A transmission error's displacement of 20 um at 25 Hz for 0.3 s, then slowing over 0.2 s
    (psi'' up to 1e3 rad/s^2, the paper's motion's at a reversal) to 5 Hz, half the
    harmonic_min_frequency (the slow stretch about a velocity reversal), for 0.3 s.

    - At 25 Hz the displacement form learns the displacement itself, (alpha, beta) = 20 um (sin,
      cos) of its phase: to 1.5 um (measured 0.7 um: the continuous model of the sampled,
      latency-compensated observer in R is a few degrees off at 25 Hz).
    - Through the slowing, the acceleration form's coefficients stand for the cancellation at the
      frequency they were learnt at (the observer's share R included) and point the wrong way as
      the frequency falls: the plate's error is under half of its (measured 0.39 against 2.05 um).
    - At 5 Hz, where the learning is held, the displacement form goes on cancelling: under a fifth
      of the acceleration form's error, which leaves the harmonic to the observer (measured
      0.0067 against 0.068 um: a tenth)."""
    new = EndpointLoopSettings(harmonics=((0, 2.0e4),), harmonic_displacement=True)
    old = dataclasses.replace(new, harmonic_displacement=False)
    assert not EndpointLoopSettings().harmonic_displacement and 5.0 <= 0.5 * new.harmonic_min_frequency
    _, _, loop, mem = _sweep_run(model, new, t_end=0.3)
    coef = mem[loop._lay["harmonic"]].reshape(3, 1, 2)[0, 0]
    # The loop's psi is c phi_0 (its encoder angle, from home phi0[0]) where the disturbance's is 0.
    lag = 0.7 - 2.0e4 * model.phi0[0]
    np.testing.assert_allclose(coef, 20e-6 * np.array([math.sin(lag), math.cos(lag)]), rtol=0, atol=1.5e-6)
    t, e_new, _, _ = _sweep_run(model, new, t_ramp=0.2, t_end=0.8)
    _, e_old, _, _ = _sweep_run(model, old, t_ramp=0.2, t_end=0.8)
    ramp, slow = (t >= 0.3) & (t < 0.5), t >= 0.55
    assert np.abs(e_new[ramp]).max() < 0.5 * np.abs(e_old[ramp]).max()
    peak_new, peak_old = np.abs(e_new[slow]).max(), np.abs(e_old[slow]).max()
    assert peak_old > 1e-8  # the observer alone leaves a measurable 5 Hz error
    assert peak_new < 0.2 * peak_old
