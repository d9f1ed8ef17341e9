"""Theorem 1 on a run with an end-point stage: the law's own error against its bounds.

:func:`with_theorem1` takes a run's end-point rows (:func:`~mami_drake.endpoint_metrics.endpoint_rows`)
and adds what the law's model omits along the run (the ``thm_*`` rows: the disturbance w from the
plant's 10 kHz rows, docs/micro_stage.md section 4) and the two checks: Theorem 1's V bound on
the law's own augmented error (:func:`theorem1_check`) and the bound under that disturbance
(:func:`theorem1_disturbed_check`). The micro-stage study and ``mami-drake simulate`` both call it.
"""

from __future__ import annotations

from mami_drake.endpoint_metrics import SETTLE_TIME

__all__ = ["theorem1_check", "theorem1_disturbed_check", "with_theorem1"]


def with_theorem1(rows: dict, run_log: dict, scenario, stage) -> tuple[dict, dict]:
    """(rows with the ``thm_*`` rows added, the metrics ``theorem1`` and ``theorem1_disturbed``)."""
    from mami_drake.verification.disturbed_theorem1 import logged_disturbance

    rows = dict(rows)
    if "torque" in run_log and len(run_log["t"]) >= 3:
        model = scenario.models()[0]
        plant_actuation = stage.plant_actuation
        if plant_actuation is None and scenario.plant.actuation != "ideal":
            from mami_drake.plants.actuated import scenario_actuation

            plant_actuation = scenario_actuation(scenario, model)  # the plant's, off its file as the run's
            plant_actuation = None if plant_actuation.ideal else plant_actuation
        rows.update(logged_disturbance(run_log, scenario, plant_actuation=plant_actuation,
                                       nominal=stage.compensation))
    metrics = {}
    if "law_eps" in rows and len(rows["law_t"]) >= 3:
        metrics["theorem1"] = theorem1_check(rows, scenario)
        if "thm_D" in rows:
            metrics["theorem1_disturbed"] = theorem1_disturbed_check(rows, scenario)
    return rows, metrics


def theorem1_check(log: dict, s) -> dict:
    """Theorem 1's V bound (Eq. 94) on the law's own augmented error, the one it computes
    from its encoders: what the theorem speaks of (docs/micro_stage.md, section 4)."""
    from mami_drake.analysis import check_lyapunov_log

    chk = check_lyapunov_log({"t": log["law_t"], "eps": log["law_eps"], "eps_dot": log["law_eps_dot"]}, s.gains)
    return {"v_bound_holds": bool(chk.holds), "worst_relative_violation": float(chk.worst_relative_violation),
            "V_max": float(chk.V_max), "v_ultimate": float(chk.v_ultimate)}


def theorem1_disturbed_check(log: dict, s, *, c_scale: float = 1.0) -> dict:
    """Theorem 1 as a bounded-disturbance bound (docs/micro_stage.md section 4) on the law's own
    (eps, eps_dot), with c from the disturbance w measured on the plant's rows (the ``thm_*`` fields):
    c, ||I*^-1 w||_max and where it peaks, V_inf, whether V stays under the bound, the worst
    V / bound. ``c_scale`` scales c (a counter-check only)."""
    from mami_drake.verification.disturbed_theorem1 import check_disturbed_theorem1

    dist = {"t": log["thm_t"], "D": log["thm_D"], "Iinv_w": log["thm_Iinv_w"], "part_gain": log["thm_part_gain"],
            "mass_gap": log["thm_mass_gap"]}
    return check_disturbed_theorem1(t=log["law_t"], eps=log["law_eps"], eps_dot=log["law_eps_dot"], gains=s.gains,
                                    disturbance=dist, c_scale=c_scale, settle_time=SETTLE_TIME)
