"""The paper's laws, unchanged, on the macro robot as it is built, part by part.

Each case runs a law (adaptive; robust with interval bounds) on the exact plant at a payload
error of +-20 % with an actuation (plants/transmission.py) built up part by part from the
paper's ideal actuators to the datasheet defaults (``models/macro_strain_wave_32.actuation.yaml``).
The controller reads the motor-side encoders (theta_m / N) unless a case says "link"; its
tracking error is what it sees. What the plate does is the true error, computed here from the
logged link-side state: ``e_xy = u(phi) - u_d`` on the closure at the true phi.

    mami-drake macro --out results/macro        (or: python -m mami_drake.studies.macro --out ...)

runs every (case, law, payload error) task on the study runner (:mod:`~mami_drake.studies.runner`:
local Dask workers or ``--scheduler``, the journal ``DIR/macro.journal``, ``--resume``) and writes
``macro.json`` (every case's figures) and ``macro.md`` (the table). Each task writes its case's
actuation file under ``DIR/actuation/<law>_<payload error>/``, its own folder.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

__all__ = ["CASES", "DEFAULT_DURATION", "MacroCase", "add_parser", "run_case", "run_macro", "table", "true_task_error",
           "write_actuation"]

DEFAULT_DURATION = 2.0
"""The paper's motion [s]."""

DEFAULT_LAWS = ("adaptive", "robust")
DEFAULT_PAYLOAD_ERRORS = (0.2, -0.2)
SETTLE_TIME = 0.2
"""The figures "after 0.2 s" need a run longer than this [s]."""

JOURNAL = "macro.journal"
"""The study's journal in its output directory (what ``--resume`` reads)."""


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


def task_folder(folder: Path, law: str, payload_error: float) -> Path:
    """Where the task (law, payload error) writes its cases' actuation files: a folder of its own,
    so that parallel workers never write the same file."""
    return Path(folder) / f"{law}_{payload_error:+g}"


def _run_task(task: tuple) -> dict:
    """One (case, law, payload error) task on a worker (picklable): :func:`run_case`'s row."""
    case, law, payload_error, folder, duration = task
    return run_case(case, law, payload_error, task_folder(Path(folder), law, payload_error), duration=duration)


def _check_study(cases, laws, payload_errors, duration, processes) -> tuple:
    """The study's inputs, checked before anything runs or is written (one-line ValueErrors)."""
    from mami_drake.control.laws import LAWS

    indices = list(range(len(CASES))) if cases is None else list(cases)
    bad = [i for i in indices if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(CASES)]
    if bad:
        raise ValueError(f"cases: no case {', '.join(map(repr, bad))}; the cases are 0..{len(CASES) - 1}")
    if not indices:
        raise ValueError("cases: give at least one case")
    laws = tuple(laws)
    unknown = [law for law in laws if law not in LAWS]
    if unknown or not laws:
        raise ValueError(f"laws: unknown law(s) {', '.join(map(repr, unknown)) or '(none given)'}; "
                         f"the laws are {', '.join(LAWS)}")
    payload_errors = tuple(float(v) for v in payload_errors)
    if not payload_errors or not all(math.isfinite(v) and v > -1.0 for v in payload_errors):
        raise ValueError(f"payload errors must be finite numbers above -1, got {list(payload_errors)}")
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > SETTLE_TIME):
        raise ValueError(f"duration must be longer than the {SETTLE_TIME:g} s the figures are taken after, "
                         f"got {duration!r}")
    if processes is not None and (isinstance(processes, bool) or not (isinstance(processes, int) and processes >= 1)):
        raise ValueError(f"processes must be a positive integer, got {processes!r}")
    return indices, laws, payload_errors, float(duration)


