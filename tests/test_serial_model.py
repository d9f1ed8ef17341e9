"""The serial-type MAMI model (models/serial/): committed file, sizes, conditioning, path, dynamics.

Everything is computed from Drake's tree (frames, Jacobians, mass matrix); the generator's
own planar kinematics is only compared against it.

Design bounds (tools/generate_serial_model.py, SerialGeometry):
- at home cond(G_l) = 4.63 < 5 and cond(G_s) = 60.1 < 65. G_s mixes w_z (1 rad/rad) with
  translations of ~5 cm/rad, so no 5 cm wrist gets below ~49; |det G_l| / |det G_s| = 320 is
  the ratio of the areas of the macro and micro joint triangles, (1.0 x 0.8) / (0.05 x 0.05).
- along the paper's path (micro at nominal) sigma_min(G_l) >= 0.435 > 0.4 (its value at home:
  the elbow only opens) and sigma_min(G_s) = 0.0288 > 0.025 (the wrist only translates).
- over the whole micro range (+-0.5 rad) sigma_min(G_s) > 0.015: the limits keep the wrist
  away from its singular (collinear) configurations.
"""

from __future__ import annotations

import importlib.util
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from pydrake.common.yaml import yaml_load
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

REPO = Path(__file__).resolve().parents[1]
FOLDER = REPO / "models" / "serial"
SDF = FOLDER / "mami_serial.sdf"

MACRO = ("macro_joint_1", "macro_joint_2", "macro_joint_3")
MICRO = ("micro_joint_1", "micro_joint_2", "micro_joint_3")
LINKS = ("macro_link_1", "macro_link_2", "macro_link_3", "micro_link_1", "micro_link_2", "micro_link_3")

COND_L_BOUND = 5.0
COND_S_BOUND = 65.0
PATH_SIGMA_L_BOUND = 0.4
PATH_SIGMA_S_BOUND = 0.025
RANGE_SIGMA_S_BOUND = 0.015

CONFIGS = {
    "continuous": MultibodyPlantConfig(time_step=0.0),
    "sap": MultibodyPlantConfig(time_step=1e-3, discrete_contact_approximation="sap"),
}


def _load_generator():
    """tools/generate_serial_model.py imported by path (tools/ is not a package)."""
    spec = importlib.util.spec_from_file_location(
        "generate_serial_model", REPO / "tools" / "generate_serial_model.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


gen = _load_generator()
GEOMETRY = gen.SerialGeometry()


def _build(config: MultibodyPlantConfig):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(config, builder)
    Parser(plant).AddModels(str(SDF))
    plant.Finalize()
    return builder, plant


@pytest.fixture(scope="module", params=list(CONFIGS))
def any_plant(request):
    return _build(CONFIGS[request.param])[1]


@pytest.fixture(scope="module")
def plant():
    return _build(CONFIGS["continuous"])[1]


def _context(plant, q, v=None):
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, np.asarray(q, dtype=float))
    if v is not None:
        plant.SetVelocities(ctx, np.asarray(v, dtype=float))
    return ctx


def plate_pose(plant, ctx) -> np.ndarray:
    """(x, y, theta) of the plate frame in the world."""
    X = plant.CalcRelativeTransform(ctx, plant.world_frame(), plant.GetFrameByName("plate"))
    R = X.rotation().matrix()
    return np.array([X.translation()[0], X.translation()[1], math.atan2(R[1, 0], R[0, 0])])


def task_jacobian(plant, ctx) -> np.ndarray:
    """Rows (w_z, v_x, v_y) of the plate frame's spatial velocity, columns v (= phidot)."""
    W = plant.world_frame()
    J = plant.CalcJacobianSpatialVelocity(
        ctx, JacobianWrtVariable.kV, plant.GetFrameByName("plate"), np.zeros(3), W, W
    )
    return J[[2, 3, 4], :]


def _sigma_min(G) -> float:
    return float(np.linalg.svd(G, compute_uv=False)[-1])


# --------------------------------------------------------------- the committed files
def test_committed_sdf_is_generator_output():
    assert SDF.read_text() == gen.build_sdf(GEOMETRY), (
        "models/serial/mami_serial.sdf differs from tools/generate_serial_model.py's output: rerun it"
    )


def test_sdf_is_strict_xml():
    """A strict parser accepts it (no "--" inside the opening comment, unlike tinyxml2's leniency)."""
    root = ET.parse(SDF).getroot()
    assert root.tag == "sdf" and root.find("model").get("name") == "mami_serial"
    assert "<mesh>" not in SDF.read_text()  # primitives only: no package lookup needed


