"""The end-point stage: an end-point sensor and loop between a scenario's controller and its plant.

:func:`~mami_drake.diagram.build_diagram` takes an optional :class:`EndpointStage` and wires,
with the scenario's own trajectory, controller and plant::

    encoders --> [MacroCompensation] --state--> controller --actuation--> EndpointLoop --> plant
                                                                            ^    ^
    plant state --> EndpointSensor --pose, valid--------------------------+    |
    trajectory ----------------------------------------desired-----------------+

- the controller reads the encoders, corrected for the deflection the nominal stiffness
  predicts (``compensation``: :class:`~mami_drake.control.macro_compensation.MacroCompensation`,
  which also gives the loop the nominal friction and rotor-inertia feed-forward);
- :class:`~mami_drake.control.endpoint_sensor.EndpointSensor` reads the plant's true state;
- :class:`~mami_drake.control.micro_loop.EndpointLoop` adds its correction to the law's
  torque and is the last stage before the plant; its ``period_torque`` is the law's payload
  estimator's ``applied_torque``, its ``payload_regression`` the estimator's
  ``endpoint_regression`` (when the estimator's regression is "endpoint"). Without a loop
  (``loop=None``) the law's torque goes to the plant unchanged and the sensor only observes.

Timing: each loop latches only its own correction at its 10 kHz samples and passes the torque
before it through (its ``actuation`` is a feedthrough of ``law_actuation``), so the law's sample
of t_k reaches the plant at t_k through the centring and the micro loop alike, as without the
stage (control/micro_loop.py, "Timing"); the end-point sensor's latency is the stage's only delay.

Two settings change the plant itself, not the scenario (the micro-stage study's cases and fault
rows): ``plant_actuation`` (an Actuation that replaces the scenario's, e.g. its friction
doubled) and ``locked_group`` (a joint group welded in the exact plant: the macro robot alone).
The stage's loggers sample at the sensor's period; :func:`~mami_drake.log.collect_log` puts
their rows in the log under ``endpoint_*`` (:func:`endpoint_log`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.primitives import LogVectorOutput

from mami_drake.control.endpoint_sensor import EndpointSensor, EndpointSensorSettings
from mami_drake.control.micro_loop import EndpointLoop, EndpointLoopSettings

__all__ = ["EndpointParts", "EndpointStage", "add_endpoint_stage", "endpoint_log"]


@dataclass(frozen=True)
class EndpointStage:
    """An end-point sensor and (optionally) an end-point loop, and what they change of the plant."""

    sensor: EndpointSensorSettings = EndpointSensorSettings()
    loop: EndpointLoopSettings | None = EndpointLoopSettings()
    """The end-point loop; None: the law's torque goes to the plant unchanged."""
    centering: EndpointLoopSettings | None = None
    """A second end-point loop before ``loop`` (e.g. a slow macro loop on the virtual end
    effector that keeps the micro joints near nominal); None: none."""
    compensation: object = None
    """The nominal :class:`~mami_drake.plants.transmission.Actuation` of the deflection and
    friction feed-forward (needs a loop); None: none."""
    plant_actuation: object = None
    """An :class:`~mami_drake.plants.transmission.Actuation` for the exact plant in place of the
    scenario's; None: the scenario's."""
    locked_group: str | None = None
    """A joint group ("micro") welded at its initial angles in the exact plant; None: none."""

    def __post_init__(self):
        from mami_drake.plants.transmission import Actuation

        if not isinstance(self.sensor, EndpointSensorSettings):
            raise ValueError(f"endpoint.sensor must be EndpointSensorSettings, got {self.sensor!r}")
        for name in ("loop", "centering"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, EndpointLoopSettings):
                raise ValueError(f"endpoint.{name} must be EndpointLoopSettings or None, got {v!r}")
        if self.centering is not None and self.loop is None:
            raise ValueError("endpoint.centering needs the end-point loop it runs before")
        for name in ("compensation", "plant_actuation"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, Actuation):
                raise ValueError(f"endpoint.{name} must be an Actuation or None, got {type(v).__name__}")
        if self.compensation is not None and self.loop is None:
            raise ValueError("endpoint.compensation needs an end-point loop (it feeds the loop's friction "
                             "feed-forward and reads the torque the loop applies)")
        if self.locked_group not in (None, "micro", "macro"):
            raise ValueError(f"endpoint.locked_group must be None, 'micro' or 'macro', got {self.locked_group!r}")


@dataclass
class EndpointParts:
    """The stage's systems and its loggers (one sample per sensor period)."""

    sensor: object
    loop: object
    compensation: object
    loggers: dict = field(default_factory=dict)
    """"true_pose", "desired", "state", "encoders" (the raw encoders' state), "loop" (its
    diagnostics, with a loop) -> VectorLogSink."""


