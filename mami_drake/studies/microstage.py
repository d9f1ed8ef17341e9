"""What the micro stage buys: the macro robot alone against the macro-micro pair, same sensors.

Every case runs the paper's motion on the same plant, with the same sensors (joint encoders
for the 1 kHz law, the end-point sensor for the fast loop), the same torque limits and the
same control-rate budget (a 1 kHz law and a 10 kHz end-point loop):

- ``macro_alone``: the micro joints held at nominal by a stiff joint servo, the 1 kHz law on
  the encoders, and an end-point loop on the macro joints at its best stable bandwidth;
- ``macro_micro``: the same 1 kHz law, and the 10 kHz micro loop on the end-point sensor
  driving the micro joints (:class:`~mami_drake.control.micro_loop.EndpointLoop`);
- the paper's laws alone (no end-point loop) on the same wiring.

:func:`build_microstage_diagram` wires one case; :func:`run_case` runs it and measures it;
:func:`run_study` (``mami-drake microstage --out DIR``) writes the table, the logs' summaries
and the figures that the README section "What the micro stage buys" quotes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from mami_drake.control.endpoint_sensor import EndpointSensor, EndpointSensorSettings
from mami_drake.control.micro_loop import EndpointLoop, EndpointLoopSettings
from mami_drake.simulation import Scenario, check_before_run, make_simulator

__all__ = ["MicrostageCase", "CaseResult", "build_microstage_diagram", "run_case", "run_study", "study_cases"]

SETTLE_TIME = 0.2
"""The targets count the error after the first 0.2 s (issue: Deliver 6 (b))."""


@dataclass(frozen=True)
class MicrostageCase:
    """One run: the scenario (plant, law, payload error, motion), the end-point sensor and loop."""

    name: str
    scenario: Scenario
    loop: EndpointLoopSettings | None = EndpointLoopSettings()
    """The end-point loop; None: the law's torque goes to the plant unchanged."""
    sensor: EndpointSensorSettings = EndpointSensorSettings()
    label: str = ""

    def __post_init__(self):
        if not isinstance(self.scenario, Scenario):
            raise ValueError(f"scenario must be a Scenario, got {self.scenario!r}")
        if self.scenario.motion.duration <= SETTLE_TIME:
            raise ValueError(
                f"the duration {self.scenario.motion.duration:g} s must be longer than the {SETTLE_TIME:g} s the "
                "targets start at"
            )
    compensation: bool = False
    """Deflection feed-forward from the nominal stiffness and friction feed-forward from the
    nominal friction model (:class:`~mami_drake.control.macro_compensation.MacroCompensation`),
    for the law and the loop (needs ``actuation`` and a loop)."""
    controller_stiffness_scale: float = 1.0
    """The compensation's stiffness over the plant's (fault: +-30 % off)."""
    plant_friction_scale: float = 1.0
    """The plant's friction over the compensation's nominal (fault: doubled)."""
    actuation: str | None = None
    """The macro robot as it is built: an actuation file (e.g. the size-32 strain-wave gear
    defaults, :func:`~mami_drake.plants.transmission.strain_wave_32_path`) for the exact
    plant's :class:`~mami_drake.plants.actuated.ActuatedPlant`; None: the paper's ideal
    actuators (ReducedPlant)."""


@dataclass
class BuiltMicrostage:
    diagram: object
    plant: object
    controller: object
    sensor: object
    loop: object
    loggers: dict
    controller_model: object
    plant_model: object
    extras: dict = field(default_factory=dict)


def _encoder_port(plant, state_port):
    """The plant's motor-side state where it has one (compliant macro joints), else its state."""
    if plant.HasOutputPort("motor_state"):
        return plant.GetOutputPort("motor_state")
    return state_port


