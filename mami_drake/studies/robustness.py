"""Does (b) hold on plants it was not tuned to? The macro-micro pair on plant variations.

The controller of a (b) scenario (default: the shipped ``models/scenarios/<mechanism>_macro_micro.yaml``:
the law, its deflection / friction / rotor compensation from the nominal actuation file, the
centring loop and the micro loop cancelling the transmission-error harmonics that file names)
runs unchanged; only the plant changes, each variant a scenario of its own:

- ``te1`` / ``te2``: each macro gear's transmission error replaced by one harmonic at once /
  twice per wave-generator (motor) turn, at the datasheet's worst case, 1 arcmin peak to peak
  (amplitude :data:`TE_AMPLITUDE`), at a phase per joint the controller does not know
  (:data:`TE_PHASES`); ``te1_90`` / ``te2_90`` the same a quarter turn of phase later (a second
  draw). The plant's actuation file is written to ``DIR/actuation/`` and named by
  ``plant.actuation``; the controller keeps the nominal file (``endpoint.compensation.actuation``);
- ``stiff+30%`` / ``stiff-30%``: every macro gear's compliance 30 % stiffer / softer than the
  nominal curve (``plant.deviation.stiffness``);
- ``friction_x2``: every friction torque doubled (``plant.deviation.friction``);
- ``noise_theta_10urad``: the end-point sensor's theta noise 10 urad (x, y 1 um as nominal).

:func:`variant_scenarios` builds them for a (b) scenario and a motion; :func:`run_variants` runs
them on the study runner (Dask, the journal ``DIR/robustness.journal``, ``--resume``) and writes
``DIR/robustness.md`` and ``.json`` (``mami-drake robustness --out DIR``; docs/micro_stage.md
section 7).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from mami_drake.endpoint_metrics import SETTLE_TIME
from mami_drake.plants.transmission import ARCMIN

__all__ = ["MOTIONS", "TARGET", "TE_AMPLITUDE", "VARIANTS", "format_table", "run_variants", "variant_scenarios"]

TARGET = 2e-6
"""(b)'s target [m]: peak ||e_xy|| after :data:`~mami_drake.endpoint_metrics.SETTLE_TIME`."""

TE_AMPLITUDE = 0.5 * ARCMIN
"""[rad] A transmission error of 1 arcmin peak to peak (the datasheet's worst case), 1.454e-4 rad."""

TE_PHASES = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)
"""The plant's transmission-error phase per macro joint [rad] (the controller knows none of them;
cycled over the macro joints)."""

MOTIONS = {"paper": {}, "A0.12_f0.6": {"amplitude": 0.12, "frequency": 0.6}}
"""The motions: the paper's (0.15 m at 0.5 Hz over 2 s) and a second one (0.12 m at 0.6 Hz)."""

VARIANTS = ("nominal", "te1", "te2", "stiff+30%", "stiff-30%", "friction_x2", "noise_theta_10urad")
"""The table's variants; also known: ``te1_90`` / ``te2_90`` (a second phase draw)."""


def _te_file(base, name: str, folder: Path) -> str:
    """The plant's actuation file of a ``te*`` variant: the base's file with each compliant macro
    gear's transmission error one harmonic (per joint, overriding the group's part)."""
    import yaml

    from mami_drake.plants.actuated import scenario_actuation

    model = base.models()[0]
    nominal = scenario_actuation(base.replace(plant={"deviation": {}}), model)
    per_turn = 1.0 if name.startswith("te1") else 2.0
    shift = 0.5 * math.pi if name.endswith("_90") else 0.0
    raw = yaml.safe_load(Path(base.plant.actuation).read_text(encoding="utf-8"))
    section = dict(raw.get("actuation") or {})
    k = 0
    for i, joint in enumerate(nominal.joints[: model.n_macro]):
        if joint.compliance.active and joint.transmission_error.active:
            name_i = model.actuator_names[i]
            entry = dict(section.get(name_i) or {})
            entry["transmission_error"] = {"amplitudes": [TE_AMPLITUDE], "harmonics": [per_turn],
                                           "phases": [TE_PHASES[k % len(TE_PHASES)] + shift]}
            section[name_i] = entry
            k += 1
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{model.name}_{name}.actuation.yaml"
    text = ("# A plant variant of mami-drake's robustness study (studies/robustness.py): the file below\n"
            f"# {base.plant.actuation}\n# with each compliant macro gear's transmission error one harmonic at "
            f"{per_turn:g} per motor turn, 1 arcmin peak to peak.\n")
    path.write_text(text + yaml.safe_dump({"actuation": section}, sort_keys=False), encoding="utf-8")
    return str(path)


def variant_scenario(base, name: str, folder: Path):
    """(b) ``base`` with the plant (or the sensor) of variant ``name``; the controller unchanged."""
    if name == "nominal":
        return base
    if name in ("te1", "te2", "te1_90", "te2_90"):
        nominal = base.endpoint.compensation.actuation or base.plant.actuation
        return base.replace(plant={"actuation": _te_file(base, name, folder)},
                            endpoint={"compensation": {"actuation": nominal}})
    if name in ("stiff+30%", "stiff-30%"):
        return base.replace(plant={"deviation": {"stiffness": 1.3 if name == "stiff+30%" else 0.7}})
    if name == "friction_x2":
        return base.replace(plant={"deviation": {"friction": 2.0}})
    if name == "noise_theta_10urad":
        return base.replace(endpoint={"sensor": {"noise": [1e-6, 1e-6, 1e-5]}})
    raise ValueError(f"unknown variant {name!r}; the known ones: {', '.join(VARIANTS)}, te1_90, te2_90")