def add_endpoint_stage(builder, stage: EndpointStage, *, scenario, controller, desired_port, state_port,
                       encoder_port, actuation_port, controller_model, plant_model, torque_limits) -> EndpointParts:
    """Wires ``stage`` between ``controller`` and the plant (module docstring): connects the
    controller's state input and the plant's actuation input."""
    s = scenario
    compensation = None
    encoders = encoder_port
    if stage.compensation is not None:
        from mami_drake.control.macro_compensation import MacroCompensation

        compensation = builder.AddSystem(MacroCompensation(model=controller_model, actuation=stage.compensation))
        compensation.set_name("macro_compensation")
        builder.Connect(encoder_port, compensation.motor_state_input)
        builder.Connect(desired_port, compensation.desired_input)
        builder.Connect(controller.actuation_output, compensation.law_actuation_input)  # rotor feedback
        encoders = compensation.link_state_output
    builder.Connect(encoders, controller.state_input)
    sensor = builder.AddSystem(EndpointSensor(settings=stage.sensor, model=plant_model, seed=s.seed))
    sensor.set_name("endpoint_sensor")
    builder.Connect(state_port, sensor.state_input)
    period = stage.sensor.period
    loop = None
    loggers = {}
    if stage.loop is not None:
        if abs(stage.loop.model_period - s.control.period) > 1e-12:
            raise ValueError(
                f"the end-point loop's model_period {stage.loop.model_period:g} s must be the law's control "
                f"period {s.control.period:g} s (the estimator regresses on the loop's period mean torque)"
            )
        loop = builder.AddSystem(
            EndpointLoop(settings=stage.loop, sensor=stage.sensor, model=controller_model,
                         torque_limits=torque_limits)
        )
        loop.set_name(f"endpoint_loop_{stage.loop.joints}")
        builder.Connect(encoders, loop.state_input)
        law_port = controller.actuation_output
        if stage.centering is not None:
            # The first loop adds its correction to the law's torque; the second reads the sum.
            first = builder.AddSystem(
                EndpointLoop(settings=stage.centering, sensor=stage.sensor, model=controller_model,
                             torque_limits=torque_limits)
            )
            first.set_name(f"endpoint_centering_{stage.centering.joints}")
            builder.Connect(encoders, first.state_input)
            builder.Connect(controller.actuation_output, first.law_actuation_input)
            builder.Connect(desired_port, first.desired_input)
            builder.Connect(sensor.pose_output, first.pose_input)
            builder.Connect(sensor.valid_output, first.valid_input)
            law_port = first.actuation_output
            builder.Connect(first.interval_actuation_output, loop.law_interval_input)
            loggers["centering"] = LogVectorOutput(first.diagnostics_output, builder, period)
        builder.Connect(law_port, loop.law_actuation_input)
        builder.Connect(desired_port, loop.desired_input)
        builder.Connect(sensor.pose_output, loop.pose_input)
        builder.Connect(sensor.valid_output, loop.valid_input)
        builder.Connect(loop.actuation_output, actuation_port)
        if compensation is not None:
            builder.Connect(loop.actuation_output, compensation.applied_input)
            builder.Connect(compensation.feedforward_output, loop.feedforward_input)
        if controller.applied_torque_input is not None:
            builder.Connect(loop.period_torque_output, controller.applied_torque_input)
        if getattr(controller, "endpoint_regression_input", None) is not None:
            builder.Connect(loop.payload_regression_output, controller.endpoint_regression_input)
        loggers["loop"] = LogVectorOutput(loop.diagnostics_output, builder, period)
    else:
        builder.Connect(controller.actuation_output, actuation_port)
    loggers["true_pose"] = LogVectorOutput(sensor.true_pose_output, builder, period)
    loggers["desired"] = LogVectorOutput(desired_port, builder, period)
    loggers["state"] = LogVectorOutput(state_port, builder, period)
    if encoder_port is not state_port:
        loggers["encoders"] = LogVectorOutput(encoder_port, builder, period)
    if compensation is not None:  # what the law reads (the deflection-corrected encoders), the feed-forward
        loggers["law_reading"] = LogVectorOutput(encoders, builder, period)
        loggers["feedforward"] = LogVectorOutput(compensation.feedforward_output, builder, period)
    for name, lg in loggers.items():
        lg.set_name(f"log_endpoint_{name}")
    return EndpointParts(sensor, loop, compensation, loggers)


def endpoint_log(parts: EndpointParts, context) -> dict:
    """The stage's rows: ``endpoint_t`` and one ``endpoint_<logger>`` array per logger."""
    logs = {k: lg.FindLog(context) for k, lg in parts.loggers.items()}
    out = {"endpoint_t": np.asarray(logs["true_pose"].sample_times(), dtype=float)}
    n = len(out["endpoint_t"])
    for name, lg in logs.items():
        out[f"endpoint_{name}"] = lg.data().T[:n]
    return out