def scaled_actuation(actuation, *, stiffness: float = 1.0, friction: float = 1.0):
    """``actuation`` with every compliance ``stiffness`` times stiffer (slopes and limit torques
    scaled: the same deflection breakpoints) and every friction torque ``friction`` times larger."""
    import dataclasses

    if stiffness == 1.0 and friction == 1.0:
        return actuation
    joints = []
    for j in actuation.joints:
        c, f = j.compliance, j.friction
        if c.active and stiffness != 1.0:
            c = dataclasses.replace(c, stiffness=tuple(stiffness * k for k in c.stiffness),
                                    limit_torques=tuple(stiffness * t for t in c.limit_torques))
        if f.active and friction != 1.0:
            f = dataclasses.replace(f, coulomb=friction * f.coulomb,
                                    static=None if f.static is None else friction * f.static,
                                    viscous=friction * f.viscous)
        joints.append(dataclasses.replace(j, compliance=c, friction=f))
    return dataclasses.replace(actuation, joints=tuple(joints))


def build_microstage_diagram(case: MicrostageCase) -> BuiltMicrostage:
    """The diagram of one case: trajectory, the 1 kHz law, the end-point sensor and loop, the plant."""
    from mami_drake.control.sampled import SampledMamiController
    from mami_drake.diagram import _add_plant
    from mami_drake.trajectories import PaperTrajectorySource

    s = case.scenario
    if s.plant.kind != "exact":
        raise ValueError(f"the micro-stage study runs on the exact plant, got plant={s.plant.kind!r}")
    builder = DiagramBuilder()
    controller_model, plant_model = s.models()
    limits = s.torque_limits(controller_model)
    hold = s.control.period if s.compensates_hold else None
    shifts = {"desired": 0.0}
    if hold is not None:
        shifts["desired_ahead"] = 0.5 * hold
    traj = PaperTrajectorySource(builder, s.trajectory, controller_model.home_pose, shifts)
    controller = builder.AddSystem(
        SampledMamiController(
            settings=s.control.law, model=controller_model, true_model=plant_model, period=s.control.period,
            hold=hold, torque_limits=limits, sensors=s.sensors, applied_torque_input=case.loop is not None,
            backend="python" if s.control.backend == "python" else "compiled",
        )
    )
    controller.set_name(f"{s.control.law.name}_controller")
    if case.actuation is None:
        parts = _add_plant(builder, s, controller_model, plant_model, None)
        plant, state_port, actuation_port, extras = parts.plant, parts.state_port, parts.actuation_port, {}
    else:
        from mami_drake.plants.actuated import ActuatedPlant
        from mami_drake.plants.transmission import load_actuation
        from mami_drake.simulation import initial_phi

        plant = builder.AddSystem(
            ActuatedPlant(
                plant_model,
                scaled_actuation(load_actuation(case.actuation, plant_model), friction=case.plant_friction_scale),
                default_phi=initial_phi(s, controller_model), compiled=s.control.backend == "compiled",
            )
        )
        plant.set_name("actuated_plant")
        state_port, actuation_port, extras = plant.GetOutputPort("state"), plant.GetInputPort("actuation"), {}
    encoders = _encoder_port(plant, state_port)
    compensation = None
    if case.compensation:
        from mami_drake.control.macro_compensation import MacroCompensation
        from mami_drake.plants.transmission import load_actuation

        if case.actuation is None or case.loop is None:
            raise ValueError("compensation needs an actuation file and an end-point loop")
        nominal = scaled_actuation(load_actuation(case.actuation, controller_model),
                                   stiffness=case.controller_stiffness_scale)
        compensation = builder.AddSystem(MacroCompensation(model=controller_model, actuation=nominal))
        compensation.set_name("macro_compensation")
        builder.Connect(encoders, compensation.motor_state_input)
        encoders_raw, encoders = encoders, compensation.link_state_output
    builder.Connect(traj.outputs["desired"], controller.desired_input)
    if hold is not None:
        builder.Connect(traj.outputs["desired_ahead"], controller.desired_ahead_input)
    builder.Connect(encoders, controller.state_input)
    sensor = builder.AddSystem(EndpointSensor(settings=case.sensor, model=plant_model, seed=s.seed))
    sensor.set_name("endpoint_sensor")
    builder.Connect(state_port, sensor.state_input)
    loop = None
    loggers = {}
    period = case.sensor.period
    if case.loop is not None:
        loop = builder.AddSystem(
            EndpointLoop(settings=case.loop, sensor=case.sensor, model=controller_model, torque_limits=limits)
        )
        loop.set_name(f"endpoint_loop_{case.loop.joints}")
        builder.Connect(encoders, loop.state_input)
        builder.Connect(controller.actuation_output, loop.law_actuation_input)
        builder.Connect(traj.outputs["desired"], loop.desired_input)
        builder.Connect(sensor.pose_output, loop.pose_input)
        builder.Connect(sensor.valid_output, loop.valid_input)
        builder.Connect(loop.actuation_output, actuation_port)
        if compensation is not None:
            builder.Connect(loop.actuation_output, compensation.applied_input)
            builder.Connect(compensation.friction_output, loop.feedforward_input)
        if controller.applied_torque_input is not None:
            if abs(case.loop.model_period - s.control.period) > 1e-12:
                raise ValueError(
                    f"the end-point loop's model_period {case.loop.model_period:g} s must be the law's control "
                    f"period {s.control.period:g} s (the estimator regresses on the loop's period mean torque)"
                )
            builder.Connect(loop.period_torque_output, controller.applied_torque_input)
        loggers["loop"] = LogVectorOutput(loop.diagnostics_output, builder, period)
    else:
        from mami_drake.diagram import _saturated

        limits_act = limits[np.asarray(controller_model.actuator_phi_indices)]
        builder.Connect(_saturated(builder, controller.actuation_output, limits_act, "torque_limits"), actuation_port)
        loggers["actuation"] = LogVectorOutput(controller.actuation_output, builder, period)
    loggers["true_pose"] = LogVectorOutput(sensor.true_pose_output, builder, period)
    loggers["desired"] = LogVectorOutput(traj.outputs["desired"], builder, period)
    loggers["state"] = LogVectorOutput(state_port, builder, period)
    if compensation is not None:
        loggers["encoders"] = LogVectorOutput(encoders_raw, builder, period)
    elif encoders is not state_port:
        loggers["encoders"] = LogVectorOutput(encoders, builder, period)
    loggers["law"] = LogVectorOutput(controller.diagnostics_output, builder, s.control.period)
    for name, lg in loggers.items():
        lg.set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name(f"microstage_{case.name}")
    return BuiltMicrostage(diagram, plant, controller, sensor, loop, loggers, controller_model, plant_model, extras)


