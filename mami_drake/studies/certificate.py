"""The certificate figure: the certified envelopes against the measured error, by a command.

``mami-drake certificate --out DIR`` runs the paper's motion on the exact plant at 1 kHz with
the adaptive law and the robust law (interval and oracle bounds), checks each run's certificate
(docs/certificate.md) and writes

- ``DIR/certificate_envelopes.png``: per law, on a log scale, the measured ||e_xy||, the sampled
  certificate (the run's envelope: the smallest of the L1, ellipsoid and, for the robust laws,
  Theorem 1 under the hold), Theorem 1 on e_xy in continuous time, and Corollary 1's ||eps||
  envelope as checked on every run;
- ``DIR/certificate.md`` and ``DIR/certificate.json``: the verdicts and the peaks after 0.2 s.

The three runs go through the study runner (:mod:`~mami_drake.studies.runner`: local Dask
workers or ``--scheduler``, the journal ``DIR/certificate.journal`` holding each run's check,
``--resume``). Notebook 03 calls :func:`certificate_runs` and :func:`plot_certificates`, the
same functions.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import fields
from pathlib import Path

__all__ = ["LAWS", "add_parser", "certificate_runs", "certificate_study", "plot_certificates"]

DEFAULT_DURATION = 2.0
"""The paper's motion [s]."""

LAWS = ("adaptive", "robust, interval bounds", "robust, oracle bounds")

JOURNAL = "certificate.journal"
"""The study's journal in its output directory (what ``--resume`` reads)."""


def _law(name: str):
    from mami_drake.control.laws import Adaptive, Robust

    return {"adaptive": Adaptive(), "robust, interval bounds": Robust(bounds="interval"),
            "robust, oracle bounds": Robust(bounds="oracle")}[name]


def certificate_runs(*, duration: float = DEFAULT_DURATION, payload_error: float = 0.2, laws=LAWS,
                     processes: int | None = 1, scheduler: str | None = None, journal=None, resume: bool = False,
                     progress: bool = False) -> dict:
    """{law: CertificateCheck} of the paper's scenario on the exact plant, one run per law, on
    the study runner.

    Args:
        processes: local Dask workers (None: one per core; 1 without ``scheduler``: in this
            process); ignored with ``scheduler``.
        scheduler: the address of an existing Dask scheduler (``tcp://host:8786``).
        journal: a JSON-lines file that receives each law's check as it finishes
            (:class:`~mami_drake.studies.runner.Journal`).
        resume: keep the checks ``journal`` holds (it must hold these runs: the same laws, each
            with the same scenario) and run the others.
    """
    from mami_drake.studies.runner import Journal, map_journaled

    laws = _check_inputs(duration, payload_error, processes, laws)
    base = certificate_base(duration=duration, payload_error=payload_error)
    tasks = [(name, base.replace(control={"law": _law(name)})) for name in laws]
    params = {"runs": {name: s.to_dict() for name, s in tasks}}
    book = Journal(journal, "certificate", params, resume=resume) if journal is not None else None
    try:
        records = map_journaled(_run_law, tasks, book, processes=processes, scheduler=scheduler, progress=progress,
                                desc="certificate", unit="run")
    finally:
        if book:
            book.close()
    return {name: _check_from_record(r) for (name, _), r in zip(tasks, records, strict=True)}


def certificate_base(*, duration: float = DEFAULT_DURATION, payload_error: float = 0.2):
    """The study's scenario before its law: the paper's, on the exact plant, for ``duration``
    with the plant's payload ``payload_error`` off the nominal (the CLI checks that its actuators
    carry that payload along the plan before anything runs)."""
    from mami_drake.scenario import load_scenario, paper_scenario_path

    _check_inputs(duration, payload_error, 1, LAWS)
    return load_scenario(paper_scenario_path()).replace(plant={"kind": "exact"}, motion={"duration": duration},
                                                         payload={"error": payload_error})