def test_mechanism_description(plant):
    desc = yaml_load(filename=str(FOLDER / "mechanism.yaml"))
    assert desc == dict(
        name="serial",
        model="mami_serial.sdf",
        macro_joints=list(MACRO),
        micro_joints=list(MICRO),
        micro_nominal=[0.0, 0.0, 0.0],
        end_effector_frame="plate",
        payload_body="plate",
    )
    assert (FOLDER / desc["model"]).is_file()
    for name in desc["macro_joints"] + desc["micro_joints"]:
        assert plant.HasJointNamed(name), name
    assert plant.HasFrameNamed(desc["end_effector_frame"])
    assert plant.HasBodyNamed(desc["payload_body"])
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    for name, nominal in zip(desc["micro_joints"], desc["micro_nominal"], strict=True):
        i = plant.GetJointByName(name).position_start()
        assert lower[i] < nominal < upper[i]


# ----------------------------------------------------------------- sizes and limits
def test_sizes_order_and_limits(any_plant):
    plant = any_plant
    assert plant.num_positions() == 6 and plant.num_velocities() == 6
    assert plant.num_actuators() == 6
    assert plant.num_constraints() == 0  # a tree: no loop closures
    # Actuators in declaration order: macro 1..3 then micro 1..3, each on the q = v index.
    names = [plant.get_joint_actuator(i).joint().name() for i in plant.GetJointActuatorIndices()]
    assert names == list(MACRO + MICRO)
    for k, name in enumerate(MACRO + MICRO):
        joint = plant.GetJointByName(name)
        assert joint.type_name() == "revolute"
        np.testing.assert_array_equal(joint.revolute_axis(), [0.0, 0.0, 1.0])
        assert joint.position_start() == k and joint.velocity_start() == k
        np.testing.assert_array_equal(plant.MakeActuationMatrix()[:, k], np.eye(6)[k])
        if name in MICRO:
            # +-0.5 rad (SerialGeometry.micro_joint_limit), exact from the SDF.
            assert joint.position_lower_limits()[0] == -0.5
            assert joint.position_upper_limits()[0] == 0.5
        else:
            assert np.isinf(joint.position_lower_limits()[0]) and np.isinf(joint.position_upper_limits()[0])
    ctx = plant.CreateDefaultContext()
    np.testing.assert_array_equal(plant.GetPositions(ctx), np.zeros(6))  # zero = home
    np.testing.assert_allclose(plate_pose(plant, ctx), GEOMETRY.plate_home, atol=1e-14)


def test_masses_and_inertias(plant):
    ctx = plant.CreateDefaultContext()
    masses = GEOMETRY.macro_link_masses + GEOMETRY.micro_link_masses
    assert plant.CalcTotalMass(ctx) == pytest.approx(sum(masses) + GEOMETRY.plate_mass, rel=1e-15)
    for name, mass, length in zip(LINKS, masses, GEOMETRY.lengths, strict=True):
        M = plant.GetBodyByName(name).CalcSpatialInertiaInBodyFrame(ctx)
        assert M.get_mass() == pytest.approx(mass, rel=1e-15)
        np.testing.assert_allclose(M.get_com(), [length / 2, 0, 0], atol=1e-15)  # thin uniform bar
        I_cm = M.Shift(M.get_com()).CalcRotationalInertia().CopyToFullMatrix3()
        np.testing.assert_allclose(np.diag(I_cm), [0, 1, 1] * np.array(mass * length**2 / 12), rtol=1e-12)
    plate = plant.GetBodyByName("plate").CalcSpatialInertiaInBodyFrame(ctx)
    a = GEOMETRY.plate_side
    assert plate.get_mass() == GEOMETRY.plate_mass
    np.testing.assert_array_equal(plate.get_com(), np.zeros(3))  # frame origin = centre of mass
    # Uniform thin square: the unit inertia depends on its size only, so I scales with m.
    np.testing.assert_allclose(
        plate.get_unit_inertia().CopyToFullMatrix3(), np.diag([a**2 / 12, a**2 / 12, a**2 / 6]), rtol=1e-14
    )


# ---------------------------------------------------------------- conditioning at home
def test_home_conditioning(plant):
    G = task_jacobian(plant, plant.CreateDefaultContext())
    G_l, G_s = G[:, :3], G[:, 3:]
    assert np.linalg.cond(G_l) < COND_L_BOUND
    assert np.linalg.cond(G_s) < COND_S_BOUND
    L1, L2 = GEOMETRY.macro_link_lengths[:2]
    s1, s2 = GEOMETRY.micro_link_lengths[:2]
    # |det G| is twice the area of the joint-axis triangle: both arms bent 90 deg at joint 2.
    assert abs(np.linalg.det(G_l)) == pytest.approx(L1 * L2, rel=1e-12)
    assert abs(np.linalg.det(G_s)) == pytest.approx(s1 * s2, rel=1e-12)
    # The generator's planar kinematics (the numbers in the SDF's opening comment) agrees.
    margins = gen.design_margins(GEOMETRY)
    assert margins["cond_l"] == pytest.approx(np.linalg.cond(G_l), rel=1e-10)
    assert margins["cond_s"] == pytest.approx(np.linalg.cond(G_s), rel=1e-10)
    np.testing.assert_allclose(
        gen.chain_pose(GEOMETRY, np.zeros(6))["plate"], GEOMETRY.plate_home[:2], atol=1e-14
    )