@dataclass
class CaseResult:
    case: MicrostageCase
    log: dict
    metrics: dict
    wall_time: float


def run_case(case: MicrostageCase) -> CaseResult:
    """Runs one case; its log (true pose error, stroke, torques) and metrics."""
    s = case.scenario
    check_before_run(s)
    built = build_microstage_diagram(case)
    simulator = make_simulator(built, s)
    context = simulator.get_mutable_context()
    if s.sensors.noise > 0:
        from pydrake.common import RandomGenerator

        built.diagram.SetRandomContext(context, RandomGenerator(s.seed))
    _set_initial(built, context, s)
    simulator.Initialize()
    start = time.perf_counter()
    simulator.AdvanceTo(s.motion.duration)
    wall = time.perf_counter() - start
    log = _collect(built, context, case)
    return CaseResult(case, log, case_metrics(log, s), wall)


def _set_initial(built, context, s):
    from mami_drake.simulation import initial_closure

    sol0 = initial_closure(s, built.controller_model)
    exact = built.plant
    exact.SetPhiState(exact.GetMyMutableContextFromRoot(context), sol0.phi, np.zeros(built.controller_model.n_phi))


def _collect(built: BuiltMicrostage, context, case: MicrostageCase) -> dict:
    logs = {k: lg.FindLog(context) for k, lg in built.loggers.items()}
    t = logs["true_pose"].sample_times()
    model = built.controller_model
    m = model.task_dim
    h = case.sensor.period
    # The sensor's true_pose logged at t_k is that of its last sample, t_k - h (the loggers
    # publish before the updates of t_k); the desired motion is compared at the same time.
    pose = logs["true_pose"].data().T
    t_pose = t - h
    origin = model.home_pose
    traj = case.scenario.trajectory
    u_d = np.array([traj.evaluate(tt, origin)[:m] for tt in t_pose])
    keep = t_pose >= 0.0
    e_true = (pose - u_d)[keep]
    state = logs["state"].data().T[keep]
    meas = [model.measured(x) for x in state]
    phi = np.array([mm.phi for mm in meas])
    log = {"t": t[keep], "t_pose": t_pose[keep], "e_true": e_true, "u_d": u_d[keep], "pose": pose[keep], "phi": phi}
    if "encoders" in logs:
        enc = logs["encoders"].data().T[keep]
        log["phi_encoders"] = np.array([model.measured(x).phi for x in enc])
    if built.loop is not None:
        diag = logs["loop"].data().T[keep]
        for name, sl in built.loop.diagnostics_slices().items():
            col = diag[:, sl]
            log[f"loop_{name}"] = col[:, 0] if sl.stop - sl.start == 1 else col
        log["stroke_lower"] = built.loop.stroke_lower
        log["stroke_upper"] = built.loop.stroke_upper
    log["n_macro"] = np.array(model.n_macro)
    log["phi0"] = np.asarray(model.phi0)
    log["phi_lower"] = np.asarray(model.phi_lower)
    log["phi_upper"] = np.asarray(model.phi_upper)
    # The 1 kHz law's own diagnostics: the loggers publish at t_k before its update, so row
    # k holds the evaluation of t_(k-1) (row 0: the initialization's).
    law = logs["law"]
    t_law = law.sample_times()[1:] - case.scenario.control.period
    data = law.data().T[1:]
    sl = built.controller.diagnostics_slices()
    log["law_t"] = t_law
    for name in ("eps", "eps_dot", "V", "torque"):
        if name in sl:
            log[f"law_{name}"] = data[:, sl[name]] if sl[name].stop - sl[name].start > 1 else data[:, sl[name]][:, 0]
    if "m_hat" in sl:
        log["law_m_hat"] = data[:, sl["m_hat"]][:, 0]
    return log


