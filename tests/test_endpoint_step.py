"""The 10 kHz stage's compiled path against its Python reference, and the stage driven by hand.

- The end-point loop's compiled sample (kernels/endpoint.py ``loop_step``) against
  ``EndpointLoop.compute``, sample by sample, each on its own memory, over every branch: the
  harmonics' learning and its hold, a dropout, the torque limits, the stroke barrier, a locked
  micro stage, the centring loop's virtual end effector and command filter.
- The compensation's compiled outputs against its Python ones.
- The whole controller (b) with its stage fused into one system (``EndpointStageStep``) against
  the separate systems on their Python paths (``make_controller(reference=True)``), driven by
  hand as docs/controller.md says: every output, sample by sample.
- Driven by hand, the forced update runs the loops at every sample and the law at its own
  instants only.

Tolerance 1e-12 (relative to max(1, |reference|)): the compiled code repeats the reference's
arithmetic term by term, in its order; they differ only where NumPy calls BLAS / LAPACK (the
3 x 3 products of the observer and the mobility, the small solves and inverses: a few ulp each)
and where NumPy's vectorized exp / sin / cos round differently from the C library's (1 ulp).
Measured: at most 3e-14 over these runs; 1e-12 leaves a factor 30 for the rounding's growth
through the observer, and a wrong term (a sign, an index, a missing factor) shows at 1e-3 or more.
One quantity is a second difference: the payload regression's acceleration
(P_k - 2 P_k-1 + P_k-2) / T^2 of the windows' mean angles (T = 1 ms), which turns an ulp of an
angle (2e-16 rad) into 2e-10 rad/s^2; it is compared at 1e-12 rad of angle through that
difference, TOL / T^2 (1e-6 rad/s^2 against accelerations of order 1 rad/s^2; measured 3e-11).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from mami_drake.control.endpoint_stage import stage_from_scenario
from mami_drake.control.macro_compensation import MacroCompensation
from mami_drake.control.micro_loop import EndpointLoop
from mami_drake.controller import make_controller
from mami_drake.studies.microstage import macro_micro_scenario

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_endpoint_step as bench  # noqa: E402 - the benchmark's inputs and driver

TOL = 1e-12
"""Relative to max(1, |reference|): see the module docstring."""


def _rel(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


@pytest.fixture(scope="module", params=["parallel", "industrial"])
def shipped(request):
    s = macro_micro_scenario(request.param)
    model = s.models()[0]
    return s, model, stage_from_scenario(s, model)


def _state(model, phi, phidot):
    rs = model.reduced_state(phi, phidot)
    return np.concatenate([rs.solution.q, rs.v])


def _loop_variants(stage):
    loop, centering = stage.loop, stage.centering
    return {
        "micro loop, harmonics": (loop, None),
        "harmonics, acceleration form": (dataclasses.replace(loop, harmonic_displacement=False), None),
        "harmonics, displacement form": (dataclasses.replace(loop, harmonic_displacement=True), None),
        "centring loop": (centering, None),
        "macro loop, micro locked": (dataclasses.replace(centering, lock_micro=True, track="plate",
                                                         command_filter=0.0, bandwidth=5.0), None),
        # half the stroke, 0.3 of it used on the first micro joint; micro torques limited to 0.5 N m
        "stroke barrier, clipped": (dataclasses.replace(loop, stroke_fraction=0.5), 0.5),
    }


@pytest.mark.parametrize("variant", ["micro loop, harmonics", "harmonics, acceleration form",
                                     "harmonics, displacement form", "centring loop", "macro loop, micro locked",
                                     "stroke barrier, clipped"])
def test_the_compiled_loop_sample_is_the_reference(shipped, variant):
    s, model, stage = shipped
    settings, micro_limit = _loop_variants(stage)[variant]
    limits = np.array(s.torque_limits(model), dtype=float)
    if micro_limit is not None:
        limits[model.n_macro:] = micro_limit
    loop = EndpointLoop(settings=settings, sensor=stage.sensor, model=model, torque_limits=limits)
    assert loop.compiled is not None
    n, traj, home, lat = model.n_phi, s.trajectory, model.home_pose, stage.sensor.latency
    rng = np.random.default_rng(20261225)
    mem_r = np.zeros(loop.memory_size)
    x0 = _state(model, model.inverse(traj.evaluate(0.3, home)[:3]).phi, np.zeros(n))
    loop._refresh_model(x0, mem_r, None)
    mem_c = mem_r.copy()
    law_prev = np.zeros(n)
    law_scale = 0.01 * np.where(np.isfinite(limits), limits, 100.0)  # a law's torque well inside the limits
    sl = loop.diagnostics_slices()
    seen = {"clipped": 0, "limit": 0, "dropout": 0}
    worst = 0.0
    for k in range(200):
        t = 0.3 + 1e-4 * k
        u = traj.evaluate(t, home)
        phi = np.asarray(model.inverse(u[:3]).phi, dtype=float)
        phidot = (np.asarray(model.inverse(traj.evaluate(t + 1e-6, home)[:3]).phi) - phi) / 1e-6
        if variant.startswith("stroke"):
            phi[model.n_macro] = model.phi0[model.n_macro] + 0.3 * (model.phi_upper[model.n_macro]
                                                                      - model.phi0[model.n_macro]) * 2
        xs = _state(model, phi, phidot + rng.normal(scale=0.01, size=n))
        law = rng.normal(size=n) * law_scale if k % 10 == 0 else law_prev
        interval, law_prev = law_prev, law
        pose = traj.evaluate(t - lat, home)[:3] + rng.normal(scale=2e-6, size=3)
        valid = 0.0 if 40 <= k < 45 else 1.0
        ff = rng.normal(scale=0.1, size=n)
        ref = loop.compute(t, xs, law, u, pose, valid, mem_r, feedforward=ff, law_interval=interval)
        fast = loop.compiled_compute(xs, law, u, pose, valid, mem_c, feedforward=ff, law_interval=interval)
        accel = loop._lay["regression"].start + np.arange(n)  # the second difference (module docstring)
        T = settings.model_period
        keep = np.setdiff1d(np.arange(loop.memory_size), accel)
        worst = max(worst, _rel(fast[0], ref[0]), _rel(fast[1], ref[1]), _rel(fast[2][keep], ref[2][keep]),
                    float(np.max(np.abs(fast[2][accel] - ref[2][accel]))) * T * T)
        mem_r, mem_c = ref[2], fast[2]
        seen["clipped"] += ref[1][sl["saturated"]][0] > 0
        seen["limit"] += ref[1][sl["at_stroke_limit"]][0] > 0
        seen["dropout"] += ref[1][sl["valid"]][0] == 0
    assert worst <= TOL, worst
    assert seen["dropout"] == 5
    if variant.startswith("stroke"):  # the branches this variant is for were taken
        assert seen["limit"] == 200 and seen["clipped"] > 0
    if settings.harmonic_displacement:  # psi'' was filtered (the displacement form's own state)
        assert np.max(np.abs(mem_r[loop._lay["harmonic_rate"]])) > 0
    if settings.harmonics:  # the harmonics' learning ran (kept where nothing clips: the hold)
        assert np.max(np.abs(mem_r[loop._lay["learnt"]])) > 0
        if not variant.startswith("stroke"):  # there every sample clips: the learning is held throughout
            assert np.max(np.abs(mem_r[loop._lay["harmonic"]])) > 0


@pytest.mark.parametrize("feedback, observer", [(False, None), (True, None), (True, 0.25)])
def test_the_compiled_compensation_is_the_reference(shipped, feedback, observer):
    s, model, stage = shipped
    comp = MacroCompensation(model=model, actuation=stage.compensation, rotor_feedback=feedback,
                             observer_ratio=observer)
    assert comp.compiled is not None
    ctx = comp.CreateDefaultContext()
    rng = np.random.default_rng(7)
    traj, home, n = s.trajectory, model.home_pose, model.n_phi
    worst, moved = 0.0, 0.0
    for k in range(30):
        xs = _state(model, model.inverse(traj.evaluate(0.3 + 1e-2 * k, home)[:3]).phi, rng.normal(scale=0.3, size=n))
        comp.motor_state_input.FixValue(ctx, xs)
        comp.applied_input.FixValue(ctx, rng.normal(scale=50.0, size=n))
        comp.desired_input.FixValue(ctx, traj.evaluate(0.3 + 1e-2 * k, home))
        comp.law_actuation_input.FixValue(ctx, rng.normal(scale=50.0, size=n))
        if observer is not None:
            ctx.SetDiscreteState(0, rng.normal(size=n) * (comp._g > 0))
        link = comp.link_state_output.Eval(ctx)
        worst = max(worst, _rel(link, comp._python_link(ctx)),
                    _rel(comp.feedforward_output.Eval(ctx), comp._python_feedforward(ctx)))
        moved = max(moved, float(np.max(np.abs(link - xs))))
    assert worst <= TOL, worst
    assert moved > 1e-4  # the deflection correction is there (rad), so the comparison compares something


STEPS = 400
"""Samples driven by hand (0.04 s: 40 law periods, the payload regression's windows complete)."""


@pytest.fixture(scope="module")
def driven(shipped):
    """(b) by hand, fused and the reference, on the benchmark's inputs (a plant on the planned
    motion, a 1 um ripple on the reading): every output of every sample."""
    s, _, _ = shipped
    s = s.replace(control={"desired_motion": "input"})
    fast, ref = make_controller(s), make_controller(s, reference=True)
    data = bench.inputs(s, fast.model, STEPS, s.endpoint.loop.period, s.endpoint.sensor.latency)
    ports = ("actuation", "loop_diagnostics", "centering_diagnostics", "law_reading", "feedforward", "diagnostics")
    rows = {"fast": {p: [] for p in ports}, "ref": {p: [] for p in ports}, "count": [], "law_torque": []}
    drivers = {"fast": bench.Driver(fast, data, simulator=False), "ref": bench.Driver(ref, data, simulator=False)}
    for k in range(1, STEPS + 1):
        for key, drv in drivers.items():
            drv.step(k)
            c = fast if key == "fast" else ref
            for p in ports:
                rows[key][p].append(getattr(c, f"{p}_output").Eval(drv.ctx).copy())
        ctx = drivers["fast"].ctx
        mem = fast.stage_step.GetMyContextFromRoot(ctx).get_discrete_state(fast.stage_step._loop_mem).value()
        rows["count"].append(mem[fast.loop._lay["count"]][0])
        rows["law_torque"].append(fast.law.actuation_output.Eval(fast.law.GetMyContextFromRoot(ctx)).copy())
    return fast, ref, rows


def test_the_fused_stage_is_the_separate_systems_reference(driven):
    fast, ref, rows = driven
    assert fast.stage_step is not None and ref.stage_step is None  # the two paths are the ones compared
    for port, fast_rows in rows["fast"].items():
        assert _rel(fast_rows, rows["ref"][port]) <= TOL, port
    # The loops corrected and the law moved over the run: the comparison compares working loops.
    sl = fast.loop.diagnostics_slices()
    corr = np.array(rows["fast"]["loop_diagnostics"])[:, sl["correction"]]
    assert np.max(np.abs(corr)) > 1e-3


def test_by_hand_the_loops_run_at_every_sample_and_the_law_at_its_instants(driven):
    """Each forced update is one 10 kHz sample of the loops (their sample count grows by one),
    and the law's held torque changes only at its 1 kHz instants (every tenth sample)."""
    fast, _, rows = driven
    np.testing.assert_array_equal(rows["count"], np.arange(1, STEPS + 1))
    torque = np.array(rows["law_torque"])
    changed = np.nonzero(np.any(torque[1:] != torque[:-1], axis=1))[0] + 1  # sample index k - 1
    every = round(fast.scenario.control.period / fast.scenario.endpoint.loop.period)
    assert len(changed) >= STEPS // every - 1
    assert np.all((changed + 1) % every == 0)  # at t = 0.3 + k h, the law's instants are k = 10 j
