"""The industrial SCARA + flexure XY-theta stage (models/industrial/): file, home, Jacobians, stroke.

Design numbers (tools/generate_industrial_model.py, IndustrialGeometry; docs/industrial_mechanism.md):
- at home the plate's centre is the world origin and its yaw 0, with the stage centred.
- G_s is the identity at home and, since the stage's theta axis passes through the plate's
  centre and its x, y axes turn with the quill, an orthogonal block diag(R(quill), 1) at every
  configuration: cond(G_s) = 1 to rounding.
- G_l at home: the planar 3R Jacobian of a 0.4 + 0.3 m arm with the elbow at 90 deg, cond 9.32
  (its rows mix m/rad and rad/rad; bound 9.5); along the paper's path sigma_min(G_l) >= 0.178.
- stroke: the stage's joint limits +-1 mm, +-1 mm, +-5 mrad, enforced by the SAP plant.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from mami_drake.mechanisms import load_mechanism
from mami_drake.mechanisms.generic import DrakeMechanism

REPO = Path(__file__).resolve().parents[1]
FOLDER = REPO / "models" / "industrial"
SDF = FOLDER / "industrial_scara_stage.sdf"

# Rounding of Drake's kinematics on quantities of order 1: ~1e-16 relative; 1e-12 leaves room.
EXACT = 1e-12
COND_L_BOUND = 9.5
PATH_SIGMA_L_BOUND = 0.175


def _load_generator():
    spec = importlib.util.spec_from_file_location(
        "generate_industrial_model", REPO / "tools" / "generate_industrial_model.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def gen():
    return _load_generator()


@pytest.fixture(scope="module")
def mech() -> DrakeMechanism:
    return load_mechanism("industrial")


def test_committed_model_is_the_generators_output(gen):
    assert SDF.read_text() == gen.build_sdf(gen.IndustrialGeometry()), (
        "models/industrial/industrial_scara_stage.sdf differs from tools/generate_industrial_model.py's output: "
        "rerun the generator"
    )


def test_loads_by_name_with_the_papers_split(mech):
    assert mech.name == "industrial"
    assert (mech.n_macro, mech.n_micro, mech.task_dim) == (3, 3, 3)
    assert mech.actuator_names == ("scara_joint_1", "scara_joint_2", "scara_joint_3", "stage_x", "stage_y",
                                   "stage_theta")
    assert mech.prismatic_joints == ("stage_x", "stage_y")
    assert mech.payload_body_name == "plate" and mech.payload_mass == 2.0
    # Effort limits of the model file, per joint: the SCARA's are its CHA-25A / 20A / 14A-class
    # actuators' maximum torques (157 / 56 / 18 N m, docs/industrial_mechanism.md), the stage's
    # its voice coils' 100 N, 100 N and 2 N m; the largest of each group is the group's default.
    np.testing.assert_array_equal(mech.effort_limits, [157.0, 56.0, 18.0, 100.0, 100.0, 2.0])
    assert mech.default_torque_limits == (157.0, 100.0)


def test_a_scenario_applies_each_joints_own_limit(mech):
    """With no group limit set, each joint gets its own effort limit (not its group's largest:
    the quill is not given the shoulder's 157 N m, nor the rotary voice coil the linear ones'
    100 N); a group limit the scenario sets replaces that group's."""
    from mami_drake.simulation import Scenario

    np.testing.assert_array_equal(Scenario(mechanism="industrial").torque_limits(mech), mech.effort_limits)
    s = Scenario(mechanism="industrial", limits={"torque_macro": 30.0})
    np.testing.assert_array_equal(s.torque_limits(mech), [30.0, 30.0, 30.0, 100.0, 100.0, 2.0])


def test_home_is_the_world_origin(mech, gen):
    np.testing.assert_allclose(mech.home_pose, [0.0, 0.0, 0.0], atol=EXACT)
    np.testing.assert_allclose(mech.solve_closure(mech.phi0).pose, [0.0, 0.0, 0.0], atol=EXACT)
    geometry = gen.IndustrialGeometry()
    assert math.isclose(geometry.reach_home, 0.5, rel_tol=EXACT)  # sqrt(0.4^2 + 0.3^2), elbow at 90 deg


