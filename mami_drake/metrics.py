"""A run's figures from its log: :func:`compute_metrics`, and :func:`chattering_check`.

Every figure carries its unit in the metrics' ``units`` mapping (metric name -> unit string;
a per-joint list's entry is a list of units, one per joint): a prismatic joint's position is
in m and its effort in N, a revolute joint's in rad and N m. A figure that would mix the two
kinds is split: ``peak_small_joint_excursion`` [rad] and ``peak_small_joint_excursion_m`` [m],
``peak_torque_norm`` [N m] and ``peak_force_norm`` [N], and so on (each written when its
kind of joint exists; a mechanism of revolute joints keeps the figures it always had).
"""

from __future__ import annotations

import math

import numpy as np

from mami_drake.scenario import Scenario

__all__ = ["CHATTER_TV_RATIO", "POSITION_LIMIT_TOLERANCE", "chattering_check", "compute_metrics",
           "joint_kinds"]


CHATTER_TV_RATIO = 3.0
"""A run chatters when its torque's total variation exceeds this multiple of the planned
motion's (the trade-off's criterion, :data:`mami_drake.studies.tradeoff.CHATTER_TV_RATIO`:
the smooth runs' TV barely depends on the gains, a chattering one's is many times it)."""

POSITION_LIMIT_TOLERANCE = 1e-4
"""A joint is at its position limit when it is within this fraction of its range (upper -
lower) of the limit, or past it: 0.2 um of the industrial stage's +-1 mm slides, 1 urad of its
+-5 mrad rotation. The SAP plant enforces a model file's joint limits with a compliant
(near-rigid) constraint: a joint pressed against its stop sits on it to within nanometres
(measured on the industrial stage's slides pinned by the default robust run: at most 2e-11 m
past the limit, and the samples at the stop within 0.1 um inside it), so an exact comparison
would miss most of the time at the stop, while a joint that only passes near its limit spends
no more than the instant it takes to cross a band of 1e-4 of its range."""

POSITION_UNITS = {False: "rad", True: "m"}
"""A joint's position unit by kind (prismatic: True)."""
EFFORT_UNITS = {False: "N m", True: "N"}
"""A joint's effort unit by kind (prismatic: True)."""


def joint_kinds(log: dict) -> np.ndarray:
    """Which of phi's entries are prismatic (the log's ``prismatic``; a log without it, written
    before the field existed, is of revolute joints)."""
    n = log["phi"].shape[1]
    if "prismatic" not in log:
        return np.zeros(n, dtype=bool)
    return np.asarray(log["prismatic"], dtype=bool).reshape(n)


def _tv(torque: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(torque, axis=0), axis=1)))


def chattering_check(scenario: Scenario, log: dict, model=None) -> dict:
    """Whether a run's torque chatters: its total variation against the planned motion's
    feedforward torque's (:func:`~mami_drake.trajectories.planned_torque`, the torque any
    exact tracking law applies along the plan, sampled at 50 Hz: a 0.5 Hz motion's smooth
    torque loses nothing to that sampling). Returns torque_total_variation,
    planned_total_variation [N m], ratio and chattering (ratio > CHATTER_TV_RATIO).

    A mechanism with prismatic joints has its forces' figures apart (force_total_variation,
    planned_force_total_variation [N], force_ratio; torque_* over its revolute joints), and
    ``ratio`` is the larger of the two kinds' ratios. ``units`` names each figure's unit."""
    from mami_drake.trajectories import planned_torque

    model = scenario.models()[0] if model is None else model
    _, planned = planned_torque(model, scenario.trajectory)
    prismatic = set(getattr(model, "prismatic_joints", ()))
    slides = np.array([name in prismatic for name in model.actuator_names], dtype=bool)
    torque = np.asarray(log["torque"])
    if not slides.any():
        tv = _tv(torque)
        planned_tv = _tv(planned)
        ratio = tv / planned_tv if planned_tv > 0 else math.inf
        return dict(torque_total_variation=tv, planned_total_variation=planned_tv, ratio=ratio,
                    chattering=bool(ratio > CHATTER_TV_RATIO),
                    units=dict(torque_total_variation="N m", planned_total_variation="N m", ratio="-"))
    out, units, ratios = {}, {}, []
    for prefix, sel, unit in (("torque", ~slides, "N m"), ("force", slides, "N")):
        if not sel.any():
            continue
        tv, planned_tv = _tv(torque[:, sel]), _tv(planned[:, sel])
        r = tv / planned_tv if planned_tv > 0 else math.inf
        ratios.append(r)
        planned_key = "planned_total_variation" if prefix == "torque" else "planned_force_total_variation"
        out[f"{prefix}_total_variation"], out[planned_key] = tv, planned_tv
        out["torque_ratio" if prefix == "torque" else "force_ratio"] = r
        units[f"{prefix}_total_variation"] = units[planned_key] = unit
    ratio = max(ratios)
    out["ratio"] = ratio
    out["chattering"] = bool(ratio > CHATTER_TV_RATIO)
    units.update(ratio="-", torque_ratio="-", force_ratio="-")
    out["units"] = {k: v for k, v in units.items() if k in out}
    return out


def _norm_figures(m: dict, units: dict, effort: np.ndarray, name: str, unit: str) -> None:
    """peak_/rms_{name}_norm and {name}_total_variation of the effort columns ``effort``."""
    n = np.linalg.norm(effort, axis=1)
    m[f"peak_{name}_norm"] = float(np.max(n))
    m[f"rms_{name}_norm"] = float(np.sqrt(np.mean(n**2)))
    m[f"{name}_total_variation"] = _tv(effort)
    for key in (f"peak_{name}_norm", f"rms_{name}_norm", f"{name}_total_variation"):
        units[key] = unit