def _check_inputs(duration, payload_error, processes, laws) -> tuple:
    """The study's inputs, checked before anything runs or is written (one-line ValueErrors)."""
    if not (math.isfinite(duration) and duration > 0.2):
        raise ValueError(f"duration must be longer than the 0.2 s the targets start at, got {duration!r}")
    if not (math.isfinite(payload_error) and -1.0 < payload_error):
        raise ValueError(f"payload_error must be a finite number above -1, got {payload_error!r}")
    if processes is not None and (isinstance(processes, bool) or not (isinstance(processes, int) and processes >= 1)):
        raise ValueError(f"processes must be a positive integer, got {processes!r}")
    laws = tuple(laws)
    unknown = [name for name in laws if name not in LAWS]
    if unknown:
        raise ValueError(f"laws: unknown {', '.join(map(repr, unknown))}; the study's are {', '.join(LAWS)}")
    return laws


def _run_law(task) -> dict:
    """One law's run and its certificate check on a worker (picklable): the check's fields, as
    the journal stores them (:func:`_check_record`)."""
    from mami_drake.simulation import simulate
    from mami_drake.verification.certificate import check_certificate_log, settings_from_scenario

    _, s = task
    return _check_record(check_certificate_log(simulate(s).log, settings_from_scenario(s)))


def _fields(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


def _check_record(c) -> dict:
    """A CertificateCheck as plain data (its fields; its input bounds and its sampled Theorem 1
    certificate as theirs), which the runner's journal stores bit-exact."""
    record = _fields(c)
    for name in ("inputs", "sampled_theorem1"):
        if record[name] is not None:
            record[name] = _fields(record[name])
    return record


def _check_from_record(record: dict):
    """The CertificateCheck of :func:`_check_record` (fresh, or read back from the journal)."""
    from mami_drake.verification.certificate import CertificateCheck
    from mami_drake.verification.inputs import InputBounds
    from mami_drake.verification.sampled_theorem1 import SampledTheorem1

    record = dict(record)
    if record["inputs"] is not None:
        record["inputs"] = InputBounds(**record["inputs"])
    if record["sampled_theorem1"] is not None:  # the journal keeps its tuples as lists
        record["sampled_theorem1"] = SampledTheorem1(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in record["sampled_theorem1"].items()})
    return CertificateCheck(**record)