def theorem1_check(log: dict, s: Scenario) -> dict:
    """Theorem 1's V bound (Eq. 94) on the law's own augmented error, the one it computes
    from its encoders: what the theorem speaks of (docs/micro_stage.md, section 4)."""
    from mami_drake.analysis import check_lyapunov_log

    chk = check_lyapunov_log({"t": log["law_t"], "eps": log["law_eps"], "eps_dot": log["law_eps_dot"]}, s.gains)
    return {"v_bound_holds": bool(chk.holds), "worst_relative_violation": float(chk.worst_relative_violation),
            "V_max": float(chk.V_max), "v_ultimate": float(chk.v_ultimate)}


def case_metrics(log: dict, s: Scenario) -> dict:
    e = np.linalg.norm(log["e_true"][:, :2], axis=1)
    t = log["t_pose"]
    after = t >= SETTLE_TIME - 1e-12
    nm = int(log["n_macro"])
    phi_s = log["phi"][:, nm:] - log["phi0"][nm:]
    rng = np.minimum(log["phi0"][nm:] - log["phi_lower"][nm:], log["phi_upper"][nm:] - log["phi0"][nm:])
    out = {
        "peak_position_error": float(e.max()),
        "peak_position_error_after_settle": float(e[after].max()),
        "rms_position_error_after_settle": float(np.sqrt(np.mean(e[after] ** 2))),
        "peak_theta_error": float(np.abs(log["e_true"][:, 2]).max()),
        "micro_stroke_used": float(np.max(np.abs(phi_s))),
        "micro_stroke_available": float(np.min(rng)),
    }
    if "loop_actuation_total" in log:
        tot = log["loop_actuation_total"]
        out["peak_micro_torque"] = float(np.max(np.abs(tot[:, nm:])))
        out["peak_macro_torque"] = float(np.max(np.abs(tot[:, :nm])))
        dt = float(np.median(np.diff(t)))
        out["time_at_stroke_limit_s"] = float(np.count_nonzero(log["loop_at_stroke_limit"] > 0.5) * dt)
        out["time_saturated_s"] = float(np.count_nonzero(log["loop_saturated"] > 0.5) * dt)
    if "phi_encoders" in log:
        defl = log["phi_encoders"][:, :nm] - log["phi"][:, :nm]
        out["peak_unseen_deflection"] = float(np.max(np.abs(defl)))
    if "law_m_hat" in log:
        out["m_hat_final"] = float(log["law_m_hat"][-1])
    if "law_eps" in log and len(log["law_t"]) >= 3:
        out["theorem1"] = theorem1_check(log, s)
    return out


