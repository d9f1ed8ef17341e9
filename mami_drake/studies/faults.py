"""The fault catalogue: what each controller survives, fault by fault.

Each fault is a scenario setting (:data:`FAULTS`); each controller is one of
:data:`CONTROLLERS`. Every cell runs the paper's motion on the exact plant under a 1 kHz
controller and reports the peak position error, the peak error from 0.2 s after the fault
on, the time in saturation, the peak small-joint excursion, Theorem 1's verdict (augmented-
error laws), and whether the run survived or was refused (with the one-line reason).
``mami-drake faults --out DIR`` writes DIR/faults.md and DIR/faults.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mami_drake.control.laws import Adaptive, ResolvedAcceleration, Robust, Stabilizing
from mami_drake.control.sensors import Sensors
from mami_drake.simulation import Scenario
from mami_drake.studies.runner import RUN_ERRORS, Journal, failure_text, map_journaled

__all__ = ["CONTROLLERS", "FAULTS", "run_faults", "write_faults"]

CONTROLLERS = {
    "resolved acceleration": ResolvedAcceleration(),
    "$T^s$ alone": Stabilizing(),
    "robust, interval bounds": Robust(bounds="interval"),
    "adaptive": Adaptive(),
}
"""The catalogue's controllers (label -> settings)."""

_OBSERVED = Sensors(counts_per_revolution=2**20, velocity="observer")

FAULTS = {
    "none (+20 % payload)": (dict(), 0.0),
    "macro torque limit 122 N m": (dict(limits={"torque_macro": 122.0}), 0.0),
    "encoders 2^20, plant velocity": (dict(sensors=Sensors(counts_per_revolution=2**20)), 0.0),
    "encoders 2^20, differenced velocity": (
        dict(sensors=Sensors(counts_per_revolution=2**20, velocity="difference")), 0.0),
    "encoders 2^20, observer": (dict(sensors=_OBSERVED), 0.0),
    "payload picked up at 1 s (+20 %)": (dict(payload={"error": 0.0, "step_time": 1.0, "step": 0.2}), 1.0),
    "payload dropped at 1 s (-20 %)": (dict(payload={"error": 0.0, "step_time": 1.0, "step": -0.2}), 1.0),
    "payload picked up at 1 s, encoders + observer": (
        dict(payload={"error": 0.0, "step_time": 1.0, "step": 0.2}, sensors=_OBSERVED), 1.0),
    "payload dropped at 1 s, encoders + observer": (
        dict(payload={"error": 0.0, "step_time": 1.0, "step": -0.2}, sensors=_OBSERVED), 1.0),
    "initial error 5 cm, 0.1 rad": (dict(motion={"initial_offset": [0.05, 0.0, 0.1]}), 0.0),
    "near-singular path (+y to 0.8 m, 1/kappa(G_l) 0.075)": (
        dict(motion={"path_direction": [0.0, 1.0, 0.0], "amplitude": 0.4, "frequency": 0.35}), 0.0),
    "path past the singularity threshold (+y to 0.92 m, 1/kappa 0.025)": (
        dict(motion={"path_direction": [0.0, 1.0, 0.0], "amplitude": 0.46, "frequency": 0.25}), 0.0),
}
"""fault label -> (scenario changes, the fault's time [s])."""


@dataclass(frozen=True)
class _Cell:
    """A picklable catalogue cell."""

    fault: str
    controller: str
    scenario: Scenario
    fault_time: float

    def __call__(self, _=None) -> dict:
        from mami_drake.analysis import check_lyapunov_log
        from mami_drake.simulation import simulate

        out = dict(fault=self.fault, controller=self.controller)
        try:
            r = simulate(self.scenario)
        except RUN_ERRORS + (ValueError,) as exc:
            out.update(survived=False, refused=failure_text(exc))
            return out
        e = np.linalg.norm(r.log["e"][:, :2], axis=1)
        after = r.log["t"] >= self.fault_time + 0.2
        verdict = None
        if self.scenario.control.law.augmented_error_law:
            check = check_lyapunov_log(r.log, self.scenario.gains)
            verdict = check.verdict
            if self.scenario.payload_within_declared_set is False:
                verdict = "void (payload outside the declared set)"
        out.update(
            survived=True,
            refused=None,
            peak_position_error=float(e.max()),
            peak_error_from_fault_plus_0_2s=float(e[after].max()) if after.any() else None,
            time_in_saturation_s=r.metrics["time_in_saturation_s"],
            peak_small_joint_excursion=r.metrics["peak_small_joint_excursion"],
            v_check=verdict,
        )
        return out