def plot_certificates(certs: dict, path=None):
    """The figure of the module docstring; saved to ``path`` when given. Returns the figure."""
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(certs), figsize=(5.4 * len(certs), 4.4), sharey=True, squeeze=False)
    for ax, (name, c) in zip(axes[0], certs.items(), strict=True):
        ax.semilogy(c.t, c.measured, "C0", lw=1.2, label=r"measured $\|e_{xy}\|$")
        ax.semilogy(c.t, c.envelope, "k-", lw=1.6, label=f"sampled certificate ({c.decisive} decisive)")
        if c.envelope_sampled_theorem1 is not None and c.decisive != "sampled Theorem 1":
            ax.semilogy(c.t, c.envelope_sampled_theorem1, "C2-.", lw=1.0, label="Theorem 1 under the hold")
        if c.envelope_l1 is not None and c.decisive != "L1":
            ax.semilogy(c.t, c.envelope_l1, "C1-.", lw=1.0, label="L1 envelope")
        ax.semilogy(c.t, c.continuous["theorem1_xy"], "C3--", lw=1.0, label=r"Theorem 1 on $e_{xy}$ (continuous)")
        ax.semilogy(c.t, c.continuous["corollary1"], color="0.45", ls=":", lw=1.4,
                    label=r"Corollary 1, $\|\varepsilon\|$")
        ax.axvline(0.2, color="0.8", lw=0.8)
        ratio = f"{c.ratio_after:.2f}x" if c.ratio_after is not None else "n/a"
        ax.set_title(f"{name}: {c.verdict}; after 0.2 s {ratio}", fontsize=10)
        ax.set_xlabel("time t [s]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="lower right")
    axes[0][0].set_ylabel("[m]")
    axes[0][0].set_ylim(1e-8, 1e-1)
    fig.suptitle("Certified envelopes against the measured plate error (exact plant, 1 kHz hold)", fontsize=11)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def certificate_study(out, *, duration: float = DEFAULT_DURATION, payload_error: float = 0.2,
                      processes: int | None = 1, scheduler: str | None = None, resume: bool = False,
                      progress: bool = False) -> dict:
    """Runs :func:`certificate_runs` (journal ``out/certificate.journal``; ``processes``,
    ``scheduler``, ``resume`` as there), writes the figure and the tables to ``out``; returns
    the records (law -> :meth:`CertificateCheck.as_dict`)."""
    _check_inputs(duration, payload_error, processes, LAWS)  # before the folder is made
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    certs = certificate_runs(duration=duration, payload_error=payload_error, processes=processes,
                             scheduler=scheduler, journal=out / JOURNAL, resume=resume, progress=progress)
    import matplotlib.pyplot as plt

    plt.close(plot_certificates(certs, out / "certificate_envelopes.png"))
    records = {name: c.as_dict() for name, c in certs.items()}
    (out / "certificate.json").write_text(json.dumps(
        {"duration": duration, "payload_error": payload_error, "runs": records}, indent=1, default=float))

    def um(v):
        return "n/a" if v is None else f"{1e6 * v:.4g}"

    lines = [
        f"# Certificates of the paper's run (exact plant, 1 kHz, payload error {payload_error:+g}, {duration:g} s)",
        "",
        "Peaks after 0.2 s [um]. The a-posteriori certificate (from each run's logged torques and states) is the "
        "smallest of the run's envelopes (docs/certificate.md).",
        "",
        "| law | verdict | measured | certified | ratio | decisive | Theorem 1 under the hold | "
        "Theorem 1 on e_xy (continuous) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, d in records.items():
        ratio = "n/a" if d.get("ratio_after") is None else f"{d['ratio_after']:.3g}x"
        lines.append(f"| {name} | {d['verdict']} | {um(d.get('peak_measured_after'))} | "
                     f"{um(d.get('peak_envelope_after'))} | {ratio} | {d.get('decisive')} | "
                     f"{um(d.get('sampled_theorem1_after'))} | {um(d.get('continuous_envelope_after'))} |")
    (out / "certificate.md").write_text("\n".join(lines) + "\n")
    return records


def add_parser(sub) -> None:
    """Registers ``mami-drake certificate`` (cli.py calls this)."""
    p = sub.add_parser("certificate", help="the certified envelopes against the measured error, three laws "
                       "(DIR/certificate_envelopes.png, DIR/certificate.md)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION,
                   help=f"simulated time [s] (default {DEFAULT_DURATION:g}: the paper's motion)")
    p.add_argument("--payload-error", dest="payload_error", type=float, default=0.2,
                   help="relative payload error of the plant (default 0.2)")
    from mami_drake.studies.command_line import add_engine_options as _add_engine_options

    _add_engine_options(p, resume=f"DIR/{JOURNAL}")
    p.set_defaults(func=_cmd_certificate)


def _cmd_certificate(args) -> int:
    from mami_drake.studies.command_line import INTERRUPTED_EXIT
    from mami_drake.studies.command_line import writable_place as _writable_place
    from mami_drake.studies.runner import interrupted_message

    _writable_place(args.out, what="--out", directory=True)
    try:
        records = certificate_study(args.out, duration=args.duration, payload_error=args.payload_error,
                                    processes=args.processes, scheduler=args.scheduler, resume=args.resume,
                                    progress=True)
    except KeyboardInterrupt:  # one line, with what the journal kept (as cli.main says it for its studies)
        print(f"mami-drake: {interrupted_message(Path(args.out) / JOURNAL)}", file=sys.stderr)
        return INTERRUPTED_EXIT
    for name, d in records.items():
        ratio = "" if d.get("ratio_after") is None else f", {d['ratio_after']:.3g}x after 0.2 s ({d['decisive']})"
        print(f"{name}: {d['verdict']}{ratio}")
    print(f"wrote {Path(args.out) / 'certificate_envelopes.png'}")
    from mami_drake.verification.certificate import certificate_exit

    return max(certificate_exit(d) for d in records.values())  # 3 violated, 4 a hypothesis failed

