"""The deployable controller: :func:`make_controller` builds a scenario's sampled controller.

The system a simulation runs (:func:`mami_drake.simulation.build_diagram` calls this factory)
is the one a robot's loop runs: a :class:`~mami_drake.control.sampled.SampledMamiController`
with the scenario's law, control period, hold compensation, torque limits and encoder models.

Ports (named; handles kept as attributes):

- ``state`` (input, ``controller.state_input``): the plant's full state (q, v) in the model's
  order; the controller reads phi, phidot (``model.measured``) and warm-starts its closure
  with the passive coordinates.
- ``desired`` (input): (u_d, u_d_dot, u_d_ddot) at the control instant,
  ``scenario.trajectory.evaluate(t, model.home_pose)``: the same formula at every t, past
  ``duration`` too, as the simulation's C++ source.
- ``desired_ahead`` (input, hold compensation only): the same at t + period / 2.
- ``encoder_noise`` (input, encoder noise only): the encoders' angle noise [rad].
- ``actuation`` (output): the torque to apply, already clipped to the torque limits (the
  estimator regresses on that clipped torque), in the plant's actuator order:
  ``actuation[i]`` drives ``phi[controller.actuator_phi_indices[i]]``.
- ``diagnostics`` (output): every logged quantity (``controller.diagnostics_slices()``).

A loop outside Drake's Simulator::

    controller = make_controller(scenario)
    context = controller.CreateDefaultContext()
    controller.state_input.FixValue(context, x0)
    controller.desired_input.FixValue(context, traj.evaluate(0.0, home))
    controller.ExecuteInitializationEvents(context)        # the held value before the first sample
    state = controller.AllocateDiscreteVariables()
    for k in range(n):
        torque = controller.actuation_output.Eval(context)  # send to the actuators
        ...                                                 # wait one period, measure x
        context.SetTime(t_k)
        controller.state_input.FixValue(context, x)
        controller.desired_input.FixValue(context, traj.evaluate(t_k, home))
        controller.CalcForcedDiscreteVariableUpdate(context, state)
        context.SetDiscreteState(state)

(tests/test_controller_factory.py runs this loop around a SAP plant and matches
:func:`~mami_drake.simulation.simulate` bit for bit.)
"""

from __future__ import annotations

__all__ = ["make_controller"]


def make_controller(scenario, *, models=None, offset: float = 0.0, initial_desired=None,
                    applied_torque_input: bool = False):
    """The sampled controller system of ``scenario`` (see the module docstring for its ports).

    Args:
        scenario: a :class:`~mami_drake.simulation.Scenario` whose wiring is sampled
            (``controller_backend`` "compiled" or "python", and on the exact plant
            ``controller_sampling`` "sampled").
        models: (controller's model, plant's model), default ``scenario.models()``; the
            plant's model is read only by a law with oracle bounds.
        offset: the first periodic sample's time [s] (a simulation's sampler timing; 0 on a
            robot).
        initial_desired: the desired motion at which the held value before the first sample is
            evaluated (at initialization); None: the ``desired`` input.
        applied_torque_input: declare the ``applied_torque`` input (the payload estimator
            regresses on it, e.g. an end-point loop's period torque, instead of its own torque).

    Raises:
        ValueError: the scenario's controller is not a sampled one (the "reference" backend or
            a continuous controller on the exact plant).
    """
    from mami_drake.control.sampled import SampledMamiController

    s = scenario
    if not s.sampled_wiring:
        raise ValueError(
            "make_controller needs a sampled controller: control.backend 'compiled' or 'python' and, on the "
            f"exact plant, control.sampling 'sampled' (got control.backend {s.control.backend!r}, "
            f"control.sampling {s.control.sampling!r})"
        )
    controller_model, plant_model = s.models() if models is None else models
    controller = SampledMamiController(
        settings=s.control.law,
        model=controller_model,
        true_model=plant_model,
        period=s.control.period,
        offset=offset,
        hold=s.control.period if s.compensates_hold else None,
        torque_limits=s.torque_limits(controller_model),
        sensors=s.sensors,
        backend="python" if s.control.backend == "python" else "compiled",
        initial_desired=initial_desired,
        applied_torque_input=applied_torque_input,
    )
    controller.set_name(f"{s.control.law.name}_controller")
    return controller
