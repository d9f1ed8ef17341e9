"""The paper's comparison (section 3.4, Figs. 3-12) and the writing of run outputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mami_drake.analysis import check_estimate_log, check_lyapunov_log
from mami_drake.control.laws import Robust
from mami_drake.simulation import Scenario, SimulationResult, simulate
from mami_drake.studies.runner import RUN_ERRORS, engine, failure_text
from mami_drake.viz.plotting import label_of, paper_figures, run_figure

__all__ = ["write_run", "comparison_runs", "reproduce", "metrics_table"]


def write_run(result: SimulationResult, out_dir: str | Path, *, key: str | None = None) -> dict:
    """Writes DIR/log.npz (named arrays), DIR/metrics.json and DIR/run.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "log.npz", **result.log)
    metrics = dict(result.metrics)
    if result.scenario.control.law.augmented_error_law:
        # Theorem 1 / Corollary 1 on this run: V against its bound (Eq. 94), ||eps||
        # against the envelope, dV/dt against -delta_m V + 1/4 (Eq. 161).
        check = check_lyapunov_log(result.log, result.scenario.gains)
        metrics["lyapunov_check"] = check.as_dict()
        if result.scenario.payload_within_declared_set is False:
            # The law's bounds cover the declared payload set only: the theorem does not apply.
            metrics["lyapunov_check"]["assumptions_hold"] = False
            metrics["lyapunov_check"]["verdict"] = "void (the true payload is outside the declared set)"
        from mami_drake.verification.certificate import certificate_record

        metrics["certificate"] = certificate_record(result.log, result.scenario)  # docs/certificate.md
    if "m_hat" in result.log:
        # The estimate against the truth, and whether the robust term's interval held it.
        metrics["estimate_check"] = check_estimate_log(
            result.log, relative_uncertainty=result.scenario.control.law.relative_mass_uncertainty
        )
    if result.endpoint is not None:
        # Theorem 1 on the law's own error, under the disturbance its model omits (end-point runs).
        from mami_drake.verification.endpoint_theorem1 import with_theorem1

        _, checks = with_theorem1(result.endpoint, result.log, result.scenario, result.stage)
        metrics["endpoint"] = {**metrics["endpoint"], **checks}
    metrics["scenario"] = scenario_dict(result.scenario)
    gains = result.scenario.gains
    metrics["feedback_gains"] = {"lambdas": list(gains.lambdas), "q_scale": gains.q_scale}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
    key = key or _key(result.scenario)
    run_figure(
        result.log,
        out / "run.png",
        key=key,
        title=f"{label_of(key)}: {_describe(result.scenario)}",
        gains=result.scenario.gains if "lyapunov_check" in metrics else None,
    )
    return metrics


def scenario_dict(s: Scenario) -> dict:
    """The scenario as JSON-ready data, the controller tagged with its law's name."""
    return s.to_dict()


def _key(s: Scenario) -> str:
    c = s.control.law
    if not isinstance(c, Robust):
        return c.name
    if c.form == "paper":
        return "robust_paper"
    return "robust_interval" if c.bounds == "interval" else "robust"


def mechanism_title(mechanism: str) -> str:
    """The name a figure or table gives a mechanism: a built-in's own, or the ``name`` of a
    user's description file (its file name when it has none), never the file's path."""
    from mami_drake.mechanisms import BUILTIN_MECHANISMS

    if mechanism in BUILTIN_MECHANISMS:
        return mechanism
    try:
        import yaml

        name = (yaml.safe_load(Path(mechanism).read_text()) or {}).get("name")
    except (OSError, ValueError, AttributeError, yaml.YAMLError):
        name = None
    return str(name) if name else Path(mechanism).stem


def _describe(s: Scenario, payload_errors=None) -> str:
    """One line naming the scenario's settings; ``payload_errors``: the several a table holds."""
    payload = (f"payload error {s.payload.error:+.0%}" if payload_errors is None
               else "payload errors " + ", ".join(f"{pe:+.0%}" for pe in payload_errors))
    motion = (f"f = {s.motion.frequency:g} Hz, A = {s.motion.amplitude:g} m" if hasattr(s.motion, "frequency")
              else s.trajectory.describe())
    return (
        f"{mechanism_title(s.mechanism)} mechanism, {payload}, {motion}, control period {s.control.period:g} s, "
        + (f"SAP plant h = {s.plant.time_step:g} s" if s.plant.kind == "sap" else f"exact plant ({s.control.sampling})")
        + (f", s = {s.control.law.q_scale:g}" if isinstance(s.control.law, Robust) else "")
    )


PAPER_ORDER = ("resolved_acceleration", "minimum_torque", "mami_decomposition", "stabilizing")
"""The comparison's rows in the paper's order (section 2's laws, then T^s); any other
registered law follows, then the robust law's variants."""


def _comparison_run(scenario: Scenario):
    """One run of the comparison (a study-runner task): its result, or why it was refused."""
    try:
        return simulate(scenario)
    except RUN_ERRORS as exc:
        return f"refused: {failure_text(exc).split(';')[0]}"


