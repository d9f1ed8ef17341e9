"""The paper's laws, unchanged, on the macro robot as it is built (issue 18, Deliver 5, first half).

Each case runs a law (adaptive; robust with interval bounds) on the exact plant at a payload
error of +-20 % with an actuation (plants/transmission.py) built up part by part from the
paper's ideal actuators to the datasheet defaults (``models/macro_strain_wave_32.actuation.yaml``).
The controller reads the motor-side encoders (theta_m / N) unless a case says "link"; its
tracking error is what it sees. What the plate does is the true error, computed here from the
logged link-side state: ``e_xy = u(phi) - u_d`` on the closure at the true phi.

    python -m mami_drake.studies.macro --out results/macro

writes ``macro.json`` (every case's figures) and ``macro.md`` (the table).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

__all__ = ["CASES", "MacroCase", "run_case", "true_task_error", "write_actuation"]


@dataclass(frozen=True)
class MacroCase:
    """One row: a name, the actuation parts on the macro joints (from the datasheet file), and
    overrides of the motor's rotor inertia [kg m^2] and the encoders' side."""

    name: str
    parts: tuple[str, ...]
    rotor_inertia: float | None = None
    encoders: str = "motor"
    friction: dict | None = None
    """Overrides of the datasheet friction's fields."""


CASES = (
    MacroCase("rigid (ideal actuators)", ()),
    MacroCase("rotor inertia alone (1e-4 kg m^2: 1 kg m^2 at the link)", ("motor",), rotor_inertia=1.0e-4),
    MacroCase("rotor inertia alone (datasheet: 6.1 kg m^2 at the link)", ("motor",)),
    MacroCase("compliant (1 kg m^2 rotor)", ("motor", "compliance"), rotor_inertia=1.0e-4),
    MacroCase("compliant", ("motor", "compliance")),
    MacroCase("compliant + friction", ("motor", "compliance", "friction")),
    MacroCase(
        "compliant + Coulomb friction of 2 % of the peak torque (the prior study's)",
        ("motor", "compliance", "friction"),
        friction={"coulomb": 2.6, "viscous": 0.0, "static": 2.6},
    ),
    MacroCase(
        "compliant + 2 % Coulomb friction, link-side encoders",
        ("motor", "compliance", "friction"),
        friction={"coulomb": 2.6, "viscous": 0.0, "static": 2.6},
        encoders="link",
    ),
    MacroCase(
        "compliant + transmission error + current loop (no friction)",
        ("motor", "compliance", "transmission_error", "current_loop"),
    ),
    MacroCase(
        "all parts (+ transmission error, current loop)",
        ("motor", "compliance", "friction", "transmission_error", "current_loop"),
    ),
    MacroCase(
        "all parts, link-side encoders",
        ("motor", "compliance", "friction", "transmission_error", "current_loop"),
        encoders="link",
    ),
)


def write_actuation(case: MacroCase, folder: Path) -> str:
    """The case's actuation file in ``folder`` (the datasheet file's macro parts); "ideal" for none."""
    from mami_drake.plants.transmission import strain_wave_32_path

    if not case.parts:
        return "ideal"
    base = yaml.safe_load(strain_wave_32_path().read_text(encoding="utf-8"))["actuation"]["macro"]
    macro = {k: dict(base[k]) for k in case.parts}
    if case.rotor_inertia is not None:
        macro["motor"]["rotor_inertia"] = case.rotor_inertia
    if case.friction is not None:
        macro["friction"].update(case.friction)
    folder.mkdir(parents=True, exist_ok=True)
    slug = "".join(c if c.isalnum() else "_" for c in case.name)[:60]
    path = folder / f"{slug}.actuation.yaml"
    path.write_text(yaml.safe_dump({"actuation": {"macro": macro}}, sort_keys=False), encoding="utf-8")
    return str(path)


def true_task_error(log: dict, model) -> np.ndarray:
    """(samples, task_dim): u(phi) - u_d at the logged true (link-side) phi, on the closure."""
    hint = None
    out = np.empty((len(log["t"]), model.task_dim))
    zeros = np.zeros(model.n_phi)
    for k, (phi, q) in enumerate(zip(log["phi"], log["q"], strict=True)):
        r = model.reduced_state(phi, zeros, q if hint is None else hint)
        hint = r.solution.q
        out[k] = r.solution.pose - log["u_d"][k]
    return out


