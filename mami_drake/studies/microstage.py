"""What the micro stage buys: the macro robot alone against the macro-micro pair, same sensors.

Every case runs the paper's motion on the same plant, with the same sensors (joint encoders
for the 1 kHz law, the end-point sensor for the fast loop), the same torque limits and the
same control-rate budget (a 1 kHz law and a 10 kHz end-point loop):

- ``macro_alone``: the micro joints welded at nominal in the plant (a mechanical lock:
  the macro robot is a 3-DOF robot with 3 actuators), the 1 kHz law on the encoders with the
  deflection and friction feed-forward, and an end-point loop on the macro joints at its best
  stable bandwidth (:func:`macro_sweep_cases` sweeps it);
- ``macro_micro``: the same 1 kHz law, and the 10 kHz micro loop on the end-point sensor
  driving the micro joints (:class:`~mami_drake.control.micro_loop.EndpointLoop`);
- the paper's laws alone (no end-point loop) on the same wiring.

:func:`case_stage` turns a case into the pipeline's inputs (its scenario and an
:class:`~mami_drake.control.endpoint_stage.EndpointStage`); :func:`run_case` runs it through
:func:`~mami_drake.run.simulate` (every up-front check, the scenario's diagram) and measures it;
:func:`run_study` (``mami-drake microstage --out DIR``) writes the table, the logs' summaries
and the figures that the README section "What the micro stage buys" quotes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mami_drake.control.endpoint_sensor import EndpointSensorSettings
from mami_drake.control.micro_loop import EndpointLoopSettings
from mami_drake.simulation import Scenario
from mami_drake.studies.runner import RUN_ERRORS

__all__ = ["MicrostageCase", "CaseResult", "StudyLoops", "case_stage", "run_case", "run_study", "study_cases",
           "study_loops"]

SETTLE_TIME = 0.2
"""The targets count the error after the first 0.2 s (issue: Deliver 6 (b))."""

RECOVERY_LEVEL = 2e-6
"""[m] The plate error that counts as recovered after the stage leaves its stroke limit: (b)'s
target (Deliver 6), so "recovered" means back to the precision the pair is there for."""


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
    centering: EndpointLoopSettings | None = None
    """A slow macro end-point loop on the virtual end effector before ``loop`` (it keeps the
    micro joints near nominal, offloading their stroke to the macro robot); None: none."""
    lock_micro: bool = False
    """The micro joints welded at nominal in the plant (ActuatedPlant's ``locked_joints``: a
    mechanical lock, not a servo): the macro robot alone, a 3-DOF robot with 3 actuators."""
    actuation: str | None = None
    """The macro robot as it is built: an actuation file (e.g. the size-32 strain-wave gear
    defaults, :func:`~mami_drake.plants.transmission.strain_wave_32_path`) for the exact
    plant's :class:`~mami_drake.plants.actuated.ActuatedPlant`; None: the paper's ideal
    actuators (ReducedPlant)."""


def scaled_actuation(actuation, *, stiffness: float = 1.0, friction: float = 1.0):
    """``actuation`` with every compliance ``stiffness`` times stiffer (slopes and limit torques
    scaled: the same deflection breakpoints) and every friction torque ``friction`` times larger."""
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


def case_stage(case: MicrostageCase):
    """The scenario and the end-point stage of one case (the pipeline's inputs): the plant's
    actuation (friction scaled for a fault row), the compensation's nominal one (stiffness
    scaled for a fault row), the lock of the macro robot alone."""
    from mami_drake.control.endpoint_stage import EndpointStage
    from mami_drake.plants.transmission import load_actuation

    s = case.scenario
    if s.plant.kind == "sap" and (case.lock_micro or case.plant_friction_scale != 1.0):
        raise ValueError("on the SAP plant the micro-stage study runs the scenario's actuation as it is (no "
                         "welded micro joints, no friction fault): those change the exact plant only")
    if case.compensation and (case.actuation is None or case.loop is None):
        raise ValueError("compensation needs an actuation file and an end-point loop")
    model = s.models()[0]
    plant_actuation = compensation = None
    if case.actuation is not None:
        s = s.replace(plant={"actuation": str(case.actuation)})
        nominal = load_actuation(case.actuation, model)
        if s.plant.kind == "exact":
            plant_actuation = scaled_actuation(nominal, friction=case.plant_friction_scale)
        if case.compensation:
            compensation = scaled_actuation(nominal, stiffness=case.controller_stiffness_scale)
    else:
        s = s.replace(plant={"actuation": "ideal"})
    stage = EndpointStage(sensor=case.sensor, loop=case.loop, centering=case.centering, compensation=compensation,
                          plant_actuation=plant_actuation, locked_group="micro" if case.lock_micro else None)
    return s, stage


@dataclass
class CaseResult:
    case: MicrostageCase
    log: dict
    metrics: dict
    wall_time: float


def run_case(case: MicrostageCase) -> CaseResult:
    """Runs one case on the pipeline (:func:`~mami_drake.run.simulate`: every up-front check, the
    scenario's diagram with the end-point stage); its log (true pose error, stroke, torques) and metrics."""
    from mami_drake.run import simulate

    s, stage = case_stage(case)
    r = simulate(s, endpoint=stage)
    log = _collect(r.log, case)
    return CaseResult(case, log, case_metrics(log, s), r.wall_time)


def _collect(run_log: dict, case: MicrostageCase) -> dict:
    """The study's arrays from a pipeline log (its ``endpoint_*`` rows at the sensor's period)."""
    from mami_drake.control.micro_loop import diagnostics_slices

    model = case.scenario.models()[0]
    m = model.task_dim
    n = model.n_phi
    h = case.sensor.period
    t = run_log["endpoint_t"]
    # The sensor's true_pose logged at t_k is that of its last sample, t_k - h (the loggers
    # publish before the updates of t_k); the desired motion is compared at the same time.
    pose = run_log["endpoint_true_pose"]
    t_pose = t - h
    origin = model.home_pose
    traj = case.scenario.trajectory
    u_d = np.array([traj.evaluate(tt, origin)[:m] for tt in t_pose])
    keep = t_pose >= 0.0
    e_true = (pose - u_d)[keep]
    state = run_log["endpoint_state"][keep]
    phi = np.array([model.measured(x).phi for x in state])
    log = {"t": t[keep], "t_pose": t_pose[keep], "e_true": e_true, "u_d": u_d[keep], "pose": pose[keep], "phi": phi}
    if "endpoint_encoders" in run_log:
        enc = run_log["endpoint_encoders"][keep]
        log["phi_encoders"] = np.array([model.measured(x).phi for x in enc])
    if "endpoint_loop" in run_log:
        diag = run_log["endpoint_loop"][keep]
        for name, at in diagnostics_slices(n).items():
            col = diag[:, at]
            log[f"loop_{name}"] = col[:, 0] if col.shape[1] == 1 else col
        f = case.loop.stroke_fraction
        nm = model.n_macro
        lo, hi, s0 = (np.asarray(v, dtype=float)[nm:] for v in (model.phi_lower, model.phi_upper, model.phi0))
        log["stroke_lower"] = np.where(np.isfinite(lo), s0 + f * (lo - s0), -np.inf)
        log["stroke_upper"] = np.where(np.isfinite(hi), s0 + f * (hi - s0), np.inf)
    log["n_macro"] = np.array(model.n_macro)
    # Each joint's kind: a prismatic joint's phi is in m and its effort in N, a revolute one's in
    # rad and N m (the metrics report each unit apart, never a max over both).
    prismatic = set(model.prismatic_joints)
    log["prismatic"] = np.array([name in prismatic for name in model.actuator_names], dtype=bool)
    log["joint_names"] = np.array(model.actuator_names)
    log["phi0"] = np.asarray(model.phi0)
    log["phi_lower"] = np.asarray(model.phi_lower)
    log["phi_upper"] = np.asarray(model.phi_upper)
    # The 1 kHz law's own diagnostics, realigned by collect_log (row k: its evaluation at t_k).
    log["law_t"] = run_log["t"]
    for name in ("eps", "eps_dot", "V", "torque"):
        if name in run_log:
            log[f"law_{name}"] = run_log[name]
    if "m_hat" in run_log:
        mh = np.asarray(run_log["m_hat"])
        log["law_m_hat"] = mh[:, 0] if mh.ndim == 2 else mh
    if "torque" in run_log and len(run_log["t"]) >= 3:
        # What the law's model omits along the run, from the plant's 10 kHz rows (the thm_ fields;
        # Theorem 1 under compliance, docs/micro_stage.md section 4).
        from mami_drake.plants.transmission import load_actuation
        from mami_drake.verification.disturbed_theorem1 import logged_disturbance

        s, stage = case_stage(case)
        plant_actuation = stage.plant_actuation
        if plant_actuation is None and case.actuation is not None:
            plant_actuation = load_actuation(case.actuation, model)  # SAP: the scenario's file as it is
        log.update(logged_disturbance(run_log, s, plant_actuation=plant_actuation, nominal=stage.compensation))
    return log


def theorem1_check(log: dict, s: Scenario) -> dict:
    """Theorem 1's V bound (Eq. 94) on the law's own augmented error, the one it computes
    from its encoders: what the theorem speaks of (docs/micro_stage.md, section 4)."""
    from mami_drake.analysis import check_lyapunov_log

    chk = check_lyapunov_log({"t": log["law_t"], "eps": log["law_eps"], "eps_dot": log["law_eps_dot"]}, s.gains)
    return {"v_bound_holds": bool(chk.holds), "worst_relative_violation": float(chk.worst_relative_violation),
            "V_max": float(chk.V_max), "v_ultimate": float(chk.v_ultimate)}


def theorem1_disturbed_check(log: dict, s: Scenario, *, c_scale: float = 1.0) -> dict:
    """Theorem 1 as a bounded-disturbance bound (docs/micro_stage.md section 4) on the law's own
    (eps, eps_dot), with c from the disturbance w measured on the plant's rows (the thm_ fields):
    c, ||I*^-1 w||_max and where it peaks, V_inf, whether V stays under the bound, the worst
    V / bound. ``c_scale`` scales c (a counter-check only)."""
    from mami_drake.verification.disturbed_theorem1 import check_disturbed_theorem1

    dist = {"t": log["thm_t"], "D": log["thm_D"], "Iinv_w": log["thm_Iinv_w"], "part_gain": log["thm_part_gain"],
            "mass_gap": log["thm_mass_gap"]}
    return check_disturbed_theorem1(t=log["law_t"], eps=log["law_eps"], eps_dot=log["law_eps_dot"], gains=s.gains,
                                    disturbance=dist, c_scale=c_scale, settle_time=SETTLE_TIME)


def stroke_limit_recoveries(t, e, at_limit) -> list[list[float | None]]:
    """Per exit from the stroke limit: [the exit's time, the time from it until ||e_xy|| is below
    :data:`RECOVERY_LEVEL`] [s], the second None when the stage is back at the limit (or the run
    ends) first. A loop that wound up at the limit would keep pushing after it: a slow or no
    recovery."""
    t, e, at_limit = np.asarray(t), np.asarray(e), np.asarray(at_limit, dtype=bool)
    out = []
    for i in np.flatnonzero(at_limit[:-1] & ~at_limit[1:]) + 1:
        back = np.flatnonzero(at_limit[i:])
        end = i + back[0] if back.size else t.size
        below = np.flatnonzero(e[i:end] < RECOVERY_LEVEL)
        out.append([float(t[i]), float(t[i + below[0]] - t[i]) if below.size else None])
    return out


def case_metrics(log: dict, s: Scenario) -> dict:
    e = np.linalg.norm(log["e_true"][:, :2], axis=1)
    t = log["t_pose"]
    after = t >= SETTLE_TIME - 1e-12
    nm = int(log["n_macro"])
    phi_s = log["phi"][:, nm:] - log["phi0"][nm:]
    rng = np.minimum(log["phi0"][nm:] - log["phi_lower"][nm:], log["phi_upper"][nm:] - log["phi0"][nm:])
    prismatic = np.asarray(log.get("prismatic", np.zeros(len(log["phi0"]), dtype=bool)), dtype=bool)
    groups = {"": ~prismatic[nm:], "_m": prismatic[nm:]}  # revolute [rad, N m], prismatic [m, N]
    out = {
        "peak_position_error": float(e.max()),
        "peak_position_error_after_settle": float(e[after].max()),
        "rms_position_error_after_settle": float(np.sqrt(np.mean(e[after] ** 2))),
        "peak_theta_error": float(np.abs(log["e_true"][:, 2]).max()),
    }
    for suffix, sel in groups.items():
        if np.any(sel):
            out[f"micro_stroke_used{suffix}"] = float(np.max(np.abs(phi_s[:, sel])))
            out[f"micro_stroke_available{suffix}"] = float(np.min(rng[sel]))
    if "loop_actuation_total" in log:
        tot = log["loop_actuation_total"]
        for key, sel in (("peak_micro_torque", groups[""]), ("peak_micro_force", groups["_m"])):
            if np.any(sel):
                out[key] = float(np.max(np.abs(tot[:, nm:][:, sel])))
        out["peak_macro_torque"] = float(np.max(np.abs(tot[:, :nm])))
        dt = float(np.median(np.diff(t)))
        at_limit = log["loop_at_stroke_limit"] > 0.5
        out["time_at_stroke_limit_s"] = float(np.count_nonzero(at_limit) * dt)
        out["stroke_limit_recoveries"] = stroke_limit_recoveries(t, e, at_limit)
        out["time_saturated_s"] = float(np.count_nonzero(log["loop_saturated"] > 0.5) * dt)
    elif "law_torque" in log:
        # No end-point loop (the paper's laws alone): the law's torque is the whole actuation.
        tot = np.asarray(log["law_torque"])
        for key, sel in (("peak_micro_torque", groups[""]), ("peak_micro_force", groups["_m"])):
            if np.any(sel):
                out[key] = float(np.max(np.abs(tot[:, nm:][:, sel])))
        out["peak_macro_torque"] = float(np.max(np.abs(tot[:, :nm])))
    if "phi_encoders" in log:
        defl = log["phi_encoders"][:, :nm] - log["phi"][:, :nm]
        out["peak_unseen_deflection"] = float(np.max(np.abs(defl)))
    if "law_m_hat" in log:
        out["m_hat_final"] = float(log["law_m_hat"][-1])
    if "law_eps" in log and len(log["law_t"]) >= 3:
        out["theorem1"] = theorem1_check(log, s)
        if "thm_D" in log:
            out["theorem1_disturbed"] = theorem1_disturbed_check(log, s)
    return out


DEFAULT_DURATION = 2.0
CENTERING_BANDWIDTH = 1.0
"""The centring macro loop's bandwidth [Hz] in (b): well below the macro transmissions' 18-23 Hz
torsional mode (at 5 Hz, the macro-alone loop's, the pair rang that mode into the torque limits;
docs/micro_stage.md section 5)."""
MICRO_BANDWIDTH = 50.0
"""The micro loop's bandwidth [Hz] in (b), (d) and the fault rows. On the compliant macro the
plate's error left after the centring loop was the gears' transmission error, twice per
wave-generator turn, at 5-27 Hz along the motion and amplified near their 18-27 Hz torsional
mode: the 40 Hz loop's observer leaves a third of a 25 Hz disturbance. With the error's harmonics
cancelled (:func:`micro_loop`) what is left is the sensor's noise passed to the plate, and 50 Hz
gives the plate error of 60 Hz (within 2 %) on 15 % less peak micro torque (6.1 against 7.2 N m
of 8); docs/micro_stage.md section 5."""
SHORT_DURATION = 0.25
"""The notebook's and the tests' short run [s] (just past the 0.2 s the targets start at)."""
MICRO_OBSERVER_RATIO = 4.0
"""The micro loop's observer pole over its bandwidth in (b): 4 (200 Hz at 50 Hz; the loop's
default is 3). At 3 the pair missed 2 um on plants it was not tuned to (a 1 arcmin p-p
transmission error twice per wave-generator turn: 2.28 / 2.48 um on the paper's / a 0.12 m,
0.6 Hz motion; friction doubled on the second motion: 2.14 um at its velocity reversal); at 4:
docs/micro_stage.md section 7 (studies/robustness.py)."""


@dataclass(frozen=True)
class StudyLoops:
    """The macro-micro pair's loop settings in (b), (d) and the fault rows: the study's defaults
    (the paper's mechanism's), or what a mechanism's description sets (``study_loops``)."""

    centering_bandwidth: float = CENTERING_BANDWIDTH
    micro_bandwidth: float = MICRO_BANDWIDTH
    micro_observer_ratio: float = MICRO_OBSERVER_RATIO


def study_loops(mechanism: str = "parallel") -> StudyLoops:
    """The loops (b) runs ``mechanism`` with: its description's ``study_loops`` (keys checked when
    the description is read: mechanisms.description.STUDY_LOOP_KEYS) over the study's defaults.
    Nothing here knows a mechanism: a description without the field runs the defaults."""
    model = Scenario(mechanism=mechanism).models()[0]
    named = dict(getattr(getattr(model, "description", None), "study_loops", ()) or ())
    loops = StudyLoops(**named)
    # A value the 10 kHz loop cannot place is refused here, naming the setting.
    try:
        micro_loop(loops.micro_bandwidth, observer_ratio=loops.micro_observer_ratio)
        centering_loop(loops.centering_bandwidth)
    except ValueError as exc:
        raise ValueError(f"mechanism {mechanism!r}: study_loops {named}: {exc}") from None
    return loops


def _resolve_loops(mechanism: str, centering_bandwidth, micro_bandwidth) -> StudyLoops:
    """The mechanism's loops with the caller's overrides (None: the mechanism's)."""
    loops = study_loops(mechanism)
    if centering_bandwidth is not None:
        loops = dataclasses.replace(loops, centering_bandwidth=float(centering_bandwidth))
    if micro_bandwidth is not None:
        loops = dataclasses.replace(loops, micro_bandwidth=float(micro_bandwidth))
    return loops


def study_cases(*, duration: float = DEFAULT_DURATION, payload_errors=(0.2, -0.2), actuation=None,
                macro_bandwidth: float = 5.0, micro_bandwidth: float | None = None, rigid: bool = False,
                paper_laws: bool = True, centering_bandwidth: float | None = None,
                mechanism: str = "parallel") -> list[MicrostageCase]:
    """The study's cases on the paper's mechanism (or ``mechanism``) and motion, at each payload error.

    Args:
        mechanism: the scenario's mechanism (a built-in name or a description file).
        actuation: the macro transmissions (default: the actuation file the mechanism's description
            names, ``study_actuation``, else the size-32 strain-wave gear file).
        rigid: the paper's ideal actuators instead (no compliance, friction or compensation).
        paper_laws: include the paper's laws alone (c).
        macro_bandwidth: the macro-alone end-point loop's bandwidth [Hz] (its best stable one).
        micro_bandwidth: the micro loop's [Hz]; None: the mechanism's (:func:`study_loops`).
        centering_bandwidth: (b)'s centring macro loop's [Hz]; None: the mechanism's.
    """
    loops = _resolve_loops(mechanism, centering_bandwidth, micro_bandwidth)
    centering_bandwidth, micro_bandwidth = loops.centering_bandwidth, loops.micro_bandwidth
    act = None if rigid else _actuation_file(actuation, mechanism)
    comp = not rigid
    cases = []
    for pe in payload_errors:
        base = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, payload={"error": pe},
                        motion={"duration": duration}, mechanism=mechanism)
        tag = f"{pe:+.0%}"
        micro = micro_loop(micro_bandwidth, act, base.models()[0], observer_ratio=loops.micro_observer_ratio)
        if paper_laws:
            cases += [
                MicrostageCase(f"paper_adaptive{tag}", base, None, actuation=act,
                               label="(c) adaptive law alone (the paper's deployable law)"),
                MicrostageCase(f"paper_robust_interval{tag}", base.with_law("robust", bounds="interval"),
                               None, actuation=act, label="(c) robust law, interval bounds (Thm. 1)"),
            ]
        cases += [
            macro_alone_case(base, macro_bandwidth, actuation=act, compensation=comp, name=f"macro_alone{tag}"),
            MicrostageCase(
                f"macro_micro{tag}", base, micro,
                actuation=act, compensation=comp, centering=centering_loop(centering_bandwidth),
                label=f"(b) macro-micro: the same, a {centering_bandwidth:g} Hz macro loop on the virtual end effector "
                      f"+ {micro_bandwidth:g} Hz micro loop at 10 kHz"
                      + (" cancelling the gears' transmission error" if micro.harmonics else ""),
            ),
        ]
    return cases