def comparison_runs(base: Scenario, *, exclude=()) -> dict[str, Scenario]:
    """The controllers of the comparison, keyed as in plotting.CONTROLLER_STYLES: every
    registered law with its default settings, and the robust law's three variants."""
    from mami_drake.control.laws import LAWS

    names = [n for n in PAPER_ORDER if n in LAWS] + [n for n in LAWS if n not in PAPER_ORDER]
    runs = {name: base.with_law(name) for name in names if name != "robust" and name not in exclude}
    runs["robust"] = base.with_law("robust", form="weighted", bounds="oracle")
    runs["robust_interval"] = base.with_law("robust", form="weighted", bounds="interval")
    runs["robust_paper"] = base.with_law("robust", form="paper", bounds="oracle")
    return runs


_TABLE_COLUMNS = [
    ("peak_error_x", "peak e_x [mm]", 1e3),
    ("peak_error_y", "peak e_y [mm]", 1e3),
    ("peak_error_theta", "peak e_θ [mrad]", 1e3),
    ("rms_error_x", "RMS e_x [mm]", 1e3),
    ("rms_error_y", "RMS e_y [mm]", 1e3),
    ("peak_small_joint_excursion", "peak φ_s excursion [rad]", 1.0),
    ("peak_torque_norm", "peak ‖T‖ [N m]", 1.0),
    ("rms_torque_norm", "RMS ‖T‖ [N m]", 1.0),
    ("torque_total_variation", "TV(T) [N m]", 1.0),
]


def metrics_table(rows: list[tuple[str, str, dict | str]]) -> str:
    """A markdown table of (payload label, controller key, metrics or failure text)."""
    head = "| payload | controller | " + " | ".join(c[1] for c in _TABLE_COLUMNS) + " |"
    sep = "|" + "---|" * (len(_TABLE_COLUMNS) + 2)
    lines = [head, sep]
    for payload, key, m in rows:
        if isinstance(m, str):
            lines.append(f"| {payload} | {label_of(key)} | {m} |" + " |" * (len(_TABLE_COLUMNS) - 1))
            continue
        cells = [f"{m[c] * scale:.3g}" for c, _, scale in _TABLE_COLUMNS]
        lines.append(f"| {payload} | {label_of(key)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def reproduce(
    out_dir: str | Path,
    base: Scenario | None = None,
    *,
    payload_errors=(0.2, -0.2),
    progress=print,
    processes: int | None = 1,
    scheduler: str | None = None,
    exclude=(),
    _engine=None,
):
    """Runs the comparison at each payload error on the study runner; writes figures, logs
    and a table. ``exclude``: law names left out.

    Args:
        processes: local Dask workers (None: one per core; 1 without ``scheduler``: in this
            process); ignored with ``scheduler``.
        scheduler: the address of an existing Dask scheduler (``tcp://host:8786``).

    Returns ``{payload_error: {key: metrics or failure text}}``.
    """
    if _engine is None:
        with engine(processes=processes, scheduler=scheduler) as eng:
            return reproduce(out_dir, base, payload_errors=payload_errors, progress=progress, exclude=exclude,
                             _engine=eng)
    base = base or Scenario()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    rows = []
    # Every run of every payload error in one map: the workers never wait for a payload's last run.
    plan = [(pe, key, sc) for pe in payload_errors
            for key, sc in comparison_runs(base.replace(payload={"error": pe}), exclude=exclude).items()]
    outcomes = _engine.map(_comparison_run, [sc for _, _, sc in plan], desc="comparison")
    for pe in payload_errors:
        tag = f"payload_{'plus' if pe >= 0 else 'minus'}{abs(round(pe * 100)):02d}"
        logs = {}
        results[pe] = {}
        for (p, key, _), res in zip(plan, outcomes, strict=True):
            if p != pe:
                continue
            if isinstance(res, str):
                text = res
                results[pe][key] = text
                rows.append((f"{pe:+.0%}", key, text))
                progress(f"  {tag} {key}: {text}")
                continue
            metrics = write_run(res, out / tag / key, key=key)
            logs[key] = res.log
            results[pe][key] = metrics
            rows.append((f"{pe:+.0%}", key, metrics))
            progress(
                f"  {tag} {key}: peak position error {1e3 * metrics['peak_position_error']:.3f} mm, "
                f"small-joint excursion {metrics['peak_small_joint_excursion']:.3f} rad "
                f"({res.wall_time:.1f} s)"
            )
        # The paper's figures: robust vs resolved acceleration, the others beside them.
        # Proposition 2 drives its small joints to their limits and loses the task by
        # ~0.4 m; drawn, it would flatten every other curve, so it is in the table only.
        shown = {k: v for k, v in logs.items() if k != "minimum_torque"}
        paper_figures(shown, out / tag / "figures", subtitle=_describe(base.replace(payload={"error": pe})))
    table = metrics_table(rows)
    (out / "metrics.md").write_text(
        "# The paper's comparison (section 3.4)\n\n" + _describe(base, payload_errors) + "\n\n" + table + "\n"
    )
    (out / "metrics.json").write_text(
        json.dumps({str(k): v for k, v in results.items()}, indent=2, default=float)
    )
    return results


