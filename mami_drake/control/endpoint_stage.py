"""The end-point stage: what a scenario's ``endpoint`` group puts between the law and the plant.

:class:`EndpointStage` holds the stage's settings objects: the end-point sensor's, the loops'
and the compensation's nominal :class:`~mami_drake.plants.transmission.Actuation`.
:func:`stage_from_scenario` makes it from a scenario (``endpoint``, ``plant.welded``); a study
may pass its own (e.g. a plant actuation object that no file holds). The controller's side of
the stage is built by :func:`mami_drake.controller.make_controller` (law, compensation,
centring loop, last loop); the plant's side, the end-point sensor and the stage's loggers, by
:func:`add_endpoint_sensor`, which :func:`~mami_drake.diagram.build_diagram` calls::

    plant --encoders--------------------------------> controller --actuation--> plant
    plant state --> EndpointSensor --pose, valid, stamp--^

Timing: each loop latches only its own correction at its 10 kHz samples and passes the torque
before it through, so the law's sample of t_k reaches the plant at t_k (control/micro_loop.py,
"Timing"); the end-point sensor's latency is the stage's only delay. The loggers sample at the
sensor's period; :func:`~mami_drake.log.collect_log` puts their rows in the log under
``endpoint_*`` (:func:`endpoint_log`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.primitives import LogVectorOutput

from mami_drake.control.endpoint_sensor import EndpointSensor, EndpointSensorSettings
from mami_drake.control.micro_loop import EndpointLoopSettings

__all__ = ["EndpointParts", "EndpointStage", "add_endpoint_sensor", "endpoint_log", "stage_from_scenario"]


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


def stage_from_scenario(scenario, model) -> EndpointStage | None:
    """The end-point stage a scenario describes (``endpoint``, ``plant.welded``), or None
    without an end-point sensor.

    The compensation's nominal actuation is ``endpoint.compensation.actuation``, else the
    plant's file (``plant.actuation``, without ``plant.deviation``: what the controller does not
    know), its stiffness scaled by ``endpoint.compensation.stiffness_scale``. The loops cancel
    the transmission-error harmonics that this nominal names
    (:func:`~mami_drake.control.macro_compensation.transmission_error_harmonics`), where their
    ``transmission_error_cancellation`` is on."""
    e = scenario.endpoint
    if not e.sensor.enabled:
        return None
    nominal = nominal_actuation(scenario, model)

    def harmonics(loop):
        if nominal is None:
            return ()
        from mami_drake.control.macro_compensation import transmission_error_harmonics

        return transmission_error_harmonics(nominal, per_motor_turn=tuple(float(h) for h in loop.extra_harmonics))

    compensation = None
    if e.compensation.enabled:
        from mami_drake.plants.transmission import deviated_actuation

        if nominal is None:
            raise ValueError("endpoint.compensation needs an actuation file (endpoint.compensation.actuation or "
                             "plant.actuation); the plant's actuators are ideal")
        compensation = deviated_actuation(nominal, stiffness=e.compensation.stiffness_scale)
    return EndpointStage(
        sensor=e.sensor.settings(),
        loop=e.loop.settings(harmonics(e.loop)) if e.loop.enabled else None,
        centering=e.centering.settings(harmonics(e.centering)) if e.centering.enabled else None,
        compensation=compensation,
        locked_group=scenario.plant.welded,
    )


def nominal_actuation(scenario, model):
    """The controller's nominal :class:`~mami_drake.plants.transmission.Actuation` (see
    :func:`stage_from_scenario`), or None where it is the ideal actuators."""
    from mami_drake.plants.actuated import scenario_actuation

    path = scenario.endpoint.compensation.actuation
    if path is None:
        path = scenario.plant.actuation
    if path == "ideal":
        return None
    bare = scenario.replace(plant={"actuation": path, "deviation": {"stiffness": 1.0, "friction": 1.0,
                                                                    "transmission_error": 1.0,
                                                                    "transmission_error_phase": 0.0}})
    actuation = scenario_actuation(bare, model)
    return None if actuation.ideal else actuation


def add_endpoint_sensor(builder, stage: EndpointStage, *, seed: int, state_port, encoder_port, controller,
                        plant_model, extra_loggers=None) -> EndpointParts:
    """The plant's side of ``stage``: the end-point sensor on the plant's true state, its
    outputs to the controller's end-point inputs (when it reads them), and the stage's loggers."""
    sensor = builder.AddSystem(EndpointSensor(settings=stage.sensor, model=plant_model, seed=seed))
    sensor.set_name("endpoint_sensor")
    builder.Connect(state_port, sensor.state_input)
    if controller.endpoint_pose_input is not None:
        builder.Connect(sensor.pose_output, controller.endpoint_pose_input)
        builder.Connect(sensor.valid_output, controller.endpoint_valid_input)
        builder.Connect(sensor.stamp_output, controller.endpoint_stamp_input)
    period = stage.sensor.period
    loggers = {}
    if controller.centering_diagnostics_output is not None:
        loggers["centering"] = LogVectorOutput(controller.centering_diagnostics_output, builder, period)
    if controller.loop_diagnostics_output is not None:
        loggers["loop"] = LogVectorOutput(controller.loop_diagnostics_output, builder, period)
    loggers["true_pose"] = LogVectorOutput(sensor.true_pose_output, builder, period)
    loggers["desired"] = LogVectorOutput(controller.desired_output, builder, period)
    loggers["state"] = LogVectorOutput(state_port, builder, period)
    if encoder_port is not state_port:
        loggers["encoders"] = LogVectorOutput(encoder_port, builder, period)
    if controller.law_reading_output is not None:  # what the law reads (the corrected encoders), the feed-forward
        loggers["law_reading"] = LogVectorOutput(controller.law_reading_output, builder, period)
        loggers["feedforward"] = LogVectorOutput(controller.feedforward_output, builder, period)
    for name, lg in loggers.items():
        lg.set_name(f"log_endpoint_{name}")
    return EndpointParts(sensor, controller.loop, controller.compensation, loggers)


def endpoint_log(parts: EndpointParts, context) -> dict:
    """The stage's rows: ``endpoint_t`` and one ``endpoint_<logger>`` array per logger."""
    logs = {k: lg.FindLog(context) for k, lg in parts.loggers.items()}
    out = {"endpoint_t": np.asarray(logs["true_pose"].sample_times(), dtype=float)}
    n = len(out["endpoint_t"])
    for name, lg in logs.items():
        out[f"endpoint_{name}"] = lg.data().T[:n]
    return out