def _actuation_file(actuation, mechanism: str) -> str:
    """``actuation``, else the mechanism's own (its description's ``study_actuation``), else the
    size-32 strain-wave gear file (:func:`~mami_drake.plants.transmission.study_actuation_path`)."""
    if actuation is not None:
        return str(actuation)
    from mami_drake.plants.transmission import study_actuation_path

    return str(study_actuation_path(Scenario(mechanism=mechanism).models()[0]))


def micro_loop(bandwidth: float, actuation=None, model=None, *,
               observer_ratio: float = MICRO_OBSERVER_RATIO) -> EndpointLoopSettings:
    """The macro-micro pair's micro loop at ``bandwidth`` (its observer at ``observer_ratio``
    times it), cancelling the harmonics of the macro gears' transmission error that the nominal
    ``actuation`` file names for ``model`` (their phase from the encoders; amplitude and phase
    learnt: EndpointLoopSettings.harmonics); none without a file."""
    if actuation is None:
        return EndpointLoopSettings(bandwidth=bandwidth, observer_ratio=observer_ratio)
    from mami_drake.control.macro_compensation import transmission_error_harmonics
    from mami_drake.plants.transmission import load_actuation

    if model is None:
        raise ValueError("micro_loop: an actuation file needs the mechanism model it describes")
    harmonics = transmission_error_harmonics(load_actuation(actuation, model))
    return EndpointLoopSettings(bandwidth=bandwidth, harmonics=harmonics, observer_ratio=observer_ratio)