DEFAULT_DURATION = 2.0
SHORT_DURATION = 0.25
"""The notebook's and the tests' short run [s] (just past the 0.2 s the targets start at)."""


def study_cases(*, duration: float = DEFAULT_DURATION, payload_errors=(0.2, -0.2), actuation=None,
                macro_bandwidth: float = 10.0, micro_bandwidth: float = 40.0, rigid: bool = False,
                paper_laws: bool = True) -> list[MicrostageCase]:
    """The study's cases on the paper's mechanism and motion, at each payload error.

    Args:
        actuation: the macro transmissions (default: the size-32 strain-wave gear file).
        rigid: the paper's ideal actuators instead (no compliance, friction or compensation).
        paper_laws: include the paper's laws alone (c).
        macro_bandwidth: the macro-alone end-point loop's bandwidth [Hz] (its best stable one).
        micro_bandwidth: the micro loop's [Hz].
    """
    from mami_drake.plants.transmission import strain_wave_32_path

    act = None if rigid else str(strain_wave_32_path() if actuation is None else actuation)
    comp = not rigid
    cases = []
    for pe in payload_errors:
        base = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, payload={"error": pe},
                        motion={"duration": duration})
        tag = f"{pe:+.0%}"
        if paper_laws:
            cases += [
                MicrostageCase(f"paper_adaptive{tag}", base, None, actuation=act,
                               label="(c) adaptive law alone (the paper's deployable law)"),
                MicrostageCase(f"paper_robust_interval{tag}", base.with_law("robust", bounds="interval"),
                               None, actuation=act, label="(c) robust law, interval bounds (Thm. 1)"),
            ]
        cases += [
            MicrostageCase(
                f"macro_alone{tag}", base,
                EndpointLoopSettings(joints="macro", lock_micro=True, bandwidth=macro_bandwidth, lock_bandwidth=50.0),
                actuation=act, compensation=comp,
                label=f"(a) macro alone: micro locked, adaptive + deflection/friction FF + {macro_bandwidth:g} Hz "
                      "end-point loop",
            ),
            MicrostageCase(
                f"macro_micro{tag}", base, EndpointLoopSettings(bandwidth=micro_bandwidth),
                actuation=act, compensation=comp,
                label=f"(b) macro-micro: the same + {micro_bandwidth:g} Hz micro loop at 10 kHz",
            ),
        ]
    return cases


def fault_cases(*, duration: float = DEFAULT_DURATION, payload_error: float = 0.2,
                micro_bandwidth: float = 40.0) -> list[MicrostageCase]:
    """The macro-micro controller under the faults of the issue (Deliver 7), on the compliant macro:
    the compensation's stiffness 30 % off either way, the plant's friction doubled, the end-point
    sensor dropping out for 50 ms (at 0.25 s) and a stroke that the motion needs more of than it has."""
    from mami_drake.plants.transmission import strain_wave_32_path

    act = str(strain_wave_32_path())
    base = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, payload={"error": payload_error},
                    motion={"duration": duration})
    loop = EndpointLoopSettings(bandwidth=micro_bandwidth)
    common = dict(actuation=act, compensation=True)
    return [
        MicrostageCase("fault_stiffness+30%", base, loop, controller_stiffness_scale=1.3,
                       label="fault: stiffness model 30 % high", **common),
        MicrostageCase("fault_stiffness-30%", base, loop, controller_stiffness_scale=0.7,
                       label="fault: stiffness model 30 % low", **common),
        MicrostageCase("fault_friction_x2", base, loop, plant_friction_scale=2.0,
                       label="fault: friction doubled", **common),
        MicrostageCase("fault_dropout_50ms", base, loop, EndpointSensorSettings(dropouts=((0.25, 0.05),)),
                       label="fault: end-point sensor out 0.25-0.30 s", **common),
        MicrostageCase("fault_stroke_limit", base, dataclasses.replace(loop, stroke_fraction=0.3),
                       label="fault: usable stroke 0.15 rad (the motion needs ~0.25)", **common),
    ]