def run_case(case: MacroCase, law: str, payload_error: float, folder: Path, *, duration: float = 2.0) -> dict:
    """Runs one case; returns its figures (true and seen errors [m], torque [N m], deflection
    [rad], wall and CPU time [s]) or, when the run fails, the failure and its time."""
    from mami_drake.control.sensors import Sensors
    from mami_drake.simulation import Scenario, simulate

    actuation = write_actuation(case, folder)
    s = Scenario(plant={"kind": "exact", "actuation": actuation}, control={"law": law}, motion={"duration": duration},
                 payload={"error": payload_error}, sensors=Sensors(encoders=case.encoders))
    if law == "robust":
        s = s.with_law(bounds="interval")
    row = {"case": case.name, "law": law, "payload_error": payload_error, "encoders": case.encoders}
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        result = simulate(s)
    except Exception as exc:  # noqa: BLE001 - a run that fails is a finding, recorded by its message
        row.update(status="failed", error=f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}")
        row.update(cpu_s=time.process_time() - cpu0, wall_s=time.perf_counter() - wall0)
        return row
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    log = result.log
    model = s.models()[0]
    e = true_task_error(log, model)
    exy = np.linalg.norm(e[:, :2], axis=1)
    seen = np.linalg.norm(log["e"][:, :2], axis=1)
    after = log["t"] >= 0.2 - 1e-12
    row.update(
        status="ok",
        peak_true_exy=float(exy.max()),
        peak_true_exy_after_0_2=float(exy[after].max()),
        peak_seen_exy=float(seen.max()),
        peak_seen_exy_after_0_2=float(seen[after].max()),
        peak_torque_norm=float(result.metrics["peak_torque_norm"]),
        peak_macro_torque=float(np.max(np.abs(log["torque"][:, : model.n_macro]))),
        time_in_saturation_s=float(result.metrics.get("time_in_saturation_s", 0.0)),
        cpu_s=cpu,
        wall_s=wall,
    )
    if "theta" in log:
        c = log["compliant_joints"]
        deflection = log["phi"][:, c] - log["theta"][:, c]
        row["peak_unseen_deflection_rad"] = float(np.max(np.abs(deflection))) if len(c) else 0.0
    if "payload_estimate" in log:
        row["payload_estimate_range"] = [float(np.min(log["payload_estimate"])), float(np.max(log["payload_estimate"]))]
    return row


def _fmt(v, scale=1e6, digits=3) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v * scale:.{digits}g}"


def table(rows) -> str:
    lines = [
        "| case | law | payload | peak true e_xy [um] | after 0.2 s [um] | seen by the controller, after 0.2 s [um] "
        "| peak macro torque [N m] | unseen deflection [mrad] | CPU [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["status"] != "ok":
            lines.append(
                f"| {r['case']} | {r['law']} | {r['payload_error']:+.0%} | {r['error']} | | | | | {r['cpu_s']:.1f} |"
            )
            continue
        lines.append(
            f"| {r['case']} | {r['law']} | {r['payload_error']:+.0%} | {_fmt(r['peak_true_exy'])} | "
            f"{_fmt(r['peak_true_exy_after_0_2'])} | {_fmt(r['peak_seen_exy_after_0_2'])} | "
            f"{r['peak_macro_torque']:.1f} | {_fmt(r.get('peak_unseen_deflection_rad'), 1e3)} | {r['cpu_s']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--laws", nargs="+", default=["adaptive", "robust"])
    parser.add_argument("--payload-errors", nargs="+", type=float, default=[0.2, -0.2])
    parser.add_argument("--cases", nargs="+", type=int, default=None, help="indices into CASES")
    parser.add_argument("--duration", type=float, default=2.0)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cases = CASES if args.cases is None else tuple(CASES[i] for i in args.cases)
    rows = []
    for case in cases:
        for law in args.laws:
            for pe in args.payload_errors:
                row = run_case(case, law, pe, args.out / "actuation", duration=args.duration)
                rows.append(row)
                print(json.dumps(row), flush=True)
                (args.out / "macro.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
                (args.out / "macro.md").write_text(table(rows), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