def centering_loop(bandwidth: float) -> EndpointLoopSettings:
    """The macro-micro pair's macro end-point loop: on the macro joints, tracking the virtual end
    effector (the reading less the micro joints' part), with the welded robot's mobility
    G_l (I*_ll)^-1 (the micro loop holds the plate: to the macro loop the micro joints are
    stiff), at ``bandwidth`` (the study's: :data:`CENTERING_BANDWIDTH`). It re-centres the micro stage."""
    return EndpointLoopSettings(joints="macro", track="virtual", lock_micro=True, lock_servo=False, bandwidth=bandwidth)


def macro_alone_case(base: Scenario, bandwidth: float, *, actuation, compensation: bool, name: str) -> MicrostageCase:
    """(a) the macro robot alone: its micro joints welded at nominal in the plant, the adaptive
    law (computed torque with the payload estimate) on the encoders with the deflection and
    friction feed-forward, and an end-point loop of ``bandwidth`` [Hz] on the macro joints
    (0: no end-point correction, the law and the feed-forward alone)."""
    if bandwidth == 0:
        loop = EndpointLoopSettings(joints="macro", lock_micro=True, lock_servo=False, enabled=False)
        what = "no end-point loop"
    else:
        loop = EndpointLoopSettings(joints="macro", lock_micro=True, lock_servo=False, bandwidth=bandwidth)
        what = f"{bandwidth:g} Hz end-point loop"
    return MicrostageCase(
        name, base, loop, actuation=actuation, compensation=compensation, lock_micro=True,
        label=f"(a) macro alone: micro welded, adaptive + deflection/friction FF + {what}",
    )


