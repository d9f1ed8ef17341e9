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
and the figures that docs/macro_micro_results.md quotes.
"""

from __future__ import annotations

import dataclasses
import json
import re
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mami_drake.endpoint_metrics import (  # noqa: F401 (the study's figures, re-exported)
    RECOVERY_LEVEL,
    SETTLE_TIME,
    endpoint_metrics,
    endpoint_rows,
    stroke_limit_recoveries,
)
from mami_drake.simulation import Scenario
from mami_drake.studies.runner import RUN_ERRORS
from mami_drake.verification.endpoint_theorem1 import (  # noqa: F401 (re-exported)
    theorem1_check,
    theorem1_disturbed_check,
    with_theorem1,
)

case_metrics = endpoint_metrics

__all__ = ["MicrostageCase", "CaseResult", "case_stage", "laws_alone_scenario", "macro_alone_scenario",
           "macro_micro_scenario", "rigid_scenario", "run_case", "run_study", "shipped_scenario_path", "study_cases"]

@dataclass(frozen=True)
class MicrostageCase:
    """One run of the study: a whole scenario (plant, law, end-point sensor and loops, motion)."""

    name: str
    scenario: Scenario
    label: str = ""

    def __post_init__(self):
        if not isinstance(self.scenario, Scenario):
            raise ValueError(f"scenario must be a Scenario, got {self.scenario!r}")
        if self.scenario.duration <= SETTLE_TIME:
            raise ValueError(
                f"the duration {self.scenario.duration:g} s must be longer than the {SETTLE_TIME:g} s the "
                "targets start at"
            )
        if not self.scenario.endpoint.sensor.enabled:
            raise ValueError(f"case {self.name!r}: the study measures the plate with the end-point sensor "
                             "(endpoint.sensor.enabled: true)")


def scaled_actuation(actuation, *, stiffness: float = 1.0, friction: float = 1.0):
    """``actuation`` with every compliance ``stiffness`` times stiffer and every friction torque
    ``friction`` times larger (:func:`~mami_drake.plants.transmission.deviated_actuation`)."""
    from mami_drake.plants.transmission import deviated_actuation

    return deviated_actuation(actuation, stiffness=stiffness, friction=friction)


def case_stage(case: MicrostageCase):
    """The scenario and the end-point stage of one case (what the run builds from the scenario)."""
    from mami_drake.control.endpoint_stage import stage_from_scenario

    s = case.scenario
    return s, stage_from_scenario(s, s.models()[0])


@dataclass
class CaseResult:
    case: MicrostageCase
    log: dict
    metrics: dict
    wall_time: float


def run_case(case: MicrostageCase) -> CaseResult:
    """Runs one case on the pipeline (:func:`~mami_drake.run.simulate`: every up-front check, the
    scenario's diagram with its end-point stage); its log (true pose error, stroke, torques) and metrics."""
    from mami_drake.run import simulate

    r = simulate(case.scenario)
    rows, checks = with_theorem1(r.endpoint, r.log, case.scenario, r.stage)
    return CaseResult(case, rows, {**r.metrics["endpoint"], **checks}, r.wall_time)


DEFAULT_DURATION = 2.0
SHORT_DURATION = 0.25
"""The notebook's and the tests' short run [s] (just past the 0.2 s the targets start at)."""
MACRO_BANDWIDTH = 5.0
"""[Hz] The macro-alone end-point loop's bandwidth: its best stable one on the compliant macro
(:func:`macro_sweep_cases`; docs/micro_stage.md)."""


def shipped_scenario_path(mechanism: str, kind: str = "macro_micro") -> Path:
    """The shipped scenario of (b) (``kind`` "macro_micro") or (a) ("macro_alone") for a built-in
    mechanism (``models/scenarios/<mechanism>_<kind>.yaml``); the paper mechanism's for one that
    has none (a user's description: the size-32 gears and the paper mechanism's loops)."""
    from mami_drake.resources import models_dir

    folder = models_dir() / "scenarios"
    path = folder / f"{mechanism}_{kind}.yaml"
    return path if path.is_file() else folder / f"parallel_{kind}.yaml"


def macro_micro_scenario(mechanism: str = "parallel") -> Scenario:
    """(b) as shipped for ``mechanism`` (:func:`shipped_scenario_path`), with ``mechanism`` set."""
    from mami_drake.scenario import load_scenario

    path = shipped_scenario_path(mechanism)
    s = load_scenario(path)
    return s if s.mechanism == mechanism else s.replace(mechanism=mechanism)


def macro_alone_scenario(base: Scenario, bandwidth: float = MACRO_BANDWIDTH) -> Scenario:
    """(a) from a macro-micro scenario: the same plant with the micro joints welded at nominal
    (a mechanical lock: a 3-DOF robot with 3 actuators), the same law, encoders, feed-forward and
    sensor, and an end-point loop of ``bandwidth`` [Hz] on the macro joints (0: none, the law and
    the feed-forward alone)."""
    from mami_drake.control.endpoint_config import EndpointLoopConfig, centering_defaults

    loop = EndpointLoopConfig(enabled=True, joints="macro", lock_micro=True, lock_servo=False,
                              transmission_error_cancellation=False, correction=bandwidth != 0)
    if bandwidth != 0:
        loop.bandwidth = float(bandwidth)
    centering = dataclasses.asdict(centering_defaults())
    a = base.replace(plant={"welded": "micro"}, endpoint={"loop": dataclasses.asdict(loop), "centering": centering})
    return _encoder_regression(a)


def _encoder_regression(s: Scenario) -> Scenario:
    """``s`` with its law's payload estimate regressed on the encoders (the law of (a) and (c) as
    the paper has it; (b) regresses on the micro loop's end-point reconstruction)."""
    if not s.control.law.estimates_payload or s.control.law.estimator.regression == "encoders":
        return s
    return s.with_law(estimator=dataclasses.replace(s.control.law.estimator, regression="encoders"))


def laws_alone_scenario(base: Scenario) -> Scenario:
    """(c) from a macro-micro scenario: the law alone (no compensation, no drives' loops, no
    end-point loop; the sensor only measures the plate) on the same plant."""
    return _encoder_regression(base.replace(endpoint={"loop": {"enabled": False}, "centering": {"enabled": False},
                                                      "compensation": {"enabled": False}, "servo": {"joints": []}}))


def rigid_scenario(base: Scenario) -> Scenario:
    """A scenario on the paper's ideal actuators: no compliance, friction, compensation or drives'
    loops (and the project's default integrator)."""
    from mami_drake.scenario import default_simulator_config

    return base.replace(plant={"actuation": "ideal"}, endpoint={"compensation": {"enabled": False},
                                                                "servo": {"joints": []}},
                        simulator=default_simulator_config())


def _base(scenario, mechanism: str, *, duration: float, payload_error: float, actuation=None,
          centering_bandwidth=None, micro_bandwidth=None) -> Scenario:
    """The study's (b) at one payload error and duration: ``scenario`` (default: the shipped one of
    ``mechanism``) with the caller's overrides."""
    s = macro_micro_scenario(mechanism) if scenario is None else scenario
    s = s.replace(payload={"error": payload_error}, motion={"duration": duration})
    if actuation is not None:
        s = s.replace(plant={"actuation": str(actuation)})
    if centering_bandwidth is not None:
        s = s.replace(endpoint={"centering": {"bandwidth": float(centering_bandwidth)}})
    if micro_bandwidth is not None:
        s = s.replace(endpoint={"loop": {"bandwidth": float(micro_bandwidth)}})
    return s


def _micro_label(s: Scenario) -> str:
    e = s.endpoint
    cancels = e.loop.transmission_error_cancellation and s.plant.actuation != "ideal"
    return (f"(b) macro-micro: the same, a {e.centering.bandwidth:g} Hz macro loop on the virtual end effector "
            f"+ {e.loop.bandwidth:g} Hz micro loop at 10 kHz"
            + (" cancelling the gears' transmission error" if cancels else "")
            + (", the drives' joint loops" if e.servo.joints else ""))


def study_cases(*, duration: float = DEFAULT_DURATION, payload_errors=(0.2, -0.2), actuation=None,
                macro_bandwidth: float = MACRO_BANDWIDTH, micro_bandwidth: float | None = None, rigid: bool = False,
                paper_laws: bool = True, centering_bandwidth: float | None = None,
                mechanism: str = "parallel", scenario: Scenario | None = None) -> list[MicrostageCase]:
    """The study's cases, at each payload error: (c) the paper's laws alone, (a) the macro robot
    alone, (b) the macro-micro pair, all from one (b) scenario.

    Args:
        scenario: the (b) scenario (default: the shipped one of ``mechanism``,
            ``models/scenarios/<mechanism>_macro_micro.yaml``); its motion and plant are every case's.
        mechanism: the mechanism of the shipped scenario (ignored with ``scenario``).
        actuation: the macro transmissions' file in place of the scenario's.
        rigid: the paper's ideal actuators instead (no compliance, friction or compensation).
        paper_laws: include the paper's laws alone (c).
        macro_bandwidth: (a)'s end-point loop bandwidth [Hz] (its best stable one).
        micro_bandwidth, centering_bandwidth: (b)'s loops [Hz] in place of the scenario's.
    """
    cases = []
    for pe in payload_errors:
        b = _base(scenario, mechanism, duration=duration, payload_error=pe, actuation=actuation,
                  centering_bandwidth=centering_bandwidth, micro_bandwidth=micro_bandwidth)
        if rigid:
            b = rigid_scenario(b)
        tag = f"{pe:+.0%}"
        if paper_laws:
            c = laws_alone_scenario(b)
            cases += [
                MicrostageCase(f"paper_adaptive{tag}", c.with_law("adaptive"),
                               label="(c) adaptive law alone (the paper's deployable law)"),
                MicrostageCase(f"paper_robust_interval{tag}", c.with_law("robust", bounds="interval"),
                               label="(c) robust law, interval bounds (Thm. 1)"),
            ]
        cases += [
            _macro_alone_case(b, macro_bandwidth, name=f"macro_alone{tag}"),
            MicrostageCase(f"macro_micro{tag}", b, label=_micro_label(b)),
        ]
    return cases


def _macro_alone_case(base: Scenario, bandwidth: float, *, name: str) -> MicrostageCase:
    a = macro_alone_scenario(base, bandwidth)
    what = "no end-point loop" if bandwidth == 0 else f"{bandwidth:g} Hz end-point loop"
    ff = " + deflection/friction FF" if a.endpoint.compensation.enabled else ""
    ff += " + drives' joint loops" if a.endpoint.servo.joints else ""
    return MicrostageCase(name, a, label=f"(a) macro alone: micro welded, {a.control.law.name}{ff} + {what}")


MACRO_SWEEP_BANDWIDTHS = (0.0, 1.0, 2.0, 3.0, 5.0, 10.0)
"""The macro-alone end-point loop's bandwidths swept [Hz] (``microstage --macro-sweep``)."""


def macro_sweep_cases(*, duration: float = DEFAULT_DURATION, payload_error: float = 0.2,
                      bandwidths=MACRO_SWEEP_BANDWIDTHS, actuation=None,
                      mechanism: str = "parallel", scenario: Scenario | None = None) -> list[MicrostageCase]:
    """(a) at each end-point loop bandwidth, on the compliant macro (the sweep that picks its best)."""
    b = _base(scenario, mechanism, duration=duration, payload_error=payload_error, actuation=actuation)
    return [_macro_alone_case(b, float(w), name=f"macro_alone_{float(w):g}Hz") for w in bandwidths]


def sap_cases(*, duration: float = DEFAULT_DURATION, payload_errors=(0.2, -0.2), time_step: float = 1e-4,
              micro_bandwidth: float | None = None, centering_bandwidth: float | None = None,
              mechanism: str = "parallel", scenario: Scenario | None = None) -> list[MicrostageCase]:
    """(d) the macro-micro pair on Drake's SAP plant at ``time_step`` (the compliant SAP plant of
    plants/sap_actuation.py: rotor bodies on spring-dampers), beside the exact plant's (b)."""
    out = []
    for pe in payload_errors:
        b = _base(scenario, mechanism, duration=duration, payload_error=pe, centering_bandwidth=centering_bandwidth,
                  micro_bandwidth=micro_bandwidth)
        from mami_drake.scenario import default_simulator_config

        d = b.replace(plant={"kind": "sap", "time_step": time_step}, simulator=default_simulator_config())
        out.append(MicrostageCase(f"macro_micro_sap{pe:+.0%}", d,
                                  label=f"(d) macro-micro on SAP at {1e3 * time_step:g} ms"))
    return out


def fault_cases(*, duration: float = DEFAULT_DURATION, payload_error: float = 0.2,
                micro_bandwidth: float | None = None, centering_bandwidth: float | None = None,
                mechanism: str = "parallel", scenario: Scenario | None = None) -> list[MicrostageCase]:
    """The macro-micro controller under faults, on the compliant macro: the compensation's
    stiffness 30 % off either way, the plant's friction doubled, the end-point sensor dropping out
    for 50 ms (at 0.25 s) and a stroke that the motion needs more of than it has."""
    b = _base(scenario, mechanism, duration=duration, payload_error=payload_error,
              centering_bandwidth=centering_bandwidth, micro_bandwidth=micro_bandwidth)
    return [
        MicrostageCase("fault_stiffness+30%", b.replace(endpoint={"compensation": {"stiffness_scale": 1.3}}),
                       label="fault: stiffness model 30 % high"),
        MicrostageCase("fault_stiffness-30%", b.replace(endpoint={"compensation": {"stiffness_scale": 0.7}}),
                       label="fault: stiffness model 30 % low"),
        MicrostageCase("fault_friction_x2", b.replace(plant={"deviation": {"friction": 2.0}}),
                       label="fault: friction doubled"),
        MicrostageCase("fault_dropout_50ms", b.replace(endpoint={"sensor": {"dropouts": [[0.25, 0.05]]}}),
                       label="fault: end-point sensor out 0.25-0.30 s"),
        # A twentieth of each micro joint's range: on the paper's mechanism 0.025 rad of 0.5, where (b)
        # uses 0.037 in the first 0.4 s and 0.062 over 2 s (with the centring loop); on the industrial
        # stage 50 um and 0.25 mrad, where (b) uses 0.23 mm and 0.66 mrad: the stage reaches its limit
        # in either run. (The label names no mechanism's numbers.)
        MicrostageCase("fault_stroke_limit", b.replace(endpoint={"loop": {"stroke_fraction": 0.05}}),
                       label="fault: usable stroke 0.05 of each micro joint's range"),
    ]


def _run_case_task(task) -> dict:
    """One case on a worker (picklable): runs it, saves its log to DIR/<name>.npz, returns its row."""
    case, out = task
    row = {"label": case.label, "payload_error": case.scenario.payload.error,
           "duration": case.scenario.duration, "mechanism": case.scenario.mechanism,
           "plant": case.scenario.plant.kind,
           "motion": ({k: getattr(case.scenario.motion, k) for k in ("amplitude", "frequency", "path_direction")}
                      if hasattr(case.scenario.motion, "amplitude") else case.scenario.to_dict()["motion"])}
    start = time.perf_counter()
    try:
        r = run_case(case)
    except RUN_ERRORS as exc:
        # A refused run is a row of the table (the paper's laws on the compliant macro leave
        # a micro joint's range): its one-line reason and the time it was refused at.
        return {**row, "wall_time_s": time.perf_counter() - start, **refusal(exc)}
    row = {**row, "wall_time_s": r.wall_time, "refused": None, **r.metrics}
    loop = case.scenario.endpoint.loop
    if case.scenario.plant.welded == "micro" and loop.enabled:
        row["macro_bandwidth_hz"] = loop.bandwidth if loop.correction else 0.0
    np.savez_compressed(Path(out) / f"{case.name}.npz", **{k: v for k, v in r.log.items()})
    return row


def run_study(out_dir, *, short: bool = False, cases=None, progress=None, processes: int | None = 1,
              scheduler: str | None = None, resume: bool = False) -> dict:
    """Runs the study's cases on the study runner (:mod:`~mami_drake.studies.runner`: Dask, the
    journal DIR/microstage.journal, ``resume``); writes DIR/microstage.md, DIR/microstage.json, a
    log per case (DIR/<case>.npz) and the figures.

    Returns the summary (per case: metrics, label, payload error, mechanism, plant, wall time)."""
    from mami_drake.studies.runner import Journal, map_journaled

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cases is None:
        cases = study_cases(duration=SHORT_DURATION if short else DEFAULT_DURATION)
    params = {"cases": {c.name: c.scenario.to_dict() for c in cases}}
    book = Journal(out / "microstage.journal", "microstage", params, resume=resume)
    try:
        rows = map_journaled(_run_case_task, [(c, str(out)) for c in cases], book, processes=processes,
                             scheduler=scheduler, progress=bool(progress), desc="microstage", unit="run")
    finally:
        book.close()
    summary = {c.name: row for c, row in zip(cases, rows, strict=True)}
    logs = {}
    for name, row in summary.items():
        if not row["refused"]:
            with np.load(out / f"{name}.npz", allow_pickle=False) as data:
                logs[name] = {k: data[k] for k in data.files}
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


def describe_runs(summary: dict) -> str:
    """One line naming what the table's runs are: mechanism(s), plant(s), duration(s), motion(s),
    and whether they are short (the paper's motion lasts :data:`DEFAULT_DURATION`)."""
    if not any("mechanism" in row for row in summary.values()):
        return "Runs of unnamed cases."

    def joined(key, fmt=str):
        return ", ".join(dict.fromkeys(fmt(row[key]) for row in summary.values() if key in row))

    def motion(m):
        return f"A = {m['amplitude']:g} m, f = {m['frequency']:g} Hz along {tuple(m['path_direction'])}"

    durations = [row["duration"] for row in summary.values() if "duration" in row]
    short = any(d < DEFAULT_DURATION for d in durations)
    note = " (SHORT runs: the paper's motion lasts 2 s; these are not the study's figures)" if short else ""
    times = joined("duration", lambda d: f"{d:g} s")
    return (f"Mechanism {joined('mechanism')}; {joined('plant')} plant; {times}{note}; "
            f"motion {joined('motion', motion)}.")


def format_table(summary: dict) -> str:
    lines = [
        describe_runs(summary),
        "",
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
