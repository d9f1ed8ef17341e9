"""Does (b) hold on plants it was not tuned to? The macro-micro pair on plant variations.

The controller of the micro-stage study's (b) (``macro_micro`` of
:func:`~mami_drake.studies.microstage.study_cases`: the law, its deflection / friction / rotor
compensation from the nominal actuation file, the centring loop and the micro loop cancelling the
transmission-error harmonics that file names) runs unchanged; only the plant changes
(the stage's ``plant_actuation`` and its ``sensor``):

- ``te1`` / ``te2``: each macro gear's transmission error replaced by one harmonic at once /
  twice per wave-generator (motor) turn, at the datasheet's worst case, 1 arcmin peak to peak
  (amplitude :data:`TE_AMPLITUDE`), at a phase per joint that the controller does not know
  (:data:`TE_PHASES`);
- ``stiff+30%`` / ``stiff-30%``: every macro gear's compliance 30 % stiffer / softer than the
  nominal curve (:func:`~mami_drake.studies.microstage.scaled_actuation`);
- ``friction_x2``: every friction torque doubled;
- ``noise_theta_10urad``: the end-point sensor's theta noise 10 urad (x, y 1 um as nominal).

:func:`variant_cases` builds (name, scenario, stage, case) for a mechanism and a motion (and,
with ``micro_loop``, the micro loop's settings changed, e.g. the loop before);
:func:`run_variants` runs them and writes a markdown table
(``python -m mami_drake.studies.robustness --out DIR [--short] [--micro-loop JSON]``). The table,
what it found and what changed for it: docs/micro_stage.md section 7.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from mami_drake.control.endpoint_sensor import EndpointSensorSettings
from mami_drake.plants.transmission import ARCMIN
from mami_drake.studies.microstage import (
    SETTLE_TIME,
    _collect,
    case_metrics,
    case_stage,
    scaled_actuation,
    study_cases,
)

__all__ = ["MOTIONS", "TARGET", "TE_AMPLITUDE", "VARIANTS", "variant_cases", "run_variants", "format_table"]

TARGET = 2e-6
"""(b)'s target [m]: peak ||e_xy|| after :data:`SETTLE_TIME`."""

TE_AMPLITUDE = 0.5 * ARCMIN
"""[rad] A transmission error of 1 arcmin peak to peak (the datasheet's worst case), 1.454e-4 rad."""

TE_PHASES = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)
"""The plant's transmission-error phase per macro joint [rad] (the controller knows none of them;
cycled over the macro joints)."""

MOTIONS = {"paper": {}, "A0.12_f0.6": {"amplitude": 0.12, "frequency": 0.6}}
"""The motions: the paper's (0.15 m at 0.5 Hz over 2 s) and a second one (0.12 m at 0.6 Hz)."""

VARIANTS = ("nominal", "te1", "te2", "stiff+30%", "stiff-30%", "friction_x2", "noise_theta_10urad")
"""The table's variants; also known: ``te1_90`` / ``te2_90``, the same errors a quarter turn of
phase later on every joint (the phase is unknown: a second draw)."""


def _with_te(actuation, per_motor_turn: float, amplitude: float = TE_AMPLITUDE, phases=TE_PHASES):
    """``actuation`` with each compliant macro gear's transmission error one harmonic of
    ``per_motor_turn`` cycles per motor turn at ``amplitude``, phase ``phases[j % len]``."""
    joints = []
    k = 0
    for j in actuation.joints:
        te = j.transmission_error
        if j.compliance.active and te.active:
            te = dataclasses.replace(te, amplitudes=(amplitude,), harmonics=(float(per_motor_turn),),
                                     phases=(phases[k % len(phases)],))
            k += 1
        joints.append(dataclasses.replace(j, transmission_error=te))
    return dataclasses.replace(actuation, joints=tuple(joints))


def plant_variant(name: str, actuation, sensor: EndpointSensorSettings):
    """(the plant's actuation, the sensor) of variant ``name`` from the nominal ones."""
    if name == "nominal":
        return actuation, sensor
    if name in ("te1", "te2", "te1_90", "te2_90"):
        phases = TE_PHASES if len(name) == 3 else tuple(p + 0.5 * math.pi for p in TE_PHASES)
        return _with_te(actuation, 1.0 if name.startswith("te1") else 2.0, phases=phases), sensor
    if name in ("stiff+30%", "stiff-30%"):
        return scaled_actuation(actuation, stiffness=1.3 if name == "stiff+30%" else 0.7), sensor
    if name == "friction_x2":
        return scaled_actuation(actuation, friction=2.0), sensor
    if name == "noise_theta_10urad":
        return actuation, dataclasses.replace(sensor, noise=(1e-6, 1e-6, 1e-5))
    raise ValueError(f"unknown variant {name!r}; the known ones: {', '.join(VARIANTS)}")


def variant_cases(*, mechanism: str = "parallel", motion: str = "paper", payload_error: float = 0.2,
                  duration: float = 2.0, variants=VARIANTS, micro_loop: dict | None = None):
    """(name, scenario, stage, case) per variant: the study's (b) at ``payload_error`` on
    ``mechanism`` with ``motion`` (a key of :data:`MOTIONS`), its plant changed as the variant says
    and its controller (compensation, loops) the nominal one; ``micro_loop``: fields of the micro
    loop's EndpointLoopSettings changed (e.g. ``{"harmonic_displacement": False}``, the loop
    before), the same for every variant."""
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; the known ones: {', '.join(MOTIONS)}")
    (case,) = [c for c in study_cases(duration=duration, payload_errors=(payload_error,), paper_laws=False,
                                      mechanism=mechanism) if c.name.startswith("macro_micro")]
    case = dataclasses.replace(case, scenario=case.scenario.replace(motion=dict(MOTIONS[motion])))
    if micro_loop:
        case = dataclasses.replace(case, loop=dataclasses.replace(case.loop, **micro_loop))
    scenario, stage = case_stage(case)
    out = []
    for v in variants:
        plant, sensor = plant_variant(v, stage.plant_actuation, stage.sensor)
        vcase = dataclasses.replace(case, name=f"{v}{payload_error:+.0%}", sensor=sensor)
        out.append((v, scenario, dataclasses.replace(stage, plant_actuation=plant, sensor=sensor), vcase))
    return out