def _time_per_joint(flags: np.ndarray, names: list[str], period: float, keep=None) -> dict:
    """{joint name: time [s] its column of ``flags`` is set} (the joints ``keep`` selects)."""
    keep = np.ones(flags.shape[1], dtype=bool) if keep is None else keep
    return {names[j]: float(np.count_nonzero(flags[:, j]) * period) for j in range(flags.shape[1]) if keep[j]}


def compute_metrics(log: dict, *, wall_time: float | None = None) -> dict:
    """Peak and RMS error per task axis, small-joint excursion, torque figures, the time at a
    torque limit and at a joint position limit (per joint), and ``units`` (each figure's)."""
    e = log["e"]
    torque = log["torque"]
    n_macro = int(log["n_macro"]) if "n_macro" in log else log["phi"].shape[1] // 2
    slides = joint_kinds(log)
    micro_slides = slides[n_macro:]
    phi_s = log["phi"][:, n_macro:]
    names = ([str(x) for x in np.asarray(log["phi_labels"])] if "phi_labels" in log
             else [f"joint {k + 1}" for k in range(log["phi"].shape[1])])
    axes = ("x", "y", "theta")
    m = {}
    units = {}
    for i, a in enumerate(axes):
        m[f"peak_error_{a}"] = float(np.max(np.abs(e[:, i])))
        m[f"rms_error_{a}"] = float(np.sqrt(np.mean(e[:, i] ** 2)))
        units[f"peak_error_{a}"] = units[f"rms_error_{a}"] = "rad" if a == "theta" else "m"
    m["peak_position_error"] = float(np.max(np.linalg.norm(e[:, :2], axis=1)))
    units["peak_position_error"] = "m"
    excursion = np.max(np.abs(phi_s), axis=0)
    if not micro_slides.any():
        m["peak_small_joint_excursion"] = float(np.max(np.abs(phi_s)))
        units["peak_small_joint_excursion"] = "rad"
    else:  # each kind apart: a max over m and rad is no figure
        if (~micro_slides).any():
            m["peak_small_joint_excursion"] = float(np.max(excursion[~micro_slides]))
            units["peak_small_joint_excursion"] = "rad"
        m["peak_small_joint_excursion_m"] = float(np.max(excursion[micro_slides]))
        units["peak_small_joint_excursion_m"] = "m"
    m["peak_small_joint_excursion_per_joint"] = [float(v) for v in excursion]
    units["peak_small_joint_excursion_per_joint"] = [POSITION_UNITS[bool(p)] for p in micro_slides]
    if not slides.any():
        _norm_figures(m, units, torque, "torque", "N m")
    else:
        if (~slides).any():
            _norm_figures(m, units, torque[:, ~slides], "torque", "N m")
        _norm_figures(m, units, torque[:, slides], "force", "N")
    period = float(np.median(np.diff(log["t"]))) if len(log["t"]) > 1 else 0.0
    if "torque_limit" in log:
        # The commanded torque is held over each period: a sample beyond a limit saturates the
        # plant's input for that period.
        limit = np.asarray(log["torque_limit"], dtype=float)
        over = np.abs(torque) > limit
        m["time_in_saturation_s"] = float(np.count_nonzero(np.any(over, axis=1)) * period)
        m["time_in_saturation_macro_s"] = float(np.count_nonzero(np.any(over[:, :n_macro], axis=1)) * period)
        m["time_in_saturation_micro_s"] = float(np.count_nonzero(np.any(over[:, n_macro:], axis=1)) * period)
        m["time_in_saturation_per_joint_s"] = _time_per_joint(over, names, period)
        for key in ("time_in_saturation_s", "time_in_saturation_macro_s", "time_in_saturation_micro_s",
                    "time_in_saturation_per_joint_s"):
            units[key] = "s"
    if "phi_lower" in log and "phi_upper" in log:
        # Within POSITION_LIMIT_TOLERANCE of its range of a finite limit, or past it.
        phi = log["phi"]
        lo = np.asarray(log["phi_lower"], dtype=float)
        hi = np.asarray(log["phi_upper"], dtype=float)
        finite = np.isfinite(lo) & np.isfinite(hi)
        band = np.where(finite, POSITION_LIMIT_TOLERANCE * np.where(finite, hi - lo, 0.0), 0.0)
        with np.errstate(invalid="ignore"):
            at = ((phi >= hi - band) & np.isfinite(hi)) | ((phi <= lo + band) & np.isfinite(lo))
        m["time_at_position_limit_s"] = float(np.count_nonzero(np.any(at, axis=1)) * period)
        m["time_at_position_limit_per_joint_s"] = _time_per_joint(at, names, period, np.isfinite(lo) | np.isfinite(hi))
        m["position_limit_tolerance"] = {names[j]: float(band[j]) for j in range(len(names)) if finite[j]}
        units["time_at_position_limit_s"] = units["time_at_position_limit_per_joint_s"] = "s"
        units["position_limit_tolerance"] = {names[j]: POSITION_UNITS[bool(slides[j])]
                                             for j in range(len(names)) if finite[j]}
    m["samples"] = int(len(log["t"]))
    units["samples"] = "-"
    if wall_time is not None:
        m["wall_time_s"] = float(wall_time)
        units["wall_time_s"] = "s"
    m["units"] = units
    return m
