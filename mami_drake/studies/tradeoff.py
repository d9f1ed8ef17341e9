"""The trade-off after Corollary 1, in numbers: the scale s of Q against what it buys and costs.

Scaling Q (Eq. 113) by s scales P by s, so the guaranteed ultimate bounds shrink as
1/sqrt(s) (:func:`~mami_drake.analysis.lyapunov_constants`), and the robust term's gain
(z = alpha beta L^-1 G~^T B^T P x) grows as s. Under a sampled controller the loop
eventually stops obeying the continuous-time theorem: ||z|| saturates, T^r flips sign from
one sample to the next (chattering), the torque's total variation jumps, and V may leave
its bound (docs/paper-errata.md §3.6, §3.10). :func:`run_tradeoff` measures, per (s, control rate,
payload error): the guaranteed bound, the peak position error, the peak torque, the
torque's total variation, the fraction of steps with ||z|| > 1 and whether the V bound of
Eq. (94) held. The control rate is the SAP plant's step, the controller evaluated at every
plant step (time_step = control_period: 1e-3 is 1 kHz, 1e-4 is 10 kHz).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mami_drake.simulation import Scenario
from mami_drake.studies.runner import RUN_ERRORS, Journal, failure_text, map_journaled

__all__ = ["DEFAULT_SCALES", "run_tradeoff", "tradeoff_row", "tradeoff_table", "write_tradeoff"]

DEFAULT_SCALES = (1e3, 3e3, 1e4, 2e4, 3e4, 5e4, 1e5, 2e5, 5e5, 1e6)
DEFAULT_TIME_STEPS = (1e-3, 1e-4)
DEFAULT_PAYLOAD_ERRORS = (0.2, -0.2)

CHATTER_TV_RATIO = 3.0
"""A run is flagged as chattering when its torque total variation exceeds this multiple of
the smallest-s run at the same rate and payload (the smooth motion's TV barely depends on s:
measured 600-650 N m at 1 kHz below s = 3e4, then 7585 N m at s = 5e4)."""


def tradeoff_row(scenario: Scenario) -> dict:
    """One run of the trade-off: its measured and guaranteed numbers (failures as text)."""
    from mami_drake.analysis import check_lyapunov_log, lyapunov_constants
    from mami_drake.simulation import simulate

    c = lyapunov_constants(scenario.gains)
    row = dict(
        q_scale=float(scenario.control.law.q_scale),
        time_step=float(scenario.plant.time_step),
        payload_error=float(scenario.payload.error),
        x_ultimate_bound=c.x_ultimate_bound,
        eps_bound_projected=c.eps_ultimate_bound_projected,
        failed=None,
    )
    try:
        res = simulate(scenario)
    except RUN_ERRORS as exc:  # an unstable or refused run is a data point of the trade-off
        row["failed"] = failure_text(exc)
        return row
    m = res.metrics
    check = check_lyapunov_log(res.log, scenario.gains)
    row.update(
        peak_position_error=m["peak_position_error"],
        peak_torque_norm=m["peak_torque_norm"],
        torque_total_variation=m["torque_total_variation"],
        saturated_fraction=float(np.mean(res.log["z_norm"] > 1.0)),
        v_bound_holds=bool(check.holds),
        worst_relative_violation=check.worst_relative_violation,
        V_max=check.V_max,
        beta_max=float(np.max(res.log["beta"])),
        wall_time_s=float(res.wall_time),
    )
    return row


def run_tradeoff(
    base: Scenario | None = None,
    *,
    scales=None,
    time_steps=None,
    payload_errors=None,
    processes: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    journal: str | Path | None = None,
    resume: bool = False,
) -> list[dict]:
    """Rows of :func:`tradeoff_row` over scales x time_steps x payload_errors (SAP plant by default).

    Args:
        processes: local Dask workers (None: one per core; 1 without ``scheduler``: in this
            process); ignored with ``scheduler``.
        scheduler: the address of an existing Dask scheduler (``tcp://host:8786``).
        journal: a JSON-lines file that receives every row as its run finishes
            (:class:`~mami_drake.studies.runner.Journal`).
        resume: keep the rows ``journal`` holds (it must hold this study: same scenario,
            scales, steps and payload errors) and run the others.
    """
    base = base or Scenario()
    if base.control.law.name != "robust":
        raise ValueError(f"the trade-off of s needs the robust controller, got {base.control.law.name!r}")
    if processes is not None and (isinstance(processes, bool) or not (isinstance(processes, int) and processes >= 1)):
        raise ValueError(f"processes must be a positive integer, got {processes!r}")
    scales = tuple(scales or DEFAULT_SCALES)
    time_steps = tuple(time_steps or DEFAULT_TIME_STEPS)
    payload_errors = tuple(payload_errors or DEFAULT_PAYLOAD_ERRORS)
    scenarios = [
        base.with_law(q_scale=float(s)).replace(plant={"time_step": float(h)}, control={"period": float(h)},
                                        payload={"error": float(pe)})
        for h in time_steps
        for pe in payload_errors
        for s in scales
    ]  # Scenario validates every value here, before any run
    from mami_drake.studies.comparison import scenario_dict

    params = dict(scenario=scenario_dict(base), scales=list(scales), time_steps=list(time_steps),
                  payload_errors=list(payload_errors))
    book = Journal(journal, "tradeoff", params, resume=resume) if journal is not None else None
    try:
        # the slow (fine-step) runs first, so that the workers finish together
        out = map_journaled(
            tradeoff_row, scenarios, book, processes=processes, scheduler=scheduler, progress=progress,
            desc="tradeoff", weight=lambda s: 1.0 / s.plant.time_step,
        )
    finally:
        if book:
            book.close()
    out = [dict(r) for r in out]
    _flag_chattering(out)
    return out


def _flag_chattering(rows: list[dict]) -> None:
    groups: dict = {}
    for r in rows:
        if not r.get("failed"):
            groups.setdefault((r["time_step"], r["payload_error"]), []).append(r)
    for group in groups.values():
        ref = min(group, key=lambda r: r["q_scale"])["torque_total_variation"]
        for r in group:
            r["chattering"] = bool(r["torque_total_variation"] > CHATTER_TV_RATIO * ref)
    for r in rows:
        r.setdefault("chattering", None)


def tradeoff_table(rows: list[dict]) -> str:
    """A markdown table of the rows, sorted by rate, payload error and s."""
    head = (
        "| rate | payload | s | guaranteed ‖ε‖ (projected) [mm] | guaranteed ‖x‖ [mm] "
        "| peak position error [mm] | peak ‖T‖ [N m] | TV(T) [N m] | steps with ‖z‖>1 "
        "| V bound | chattering |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in sorted(rows, key=lambda r: (-r["time_step"], -r["payload_error"], r["q_scale"])):
        rate = f"{1.0 / r['time_step']:g} Hz"
        lead = (
            f"| {rate} | {r['payload_error']:+.0%} | {r['q_scale']:.0e} "
            f"| {1e3 * r['eps_bound_projected']:.3g} | {1e3 * r['x_ultimate_bound']:.3g} "
        )
        if r.get("failed"):
            lines.append(lead + f"| failed: {r['failed']} | | | | | |")
            continue
        verdict = "holds" if r["v_bound_holds"] else f"violated ({r['worst_relative_violation']:+.2g})"
        lines.append(
            lead
            + f"| {1e3 * r['peak_position_error']:.3g} | {r['peak_torque_norm']:.4g} "
            f"| {r['torque_total_variation']:.4g} | {r['saturated_fraction']:.1%} | {verdict} "
            f"| {'yes' if r['chattering'] else 'no'} |"
        )
    return "\n".join(lines)


def recommended_scale(rows: list[dict], time_step: float) -> float | None:
    """The largest s at ``time_step`` with no saturation and no chattering at every payload error."""
    ok: dict[float, bool] = {}
    for r in rows:
        if r["time_step"] != time_step:
            continue
        good = (
            not r.get("failed")
            and r["saturated_fraction"] == 0.0
            and not r["chattering"]
            and r["v_bound_holds"]
        )
        ok[r["q_scale"]] = ok.get(r["q_scale"], True) and bool(good)
    best = None
    for s in sorted(ok):
        if not ok[s]:
            break
        best = s
    return best


def write_tradeoff(rows: list[dict], out_dir: str | Path, *, base: Scenario | None = None) -> list[Path]:
    """DIR/tradeoff.json, DIR/tradeoff.md (table) and DIR/tradeoff.png."""
    from mami_drake.viz.plotting import tradeoff_figure

    base = base or Scenario()
    if base.control.law.name != "robust":
        raise ValueError(f"the trade-off of s needs the robust controller, got {base.control.law.name!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    js = out / "tradeoff.json"
    js.write_text(json.dumps(rows, indent=2, default=float))
    ok_rows = [r for r in rows if not r.get("failed")]
    fig = tradeoff_figure(
        ok_rows,
        out / "tradeoff.png",
        title=(
            f"Scale s of Q: weighted robust, {base.control.law.bounds} bounds, SAP plant, "
            f"{base.motion.duration:g} s of the "
            f"paper's motion (open circles: V bound violated)"
        ),
    )
    rec = {h: recommended_scale(rows, h) for h in sorted({r["time_step"] for r in rows}, reverse=True)}
    rec_lines = [
        f"- {1.0 / h:g} Hz: largest s without saturation or chattering at every payload error: "
        + (f"{s:.0e}" if s is not None else "none of the scales tried")
        for h, s in rec.items()
    ]
    md = out / "tradeoff.md"
    md.write_text(
        "# The scale of Q (trade-off after Corollary 1)\n\n"
        + tradeoff_table(rows)
        + "\n\n"
        + "\n".join(rec_lines)
        + "\n"
    )
    return [js, md, fig]
