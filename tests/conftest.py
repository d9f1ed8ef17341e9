"""Shared fixtures and Drake-side helpers for the model tests.

The helpers here compute everything from Drake's tree (frames, Jacobians, bias terms)
and never from ``mami_drake.kinematics``, so the tests compare two independent
implementations of the same closed chain.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.multibody.tree import JacobianWrtVariable

from mami_drake import MamiModel

# Sampling box around home used throughout (docs/paper-errata.md §1: the micro range is +-0.5 rad;
# the large joints move the plate ~0.15 m at +-0.15 rad, far from any singularity).
LARGE_RANGE = 0.15
SMALL_RANGE = 0.3


@pytest.fixture(scope="session", autouse=True)
def _kernels_compiled():
    """Every law's compiled period, compiled (or loaded from numba's cache) once for the session,
    as a user's first command leaves them: a CLI test then sees only its own output, whatever
    order the tests run in (a command compiling a law prints one progress line first)."""
    from mami_drake.warmup import warm_up

    warm_up()


@pytest.fixture(scope="session")
def model() -> MamiModel:
    """The nominal model (SDF as committed, 30 kg plate), shared by all tests.

    Its plant context is overwritten whole by every dynamics call, so sharing it is safe.
    """
    return MamiModel()


def sample_phi(rng: np.random.Generator, n: int) -> np.ndarray:
    """n random actuated configurations in the box around home, shape (n, 6)."""
    large = rng.uniform(-LARGE_RANGE, LARGE_RANGE, size=(n, 3))
    small = rng.uniform(-SMALL_RANGE, SMALL_RANGE, size=(n, 3))
    return np.hstack([large, small])


def solve_by_continuation(model: MamiModel, phi: np.ndarray, steps: int = 4):
    """solve_closure at phi, walking from home in ``steps`` warm-started increments.

    The continuation keeps the solution on the home pose's assembly mode.
    """
    sol = model.solve_closure(model.phi0)
    for t in np.linspace(0.0, 1.0, steps + 1)[1:]:
        sol = model.solve_closure(t * np.asarray(phi), sol)
    return sol


@pytest.fixture(scope="session")
def reachable(model):
    """40 random reachable configurations near home with their closure solutions."""
    rng = np.random.default_rng(20240611)
    return [solve_by_continuation(model, phi) for phi in sample_phi(rng, 40)]


# ---------------------------------------------------------------------- Drake side
def drake_context(model: MamiModel, q, v=None):
    """A fresh context of the model's plant at (q, v)."""
    plant = model.plant
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, np.asarray(q))
    if v is not None:
        plant.SetVelocities(ctx, np.asarray(v))
    return ctx


def drake_loop_gaps(mami, plant, ctx) -> np.ndarray:
    """|p_W(tip_k) - p_W(vertex_k)| for legs 1..3 [m], by Drake's forward kinematics."""
    W = plant.world_frame()
    zero = np.zeros(3)
    return np.array(
        [
            np.linalg.norm(
                plant.CalcPointsPositions(ctx, tip, zero, W) - plant.CalcPointsPositions(ctx, vert, zero, W)
            )
            for tip, vert in zip(mami.tip_frames, mami.vertex_frames, strict=True)
        ]
    )


def drake_closure_jacobian(mami, plant, ctx, legs=(1, 2)) -> np.ndarray:
    """J_c: x-y rows of v-Jacobian of (tip_k - vertex_k) for the given 0-based legs."""
    W = plant.world_frame()
    zero = np.zeros(3)
    rows = []
    for k in legs:
        J_tip = plant.CalcJacobianTranslationalVelocity(
            ctx, JacobianWrtVariable.kV, mami.tip_frames[k], zero, W, W
        )
        J_vert = plant.CalcJacobianTranslationalVelocity(
            ctx, JacobianWrtVariable.kV, mami.vertex_frames[k], zero, W, W
        )
        rows.append((J_tip - J_vert)[:2])
    return np.vstack(rows)


def drake_closure_bias(mami, plant, ctx, legs=(1, 2)) -> np.ndarray:
    """Jdot_c v: x-y bias accelerations of (tip_k - vertex_k) at the context's v."""
    W = plant.world_frame()
    zero = np.zeros(3)
    rows = []
    for k in legs:
        a_tip = plant.CalcBiasTranslationalAcceleration(
            ctx, JacobianWrtVariable.kV, mami.tip_frames[k], zero, W, W
        )
        a_vert = plant.CalcBiasTranslationalAcceleration(
            ctx, JacobianWrtVariable.kV, mami.vertex_frames[k], zero, W, W
        )
        rows.append((a_tip - a_vert)[:2, 0])
    return np.concatenate(rows)