def test_jacobians_at_home(mech, gen):
    step = mech.step(mech.phi0, np.zeros(6))
    G_l, G_s = step.actual.G_l, step.actual.G_s
    np.testing.assert_allclose(G_s, np.eye(3), atol=EXACT)
    # The generator's planar Jacobian (rows v_x, v_y, w_z) from the joint axes.
    points = gen.macro_points(gen.IndustrialGeometry(), np.zeros(3))["joints"]
    r = -points  # the plate's centre (origin) minus each axis
    G_ref = np.vstack([-r[:, 1], r[:, 0], np.ones(3)])
    np.testing.assert_allclose(G_l, G_ref, atol=EXACT)
    assert 9.0 < np.linalg.cond(G_l) < COND_L_BOUND
    # The virtual Jacobian is the actual one at phi_s = phi_s0 = 0 (Eq. 40): [G_l 0].
    np.testing.assert_allclose(step.virtual.G[:, :3], G_l, atol=EXACT)


def test_G_s_is_orthogonal_over_the_stroke(mech):
    rng = np.random.default_rng(11)
    for _ in range(5):
        phi = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-1, 1, 2) * 1e-3, rng.uniform(-5, 5, 1) * 1e-3])
        G_s = mech.step(phi, np.zeros(6)).actual.G_s
        np.testing.assert_allclose(G_s.T @ G_s, np.eye(3), atol=EXACT)
        yaw = phi[0] + phi[1] + phi[2]  # the quill's yaw: the stage's x, y axes turn with it
        np.testing.assert_allclose(G_s[:2, 0], [math.cos(yaw), math.sin(yaw)], atol=EXACT)


def test_paper_path_is_well_conditioned(mech, gen):
    margins = gen.design_margins(gen.IndustrialGeometry())
    lo, hi = margins["elbow_deg"]
    assert 80.0 < lo < hi < 100.0
    sigma = []
    hint = None
    for s in gen.path_offsets(41):
        sol = mech.inverse(np.array([s, s, 0.0]), hint=hint)
        hint = sol
        G_l = mech.step(sol.phi, np.zeros(6), sol).actual.G_l
        sigma.append(np.linalg.svd(G_l, compute_uv=False)[-1])
    assert min(sigma) >= PATH_SIGMA_L_BOUND
    # The generator's planar model samples the path more finely (401 points): same minimum
    # to the difference the coarser sampling makes (the minimum lies at the path's far end,
    # sampled by both).
    assert abs(min(sigma) - margins["path_sigma_l"]) < 1e-9


def test_stroke_limits_and_the_sap_stop(mech):
    np.testing.assert_array_equal(mech.phi_lower[3:], [-1e-3, -1e-3, -5e-3])
    np.testing.assert_array_equal(mech.phi_upper[3:], [1e-3, 1e-3, 5e-3])
    # The stage's x voice coil at its 100 N peak: its flexure (6e4 N/m) alone would stop it
    # at 1.67 mm; the SAP plant's joint limit stops it at its 1 mm stroke.
    builder = DiagramBuilder()
    sap = mech.AddToBuilder(builder, time_step=1e-3)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ctx = sap.plant.GetMyContextFromRoot(simulator.get_mutable_context())
    u = np.zeros(6)
    u[list(mech.actuator_phi_indices).index(3)] = 100.0
    sap.plant.get_actuation_input_port().FixValue(ctx, u)
    simulator.AdvanceTo(0.5)
    q = sap.plant.GetPositions(ctx)
    x = q[mech.plant.GetJointByName("stage_x").position_start()]
    # SAP's joint limits are stiff but compliant constraints: within 2 % of the stop.
    assert 0.98e-3 < x < 1.02e-3, x


def test_the_industrial_scenario_follows_the_papers_motion():
    """models/scenarios/industrial.yaml's first 0.3 s (the error's peak is at 0.1 s, the
    first hold's transient: 8.5 um over the whole 2 s run, docs/industrial_mechanism.md)."""
    from mami_drake.analysis import check_lyapunov_log
    from mami_drake.scenario import load_scenario
    from mami_drake.simulation import simulate

    scenario = load_scenario(REPO / "models" / "scenarios" / "industrial.yaml")
    assert (scenario.mechanism, scenario.plant.kind, scenario.control.law.name) == ("industrial", "exact", "adaptive")
    assert (scenario.motion.amplitude, scenario.motion.frequency, scenario.motion.duration) == (0.15, 0.5,
        2.0)  # the paper's
    r = simulate(scenario.replace(motion={"duration": 0.3}))
    m = r.metrics
    # Micron tracking on the rigid exact plant: the same order as the paper's mechanism
    # under the same law (8.4 / 10.7 um over 2 s); 20 um is twice that.
    assert m["peak_position_error"] < 20e-6, m["peak_position_error"]
    # The stage stays well inside its +-1 mm stroke (the micro loop has room to work).
    assert np.max(np.abs(r.log["phi"][:, 3:5])) < 0.05e-3
    assert check_lyapunov_log(r.log, r.scenario.gains).holds  # Theorem 1's bound on this run
    assert m["time_in_saturation_s"] == 0.0