def run_study(out_dir, *, short: bool = False, cases=None, progress=None) -> dict:
    """Runs the study's cases; writes DIR/microstage.md, DIR/microstage.json and the figures.

    Returns the summary (per case: metrics, label, payload error, wall time)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cases is None:
        cases = study_cases(duration=SHORT_DURATION if short else DEFAULT_DURATION)
    summary = {}
    logs = {}
    for case in cases:
        if progress is not None:
            print(f"microstage: {case.name} ...", file=progress, flush=True)
        r = run_case(case)
        summary[case.name] = {
            "label": case.label, "payload_error": case.scenario.payload.error,
            "duration": case.scenario.motion.duration, "wall_time_s": r.wall_time, **r.metrics,
        }
        logs[case.name] = r.log
        np.savez_compressed(out / f"{case.name}.npz", **{k: v for k, v in r.log.items()})
    _ratios(summary)
    (out / "microstage.json").write_text(json.dumps(summary, indent=2))
    (out / "microstage.md").write_text(format_table(summary))
    write_figures(logs, summary, out)
    return summary


def _ratios(summary: dict) -> None:
    """Macro alone over macro-micro, per payload error (the target: >= 100)."""
    for name, row in summary.items():
        if name.startswith("macro_micro"):
            tag = name[len("macro_micro"):]
            alone = summary.get(f"macro_alone{tag}")
            if alone is not None:
                key = "peak_position_error_after_settle"
                row["ratio_macro_alone_over_macro_micro"] = alone[key] / row[key]


def format_table(summary: dict) -> str:
    lines = [
        "| case | payload | peak ‖e_xy‖ [um] | peak ‖e_xy‖ after 0.2 s [um] | RMS after 0.2 s [um] | "
        "micro stroke used / available [rad] | peak micro torque [N m] | unseen deflection [mrad] | "
        "macro alone / this | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in summary.values():
        def um(k, row=row):
            return f"{1e6 * row[k]:.3g}"
        ratio = row.get("ratio_macro_alone_over_macro_micro")
        lines.append(
            f"| {row['label']} | {row['payload_error']:+.0%} | {um('peak_position_error')} | "
            f"{um('peak_position_error_after_settle')} | {um('rms_position_error_after_settle')} | "
            f"{row['micro_stroke_used']:.3g} / {row['micro_stroke_available']:.3g} | "
            f"{row.get('peak_micro_torque', float('nan')):.3g} | "
            f"{1e3 * row.get('peak_unseen_deflection', float('nan')):.3g} | "
            f"{'' if ratio is None else f'{ratio:.3g}x'} | {row['wall_time_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def write_figures(logs: dict, summary: dict, out: Path) -> list[Path]:
    """||e_xy(t)|| macro alone vs macro-micro (log scale), micro stroke used vs available, and
    the deflection the motor encoders cannot see."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    tags = sorted({n[len("macro_micro"):] for n in logs if n.startswith("macro_micro")})
    fig, axes = plt.subplots(1, max(1, len(tags)), figsize=(6 * max(1, len(tags)), 4), squeeze=False)
    for ax, tag in zip(axes[0], tags, strict=False):
        for name, style in ((f"paper_adaptive{tag}", ":"), (f"macro_alone{tag}", "-"), (f"macro_micro{tag}", "-")):
            if name in logs:
                lg = logs[name]
                ax.semilogy(lg["t_pose"], np.maximum(np.linalg.norm(lg["e_true"][:, :2], axis=1), 1e-10), style,
                            lw=0.8, label=summary[name]["label"][:48])
        ax.axhline(2e-6, color="k", lw=0.6, ls="--", label="2 um target")
        ax.axvline(SETTLE_TIME, color="grey", lw=0.6)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("‖e_xy‖ of the plate [m]")
        ax.set_title(f"payload {tag}")
        ax.legend(fontsize=6)
    fig.tight_layout()
    p = out / "error_norm_macro_alone_vs_macro_micro.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in (n for n in logs if n.startswith("macro_micro")):
        lg = logs[name]
        nm = int(lg["n_macro"])
        used = np.abs(lg["phi"][:, nm:] - lg["phi0"][nm:])
        for j in range(used.shape[1]):
            ax.plot(lg["t_pose"], used[:, j], lw=0.8, label=f"{name} micro {j + 1}")
        if "stroke_upper" in lg:
            ax.axhline(float(np.min(lg["stroke_upper"] - lg["phi0"][nm:])), color="r", lw=0.6, ls="--",
                       label="usable stroke")
        ax.axhline(float(np.min(lg["phi_upper"][nm:] - lg["phi0"][nm:])), color="k", lw=0.6, label="joint range")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|phi_s - phi_s0| [rad]")
    ax.set_title("micro stroke used against available")
    ax.legend(fontsize=6)
    fig.tight_layout()
    p = out / "micro_stroke.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, lg in logs.items():
        if "phi_encoders" in lg and name.startswith("macro_micro"):
            nm = int(lg["n_macro"])
            d = lg["phi_encoders"][:, :nm] - lg["phi"][:, :nm]
            for j in range(nm):
                ax.plot(lg["t_pose"], 1e3 * d[:, j], lw=0.8, label=f"{name} macro {j + 1}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("encoder - link angle [mrad]")
    ax.set_title("the deflection the motor encoders cannot see")
    ax.legend(fontsize=6)
    fig.tight_layout()
    p = out / "unseen_deflection.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    return paths


def add_parser(sub) -> None:
    """Registers ``mami-drake microstage`` (cli.py calls this)."""
    p = sub.add_parser(
        "microstage",
        help="what the micro stage buys: macro alone vs macro-micro on the compliant macro "
        "(DIR/microstage.md, figures)",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--duration", type=float, default=None,
                   help=f"simulated time [s] (default {DEFAULT_DURATION:g}: the paper's motion)")
    p.add_argument("--short", action="store_true", help=f"a {SHORT_DURATION:g} s run of every case (tests, notebook)")
    p.add_argument("--payload-errors", dest="payload_errors", default="0.2,-0.2",
                   help="payload errors (comma-separated; default 0.2,-0.2)")
    p.add_argument("--faults", action="store_true",
                   help="the macro-micro controller's fault rows instead (stiffness +-30 %%, friction x2, "
                   "50 ms sensor dropout, stroke limit), at the first payload error")
    p.set_defaults(func=_cmd_microstage)


def _cmd_microstage(args) -> int:
    import sys

    try:
        errors = tuple(float(v) for v in args.payload_errors.split(","))
    except ValueError:
        raise ValueError(f"--payload-errors must be comma-separated numbers, got {args.payload_errors!r}") from None
    duration = args.duration if args.duration is not None else (SHORT_DURATION if args.short else DEFAULT_DURATION)
    if not (math.isfinite(duration) and duration > SETTLE_TIME):
        raise ValueError(f"--duration must be longer than the {SETTLE_TIME:g} s the targets start at, got {duration:g}")
    if args.faults:
        cases = fault_cases(duration=duration, payload_error=errors[0])
    else:
        cases = study_cases(duration=duration, payload_errors=errors)
    summary = run_study(args.out, cases=cases, progress=sys.stderr if sys.stderr.isatty() else None)
    print(f"microstage: {len(summary)} runs; wrote {Path(args.out) / 'microstage.md'}")
    return 0
