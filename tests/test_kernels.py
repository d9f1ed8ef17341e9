"""The compiled kernel against the Python reference: the mechanism, every law, the estimator,
the hold compensation and the exact plant, over seeded random states.

Tolerance: 1e-12 relative to each quantity's size. The kernel repeats the reference's
operations in the same order, but its small solves (LU with partial pivoting, Cholesky,
Jacobi for a spectral norm) are not LAPACK's, so results differ by rounding (~1e-16)
amplified by the conditioning of G~ and I* (cond ~1e3-1e4 here): measured worst 7e-13.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest
from conftest import assert_model_step_is_the_reference, assert_period_is_the_python_period, close

from mami_drake.control import common
from mami_drake.control.common import AssumptionViolation
from mami_drake.control.laws import (
    Adaptive,
    MamiDecomposition,
    MinimumTorque,
    ResolvedAcceleration,
    Robust,
    Stabilizing,
)
from mami_drake.control.sampled import SampledMamiController
from mami_drake.kernels import compiled as K
from mami_drake.kernels.mechanism import KernelUnavailable, MechanismKernel
from mami_drake.mechanisms import ClosureError, load_mechanism
from mami_drake.trajectories import TrajectoryParameters


def random_state(model, rng):
    """A reachable state near the workspace's middle: phi_l within 0.1 rad, phi_s 0.02 rad."""
    phi = np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.02, 0.02, 3)])
    phidot = rng.normal(scale=0.5, size=6)
    return phi, phidot


def plant_state(model, phi, phidot):
    rs = model.reduced_state(phi, phidot)
    return np.concatenate([rs.solution.q, rs.v])


def test_singularity_ratio_is_the_reference_one():
    assert K.SINGULARITY_RATIO == common.SINGULARITY_RATIO


@pytest.mark.parametrize("seed", range(3))
def test_tree_dynamics_are_drakes_mass_matrix_and_bias_term(models, seed):
    model = models[0]
    kernel = model.compiled_kernel()
    plant = model.plant
    ctx = plant.CreateDefaultContext()
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, plant.num_positions())  # any tree configuration, not only closed ones
    v = rng.normal(size=plant.num_velocities())
    plant.SetPositionsAndVelocities(ctx, np.concatenate([q, v]))
    M, Cv = kernel.tree_dynamics(q, v)
    close(M, plant.CalcMassMatrix(ctx))
    close(Cv, plant.CalcBiasTerm(ctx))


@pytest.mark.parametrize("name", ["parallel", "serial", "parallel-drake"])
def test_model_step_is_the_reference_step(name):
    """Both kinds: the parallel closed form, and the planar kind (any planar tree of vertical
    revolute joints with point loops)."""
    model = load_mechanism(name)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    for _ in range(16):
        phi = model.phi0 + np.concatenate(
            [rng.uniform(-0.1, 0.1, model.n_macro), rng.uniform(-0.02, 0.02, model.n_micro)]
        )
        phidot = rng.normal(scale=0.5, size=model.n_phi)
        assert_model_step_is_the_reference(model, phi, phidot)


@pytest.mark.parametrize("law", ["robust", "adaptive"])
def test_serial_laws_compiled_are_their_python_reference(law):
    from mami_drake.control.laws import law_settings_class

    nominal = load_mechanism("serial")
    true = nominal.with_payload_mass(1.2 * nominal.payload_mass)
    c = SampledMamiController(settings=law_settings_class(law)(), model=nominal, true_model=true, period=1e-3,
                              hold=1e-3 if law == "adaptive" else None)
    assert c.backend == "compiled", c.kernel_unavailable_reason
    rng = np.random.default_rng(11)
    memory = np.zeros(c.memory_size)
    traj = TrajectoryParameters(amplitude=0.05)
    for _ in range(8):
        phi = nominal.phi0 + np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.02, 0.02, 3)])
        phidot = rng.normal(scale=0.5, size=6)
        xs = plant_state(nominal, phi, phidot)
        memory = assert_period_is_the_python_period(c, xs, memory, traj, nominal.home_pose)


def test_warm_start_from_the_measured_q_is_the_reference_hint(models):
    model = models[0]
    kernel = model.compiled_kernel()
    rng = np.random.default_rng(7)
    phi, _ = random_state(model, rng)
    q = model.solve_closure(phi).q
    close(kernel.y_from_positions(q), model.kinematics.y_from_positions(q))
    close(kernel.hint_from_positions(q), model.kinematics.y_from_positions(q))