def run_faults(*, base: Scenario | None = None, processes: int | None = None, scheduler: str | None = None,
               faults=None, controllers=None, progress: bool = False, journal: str | Path | None = None,
               resume: bool = False) -> list[dict]:
    """Every fault x controller cell (see the module docstring), in the tables' order.

    Args:
        processes: local Dask workers (None: one per core; 1 without ``scheduler``: in this
            process); ignored with ``scheduler``.
        scheduler: the address of an existing Dask scheduler (``tcp://host:8786``).
        journal: a JSON-lines file that receives every cell as it finishes
            (:class:`~mami_drake.studies.runner.Journal`).
        resume: keep the cells ``journal`` holds (it must hold this catalogue: the same cells,
            each with the same scenario) and run the others.
    """
    from mami_drake.studies.comparison import scenario_dict

    if processes is not None and (isinstance(processes, bool) or not (isinstance(processes, int) and processes >= 1)):
        raise ValueError(f"processes must be a positive integer, got {processes!r}")  # before the journal is made
    base = Scenario(plant={"kind": "exact"}) if base is None else base
    faults = FAULTS if faults is None else faults
    controllers = CONTROLLERS if controllers is None else controllers
    cells = [
        _Cell(f, c, base.replace(control={"law": settings}).replace(**changes), t)
        for f, (changes, t) in faults.items()
        for c, settings in controllers.items()
    ]
    params = dict(cells=[dict(fault=c.fault, controller=c.controller, fault_time=c.fault_time,
                              scenario=scenario_dict(c.scenario)) for c in cells])
    book = Journal(journal, "faults", params, resume=resume) if journal is not None else None
    try:
        return map_journaled(_run_cell, cells, book, processes=processes, scheduler=scheduler, progress=progress,
                             desc="faults", unit="run")
    finally:
        if book:
            book.close()


def _run_cell(cell: _Cell) -> dict:
    return cell()


def _cell_text(d: dict) -> str:
    if not d["survived"]:
        # The reason's first clause, without the system's name (faults.json has it whole).
        reason = d["refused"].split("; ")[0]
        reason = reason.split(": ", 1)[1] if reason.startswith("exact_plant: ") else reason
        return f"refused: {reason}"
    after = d["peak_error_from_fault_plus_0_2s"]
    parts = [f"{1e6 * d['peak_position_error']:.3g} um"]
    if after is not None:
        parts.append(f"{1e6 * after:.3g} um from +0.2 s")
    if d["time_in_saturation_s"]:
        parts.append(f"sat {d['time_in_saturation_s']:.3g} s")
    parts.append(f"phi_s {d['peak_small_joint_excursion']:.2g} rad")
    if d["v_check"]:
        parts.append(f"V {d['v_check']}")
    return "; ".join(parts)


def write_faults(results: list[dict], out_dir) -> list[Path]:
    """DIR/faults.json (every cell) and DIR/faults.md (a fault x controller table)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "faults.json").write_text(json.dumps(results, indent=2))
    controllers = list(dict.fromkeys(d["controller"] for d in results))
    faults = list(dict.fromkeys(d["fault"] for d in results))
    cell = {(d["fault"], d["controller"]): d for d in results}
    lines = [
        "| fault | " + " | ".join(controllers) + " |",
        "|---|" + "---|" * len(controllers),
    ]
    for f in faults:
        lines.append(f"| {f} | " + " | ".join(_cell_text(cell[(f, c)]) for c in controllers) + " |")
    text = (
        "# Fault catalogue\n\nExact plant, 1 kHz controller, the paper's motion (2 s). Each cell: peak plate "
        "position error; the peak from 0.2 s after the fault; time in torque saturation; peak small-joint "
        "excursion; Theorem 1's V check (augmented-error laws); or the one-line reason it was refused.\n\n"
        + "\n".join(lines) + "\n"
    )
    (out / "faults.md").write_text(text)
    return [out / "faults.json", out / "faults.md"]
