"""The paper's comparison (section 3.4, Figs. 3-12) and the writing of run outputs."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from mami_drake.analysis import check_estimate_log, check_lyapunov_log
from mami_drake.control.laws import Robust
from mami_drake.simulation import Scenario, SimulationResult, simulate
from mami_drake.studies.runner import RUN_ERRORS, failure_text, map_runs
from mami_drake.viz.plotting import label_of, paper_figures, run_figure

__all__ = ["write_run", "comparison_runs", "reproduce", "metrics_table"]


def write_run(result: SimulationResult, out_dir: str | Path, *, key: str | None = None) -> dict:
    """Writes DIR/log.npz (named arrays), DIR/metrics.json and DIR/run.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "log.npz", **result.log)
    metrics = dict(result.metrics)
    if result.scenario.controller.augmented_error_law:
        # Theorem 1 / Corollary 1 on this run: V against its bound (Eq. 94), ||eps||
        # against the envelope, dV/dt against -delta_m V + 1/4 (Eq. 161).
        check = check_lyapunov_log(result.log, result.scenario.gains)
        metrics["lyapunov_check"] = check.as_dict()
    if "m_hat" in result.log:
        # The estimate against the truth, and whether the robust term's interval held it.
        metrics["estimate_check"] = check_estimate_log(
            result.log, relative_uncertainty=result.scenario.controller.relative_mass_uncertainty
        )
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
    d = asdict(s)
    d["controller"] = {"law": s.controller.name, **asdict(s.controller)}
    return d


def _key(s: Scenario) -> str:
    c = s.controller
    if not isinstance(c, Robust):
        return c.name
    if c.form == "paper":
        return "robust_paper"
    return "robust_interval" if c.bounds == "interval" else "robust"


def _describe(s: Scenario) -> str:
    q = getattr(s.controller, "q_scale", None)
    return (
        f"{s.mechanism} mechanism, payload error {s.payload_error:+.0%}, f = {s.frequency:g} Hz, "
        f"A = {s.amplitude:g} m, control period {s.control_period:g} s, "
        + (f"SAP plant h = {s.time_step:g} s" if s.plant == "sap" else f"exact plant ({s.controller_sampling})")
        + (f", s = {q:g}" if isinstance(s.controller, Robust) else "")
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


def comparison_runs(base: Scenario) -> dict[str, Scenario]:
    """The controllers of the comparison, keyed as in plotting.CONTROLLER_STYLES: every
    registered law with its default settings, and the robust law's three variants."""
    from mami_drake.control.laws import LAWS

    names = [n for n in PAPER_ORDER if n in LAWS] + [n for n in LAWS if n not in PAPER_ORDER]
    runs = {name: base.replace(controller=name) for name in names if name != "robust"}
    runs["robust"] = base.replace(controller="robust", form="weighted", bounds="oracle")
    runs["robust_interval"] = base.replace(controller="robust", form="weighted", bounds="interval")
    runs["robust_paper"] = base.replace(controller="robust", form="paper", bounds="oracle")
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
    processes: int = 1,
):
    """Runs the comparison at each payload error (on the study runner, in ``processes``
    worker processes); writes figures, logs and a table.

    Returns ``{payload_error: {key: metrics or failure text}}``.
    """
    base = base or Scenario()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    rows = []
    for pe in payload_errors:
        tag = f"payload_{'plus' if pe >= 0 else 'minus'}{abs(round(pe * 100)):02d}"
        logs = {}
        results[pe] = {}
        runs = comparison_runs(base.replace(payload_error=pe))
        outcomes = map_runs(_comparison_run, list(runs.values()), processes=processes, desc=tag)
        for key, res in zip(runs, outcomes, strict=True):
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
        paper_figures(shown, out / tag / "figures", subtitle=_describe(base.replace(payload_error=pe)))
    table = metrics_table(rows)
    (out / "metrics.md").write_text(
        "# The paper's comparison (section 3.4)\n\n" + _describe(base) + "\n\n" + table + "\n"
    )
    (out / "metrics.json").write_text(
        json.dumps({str(k): v for k, v in results.items()}, indent=2, default=float)
    )
    return results