LAW_CASES = {
    "robust weighted oracle": (Robust(), None),
    "robust weighted interval": (Robust(bounds="interval"), None),
    "robust paper oracle": (Robust(form="paper"), None),
    # r small enough that the paper form's interval bound holds (r m~ ||I~^-1 I_m|| < 1).
    "robust paper interval": (Robust(form="paper", bounds="interval", relative_mass_uncertainty=0.01), None),
    "robust, hold compensation": (Robust(), 1e-3),
    "stabilizing": (Stabilizing(), None),
    "stabilizing, hold compensation": (Stabilizing(), 1e-3),
    "adaptive": (Adaptive(), None),
    "adaptive, hold compensation": (Adaptive(), 1e-3),
    "resolved acceleration": (ResolvedAcceleration(), None),
    "minimum torque": (MinimumTorque(), None),
    "MAMI decomposition": (MamiDecomposition(), None),
}


@pytest.mark.parametrize("case", list(LAW_CASES))
def test_every_law_compiled_is_its_python_reference(models, case):
    settings, hold = LAW_CASES[case]
    nominal, true = models
    c = SampledMamiController(settings=settings, model=nominal, true_model=true, period=1e-3, hold=hold)
    assert c.backend == "compiled", c.kernel_unavailable_reason
    traj = TrajectoryParameters()
    rng = np.random.default_rng(zlib.crc32(case.encode()))
    memory = np.zeros(c.memory_size)
    slices = c.diagnostics_slices()
    checked = refused = 0
    for _ in range(15):
        phi, phidot = random_state(nominal, rng)
        xs = plant_state(nominal, phi, phidot)
        t = float(rng.uniform(0.0, 1.9))
        desired = traj.evaluate(t, nominal.home_pose)
        ahead = traj.evaluate(t + 5e-4, nominal.home_pose)
        try:
            ref = c.python_period(t, xs, desired, ahead, memory)
        except AssumptionViolation:
            # The paper form's Assumption 1 fails at some states (docs/paper-errata.md §3.8):
            # the kernel must refuse them too, with the reference's error.
            with pytest.raises(AssumptionViolation):
                c.compute_period(t, xs, desired, ahead, memory)
            refused += 1
            continue
        act, diag, mem = c.compute_period(t, xs, desired, ahead, memory)
        close(act, ref[0])
        for sl in slices.values():  # each diagnostic at its own scale
            close(diag[sl], ref[1][sl], floor=1e-6)
        close(mem, ref[2])
        memory = ref[2]  # the estimator's sums accumulate over the samples
        checked += 1
    # The paper form with oracle bounds is refused at every state here (its alpha < 0 on
    # this mechanism); every other case is compared at most states.
    assert refused == 15 if case == "robust paper oracle" else checked >= 5


def test_estimator_is_excited_in_the_law_comparison(models):
    """The adaptive cases above compare the estimator's regression, not just its prior."""
    nominal, true = models
    c = SampledMamiController(settings=Adaptive(), model=nominal, period=1e-3)
    rng = np.random.default_rng(3)
    memory = np.zeros(c.memory_size)
    traj = TrajectoryParameters()
    for _ in range(4):
        phi, phidot = random_state(nominal, rng)
        xs = plant_state(nominal, phi, phidot)
        _, diag, memory = c.compute_period(0.5, xs, traj.evaluate(0.5, nominal.home_pose), None, memory)
    m_hat = diag[c.diagnostics_slices()["m_hat"]][0]
    assert m_hat != nominal.payload_mass  # the regression moved the estimate


def test_kernel_failures_raise_the_reference_errors(models):
    nominal, true = models
    c = SampledMamiController(settings=Robust(), model=nominal, true_model=true, period=1e-3)
    traj = TrajectoryParameters()
    desired = traj.evaluate(0.1, nominal.home_pose)
    xs = plant_state(nominal, np.zeros(6), np.zeros(6))
    bad = xs.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        c.compute_period(0.1, bad, desired)
    # A configuration whose loops cannot close: leg angles far outside the workspace.
    far = xs.copy()
    for i in nominal.phi_position_indices[:3]:
        far[i] = 2.5
    with pytest.raises(ClosureError, match="cannot close"):
        c.compute_period(0.1, far, desired)


def test_a_law_without_a_kernel_runs_the_python_path_and_says_so_once(models):
    from mami_drake.control.laws.task_space import FunctionLaw
    from mami_drake.control.sampled import LawNotCompiled

    @dataclasses.dataclass
    class MyLaw(Stabilizing):  # a user's plug-in with its own Python law: no kernel of its own
        name = "my_law_without_kernel"

        def build(self, model, *, true_model=None):
            return FunctionLaw(lambda step, desired, settings, t: np.asarray(step.bias, dtype=float), self)

    nominal, _ = models
    with pytest.warns(LawNotCompiled, match="my_law_without_kernel"):
        c = SampledMamiController(settings=MyLaw(), model=nominal, period=1e-3)
    assert c.backend == "python" and "no compiled kernel" in c.kernel_unavailable_reason
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", LawNotCompiled)  # once per process, not per controller
        SampledMamiController(settings=MyLaw(), model=nominal, period=1e-3)


