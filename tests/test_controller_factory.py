"""The deployable controller (mami_drake.controller.make_controller) run outside the simulator.

A hand-written loop (what a robot's 1 kHz loop does: measure, update, apply) drives the
factory's controller through its ports around a SAP plant stepped on its own; the torques and
states equal simulate()'s bit for bit (the same kernel calls on the same inputs; 1e-12 is the
standard's bound for a fast path against its reference, and the loop is the same path).
"""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from mami_drake.controller import make_controller
from mami_drake.simulation import Scenario, initial_closure, simulate


def _hand_loop(s: Scenario):
    """The run of ``s`` on SAP with the controller driven by hand: (t, phi, torque, actuation)."""
    controller = make_controller(s)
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
    controller.state_input.FixValue(context, measured())
    controller.desired_input.FixValue(context, s.trajectory.evaluate(0.0, model.home_pose))
    if controller.desired_ahead_input is not None:
        controller.desired_ahead_input.FixValue(context, s.trajectory.evaluate(0.0, model.home_pose, 0.5 * h))
    controller.ExecuteInitializationEvents(context)
    state = controller.AllocateDiscreteVariables()
    slices = controller.diagnostics_slices()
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
        controller.state_input.FixValue(context, measured())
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
