"""The compiled kernel on prismatic joints and joint springs: the industrial mechanism (a
SCARA carrying a flexure XY + theta stage: two prismatic micro joints and three flexure
springs with damping) and the same model closed by a passive slide and rod (a loop whose
passive coordinates are a prismatic and a revolute joint), against the Python path.

Tolerance: 1e-12 relative to each quantity's size (conftest.close), as tests/test_kernels.py:
the kernel and the reference compute the same quantities by different algorithms (the planar
chain walk against Drake's multibody recursions; the kernel's LU against LAPACK), so they agree
to rounding amplified by the conditioning of I* and of the closure Jacobian.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_model_step_is_the_reference, assert_period_is_the_python_period, close

from mami_drake.control.laws import Adaptive
from mami_drake.control.sampled import SampledMamiController
from mami_drake.kernels import compiled as K
from mami_drake.kernels.mechanism import KernelUnavailable, MechanismKernel
from mami_drake.mechanisms import load_mechanism
from mami_drake.mechanisms.generic import DrakeMechanism
from mami_drake.plants.exact import ReducedPlant
from mami_drake.trajectories import TrajectoryParameters

REPO = Path(__file__).resolve().parents[1]
FOLDER = REPO / "models" / "industrial"


@pytest.fixture(scope="module")
def mech() -> DrakeMechanism:
    return load_mechanism("industrial")


@pytest.fixture(scope="module")
def looped(tmp_path_factory) -> DrakeMechanism:
    """The industrial model closed by a passive slide along world x and a rod pinned to the
    plate's centre (tests/test_prismatic_mechanism.py's loop)."""
    from test_prismatic_mechanism import LOOP

    folder = tmp_path_factory.mktemp("looped_kernel")
    text = (FOLDER / "industrial_scara_stage.sdf").read_text()
    text = text.replace('<sdf version="1.9">', '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">')
    text = text.replace("  </model>", LOOP + "  </model>")
    (folder / "industrial_scara_stage.sdf").write_text(text)
    shutil.copy(FOLDER / "mechanism.yaml", folder / "mechanism.yaml")
    shutil.copy(FOLDER / "scara_strain_wave.actuation.yaml", folder)  # the description names it
    return DrakeMechanism.from_yaml(folder / "mechanism.yaml")


def _state(mech, rng, macro=0.4):
    """(phi, phidot) about phi0 inside the stroke: SCARA +-macro rad, stage +-0.8 mm / +-4 mrad
    (off the flexures' nominal, so the springs act), rates up to 1 rad/s, 20 mm/s, 0.1 rad/s."""
    scale = np.array([macro, macro, macro, 0.8e-3, 0.8e-3, 4e-3])
    rate = np.array([1.0, 1.0, 1.0, 0.02, 0.02, 0.1])
    return mech.phi0 + scale * rng.uniform(-1, 1, 6), rate * rng.uniform(-1, 1, 6)


def test_the_industrial_mechanism_packs(mech):
    kernel = mech.compiled_kernel()
    assert isinstance(kernel, MechanismKernel) and kernel is mech.compiled_kernel()
    assert kernel.MI[K.H_KIND] == K.KIND_PLANAR
    # Three flexure springs, damping on the three stage joints.
    assert kernel.MI[K.H_JFORCES] == 1 and kernel.MI[K.H_NSPRING] == 3
    nb = kernel.MI[K.H_NB]
    entries = kernel.MI[kernel.MI[K.H_I_CSTART] + nb]
    sign = kernel.MF[kernel.MI[K.H_F_CSIGN] : kernel.MI[K.H_F_CSIGN] + entries]
    assert np.count_nonzero(sign == 0.0) > 0  # prismatic entries in the chains


@pytest.mark.parametrize("seed", range(4))
def test_tree_dynamics_are_drakes_with_prismatic_joints(mech, seed):
    """M and C v at any configuration, not only inside the stroke: the sliders' Coriolis
    terms need the stage far out and turning fast to be of any size."""
    kernel = mech.compiled_kernel()
    plant = mech.plant
    ctx = plant.CreateDefaultContext()
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.0, 1.0, plant.num_positions())  # the sliders up to 1 m out
    v = rng.normal(size=plant.num_velocities())
    plant.SetPositionsAndVelocities(ctx, np.concatenate([q, v]))
    M, Cv = kernel.tree_dynamics(q, v)
    close(M, plant.CalcMassMatrix(ctx))
    close(Cv, plant.CalcBiasTerm(ctx))


@pytest.mark.parametrize("seed", range(6))
def test_model_step_of_the_industrial_mechanism_is_the_python_step(mech, seed):
    phi, phidot = _state(mech, np.random.default_rng(100 + seed))
    ref = assert_model_step_is_the_reference(mech, phi, phidot)
    # The springs and dampers are in N: at least the flexure's force at 0.8 mm scale matters.
    T_k = mech.joint_spring_force(phi, phidot)
    assert np.max(np.abs(T_k[3:5])) > 1.0  # [N]: k = 5e4-6e4 N/m times up to 0.8 mm
    reduced = mech.compiled_kernel().reduced_state(phi, phidot, mech.compiled_kernel().home_hint())
    assert reduced[0] == K.OK
    close(reduced[5], ref.bias)
    close(reduced[4], ref.inertia)