def test_the_self_check_refuses_a_kernel_that_does_not_reproduce_drake(models):
    model = models[0]
    k = model.compiled_kernel()
    MF = k.MF.copy()
    MF[k.MI[K.H_F_MASS]] *= 2.0  # a wrong mass for the first body
    with pytest.raises(KernelUnavailable, match="do not reproduce"):
        MechanismKernel(MF, k.MI, model).check_tree()


@pytest.mark.parametrize("seed", range(3))
def test_exact_plant_compiled_derivative_is_the_reference(models, seed):
    from mami_drake.plants.exact import ReducedPlant

    _, true = models
    rng = np.random.default_rng(200 + seed)
    phi, phidot = random_state(true, rng)
    torque = rng.normal(scale=50.0, size=6)
    out = {}
    for compiled in (False, True):
        plant = ReducedPlant(true, compiled=compiled)
        ctx = plant.CreateDefaultContext()
        plant.SetPhiState(ctx, phi, phidot)
        plant.get_actuation_input_port().FixValue(ctx, torque)
        out[compiled] = (
            plant.EvalTimeDerivatives(ctx).CopyToVector(),
            plant.get_state_output_port().Eval(ctx),
        )
    assert plant._kernel is not None
    close(out[True][0], out[False][0])
    close(out[True][1], out[False][1])


def test_the_runner_loads_the_kernels_before_it_starts_workers(monkeypatch):
    """A process tree compiles the kernels at most once: the parent, before any worker."""
    import mami_drake.warmup as warmup
    from mami_drake.studies.runner import map_runs

    calls = []
    monkeypatch.setattr(warmup, "warm_up", lambda **kw: calls.append(kw) or 0.0)
    assert map_runs(abs, [-1, -2], processes=2) == [1, 2]
    assert len(calls) == 1
    assert map_runs(abs, [-3], processes=1) == [3] and len(calls) == 1  # no workers: nothing to load


def test_warm_up_says_when_it_compiles(monkeypatch):
    import io

    import mami_drake.kernels as kernels
    from mami_drake.warmup import warm_up

    out = io.StringIO()
    monkeypatch.setattr(kernels, "cache_is_warm", lambda: False)
    warm_up(announce=out)
    assert "compiling the controller kernels" in out.getvalue()
    out = io.StringIO()
    monkeypatch.setattr(kernels, "cache_is_warm", lambda: True)
    warm_up(announce=out)
    assert out.getvalue() == ""


def test_warm_up_compiles_only_the_laws_asked_for(monkeypatch):
    """A command that runs one law compiles that law's period only (each law's period is an
    entry point of its own, about a minute of CPU when cold); None keeps every law."""
    from mami_drake import warmup

    seen = []
    original = warmup.compiled_period
    monkeypatch.setattr(warmup, "compiled_period", lambda cls: seen.append(cls.name) or original(cls))
    warmup.warm_up(laws=("adaptive",))
    assert set(seen) == {"adaptive"}
    seen.clear()
    warmup.warm_up(laws=())
    assert seen == []
    seen.clear()
    warmup.warm_up()
    from mami_drake.control.laws import LAWS

    assert set(seen) == {name for name, c in LAWS.items() if getattr(c, "kernel", None) is not None}
    with pytest.raises(ValueError, match="no registered law named 'nope'"):
        warmup.warm_up(laws=("nope",))


def test_the_simulate_command_warms_up_its_own_law_only(monkeypatch):
    from mami_drake import cli, warmup

    class Stop(Exception):
        pass

    calls = []

    def record(**kw):
        calls.append(kw["laws"])
        raise Stop

    monkeypatch.setattr(warmup, "warm_up", record)
    for argv, laws in ((["simulate", "--controller", "adaptive", "--out", "x"], ("adaptive",)),
                       (["simulate", "--out", "x"], ("robust",)),
                       (["check", "some/log.npz"], ())):
        with pytest.raises(Stop):
            cli.main(argv)
        assert calls[-1] == laws


def test_is_cached_names_a_compiled_period():
    """is_cached reads numba's index of a period: True once it is compiled (this process
    compiled or loaded it), and never True for a function that was never compiled."""
    from mami_drake.control.period import compiled_period
    from mami_drake.kernels.jit import is_cached, njit

    kernels_warm = compiled_period(Robust)
    assert is_cached(kernels_warm) is True  # the session's warm_up compiled or loaded it

    @njit(cache=True)
    def never_called(x):
        return x

    assert is_cached(never_called) is False
    assert is_cached(object()) is None
