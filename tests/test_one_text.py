"""Each law, the estimator, the encoders, the observer and the control period are written once:
the compiled function against the same text interpreted (:func:`mami_drake.kernels.jit.interpreted`,
its ``py_func`` with every compiled callee interpreted too), over seeded random states.

Tolerance: 1e-12 relative to each quantity's size. One text, so the operations are the same
in the same order; what can differ is LLVM's code generation against CPython's (numba's
``math`` and numpy's ufuncs, which can differ in the last bit for cos, sin, sqrt is exact), then
amplified by the conditioning of G~ and I* (cond ~1e3-1e4 here).
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from conftest import close

from mami_drake.control.laws import LAWS, Adaptive, Robust
from mami_drake.control.laws.params import LI_CONTROLLER_F, LI_CONTROLLER_I, law_head_size, pack_law_block
from mami_drake.control.period import compiled_period, control_period
from mami_drake.control.sampled import SampledMamiController
from mami_drake.control.sensors import Sensors
from mami_drake.kernels.jit import OK, interpreted
from mami_drake.trajectories import TrajectoryParameters


def states(model, rng, count):
    kernel = model.compiled_kernel()
    for _ in range(count):
        phi = model.phi0 + np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.02, 0.02, 3)])
        phidot = rng.normal(scale=0.5, size=6)
        out = kernel.step(phi, phidot, kernel.home_hint())
        assert out["status"] == OK
        rs = model.reduced_state(phi, phidot)
        yield out, np.concatenate([rs.solution.q, rs.v])


@pytest.mark.parametrize("name", list(LAWS))
def test_each_law_packs_its_own_parameters_after_the_shared_head(models, name):
    """The law block is (lambdas, P) then the law's own floats; LI says where the
    controller's blocks start, so the period reads past any law's block."""
    settings_class = LAWS[name]
    nominal, true = models
    settings = settings_class()
    LF, LI = pack_law_block(settings, nominal, true_model=true)
    own_f, own_i = settings_class.kernel.parameters(settings, nominal, true)
    m = nominal.task_dim
    assert LI[LI_CONTROLLER_F] == LF.size == law_head_size(m) + len(own_f)
    assert LI[LI_CONTROLLER_I] == LI.size
    np.testing.assert_array_equal(LF[law_head_size(m):], np.asarray(own_f, dtype=float))
    np.testing.assert_array_equal(LI[LI.size - len(own_i):], np.asarray(own_i, dtype=np.int64))


@pytest.mark.parametrize("name", list(LAWS))
def test_each_law_kernel_compiled_is_its_text_interpreted(models, name):
    settings_class = LAWS[name]
    settings = settings_class() if name != "robust" else Robust(bounds="interval")
    nominal, true = models
    law = settings.build(nominal, true_model=true)
    compiled = type(settings).kernel.function
    python = interpreted(compiled)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    traj = TrajectoryParameters()
    for out, _ in states(nominal, rng, 6):
        args = (out["G_tilde"], out["U"], out["U_dot"], out["H_tilde_phidot"], out["inertia"], out["bias"],
                out["I_m"], out["N_m"], out["h_ll"])
        desired = traj.evaluate(float(rng.uniform(0, 1.9)), nominal.home_pose)
        m_hat = float(nominal.payload_mass) * float(rng.uniform(0.85, 1.15))
        radius = 0.05 * m_hat
        got = compiled(law.LF, law.LI, *args, desired, m_hat, radius)
        want = python(law.LF, law.LI, *args, desired, m_hat, radius)
        assert got[0] == want[0] == OK
        for a, b in zip(got[1:4], want[1:4], strict=True):
            close(a, b)


def test_the_control_period_compiled_is_its_text_interpreted(models):
    """The whole period (encoders, estimator, model step, law, hold compensation) with the
    mechanism's kernel interpreted too: one text from the encoder to the torque."""
    nominal, _ = models
    c = SampledMamiController(settings=Adaptive(), model=nominal, period=1e-3, hold=1e-3,
                              sensors=Sensors(counts_per_revolution=2**20, velocity="filtered"))
    assert c.backend == "compiled", c.kernel_unavailable_reason
    period = compiled_period(Adaptive)
    python = interpreted(period)
    MF, MI, LF, LI = c.kernel
    rng = np.random.default_rng(5)
    traj = TrajectoryParameters()
    memory = np.zeros(c.memory_size)
    for k, (_, xs) in enumerate(states(nominal, rng, 4)):
        d = traj.evaluate(0.3 + 1e-3 * k, nominal.home_pose)
        ahead = traj.evaluate(0.3005 + 1e-3 * k, nominal.home_pose)
        noise = np.zeros(6)
        got = control_period(period, MF, MI, LF, LI, 0.3, xs, d, ahead, memory, noise)
        want = control_period(python, MF, MI, LF, LI, 0.3, xs, d, ahead, memory, noise)
        assert got[0] == want[0] == OK
        for a, b in zip(got[1:], want[1:], strict=True):
            close(a, b, floor=1e-6)
        memory = want[3]
    assert memory[0] == 1.0  # the estimator has seen samples: its regression ran


def test_the_observer_period_compiled_is_its_text_interpreted(models):
    nominal, _ = models
    c = SampledMamiController(settings=Adaptive(), model=nominal, period=1e-3,
                              sensors=Sensors(counts_per_revolution=2**20, velocity="observer"))
    period = compiled_period(Adaptive)
    python = interpreted(period)
    MF, MI, LF, LI = c.kernel
    rng = np.random.default_rng(6)
    traj = TrajectoryParameters()
    memory = np.zeros(c.memory_size)
    for k, (_, xs) in enumerate(states(nominal, rng, 3)):
        d = traj.evaluate(0.3 + 1e-3 * k, nominal.home_pose)
        got = control_period(period, MF, MI, LF, LI, 0.3, xs, d, d, memory, np.zeros(6))
        want = control_period(python, MF, MI, LF, LI, 0.3, xs, d, d, memory, np.zeros(6))
        assert got[0] == want[0] == OK
        for a, b in zip(got[1:], want[1:], strict=True):
            close(a, b, floor=1e-6)
        memory = want[3]