JUDGES = {
    "exact": dict(plant={"kind": "exact"}, control={"sampling": "sampled", "period": 1e-3}),
    "sap_0.1ms": dict(plant={"kind": "sap", "time_step": 1e-4}, control={"period": 1e-3}),
    "sap_1ms": dict(plant={"kind": "sap", "time_step": 1e-3}, control={"period": 1e-3}),
}
"""The plants the comparison is judged on, all under a 1 kHz controller: the exact plant (the
micron judge), SAP at 0.1 ms (Drake's own physics, first order in its step) and SAP at 1 ms
with the controller at every plant step (no hold, as the comparison first ran)."""

JUDGE_EXCLUDES = {"exact": ("minimum_torque",), "sap_0.1ms": ("minimum_torque",)}
"""Proposition 2 runs its small joints out of their range within 0.5 s (docs/comparison.md): SAP's stops
hold them at 1 ms, where it stays in the table; without stops (the exact plant) its closure
turns singular, and at 0.1 ms it only costs time."""

JUDGE_LABELS = {
    "exact": "exact plant, 1 kHz hold",
    "sap_0.1ms": "SAP 0.1 ms, 1 kHz hold",
    "sap_1ms": "SAP 1 ms (previous release)",
}


def reproduce_on_judges(
    out_dir: str | Path,
    base: Scenario | None = None,
    *,
    judges=tuple(JUDGES),
    payload_errors=(0.2, -0.2),
    progress=print,
    processes: int | None = 1,
    scheduler: str | None = None,
) -> dict:
    """:func:`reproduce` on each plant of :data:`JUDGES`, into ``DIR/<judge>/``, and a headline
    table of every controller's peak position error on every plant (``DIR/metrics.md``), with
    a log-scale figure of ||e_xy(t)|| per plant and payload error (``DIR/error_norm_*.png``).

    Returns ``{judge: {payload_error: {key: metrics or failure text}}}``.
    """
    from mami_drake.viz.plotting import error_norm_figure

    base = base or Scenario()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for judge in judges:
        if judge not in JUDGES:
            raise ValueError(f"unknown judge {judge!r}; choose from {', '.join(JUDGES)}")
    with engine(processes=processes, scheduler=scheduler) as eng:  # one cluster for every plant
        for judge in judges:
            progress(f"{JUDGE_LABELS[judge]}:")
            results[judge] = reproduce(
                out / judge, base.replace(**JUDGES[judge]), payload_errors=payload_errors, progress=progress,
                exclude=JUDGE_EXCLUDES.get(judge, ()), _engine=eng,
            )
    keys = []
    for j in judges:
        for key in next(iter(results[j].values())):
            if key not in keys:
                keys.append(key)
    head = "| controller | " + " | ".join(
        f"{JUDGE_LABELS[j]}, {pe:+.0%} [um]" for j in judges for pe in payload_errors
    ) + " |"
    lines = [head, "|" + "---|" * (1 + len(judges) * len(payload_errors))]
    for key in keys:
        cells = []
        for j in judges:
            for pe in payload_errors:
                m = results[j][pe].get(key)
                if m is None:
                    cells.append("not run")
                else:
                    cells.append("refused" if isinstance(m, str) else f"{1e6 * m['peak_position_error']:.3g}")
        lines.append(f"| {label_of(key)} | " + " | ".join(cells) + " |")
    figures = []
    for j in judges:
        for pe in payload_errors:
            tag = f"payload_{'plus' if pe >= 0 else 'minus'}{abs(round(pe * 100)):02d}"
            logs, missing = {}, {}
            for key in keys:
                path = out / j / tag / key / "log.npz"
                m = results[j][pe].get(key)
                if isinstance(m, str) or m is None:
                    missing[key] = "not run on this plant" if m is None else m
                elif path.is_file():
                    with np.load(path) as data:
                        logs[key] = {k: data[k] for k in ("t", "e")}
            fig = out / f"error_norm_{j}_{tag}.png"
            error_norm_figure(logs, fig, title=f"{JUDGE_LABELS[j]}, payload error {pe:+.0%}", missing=missing)
            figures.append(fig)
    text = (
        "# The paper's comparison on the plants that judge it\n\n"
        f"Peak plate position error ||e_xy|| over the {base.motion.duration:g} s motion; one folder per plant "
        "holds its full table, logs and figures.\n\n" + "\n".join(lines) + "\n"
    )
    (out / "metrics.md").write_text(text)
    (out / "metrics.json").write_text(
        json.dumps({j: {str(k): v for k, v in r.items()} for j, r in results.items()}, indent=2, default=float)
    )
    return results
