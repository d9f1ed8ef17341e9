"""The deployable controller (mami_drake.controller.make_controller) run outside the project's plant.

- A hand-written loop (what a robot's 1 kHz loop does: measure, update, apply) drives the law
  alone through the factory's ports around a SAP plant stepped on its own; the torques and
  states equal simulate()'s bit for bit (the same kernel calls on the same inputs; 1e-12 is the
  standard's bound for a fast path against its reference, and the loop is the same path).
- The macro-micro controller (b) wired by hand around a bare SAP MultibodyPlant parsed from the
  SDF here, with an end-point sensor written here: the same as simulate() to 1e-12.
- The snippet of the module docstring runs for every law.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

import mami_drake.controller
from mami_drake.control.laws import LAWS
from mami_drake.controller import MamiControllerDiagram, make_controller
from mami_drake.simulation import Scenario, initial_closure, simulate


def _hand_loop(s: Scenario):
    """The run of ``s`` on SAP with the law driven by hand: (controller, t, phi, torque, actuation)."""
    controller = make_controller(s.replace(control={"desired_motion": "input"}))
    model, plant_model = s.models()
    h = s.plant.time_step
    builder = DiagramBuilder()
    sap = plant_model.AddToBuilder(builder, time_step=h)
    builder.ExportInput(sap.plant.get_actuation_input_port(), "actuation")
    plant_diagram = builder.Build()
    simulator = Simulator(plant_diagram)
    root = simulator.get_mutable_context()
    plant_context = sap.plant.GetMyMutableContextFromRoot(root)
    sap.plant.SetPositions(plant_context, initial_closure(s, model).q)

    def measured():
        return sap.plant.get_state_output_port().Eval(plant_context)

    context = controller.CreateDefaultContext()
    controller.encoders_input.FixValue(context, measured())
    controller.desired_input.FixValue(context, s.trajectory.evaluate(0.0, model.home_pose))
    if controller.desired_ahead_input is not None:
        controller.desired_ahead_input.FixValue(context, s.trajectory.evaluate(0.0, model.home_pose, 0.5 * h))
    controller.ExecuteInitializationEvents(context)
    state = context.get_discrete_state().Clone()
    slices = controller.law.diagnostics_slices()
    ts, phi, torque, actuation = [], [], [], []
    n = round(s.motion.duration / h)
    for k in range(n + 1):
        x = measured()
        ts.append(root.get_time())
        phi.append(model.measured(x).phi)
        torque.append(controller.diagnostics_output.Eval(context)[slices["torque"]])
        act = controller.actuation_output.Eval(context).copy()
        actuation.append(act)
        if k == n:
            break
        # The plant applies the torque over [t_k, t_k + h); then the controller sees x(t_k + h).
        # The simulation's sampler fires at t_k, one plant step before the state's time, with
        # the motion of the state's time: evaluate(t_k, shift=h), the diagram source's own
        # arithmetic (a robot's loop reads evaluate(t_state); it differs in the last bit).
        plant_diagram.get_input_port(0).FixValue(root, act)
        simulator.AdvanceTo((k + 1) * h)
        t_event = k * h  # the simulation's sample time: Drake's periodic event at k h
        context.SetTime(t_event + h)
        controller.encoders_input.FixValue(context, measured())
        controller.desired_input.FixValue(context, s.trajectory.evaluate(t_event, model.home_pose, shift=h))
        if controller.desired_ahead_input is not None:
            controller.desired_ahead_input.FixValue(
                context, s.trajectory.evaluate(t_event, model.home_pose, shift=h + 0.5 * s.control.period))
        controller.CalcForcedDiscreteVariableUpdate(context, state)
        context.SetDiscreteState(state)
    return controller, np.array(ts), np.array(phi), np.array(torque), np.array(actuation)


CASES = {
    "robust (the paper run)": dict(),
    "adaptive": dict(control={"law": "adaptive"}),
    # the macro limit below the feedback's peak (122 N m at 8 ms): the controller clips, and
    # the estimator regresses on the clipped torque
    "adaptive, macro torque saturated": dict(control={"law": "adaptive"}, limits={"torque_macro": 120.5}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_hand_written_loop_matches_simulate(case):
    s = Scenario(motion={"duration": 0.05}).replace(**CASES[case])
    controller, t, phi, torque, actuation = _hand_loop(s)
    log = simulate(s).log
    # the plant's simulator adds h per step, Drake's events take k h: rounding of the times
    np.testing.assert_allclose(t, log["t"], rtol=0, atol=1e-15)
    np.testing.assert_allclose(phi, log["phi"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(torque, log["torque"], rtol=0, atol=1e-12 * np.max(np.abs(log["torque"])))
    # actuation is the command clipped to the limits, in the actuators' order
    limits = log["torque_limit"]
    order = controller.actuator_phi_indices
    np.testing.assert_array_equal(actuation, np.clip(torque, -limits, limits)[:, order])
    if "saturated" in case:
        assert np.count_nonzero(log["saturated"]) >= 5 and not np.array_equal(actuation, torque[:, order])


# --------------------------------------------------------------------- (b) around a bare plant
class _TestSensor(LeafSystem):
    """The test's own end-point sensor: every ``period`` it stores the plate's pose f(phi) of the
    plant's state (the mechanism's closure kinematics: what an interferometer on the plate reads,
    without noise or quantization) with its time stamp; a reader sees the stored sample (one
    period of latency); always valid."""

    def __init__(self, model, period: float, nx: int):
        super().__init__()
        from mami_drake.control.endpoint_sensor import PoseKinematics

        self._kinematics = PoseKinematics(model)
        self.state_input = self.DeclareVectorInputPort("state", nx)
        self._s = self.DeclareDiscreteState(4)  # pose (3), stamp
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.period = period
        ticket = {self.discrete_state_ticket(self._s)}
        self.pose_output = self.DeclareVectorOutputPort(
            "pose", BasicVector(3), lambda c, o: o.SetFromVector(c.get_discrete_state(self._s).value()[:3]), ticket)
        self.stamp_output = self.DeclareVectorOutputPort(
            "stamp", BasicVector(1), lambda c, o: o.SetAtIndex(0, c.get_discrete_state(self._s).value()[3]), ticket)
        self.valid_output = self.DeclareVectorOutputPort("valid", BasicVector(1), lambda c, o: o.SetAtIndex(0, 1.0))

    def _pose(self, context):
        # The mechanism's forward kinematics at the plant's state, warm-started by its passive
        # coordinates (PoseKinematics: the fastest path the mechanism has). A cold-started closure
        # converges to other last bits (a few 1e-15 m), which the loops carry to 3e-12 rad in 0.3 s.
        return self._kinematics.evaluate(self.state_input.Eval(context))[0]

    def _update(self, context, state):
        state.get_mutable_vector(self._s).SetFromVector(np.append(self._pose(context), context.get_time()))

    def _initialize(self, context, state):
        state.get_mutable_vector(self._s).SetFromVector(np.append(self._pose(context),
                                                                  context.get_time() - self.period))


def _macro_micro_on_sap(duration: float) -> Scenario:
    """(b) on the SAP plant at 0.1 ms with ideal actuators (what a bare SDF plant is): the adaptive
    law, the centring loop and the micro loop on a noise-free, unquantized end-point sensor."""
    return Scenario(
        plant={"kind": "sap", "time_step": 1e-4, "actuation": "ideal"}, control={"law": "adaptive"},
        payload={"error": 0.0}, motion={"duration": duration},
        endpoint={"sensor": {"enabled": True, "noise": [0.0, 0.0, 0.0], "resolution": [0.0, 0.0, 0.0]},
                  "centering": {"enabled": True}, "loop": {"enabled": True, "bandwidth": 50.0}},
    )


@pytest.mark.slow
def test_b_drives_a_bare_sap_plant_with_a_sensor_written_here_as_simulate_does():
    """(b) for 0.3 s around a MultibodyPlant parsed here from the SDF (SAP, 0.1 ms, the model file's
    own plate: the same plant as simulate()'s at payload error 0) and _TestSensor: the plate's
    readings and the joints equal simulate()'s to 1e-12 (the same plant, sensor samples and
    controller calls). With the plate's inertia set in the context instead of parsed (a 20 %
    heavier plate) the joints differ by up to 5e-12 rad after 0.3 s: the two representations of one
    inertia round differently, not a different loop."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig

    from mami_drake.resources import models_dir

    s = _macro_micro_on_sap(0.3)
    model, plant_model = s.models()
    h = s.plant.time_step
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=h, discrete_contact_approximation="sap"), builder)
    parser = Parser(plant)
    parser.package_map().AddPackageXml(str(models_dir() / "package.xml"))  # the plate's mesh
    parser.AddModels(str(models_dir() / "mami_parallel.sdf"))
    plant.Finalize()
    nx = plant.num_positions() + plant.num_velocities()
    # The simulation's sampler timing on SAP (diagram._sampler_timing): the law fires one plant
    # step before each control instant and reads the motion of the state's time.
    controller = builder.AddSystem(make_controller(
        s, offset=s.control.period - h, desired_shift=h,
        initial_desired=s.trajectory.evaluate(0.0, model.home_pose) if not s.held else None))
    sensor = builder.AddSystem(_TestSensor(model, s.endpoint.sensor.period, nx))
    builder.Connect(plant.get_state_output_port(), controller.encoders_input)
    builder.Connect(plant.get_state_output_port(), sensor.state_input)
    builder.Connect(sensor.pose_output, controller.endpoint_pose_input)
    builder.Connect(sensor.valid_output, controller.endpoint_valid_input)
    builder.Connect(sensor.stamp_output, controller.endpoint_stamp_input)
    builder.Connect(controller.actuation_output, plant.get_actuation_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    pc = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(pc, initial_closure(s, model).q)
    assert plant.GetBodyByName("plate").default_mass() == plant_model.payload_mass  # the same plant
    simulator.Initialize()
    ts, poses, phis = [], [], []
    n = round(s.motion.duration / h)
    sc = sensor.GetMyContextFromRoot(context)
    for k in range(1, n + 1):
        simulator.AdvanceTo(k * h)
        ts.append(round(context.get_time() / h))
        # At k h the events of k h have not run yet: the sensor holds its sample of (k - 1) h.
        poses.append(sensor.pose_output.Eval(sc).copy())
        phis.append(model.measured(plant.get_state_output_port().Eval(pc)).phi)
    ref = simulate(s)
    rows = ref.endpoint
    ts = np.array(ts)
    # rows["pose"][i]: the sample taken at rows["t_pose"][i] (= the logger's time less h).
    at = np.searchsorted(ts, np.round(rows["t_pose"] / h).astype(int) + 1)
    np.testing.assert_array_equal(ts[at], np.round(rows["t_pose"] / h).astype(int) + 1)
    np.testing.assert_allclose(np.array(poses)[at], rows["pose"], rtol=0, atol=1e-12)
    # The joints at the logger's times: the whole closed loop is the same.
    at = np.searchsorted(ts, np.round(rows["t"] / h).astype(int))
    ok = at < len(ts)
    np.testing.assert_allclose(np.array(phis)[at[ok]], rows["phi"][ok], rtol=0, atol=1e-12)
    assert ref.metrics["endpoint"]["peak_position_error_after_settle"] <= 2e-6  # (b) meets the target here too


def test_the_factory_builds_every_controller_as_one_diagram_with_named_ports():
    """The law alone, (a) and (b) are each one MamiControllerDiagram: inputs the encoders, the
    end-point pose / validity / stamp with an end-point loop, the desired motion only when asked;
    the output the clipped actuation."""
    from mami_drake.scenario import load_scenario
    from mami_drake.studies.microstage import shipped_scenario_path

    law = make_controller(Scenario())
    assert isinstance(law, MamiControllerDiagram) and law.loop is None and law.endpoint_pose_input is None
    assert law.desired_input is None and law.desired_output is not None  # the planned motion inside
    for kind in ("macro_alone", "macro_micro"):
        s = load_scenario(shipped_scenario_path("parallel", kind))
        c = make_controller(s)
        names = {c.get_input_port(i).get_name() for i in range(c.num_input_ports())}
        assert names == {"encoders", "endpoint_pose", "endpoint_valid", "endpoint_stamp"}, kind
        assert c.actuation_output.size() == c.model.n_phi
        assert (c.centering is not None) == (kind == "macro_micro") and c.compensation is not None
    inp = make_controller(Scenario(plant={"kind": "exact"}, control={"desired_motion": "input", "law": "adaptive"}))
    assert inp.desired_input is not None and inp.desired_ahead_input is not None  # hold compensation


def test_a_stale_or_future_endpoint_reading_is_a_dropout():
    from mami_drake.controller import EndpointFreshness

    f = EndpointFreshness(latency=1e-4, period=1e-4)
    ctx = f.CreateDefaultContext()
    f.valid_input.FixValue(ctx, [1.0])
    for t, stamp, expected in ((1.0, 1.0 - 1e-4, 1.0), (1.0, 1.0 - 2e-4, 0.0), (1.0, 1.0 + 1e-4, 0.0),
                               (1.0, 1.0 - 1.4e-4, 1.0)):
        ctx.SetTime(t)
        f.stamp_input.FixValue(ctx, [stamp])
        assert f.valid_output.Eval(ctx)[0] == expected, (t, stamp)
    f.valid_input.FixValue(ctx, [0.0])
    f.stamp_input.FixValue(ctx, [1.0 - 1e-4])
    assert f.valid_output.Eval(ctx)[0] == 0.0


def _docstring_snippet() -> str:
    """The loop of mami_drake.controller's docstring, as code (its ``...`` lines are the robot's part)."""
    doc = mami_drake.controller.__doc__
    block = doc.split("A loop outside Drake's Simulator")[1].split("::\n", 1)[1].split("\n(")[0]
    lines = [line[4:] for line in block.splitlines() if line.strip()]
    code = "\n".join(line for line in lines if not line.strip().startswith("..."))
    return re.sub(r"\s+# .*", "", code)


@pytest.mark.parametrize("law", list(LAWS))
def test_the_documented_loop_runs_for_every_law(law):
    """The docstring's snippet, run as written for each registered law (the plant replaced by
    holding the encoders at the initial state): it runs, and gives finite torques within the limits."""
    s = Scenario(control={"law": law, "desired_motion": "input"}, motion={"duration": 0.01})
    code = _docstring_snippet()
    n = 5
    env = {"scenario": s, "n": n}
    exec(code, env)  # noqa: S102 (the project's own docstring)
    torque = env["torque"]
    limits = env["controller"].torque_limits[list(env["controller"].actuator_phi_indices)]
    assert np.all(np.isfinite(torque)) and np.all(np.abs(torque) <= limits + 1e-12)
    assert math.isclose(env["context"].get_time(), (n - 1) * s.control.period)