def variant_scenarios(base, folder, *, variants=VARIANTS) -> list[tuple[str, object]]:
    """(variant, scenario) for each variant of the (b) scenario ``base`` (module docstring)."""
    if not (base.endpoint.sensor.enabled and base.endpoint.loop.enabled):
        raise ValueError("the robustness study runs a macro-micro scenario (endpoint.sensor and endpoint.loop "
                         "enabled; e.g. models/scenarios/parallel_macro_micro.yaml)")
    if base.plant.actuation in (None, "ideal"):
        raise ValueError("the robustness study varies the plant's actuation file: plant.actuation must name one")
    return [(v, variant_scenario(base, v, Path(folder))) for v in variants]


def _run_task(task) -> dict:
    """One variant on a worker (picklable): its end-point figures and the peak's time."""
    from mami_drake.run import simulate
    from mami_drake.studies.runner import RUN_ERRORS, failure_text

    key, scenario = task
    start = time.perf_counter()
    try:
        r = simulate(scenario)
    except RUN_ERRORS as exc:  # a refused run is a row of the table
        return {"refused": failure_text(exc), "wall_time_s": time.perf_counter() - start}
    m = dict(r.metrics["endpoint"])
    rows = r.endpoint
    e = np.linalg.norm(rows["e_true"][:, :2], axis=1)
    t = rows["t_pose"]
    after = t >= SETTLE_TIME - 1e-12
    m["time_of_peak_after_settle"] = float(t[after][np.argmax(e[after])])
    m["wall_time_s"] = r.wall_time
    m["refused"] = None
    return m


def run_variants(out_dir, *, bases: dict, motions=tuple(MOTIONS), payload_errors=(0.2,), duration: float = 2.0,
                 variants=VARIANTS, processes: int | None = 1, scheduler: str | None = None, resume: bool = False,
                 progress: bool = False) -> dict:
    """Runs every (mechanism, motion, payload error, variant) of the (b) scenarios ``bases``
    (mechanism label -> scenario) on the study runner; writes DIR/robustness.md and .json."""
    from mami_drake.studies.runner import Journal, map_journaled

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tasks, meta = [], []
    for label, base in bases.items():
        for motion in motions:
            if motion not in MOTIONS:
                raise ValueError(f"unknown motion {motion!r}; the known ones: {', '.join(MOTIONS)}")
            for pe in payload_errors:
                b = base.replace(payload={"error": pe}, motion={**MOTIONS[motion], "duration": duration})
                for v, s in variant_scenarios(b, out / "actuation", variants=variants):
                    key = f"{label}/{motion}/{pe:+.0%}/{v}"
                    tasks.append((key, s))
                    meta.append({"mechanism": label, "motion": motion, "payload_error": pe, "variant": v})
    params = {"runs": {key: s.to_dict() for key, s in tasks}}
    book = Journal(out / "robustness.journal", "robustness", params, resume=resume)
    try:
        results = map_journaled(_run_task, tasks, book, processes=processes, scheduler=scheduler,
                                progress=progress, desc="robustness", unit="run")
    finally:
        book.close()
    rows = {key: {**info, **m} for (key, _), info, m in zip(tasks, meta, results, strict=True)}
    (out / "robustness.json").write_text(json.dumps(rows, indent=2, default=str))
    (out / "robustness.md").write_text(format_table(rows))
    return rows


def format_table(rows: dict) -> str:
    """The rows (of :func:`run_variants`, or its robustness.json) as a markdown table."""
    lines = ["| mechanism | motion | payload | plant variant | peak ‖e_xy‖ after 0.2 s [um] | at t [s] | "
             "RMS after 0.2 s [um] | <= 2 um | peak micro torque [N m] | torques clipped [ms] | "
             "payload estimate [kg] | wall [s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows.values():
        head = f"| {r['mechanism']} | {r['motion']} | {r['payload_error']:+.0%} | {r['variant']} |"
        if r.get("refused"):
            lines.append(f"{head} refused: {r['refused'].replace('|', '/')} | | | no | | | | "
                         f"{r['wall_time_s']:.0f} |")
            continue
        peak = r["peak_position_error_after_settle"]
        torque = r.get("peak_micro_torque")
        clipped = r.get("time_saturated_s")
        m_hat = r.get("m_hat_final")
        lines.append(f"{head} {1e6 * peak:.3g} | {r['time_of_peak_after_settle']:.3g} | "
                     f"{1e6 * r['rms_position_error_after_settle']:.3g} | {'yes' if peak <= TARGET else 'NO'} | "
                     f"{'-' if torque is None else f'{torque:.3g}'} | "
                     f"{'-' if clipped is None else f'{1e3 * clipped:.3g}'} | "
                     f"{'-' if m_hat is None else f'{m_hat:.4g}'} | {r['wall_time_s']:.0f} |")
    return "\n".join(lines) + "\n"