MACRO_SWEEP_BANDWIDTHS = (0.0, 1.0, 2.0, 3.0, 5.0, 10.0)
"""The macro-alone end-point loop's bandwidths swept [Hz] (``microstage --macro-sweep``)."""


def macro_sweep_cases(*, duration: float = DEFAULT_DURATION, payload_error: float = 0.2,
                      bandwidths=MACRO_SWEEP_BANDWIDTHS, actuation=None,
                      mechanism: str = "parallel") -> list[MicrostageCase]:
    """(a) at each end-point loop bandwidth, on the compliant macro (the sweep that picks its best)."""
    act = _actuation_file(actuation, mechanism)
    base = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, payload={"error": payload_error},
                    motion={"duration": duration}, mechanism=mechanism)
    return [macro_alone_case(base, float(b), actuation=act, compensation=True, name=f"macro_alone_{float(b):g}Hz")
            for b in bandwidths]


def sap_cases(*, duration: float = DEFAULT_DURATION, payload_errors=(0.2, -0.2), time_step: float = 1e-4,
              micro_bandwidth: float | None = None, centering_bandwidth: float | None = None,
              mechanism: str = "parallel") -> list[MicrostageCase]:
    """(d) the macro-micro pair on Drake's SAP plant at ``time_step`` (the compliant SAP plant of
    plants/sap_actuation.py: rotor bodies on spring-dampers), beside the exact plant's (b); its
    loops the mechanism's (:func:`study_loops`) unless given."""
    loops = _resolve_loops(mechanism, centering_bandwidth, micro_bandwidth)
    act = _actuation_file(None, mechanism)
    out = []
    for pe in payload_errors:
        base = Scenario(plant={"kind": "sap", "time_step": time_step}, control={"law": "adaptive"},
                        payload={"error": pe}, motion={"duration": duration}, mechanism=mechanism)
        out.append(MicrostageCase(
            f"macro_micro_sap{pe:+.0%}", base,
            micro_loop(loops.micro_bandwidth, act, base.models()[0], observer_ratio=loops.micro_observer_ratio),
            actuation=act, compensation=True, centering=centering_loop(loops.centering_bandwidth),
            label=f"(d) macro-micro on SAP at {1e3 * time_step:g} ms",
        ))
    return out