# ------------------------------------------------------------------ simulations
def simulate_sap(torque_phi_source, T: float, time_step: float, monitor=None):
    """Runs the SDF's SAP plant from home at rest under a torque source (phi order).

    ``torque_phi_source(builder, actuator_phi_indices)`` adds a system and returns its
    output port, already in the plant's actuator order. ``monitor(mami, plant_context)``
    is called after every step. Returns (mami, plant context at T).
    """
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder, EventStatus

    from mami_drake import AddMamiPlant, ModelParameters

    builder = DiagramBuilder()
    mami = AddMamiPlant(builder, ModelParameters(time_step=time_step))
    port = torque_phi_source(builder, mami.actuator_phi_indices())
    builder.Connect(port, mami.plant.get_actuation_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    if monitor is not None:

        def _monitor(root):
            monitor(mami, mami.plant.GetMyContextFromRoot(root))
            return EventStatus.Succeeded()

        simulator.set_monitor(_monitor)
    simulator.AdvanceTo(T)
    return mami, mami.plant.GetMyContextFromRoot(simulator.get_context())


def simulate_reduced(model, torque_phi_source, T: float, accuracy: float, phi=None, phidot=None):
    """Integrates ReducedPlant(model) with Drake's default error-controlled integrator.

    Returns (plant system, its context at T, simulator).
    """
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from mami_drake.plants.exact import ReducedPlant

    builder = DiagramBuilder()
    plant = builder.AddSystem(ReducedPlant(model))
    port = torque_phi_source(builder, model.mami.actuator_phi_indices())
    builder.Connect(port, plant.get_input_port(0))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = plant.GetMyContextFromRoot(simulator.get_mutable_context())
    if phi is not None:
        plant.SetPhiState(context, phi, phidot)
    integrator = simulator.get_mutable_integrator()
    integrator.set_target_accuracy(accuracy)
    simulator.AdvanceTo(T)
    return plant, plant.GetMyContextFromRoot(simulator.get_context()), simulator


def constant_torque(torque_phi):
    """A torque source factory for the simulate_* helpers (phi order in, plant order out)."""
    from pydrake.systems.primitives import ConstantVectorSource

    def add(builder, actuator_phi):
        src = builder.AddSystem(ConstantVectorSource(np.asarray(torque_phi, dtype=float)[actuator_phi]))
        return src.get_output_port()

    return add


# ------------------------------------------------------------------ Dask
@pytest.fixture(scope="session")
def dask_cluster():
    """A two-worker Dask cluster of real processes for the whole session, reached by its address.

    The kernels are loaded here first, so its workers load numba's cache instead of compiling.
    """
    from mami_drake.studies.runner import local_cluster
    from mami_drake.warmup import warm_up

    warm_up()
    with local_cluster(2) as cluster:
        yield cluster


# ---------------------------------------------------------------- compiled == reference
RTOL = 1e-12
"""Compiled against interpreted (or against Drake): rounding only, relative to each quantity's size."""


def close(a, b, rtol=RTOL, floor=1e-9):
    """max |a - b| <= rtol max(|b|_max, floor): rounding relative to the quantity's size (the
    floor keeps a quantity that is zero by construction from demanding an absolute 0)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    scale = max(float(np.max(np.abs(b))) if b.size else 0.0, floor)
    err = float(np.max(np.abs(a - b))) if b.size else 0.0
    assert err <= rtol * scale, (err, scale)


def assert_model_step_is_the_reference(model, phi, phidot):
    """The compiled kernel's model step at (phi, phidot) against the mechanism's Python
    ``step`` (and the quantities the laws derive from it), each at :func:`close`'s rounding
    tolerance. Returns the reference step."""
    from mami_drake.kernels import compiled as K

    kernel = model.compiled_kernel()
    ref = model.step(phi, phidot)
    out = kernel.step(phi, phidot, kernel.home_hint())
    assert out["status"] == K.OK
    I_m, N_m = model.payload_sensitivity(ref)
    phidot_l = phidot.copy()
    phidot_l[model.n_macro :] = 0.0
    for key, want in (
        ("inertia", ref.inertia),
        ("bias", ref.bias),
        ("G_tilde", ref.G_tilde),
        ("H_tilde_phidot", ref.H_tilde_phidot),
        ("q", ref.q),
        ("v", ref.v),
        ("I_m", I_m),
        ("N_m", N_m),
        ("h_ll", model.task_bias(ref, phidot_l)),
        ("U", np.concatenate([ref.actual.u, ref.virtual.u])),
        ("U_dot", np.concatenate([ref.actual.u_dot, ref.virtual.u_dot])),
    ):
        close(out[key], want)
    return ref


def assert_period_is_the_python_period(controller, xs, memory, trajectory, home_pose, t: float = 0.4):
    """One control period of ``controller`` (a SampledMamiController on its compiled path) at
    plant state ``xs`` against its Python reference period: the actuation and the memory at
    :func:`close`'s rounding tolerance, each diagnostic at the same with a 1e-6 floor (some are
    zero by construction). Returns the reference's new memory."""
    h = 5e-4  # the look-ahead the controller's hold compensation reads (half a 1 ms period)
    desired = trajectory.evaluate(t, home_pose)
    ahead = trajectory.evaluate(t + h, home_pose)
    ref = controller.python_period(t, xs, desired, ahead, memory)
    act, diag, mem = controller.compute_period(t, xs, desired, ahead, memory)
    close(act, ref[0])
    for sl in controller.diagnostics_slices().values():
        close(diag[sl], ref[1][sl], floor=1e-6)
    close(mem, ref[2])
    return ref[2]


@pytest.fixture(scope="module")
def models():
    """(the paper's mechanism at its nominal payload, the same with a 20 % heavier payload)."""
    from mami_drake.mechanisms import load_mechanism

    nominal = load_mechanism("parallel")
    return nominal, nominal.with_payload_mass(1.2 * nominal.payload_mass)