def run_macro(out, *, cases=None, laws=DEFAULT_LAWS, payload_errors=DEFAULT_PAYLOAD_ERRORS,
              duration: float = DEFAULT_DURATION, processes: int | None = 1, scheduler: str | None = None,
              resume: bool = False, progress: bool = False) -> list[dict]:
    """Every (case, law, payload error) task, in that nesting order, on the study runner; writes
    ``out/macro.json`` and ``out/macro.md`` and returns the rows (:func:`run_case`'s).

    Args:
        cases: indices into :data:`CASES` (None: all).
        processes: local Dask workers (None: one per core; 1 without ``scheduler``: in this
            process); ignored with ``scheduler``.
        scheduler: the address of an existing Dask scheduler (``tcp://host:8786``).
        resume: keep the tasks ``out/macro.journal`` holds (it must hold this study: the same
            cases, laws, payload errors and duration) and run the others.

    Raises:
        ValueError: a case, law, payload error, duration or number of processes out of range, or
            a journal of another study (one line).
    """
    from mami_drake.studies.runner import Journal, map_journaled

    indices, laws, payload_errors, duration = _check_study(cases, laws, payload_errors, duration, processes)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = [CASES[i] for i in indices]
    tasks = [(case, law, pe, str(out / "actuation"), duration)
             for case in chosen for law in laws for pe in payload_errors]
    params = {"cases": [asdict(c) for c in chosen], "laws": list(laws), "payload_errors": list(payload_errors),
              "duration": duration}
    book = Journal(out / JOURNAL, "macro", params, resume=resume)
    try:
        rows = map_journaled(_run_task, tasks, book, processes=processes, scheduler=scheduler, progress=progress,
                             desc="macro", unit="run")
    finally:
        book.close()
    (out / "macro.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    (out / "macro.md").write_text(table(rows), encoding="utf-8")
    return rows


def _listed(kind):
    """An argparse type: one value, or several separated by commas (``0,1`` as well as ``0 1``)."""

    def parse(text: str):
        import argparse

        try:
            return [kind(v) for v in text.split(",") if v]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__} values, got {text!r}") from None

    return parse


def add_parser(sub) -> None:
    """Registers ``mami-drake macro`` (cli.py calls this)."""
    from mami_drake.studies.command_line import add_engine_options as _add_engine_options

    p = sub.add_parser("macro", help="the paper's laws on the macro robot as built, part by part "
                       "(DIR/macro.md, DIR/macro.json)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--laws", nargs="+", type=_listed(str), default=None, metavar="LAW",
                   help=f"the laws to run (default: {' '.join(DEFAULT_LAWS)})")
    p.add_argument("--payload-errors", dest="payload_errors", nargs="+", type=_listed(float), default=None,
                   metavar="E,E,...", help="relative payload errors of the plant, comma-separated (default: "
                   "0.2,-0.2; space-separated too when the first is not negative)")
    p.add_argument("--cases", nargs="+", type=_listed(int), default=None, metavar="I",
                   help=f"indices into the study's cases, 0..{len(CASES) - 1} (default: all)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION,
                   help=f"simulated time [s] (default {DEFAULT_DURATION:g}: the paper's motion)")
    _add_engine_options(p, resume=f"DIR/{JOURNAL}")
    p.set_defaults(func=_cmd_macro)


def _flat(values):
    return None if values is None else [v for group in values for v in group]


def _cmd_macro(args) -> int:
    from mami_drake.studies.command_line import INTERRUPTED_EXIT
    from mami_drake.studies.command_line import writable_place as _writable_place
    from mami_drake.studies.runner import interrupted_message
    from mami_drake.warmup import warm_up

    laws = list(DEFAULT_LAWS) if args.laws is None else _flat(args.laws)
    payload_errors = list(DEFAULT_PAYLOAD_ERRORS) if args.payload_errors is None else _flat(args.payload_errors)
    cases = _flat(args.cases)
    _check_study(cases, laws, payload_errors, args.duration, args.processes)
    _writable_place(args.out, what="--out", directory=True)
    warm_up(announce=sys.stderr, laws=laws)
    try:
        rows = run_macro(args.out, cases=cases, laws=laws, payload_errors=payload_errors, duration=args.duration,
                         processes=args.processes, scheduler=args.scheduler, resume=args.resume,
                         progress=True)
    except KeyboardInterrupt:  # one line, with what the journal kept (as cli.main says it for its studies)
        print(f"mami-drake: {interrupted_message(Path(args.out) / JOURNAL)}", file=sys.stderr)
        return INTERRUPTED_EXIT
    failed = sum(1 for r in rows if r["status"] != "ok")
    print(f"macro: {len(rows)} runs, {failed} failed; wrote {Path(args.out) / 'macro.md'}")
    return 0


def main(argv=None) -> int:
    """``python -m mami_drake.studies.macro ARGS``: ``mami-drake macro ARGS``."""
    from mami_drake.studies.command_line import run_study_command

    return run_study_command("macro", add_parser, _comma_joined(sys.argv[1:] if argv is None else list(argv)))


_LIST_OPTIONS = ("--laws", "--payload-errors", "--cases")


def _comma_joined(argv: list[str]) -> list[str]:
    """``--payload-errors -0.2 0.2`` (the script's old form) as ``--payload-errors=-0.2,0.2``: the
    CLI reads a value starting with '-' after an option of comma-separated numbers as that
    option's one value."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        i += 1
        if token in _LIST_OPTIONS:
            values = []
            while i < len(argv) and not (argv[i].startswith("--") or argv[i] == "-h"):
                values.append(argv[i])
                i += 1
            if values:
                token = f"{token}={','.join(values)}"
        out.append(token)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