def fault_cases(*, duration: float = DEFAULT_DURATION, payload_error: float = 0.2,
                micro_bandwidth: float | None = None, centering_bandwidth: float | None = None,
                mechanism: str = "parallel") -> list[MicrostageCase]:
    """The macro-micro controller (its loops the mechanism's, :func:`study_loops`, unless given)
    under the faults of the issue (Deliver 7), on the compliant macro:
    the compensation's stiffness 30 % off either way, the plant's friction doubled, the end-point
    sensor dropping out for 50 ms (at 0.25 s) and a stroke that the motion needs more of than it has."""
    act = _actuation_file(None, mechanism)
    base = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, payload={"error": payload_error},
                    motion={"duration": duration}, mechanism=mechanism)
    loops = _resolve_loops(mechanism, centering_bandwidth, micro_bandwidth)
    loop = micro_loop(loops.micro_bandwidth, act, base.models()[0], observer_ratio=loops.micro_observer_ratio)
    common = dict(actuation=act, compensation=True,
                  centering=centering_loop(loops.centering_bandwidth))  # (b) as in study_cases
    return [
        MicrostageCase("fault_stiffness+30%", base, loop, controller_stiffness_scale=1.3,
                       label="fault: stiffness model 30 % high", **common),
        MicrostageCase("fault_stiffness-30%", base, loop, controller_stiffness_scale=0.7,
                       label="fault: stiffness model 30 % low", **common),
        MicrostageCase("fault_friction_x2", base, loop, plant_friction_scale=2.0,
                       label="fault: friction doubled", **common),
        MicrostageCase("fault_dropout_50ms", base, loop, EndpointSensorSettings(dropouts=((0.25, 0.05),)),
                       label="fault: end-point sensor out 0.25-0.30 s", **common),
        # A twentieth of each micro joint's range: on the paper's mechanism 0.025 rad of 0.5, where (b)
        # uses 0.037 in the first 0.4 s and 0.062 over 2 s (with the centring loop); on the industrial
        # stage 50 um and 0.25 mrad, where (b) uses 0.23 mm and 0.66 mrad: the stage reaches its limit
        # in either run. (The label names no mechanism's numbers.)
        MicrostageCase("fault_stroke_limit", base, dataclasses.replace(loop, stroke_fraction=0.05),
                       label="fault: usable stroke 0.05 of each micro joint's range", **common),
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
        row = {"label": case.label, "payload_error": case.scenario.payload.error,
               "duration": case.scenario.motion.duration}
        start = time.perf_counter()
        try:
            r = run_case(case)
        except RUN_ERRORS as exc:
            # A refused run is a row of the table (the paper's laws on the compliant macro leave
            # a micro joint's range): its one-line reason and the time it was refused at.
            summary[case.name] = {**row, "wall_time_s": time.perf_counter() - start, **refusal(exc)}
            continue
        summary[case.name] = {**row, "wall_time_s": r.wall_time, "refused": None, **r.metrics}
        if case.lock_micro and case.loop is not None:
            summary[case.name]["macro_bandwidth_hz"] = case.loop.bandwidth if case.loop.enabled else 0.0
        logs[case.name] = r.log
        np.savez_compressed(out / f"{case.name}.npz", **{k: v for k, v in r.log.items()})
    _ratios(summary)
    (out / "microstage.json").write_text(json.dumps(summary, indent=2))
    (out / "microstage.md").write_text(format_table(summary))
    write_figures(logs, summary, out)
    return summary


_REFUSAL_TIME = re.compile(r"at t = ([-+0-9.eE]+) s")


def refusal(exc: BaseException) -> dict:
    """A refused run's row: ``refused`` (the error's one-line reason) and ``refused_at_s`` (the
    simulated time it names: the plant's refusals say "at t = ... s"; None when it names none)."""
    from mami_drake.studies.runner import failure_text

    text = failure_text(exc)
    m = _REFUSAL_TIME.search(text)
    return {"refused": text, "refused_at_s": float(m.group(1)) if m else None}


def _ratios(summary: dict) -> None:
    """Macro alone over macro-micro, per payload error (the target: >= 100)."""
    for name, row in summary.items():
        if name.startswith("macro_micro") and not row["refused"]:
            tag = name[len("macro_micro"):]
            alone = summary.get(f"macro_alone{tag}")
            if alone is not None and not alone["refused"]:
                key = "peak_position_error_after_settle"
                row["ratio_macro_alone_over_macro_micro"] = alone[key] / row[key]


def _stroke(row: dict, suffix: str, scale: float, unit: str) -> str | None:
    used, available = row.get(f"micro_stroke_used{suffix}"), row.get(f"micro_stroke_available{suffix}")
    return None if used is None else f"{scale * used:.3g} / {scale * available:.3g}{unit}"


def _effort(row: dict, key: str, unit: str) -> str | None:
    return None if row.get(key) is None else f"{row[key]:.3g}{unit}"


def _joined(revolute: str | None, prismatic: str | None) -> str:
    """A table cell: the revolute micro joints' figure [rad, N m] and the prismatic ones' (in their
    own unit), a dash for a figure the run did not produce (never a NaN)."""
    parts = [p for p in (revolute, prismatic) if p is not None]
    return "; ".join(parts) if parts else "-"


def format_table(summary: dict) -> str:
    lines = [
        "| case | payload | peak ‖e_xy‖ [um] | peak ‖e_xy‖ after 0.2 s [um] | RMS after 0.2 s [um] | "
        "micro stroke used / available [rad; prismatic mm] | peak micro torque [N m; prismatic N] | "
        "unseen deflection [mrad] | macro alone / this | Thm 1 disturbed: V_max / V_inf | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in summary.values():
        if row.get("refused"):
            at = row.get("refused_at_s")
            when = "" if at is None else f" at {at:.3g} s"
            # The reason's first clause without the system's name (microstage.json has it whole).
            reason = row["refused"].split("; ")[0]
            reason = reason.split(": ", 1)[1] if reason.startswith("exact_plant: ") else reason
            reason = reason.replace("|", "/")
            lines.append(f"| {row['label']} | {row['payload_error']:+.0%} | refused{when}: {reason} "
                         f"| | | | | | | | {row['wall_time_s']:.0f} |")
            continue

        def um(k, row=row):
            return f"{1e6 * row[k]:.3g}"

        ratio = row.get("ratio_macro_alone_over_macro_micro")
        defl = row.get("peak_unseen_deflection")
        lines.append(
            f"| {row['label']} | {row['payload_error']:+.0%} | {um('peak_position_error')} | "
            f"{um('peak_position_error_after_settle')} | {um('rms_position_error_after_settle')} | "
            f"{_joined(_stroke(row, '', 1.0, ''), _stroke(row, '_m', 1e3, ' mm'))} | "
            f"{_joined(_effort(row, 'peak_micro_torque', ''), _effort(row, 'peak_micro_force', ' N'))} | "
            f"{'-' if defl is None else f'{1e3 * defl:.3g}'} | "
            f"{'' if ratio is None else f'{ratio:.3g}x'} | {_disturbed_cell(row.get('theorem1_disturbed'))} | "
            f"{row['wall_time_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def _disturbed_cell(chk: dict | None) -> str:
    """Theorem 1's disturbed bound in the table: holds or violated, V_max / V_inf (how much of the
    bound the run used; docs/micro_stage.md section 4)."""
    if chk is None:
        return "-"
    return f"{'holds' if chk['holds'] else 'VIOLATED'}, {chk['V_max_over_V_inf']:.2g}"


def _figure(path: Path, panels, *, xlabel: str = "t [s]", logy: bool = False) -> Path:
    """One figure of side-by-side panels; each panel is (title, ylabel, curves, lines): curves
    (x, y, label, style), lines (axis "h" or "v", value, label or None, colour, style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (title, ylabel, curves, lines) in zip(axes[0], panels, strict=True):
        for x, y, label, style in curves:
            (ax.semilogy if logy else ax.plot)(x, y, style, lw=0.8, label=label)
        for axis, value, label, colour, style in lines:
            (ax.axhline if axis == "h" else ax.axvline)(value, color=colour, lw=0.6, ls=style, label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        if ax.get_legend_handles_labels()[0]:  # an empty panel (ideal actuators: no deflection) has none
            # Below the panel, where it hides no curve.
            ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(0.0, -0.2), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _legend(label: str) -> str:
    """A case's whole label as a legend entry, wrapped (never cut short)."""
    return textwrap.fill(label, 64)


def stroke_fractions(log: dict):
    """Each micro joint's |phi_s - phi_s0| as a fraction of its own range about nominal (a stage
    mixes slides [m] and a rotation [rad], so one axis in one unit would mislead), with a label
    naming the joint and its range, and the usable stroke as the same fraction (None without a
    micro loop). Returns (fractions (N, n_micro), labels, usable (n_micro) or None)."""
    nm = int(log["n_macro"])
    phi0 = np.asarray(log["phi0"], dtype=float)[nm:]
    reach = np.minimum(phi0 - np.asarray(log["phi_lower"])[nm:], np.asarray(log["phi_upper"])[nm:] - phi0)
    fractions = np.abs(np.asarray(log["phi"])[:, nm:] - phi0) / reach
    names = ([str(v) for v in log["joint_names"][nm:]] if "joint_names" in log
             else [f"micro {j + 1}" for j in range(phi0.size)])
    prismatic = np.asarray(log.get("prismatic", np.zeros(nm + phi0.size, dtype=bool)), dtype=bool)[nm:]
    labels = [f"{n} (range +-{1e3 * r:.3g} mm)" if p else f"{n} (range +-{r:.3g} rad)"
              for n, r, p in zip(names, reach, prismatic, strict=True)]
    usable = (np.asarray(log["stroke_upper"]) - phi0) / reach if "stroke_upper" in log else None
    return fractions, labels, usable


def write_figures(logs: dict, summary: dict, out: Path) -> list[Path]:
    """||e_xy(t)|| macro alone vs macro-micro (log scale), micro stroke used vs available, and
    the deflection the motor encoders cannot see; with a macro-alone bandwidth sweep, its figure."""
    paths = []
    tags = sorted({n[len("macro_micro"):] for n in logs if n.startswith("macro_micro")})
    panels = []
    for tag in tags:
        names = ((f"paper_adaptive{tag}", ":"), (f"paper_robust_interval{tag}", ":"), (f"macro_alone{tag}", "-"),
                 (f"macro_micro{tag}", "-"))
        curves = [(logs[n]["t_pose"], np.maximum(np.linalg.norm(logs[n]["e_true"][:, :2], axis=1), 1e-10),
                   _legend(summary[n]["label"]), style) for n, style in names if n in logs]
        lines = [("h", 2e-6, "2 um target", "k", "--"), ("v", SETTLE_TIME, None, "grey", "-")]
        # A refused case has no motion to draw: the time it was refused at, with its label.
        lines += [("v", summary[n]["refused_at_s"], _legend(f"{summary[n]['label']}: refused at "
                                                              f"{summary[n]['refused_at_s']:.3g} s"), colour, ":")
                  for (n, _), colour in zip(names[:2], ("tab:red", "tab:purple"), strict=True)
                  if n in summary and summary[n]["refused"] and summary[n].get("refused_at_s") is not None]
        panels.append((f"payload {tag}", "‖e_xy‖ of the plate [m]", curves, lines))
    if panels:
        paths.append(_figure(out / "error_norm_macro_alone_vs_macro_micro.png", panels, logy=True))
    micro = [n for n in logs if n.startswith("macro_micro")]
    if micro:
        curves, lines = [], []
        for name in micro:
            lg = logs[name]
            nm = int(lg["n_macro"])
            used, labels, _ = stroke_fractions(lg)
            curves += [(lg["t_pose"], used[:, j], f"{name} {label}", "-") for j, label in enumerate(labels)]
        usable = stroke_fractions(logs[micro[0]])[2]
        if usable is not None:
            lines.append(("h", float(np.min(usable)), "usable stroke", "r", "--"))
        lines.append(("h", 1.0, "joint range", "k", "-"))
        paths.append(_figure(out / "micro_stroke.png",
                             [("micro stroke used against available", "|phi_s - phi_s0| / the joint's range",
                               curves, lines)]))
        curves = []
        for name in micro:
            lg = logs[name]
            if "phi_encoders" in lg:
                nm = int(lg["n_macro"])
                d = lg["phi_encoders"][:, :nm] - lg["phi"][:, :nm]
                curves += [(lg["t_pose"], 1e3 * d[:, j], f"{name} macro {j + 1}", "-") for j in range(nm)]
        # Drawn even when empty (ideal actuators: there are no motor-side encoders to differ).
        paths.append(_figure(out / "unseen_deflection.png", [
            ("the deflection the motor encoders cannot see", "encoder - link angle [mrad]", curves, [])]))
    sweep = sorted((summary[n]["macro_bandwidth_hz"], n) for n in summary if "macro_bandwidth_hz" in summary[n])
    if sweep:
        bw = np.array([b for b, _ in sweep])
        curves = [(bw, np.array([summary[n][key] for _, n in sweep]), label, "o-")
                  for key, label in (("peak_position_error_after_settle", "peak after 0.2 s"),
                                     ("rms_position_error_after_settle", "RMS after 0.2 s"))]
        paths.append(_figure(out / "macro_alone_bandwidth_sweep.png", [
            ("macro alone: end-point loop bandwidth sweep", "‖e_xy‖ [m]", curves,
             [("h", 2e-6, "2 um target", "k", "--")])], xlabel="end-point loop bandwidth [Hz]", logy=True))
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
    p.add_argument("--macro-sweep", dest="macro_sweep", default=None, metavar="HZ,HZ,...",
                   help="the macro-alone end-point loop's bandwidth sweep instead (e.g. 2,5,10,14,20,30), at the "
                   "first payload error (DIR/macro_alone_bandwidth_sweep.png)")
    p.add_argument("--sap", action="store_true",
                   help="add (d): the macro-micro pair on the SAP plant at 0.1 ms beside the exact plant's")
    p.add_argument("--mechanism", default="parallel",
                   help="the mechanism (parallel, the default; industrial; or a description *.yaml): the macro "
                   "joints on the actuation file's gears, the paper's motion")
    p.add_argument("--centering-bandwidth", dest="centering_bandwidth", type=float, default=None,
                   metavar="HZ", help="(b)'s centring macro loop's bandwidth (default: the mechanism's, its "
                   f"description's study_loops, else {CENTERING_BANDWIDTH:g} Hz)")
    p.add_argument("--cases", default=None, metavar="NAME,NAME,...",
                   help="run only these of the study's cases (e.g. macro_micro+20%%,macro_alone+20%%)")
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
    centering = args.centering_bandwidth
    if centering is not None and not (math.isfinite(centering) and centering > 0):
        raise ValueError(f"--centering-bandwidth must be a positive number of Hz, got {centering:g}")
    if args.faults and args.macro_sweep is not None:
        raise ValueError("--faults and --macro-sweep are two different studies: give one")
    if args.faults:
        cases = fault_cases(duration=duration, payload_error=errors[0], mechanism=args.mechanism,
                            centering_bandwidth=centering)
    elif args.macro_sweep is not None:
        try:
            bandwidths = tuple(float(v) for v in args.macro_sweep.split(","))
        except ValueError:
            raise ValueError(f"--macro-sweep must be comma-separated bandwidths, got {args.macro_sweep!r}") from None
        for b in bandwidths:
            if b != 0:  # 0: the law and the feed-forward alone
                EndpointLoopSettings(joints="macro", bandwidth=b)  # refuses a bandwidth the 10 kHz loop cannot place
        cases = macro_sweep_cases(duration=duration, payload_error=errors[0], bandwidths=bandwidths,
                                  mechanism=args.mechanism)
    else:
        cases = study_cases(duration=duration, payload_errors=errors, mechanism=args.mechanism,
                            centering_bandwidth=centering)
        if args.sap:
            cases += sap_cases(duration=duration, payload_errors=errors, mechanism=args.mechanism,
                               centering_bandwidth=centering)
    if args.cases is not None:
        wanted = [c for c in args.cases.split(",") if c]
        known = {c.name: c for c in cases}
        unknown = [c for c in wanted if c not in known]
        if unknown:
            raise ValueError(f"--cases: unknown case(s) {', '.join(unknown)}; the study's are {', '.join(known)}")
        cases = [known[c] for c in wanted]
    summary = run_study(args.out, cases=cases, progress=sys.stderr if sys.stderr.isatty() else None)
    refused = sum(1 for row in summary.values() if row["refused"])
    print(f"microstage: {len(summary)} runs, {refused} refused; wrote {Path(args.out) / 'microstage.md'}")
    return 0