def run_variant(scenario, stage, case, *, keep_log: bool = False):
    """Runs one variant; its metrics (the study's, :func:`~mami_drake.studies.microstage.case_metrics`),
    and with ``keep_log`` (metrics, the study's log)."""
    from mami_drake.run import simulate

    r = simulate(scenario, endpoint=stage)
    # The law's torque rows left out: _collect would measure the disturbance on the case's own
    # (nominal) plant, not this variant's; the plate error is what is compared here.
    log = _collect({k: v for k, v in r.log.items() if k != "torque"}, case)
    m = case_metrics(log, scenario)
    e = np.linalg.norm(log["e_true"][:, :2], axis=1)
    t = log["t_pose"]
    after = t >= SETTLE_TIME - 1e-12
    m["time_of_peak_after_settle"] = float(t[after][np.argmax(e[after])])
    m["wall_time_s"] = r.wall_time
    return (m, log) if keep_log else m


def run_variants(out_dir, *, mechanisms=("parallel", "industrial"), motions=tuple(MOTIONS), payload_errors=(0.2,),
                 duration: float = 2.0, variants=VARIANTS, micro_loop: dict | None = None, progress=None) -> dict:
    """Runs every (mechanism, motion, payload error, variant); writes DIR/robustness.md and .json."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for mech in mechanisms:
        for motion in motions:
            for pe in payload_errors:
                for v, s, stage, case in variant_cases(mechanism=mech, motion=motion, payload_error=pe,
                                                       duration=duration, variants=variants,
                                                       micro_loop=micro_loop):
                    key = f"{mech}/{motion}/{pe:+.0%}/{v}"
                    if progress is not None:
                        print(f"robustness: {key} ...", file=progress, flush=True)
                    start = time.perf_counter()
                    try:
                        m, log = run_variant(s, stage, case, keep_log=True)
                        m["refused"] = None
                        np.savez_compressed(out / f"{key.replace('/', '_')}.npz",
                                            t=log["t_pose"], e_true=log["e_true"], phi=log["phi"])
                    except Exception as exc:  # a refused run is a row of the table
                        m = {"refused": str(exc).splitlines()[0][:200], "wall_time_s": time.perf_counter() - start}
                    rows[key] = {"mechanism": mech, "motion": motion, "payload_error": pe, "variant": v, **m}
                    (out / "robustness.json").write_text(json.dumps(rows, indent=2, default=str))
                    (out / "robustness.md").write_text(format_table(rows))
    return rows


def format_table(rows: dict) -> str:
    """The rows (of :func:`run_variants`, or its robustness.json) as a markdown table."""
    lines = ["| mechanism | motion | payload | plant variant | peak ‖e_xy‖ after 0.2 s [um] | at t [s] | "
             "RMS after 0.2 s [um] | <= 2 um | peak micro torque [N m] | torques clipped [ms] | wall [s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows.values():
        head = f"| {r['mechanism']} | {r['motion']} | {r['payload_error']:+.0%} | {r['variant']} |"
        if r.get("refused"):
            lines.append(f"{head} refused: {r['refused'].replace('|', '/')} | | | no | | | {r['wall_time_s']:.0f} |")
            continue
        peak = r["peak_position_error_after_settle"]
        torque = r.get("peak_micro_torque")
        clipped = r.get("time_saturated_s")
        lines.append(f"{head} {1e6 * peak:.3g} | {r['time_of_peak_after_settle']:.3g} | "
                     f"{1e6 * r['rms_position_error_after_settle']:.3g} | {'yes' if peak <= TARGET else 'NO'} | "
                     f"{'-' if torque is None else f'{torque:.3g}'} | "
                     f"{'-' if clipped is None else f'{1e3 * clipped:.3g}'} | {r['wall_time_s']:.0f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m mami_drake.studies.robustness", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--short", action="store_true", help="the paper's mechanism and motion, +20 %% only")
    p.add_argument("--mechanisms", default="parallel,industrial")
    p.add_argument("--motions", default=",".join(MOTIONS))
    p.add_argument("--payload-errors", default="0.2")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--micro-loop", default=None, metavar="JSON",
                   help='micro-loop settings changed, e.g. \'{"harmonic_displacement": false}\' (the loop before)')
    a = p.parse_args(argv)
    if a.short:
        mechs, motions, pes = ("parallel",), ("paper",), (0.2,)
    else:
        mechs = tuple(a.mechanisms.split(","))
        motions = tuple(a.motions.split(","))
        pes = tuple(float(v) for v in a.payload_errors.split(","))
    micro = None if a.micro_loop is None else json.loads(a.micro_loop)
    if micro and "harmonics" in micro:  # JSON lists to the settings' tuple of (joint, rad per rad) pairs
        micro["harmonics"] = tuple((int(j), float(c)) for j, c in micro["harmonics"])
    rows = run_variants(a.out, mechanisms=mechs, motions=motions, payload_errors=pes, duration=a.duration,
                        variants=tuple(a.variants.split(",")), micro_loop=micro, progress=sys.stderr)
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