@pytest.mark.parametrize("seed", range(4))
def test_model_step_with_a_passive_prismatic_joint_in_a_loop(looped, seed):
    phi, phidot = _state(looped, np.random.default_rng(300 + seed), macro=0.15)
    assert_model_step_is_the_reference(looped, phi, phidot)


@pytest.mark.parametrize("seed", range(3))
def test_exact_plant_compiled_derivative_is_the_python_one(mech, seed):
    """The exact plant's derivative (closure, I*, N with the springs, the solve), compiled and
    Python, at the model's payload and 20 % heavier (a payload parameter change)."""
    rng = np.random.default_rng(400 + seed)
    phi, phidot = _state(mech, rng)
    torque = np.array([50.0, 30.0, 5.0, 40.0, -40.0, 0.5]) * rng.uniform(-1, 1, 6)
    for mass in (mech.payload_mass, 1.2 * mech.payload_mass):
        out = {}
        for compiled in (False, True):
            plant = ReducedPlant(mech, compiled=compiled)
            assert (plant._kernel is not None) == compiled
            ctx = plant.CreateDefaultContext()
            plant.SetPhiState(ctx, phi, phidot)
            plant.SetPayloadMass(ctx, mass)
            plant.get_actuation_input_port().FixValue(ctx, torque[mech.actuator_phi_indices])
            out[compiled] = (plant.EvalTimeDerivatives(ctx).CopyToVector(), plant.get_state_output_port().Eval(ctx))
        close(out[True][0], out[False][0])
        close(out[True][1], out[False][1])


def test_the_adaptive_law_compiled_is_its_python_reference(mech):
    true = mech.with_payload_mass(1.2 * mech.payload_mass)
    c = SampledMamiController(settings=Adaptive(), model=mech, true_model=true, period=1e-3, hold=1e-3)
    assert c.backend == "compiled", c.kernel_unavailable_reason
    rng = np.random.default_rng(11)
    memory = np.zeros(c.memory_size)
    traj = TrajectoryParameters(amplitude=0.05)
    for _ in range(6):
        phi, phidot = _state(mech, rng, macro=0.1)
        rs = mech.reduced_state(phi, phidot)
        xs = np.concatenate([rs.solution.q, rs.v])
        memory = assert_period_is_the_python_period(c, xs, memory, traj, mech.home_pose)


def test_the_industrial_scenario_runs_compiled():
    from mami_drake.scenario import load_scenario
    from mami_drake.simulation import build_diagram

    scenario = load_scenario(REPO / "models" / "scenarios" / "industrial.yaml")
    built = build_diagram(scenario.replace(motion={"duration": 0.01}))
    assert built.exact_plant is not None and built.exact_plant._kernel is not None
    assert built.sampled_controller.backend == "compiled", built.sampled_controller.kernel_unavailable_reason


def _tilted(tmp_path, joint: str, axis: str) -> DrakeMechanism:
    """The industrial mechanism with ``joint``'s axis replaced by ``axis`` (the SDF's xyz)."""
    text = (FOLDER / "industrial_scara_stage.sdf").read_text()
    start = text.index(f'<joint name="{joint}"')
    at = text.index("<xyz>", start)
    end = text.index("</xyz>", at)
    (tmp_path / "industrial_scara_stage.sdf").write_text(text[: at + 5] + axis + text[end:])
    shutil.copy(FOLDER / "mechanism.yaml", tmp_path / "mechanism.yaml")
    shutil.copy(FOLDER / "scara_strain_wave.actuation.yaml", tmp_path)  # the description names it
    return DrakeMechanism.from_yaml(tmp_path / "mechanism.yaml")


def test_a_joint_out_of_the_plane_is_refused_with_the_reason(tmp_path):
    """A slide tilted out of the plane (gravity does work on it: the planar kernel has no
    gravity term) is a valid mechanism for the Python path, but not for the kernel."""
    model = _tilted(tmp_path, "stage_x", "1 0 0.2")
    why = "prismatic joint stage_x does not slide in the plane of motion"
    with pytest.raises(KernelUnavailable) as info:
        model.compiled_kernel()
    message = str(info.value)
    assert message.startswith("mechanism 'industrial': ") and why in message, message
    assert "runs on the Python path" in message
    # The plant and the controller then run the Python path, and say why.
    assert ReducedPlant(model, compiled=True)._kernel is None
    c = SampledMamiController(settings=Adaptive(), model=model, period=1e-3)
    assert c.backend != "compiled" and why in c.kernel_unavailable_reason