def test_micro_range_keeps_wrist_regular(plant):
    """Anywhere in the +-0.5 rad micro box (macro at home) G_s stays far from singular."""
    rng = np.random.default_rng(7)
    lim = GEOMETRY.micro_joint_limit
    corners = np.array(np.meshgrid(*[[-lim, lim]] * 3)).reshape(3, -1).T
    samples = np.vstack([corners, rng.uniform(-lim, lim, size=(200, 3))])
    worst = min(
        _sigma_min(task_jacobian(plant, _context(plant, np.concatenate([np.zeros(3), qs])))[:, 3:])
        for qs in samples
    )
    assert worst > RANGE_SIGMA_S_BOUND


# --------------------------------------------------------------------- the paper path
def _solve_macro(plant, target, q_l):
    """Newton on the macro joints (micro at nominal) for the plate pose ``target``."""
    for _ in range(50):
        ctx = _context(plant, np.concatenate([q_l, np.zeros(3)]))
        err = target - plate_pose(plant, ctx)
        if np.linalg.norm(err) < 1e-13:
            return q_l, ctx
        G_l = task_jacobian(plant, ctx)[[1, 2, 0], :3]  # rows (x, y, theta)
        q_l = q_l + np.linalg.solve(G_l, err)
    raise AssertionError(f"macro IK did not converge at {target}: residual {np.linalg.norm(err)}")


def test_paper_path_reachable_and_regular(plant):
    home = plate_pose(plant, plant.CreateDefaultContext())
    q_l = np.zeros(3)
    sigma_l, sigma_s, peak = [], [], 0.0
    for s in gen.path_offsets(201):
        target = home + np.array([s, s, 0.0])
        q_l, ctx = _solve_macro(plant, target, q_l)
        G = task_jacobian(plant, ctx)
        sigma_l.append(_sigma_min(G[:, :3]))
        sigma_s.append(_sigma_min(G[:, 3:]))
        peak = max(peak, s)
        np.testing.assert_allclose(q_l, gen.macro_inverse(GEOMETRY, (s, s)), atol=1e-10)
    assert peak == pytest.approx(2 * gen.PATH_AMPLITUDE)  # the path reaches 0.3 m along each axis
    assert min(sigma_l) > PATH_SIGMA_L_BOUND
    assert min(sigma_s) > PATH_SIGMA_S_BOUND
    margins = gen.design_margins(GEOMETRY, samples=201)
    assert margins["path_sigma_l"] == pytest.approx(min(sigma_l), rel=1e-9)
    assert margins["path_sigma_s"] == pytest.approx(min(sigma_s), rel=1e-9)


# ------------------------------------------------------------------------ dynamics
def test_gravity_does_no_work(any_plant):
    plant = any_plant
    rng = np.random.default_rng(11)
    assert plant.gravity_field().gravity_vector()[2] < -9.0  # gravity is on, along -z
    for _ in range(10):
        ctx = _context(plant, rng.uniform(-math.pi, math.pi, 6))
        np.testing.assert_array_equal(plant.CalcGravityGeneralizedForces(ctx), np.zeros(6))
        assert plant.CalcPotentialEnergy(ctx) == pytest.approx(0.0, abs=1e-12)


def test_kinetic_energy_is_half_vMv(plant):
    rng = np.random.default_rng(3)
    for _ in range(5):
        v = rng.normal(size=6)
        ctx = _context(plant, rng.uniform(-math.pi, math.pi, 6), v)
        M = plant.CalcMassMatrix(ctx)
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M)[0] > 0
        assert plant.CalcKineticEnergy(ctx) == pytest.approx(0.5 * v @ M @ v, rel=1e-12)


def test_sap_simulation_runs():
    """1 s of the discrete SAP plant under small constant torques, from home at rest."""
    builder, plant = _build(CONFIGS["sap"])
    tau = np.array([1.0, 0.5, 0.2, 1e-3, 1e-3, 1e-3])  # [N m], actuator order
    source = builder.AddSystem(ConstantVectorSource(tau))
    builder.Connect(source.get_output_port(), plant.get_actuation_input_port())
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(1.0)
    ctx = plant.GetMyContextFromRoot(simulator.get_context())
    q, v = plant.GetPositions(ctx), plant.GetVelocities(ctx)
    assert np.isfinite(q).all() and np.isfinite(v).all()
    assert np.linalg.norm(q[:3]) > 1e-3  # it moved
    assert np.all(np.abs(q[3:]) < GEOMETRY.micro_joint_limit + 0.01)  # limits hold (SAP: compliant)
