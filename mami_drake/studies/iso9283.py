"""ISO 9283 performance tests, adapted to a planar manipulator (docs/iso9283.md).

ISO 9283 ("Manipulating industrial robots - Performance criteria and related test methods")
places its test poses in a cube in the robot's workspace; a planar plate (x, y, theta) has a
test *square* instead, the cube face the standard places its five poses on:

- the test square is centred at the mechanism's home pose, its side the largest the plate
  reaches with the small joints at nominal and 1/kappa(G_l) above MIN_INVERSE_CONDITION along
  its edges, times :attr:`IsoSettings.square_margin`, capped at :attr:`IsoSettings.max_side`;
- P1 is its centre, P2..P5 lie on its diagonals at 10 % of the diagonal from the corners;
- pose accuracy and repeatability (AP, RP; ISO 9283 7.2): every cycle is one run visiting
  P1 -> P2 -> P3 -> P4 -> P5 -> P1 with jerk-limited moves and a dwell at each pose, so each
  pose is approached from the same direction every cycle; the attained pose is the plate's true
  pose averaged over the last :attr:`IsoSettings.measure_window` of the dwell. The cycles
  differ in the end-point sensor's noise seed, the plant's payload (drawn inside the law's
  declared set |error| <= r) and the plant's friction (drawn in 1 +- friction_tolerance);
- position stabilization time and overshoot (7.5, 7.6) on the same moves: the time from the
  plan's arrival until ||e_xy|| stays inside the band, and the largest excursion past the
  target along the approach direction;
- path accuracy and repeatability (AT, RT; 8.2) on the square's diagonal line and on two
  circles (large and small), at 100, 50 and 10 % of the rated speed; the path error is the
  distance to the commanded path (the contour error, not the lag along it);
- cornering round-off and overshoot (8.5) on a rectangle whose programmed corners are sharp
  (each side a jerk-limited move that stops at the corner).

Every run goes through the study runner (:mod:`mami_drake.studies.runner`: Dask, the journal
``DIR/iso9283.journal``, ``--resume``); :func:`run_iso` writes ``iso9283.md`` (the table),
``iso9283.json``, the per-test figures and each scenario it ran (``scenario_<label>.yaml``).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

__all__ = ["IsoSettings", "add_parser", "iso_poses", "iso_tasks", "run_iso", "test_square"]

JOURNAL = "iso9283.journal"
CLOSE_UP = 2e-3
"""[m] The corner close-up's reach around the corner."""
CLOSE_UP_MIN = 5.0
"""[um] The smallest half-width of the close-up's window (4 x the larger of CR and CO otherwise)."""
FLOOR_WINDOW = 0.1
"""[s] The end of a dwell over which the error at rest (the floor) is measured."""
UNSETTLED_MARGIN = 1e-3
"""[s] A stabilization time this close to the dwell's end is "not inside the band by the end"."""
TRACE_POINTS = 1500
"""Samples a run's thinned traces keep. The pose figures, the corner's and a path's peak and
cruise extremes use every sample; AT and RT are computed on the paths' thinned traces (2 x this
many samples per run: every 11th of the sensor's on the 100 mm circle at 100 mm/s)."""


@dataclass(frozen=True)
class IsoSettings:
    """The stated conditions of the tests (docs/iso9283.md)."""

    rated_speed: float = 0.1
    """[m/s] The rated path speed the 100/50/10 % feeds are of (the 100 mm circle at 100 mm/s
    is the pair's AT goal)."""
    path_speeds: tuple[float, ...] = (1.0, 0.5, 0.1)
    """Fractions of the rated speed the path tests run at (ISO 9283 8.2: 100, 50, 10 %)."""
    pose_speed: float = 0.5
    """[m/s] of the pose moves (P1 .. P5)."""
    max_acceleration: float = 2.0
    """[m/s^2] of every move."""
    max_jerk: float = 50.0
    """[m/s^3] of every move."""
    dwell: float = 0.15
    """[s] held at each pose (the stabilization is measured inside it)."""
    measure_window: float = 0.01
    """[s] at the end of each dwell over which the attained pose is averaged."""
    cycles: int = 30
    """Pose cycles (ISO 9283 7.2.1: 30)."""
    path_cycles: int = 10
    """Cycles of each path (ISO 9283 8.2: 10)."""
    band: float = 1e-6
    """[m] The stabilization band on ||e_xy|| (+-1 um)."""
    square_margin: float = 0.8
    """The test square's side over the largest reachable."""
    max_side: float = 0.2
    """[m] The test square's largest side (the pose moves' length, and so the runs' cost)."""
    large_circle_diameter: float = 0.1
    """[m] (ISO: 80 % of the cube's side; here the 100 mm of the pair's goal)."""
    small_circle_diameter: float = 0.01
    """[m] (ISO: 10 % of the large one)."""
    rectangle: tuple[float, float] = (0.1, 0.05)
    """(width, height) [m] of the cornering rectangle."""
    fast_circle_feed: float | None = 0.7
    """[m/s] The feed of the high-speed small circle (the ABB anchor's 700 mm/s), or the fastest
    the up-front plan checks allow on the mechanism below it (:func:`fastest_circle_feed`);
    None: not run."""
    fast_circle_resolution: float = 0.01
    """The fast circle's feed is found to this fraction of ``fast_circle_feed``."""
    friction_tolerance: float = 0.2
    """The plant's friction drawn in 1 +- this per cycle (the actuation files state no tolerance
    for the breakaway, which they assume at 1.3 F_c: +-20 % is this study's stated one)."""
    seed: int = 0
    """The first cycle's seed (cycle i: seed + i)."""

    @classmethod
    def short(cls) -> IsoSettings:
        """A SHORT run: 3 pose cycles, 2 cycles of each path at 100 % only (not the standard's)."""
        return cls(cycles=3, path_cycles=2, path_speeds=(1.0,))


# ----------------------------------------------------------------------------- geometry


def test_square(model, settings: IsoSettings) -> tuple[np.ndarray, float]:
    """(centre offset from home, side) [m] of the test square (see the module)."""
    from mami_drake.mechanisms.base import ClosureError
    from mami_drake.trajectories import MIN_INVERSE_CONDITION

    home = np.asarray(model.home_pose, dtype=float)
    zero = np.zeros(model.n_phi)

    def reaches(half: float) -> bool:
        s = np.linspace(-half, half, 21)
        edge = [(x, -half) for x in s] + [(half, y) for y in s] + [(x, half) for x in s[::-1]] + \
            [(-half, y) for y in s[::-1]]
        hint = None
        for x, y in edge:
            try:
                hint = model.inverse(home + np.array([x, y, 0.0]), hint=hint)
            except ClosureError:
                return False
            sv = np.linalg.svd(model.step(hint.phi, zero, hint).actual.G_l, compute_uv=False)
            if not sv[-1] / sv[0] >= MIN_INVERSE_CONDITION:
                return False
        return True

    lo, hi = 0.0, 1.0
    for _ in range(16):  # 1 m / 2**16: 15 um on the half side
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if reaches(mid) else (lo, mid)
    side = min(2.0 * lo * settings.square_margin, settings.max_side)
    return np.zeros(2), side


def iso_poses(center, side: float) -> np.ndarray:
    """P1..P5 (5, 2) [m]: the centre, then on the diagonals at 10 % of the diagonal from the corners
    (P2 lower left, P3 lower right, P4 upper right, P5 upper left)."""
    c = np.asarray(center, dtype=float)
    h = 0.4 * side  # the corner's half side, 10 % of the diagonal in from it
    return np.array([c, c + (-h, -h), c + (h, -h), c + (h, h), c + (-h, h)])


# ----------------------------------------------------------------------------- the runs


def _fast_circle(center, radius: float, feed: float, settings: IsoSettings):
    """The small circle at ``feed``, with as many turns as put one whole turn at the full feed
    between the jerk-limited start and stop; and that cruise's (start, end) [s] in the plan."""
    from mami_drake.motions import Circle, JerkLimitedProfile

    a, j = settings.max_acceleration, settings.max_jerk
    circumference = 2.0 * np.pi * radius
    # Each ramp is at most feed^2 / (2 a) + feed a / (2 j) long (the double S with its
    # acceleration reached; shorter when it is not).
    ramps = feed**2 / a + feed * a / j
    turns = float(np.ceil((ramps + circumference) / circumference))
    motion = Circle(center=list(center), radius=radius, feed=feed, turns=turns, max_acceleration=a, max_jerk=j)
    times, states = JerkLimitedProfile(turns * circumference, feed, a, j).knots
    cruise = [k for k in range(len(times) - 1) if states[k][1] == states[k + 1][1] and states[k][2] == 0.0
              and states[k][1] > 0.0]
    k = cruise[0]
    return motion, (motion.dwell + float(times[k]), motion.dwell + float(times[k + 1]))


def fastest_circle_feed(base, center, radius: float, settings: IsoSettings) -> tuple[float, str | None]:
    """(feed [m/s], the refusal at ``settings.fast_circle_feed`` or None): the fastest feed on
    the circle up to ``fast_circle_feed`` that the up-front checks (workspace, conditioning,
    planned torque) pass, by bisection to ``fast_circle_resolution`` of it."""
    from mami_drake.run import check_motion
    from mami_drake.studies.runner import RUN_ERRORS, failure_text
    from mami_drake.trajectories import InfeasibleMotion, NearSingularMotion

    errors = (*RUN_ERRORS, InfeasibleMotion, NearSingularMotion)
    model = base.models()[0]

    def refusal(feed):
        try:
            check_motion(base.replace(motion=_fast_circle(center, radius, feed, settings)[0]), model)
        except errors as exc:
            return failure_text(exc)
        return None

    target = settings.fast_circle_feed
    first = refusal(target)
    if first is None:
        return target, None
    lo, hi = 0.0, target
    while hi - lo > settings.fast_circle_resolution * target:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if refusal(mid) is None else (lo, mid)
    return lo, first


def _cycle_scenario(base, motion, index: int, settings: IsoSettings):
    """The base scenario with ``motion`` and cycle ``index``'s draws: the sensor's noise seed, the
    payload inside the law's declared set, the friction within the tolerance."""
    seed = settings.seed + index
    rng = np.random.default_rng([seed, 9283])
    r = getattr(base.control.law, "relative_mass_uncertainty", None) or 0.0
    payload = float(rng.uniform(-r, r))
    friction = float(rng.uniform(1.0 - settings.friction_tolerance, 1.0 + settings.friction_tolerance))
    deviation = {"friction": friction}
    return base.replace(motion=motion, seed=seed, payload={"error": payload}, plant={"deviation": deviation})


def iso_tasks(label: str, base, settings: IsoSettings) -> list[tuple]:
    """The tasks of one scenario: (label, test, cycle, scenario, geometry)."""
    from mami_drake.motions import Circle, Line, PointToPoint, Rectangle

    model = base.models()[0]
    center, side = test_square(model, settings)
    poses = iso_poses(center, side)
    seq = [poses[i] for i in (0, 1, 2, 3, 4, 0)]
    limits = dict(max_acceleration=settings.max_acceleration, max_jerk=settings.max_jerk)
    pose_motion = PointToPoint(poses=[[float(p[0]), float(p[1]), 0.0] for p in seq], max_speed=settings.pose_speed,
                               dwell=settings.dwell, **limits)
    geometry = {"center": center.tolist(), "side": side, "poses": poses.tolist(), "band": settings.band,
                "window": settings.measure_window}
    tasks = [(label, "pose", i, _cycle_scenario(base, pose_motion, i, settings), geometry)
             for i in range(settings.cycles)]
    r_large, r_small = 0.5 * settings.large_circle_diameter, 0.5 * settings.small_circle_diameter
    for fraction in settings.path_speeds:
        feed = settings.rated_speed * fraction
        paths = {
            "line": (Line(start=[*poses[1], 0.0], end=[*poses[3], 0.0], feed=feed, **limits),
                     {"kind": "line", "start": poses[1].tolist(), "end": poses[3].tolist()}),
            "circle_large": (Circle(center=center.tolist(), radius=r_large, feed=feed, **limits),
                             {"kind": "circle", "center": center.tolist(), "radius": r_large}),
            "circle_small": (Circle(center=center.tolist(), radius=r_small, feed=feed, **limits),
                             {"kind": "circle", "center": center.tolist(), "radius": r_small}),
        }
        for name, (motion, geo) in paths.items():
            for i in range(settings.path_cycles):
                tasks.append((label, f"{name}@{fraction:g}", i, _cycle_scenario(base, motion, i, settings),
                              {**geo, "feed": feed}))
    if settings.fast_circle_feed is not None:
        feed, first = fastest_circle_feed(base, center, r_small, settings)
        if feed > 0.0:
            motion, cruise = _fast_circle(center, r_small, feed, settings)
            for i in range(settings.path_cycles):
                tasks.append((label, "circle_fast", i, _cycle_scenario(base, motion, i, settings),
                              {"kind": "circle", "center": center.tolist(), "radius": r_small, "feed": feed,
                               "target": settings.fast_circle_feed, "refusal": first, "cruise": list(cruise)}))
    w, h = settings.rectangle
    rect = Rectangle(center=center.tolist(), width=w, height=h, feed=settings.rated_speed, **limits)
    from mami_drake.motions import rectangle_corners

    tasks.append((label, "corner", 0, _cycle_scenario(base, rect, 0, settings),
                  {"corners": rectangle_corners(rect)[:, :2].tolist()}))
    return tasks


def _priority(task) -> float:
    """The order the runs are started in, highest first (their results and journal indices do not
    depend on it): the pose cycles, the corner, the fast circle, then the paths from the fastest
    feed to the slowest, each test's cycles in order, the scenarios interleaved. A study stopped
    part-way then has the most cycles of the cheapest figures (a 10 % line is 23 s of simulated
    time, a pose cycle about 4)."""
    _, test, cycle, *_ = task
    if test == "pose":
        rank = 0.0
    elif test == "corner":
        rank = 1.0
    elif test == "circle_fast":
        rank = 2.0
    else:
        rank = 4.0 - float(test.split("@")[1])  # 100 % -> 3, 50 % -> 3.5, 10 % -> 3.9
    return -(rank * 1e4 + cycle)


def rest_intervals(plan) -> list[tuple[float, float]]:
    """(start, end) [s] of each stretch where the plan holds still (its dwells), from its knots."""
    t, p, v = plan.times, plan.positions, plan.velocities
    out = []
    for k in range(len(t) - 1):
        still = not np.any(v[k]) and not np.any(v[k + 1]) and np.array_equal(p[k], p[k + 1])
        if still:
            if out and abs(out[-1][1] - t[k]) < 1e-12:
                out[-1] = (out[-1][0], float(t[k + 1]))
            else:
                out.append((float(t[k]), float(t[k + 1])))
    return out


def _stroke_use(rows) -> dict:
    """{micro joint: the largest fraction of its range, from phi0 toward the side it went, the run
    used}: how near the stroke the run came (the exact plant refuses a joint past its range)."""
    nm = int(rows["n_macro"])
    phi, phi0, lo, hi = rows["phi"], rows["phi0"], rows["phi_lower"], rows["phi_upper"]
    out = {}
    for j in range(nm, phi.shape[1]):
        d = phi[:, j] - phi0[j]
        up, down = hi[j] - phi0[j], phi0[j] - lo[j]
        if np.isfinite(up) and np.isfinite(down) and up > 0 and down > 0:
            out[str(rows["joint_names"][j])] = float(max(np.max(d) / up, np.max(-d) / down, 0.0))
    return out


def _run_task(task) -> dict:
    """One run on a worker (picklable): the figures its test needs, and a thinned trace."""
    from mami_drake.run import simulate
    from mami_drake.studies.runner import RUN_ERRORS, failure_text
    from mami_drake.trajectories import InfeasibleMotion, NearSingularMotion

    label, test, cycle, scenario, geo = task
    start = time.perf_counter()
    try:
        r = simulate(scenario)
    except (*RUN_ERRORS, InfeasibleMotion, NearSingularMotion) as exc:  # a plan refused up front is a data point
        return {"refused": failure_text(exc), "wall_time_s": time.perf_counter() - start}
    rows = r.endpoint
    t, pose, e = rows["t_pose"], rows["pose"], rows["e_true"]
    home = np.asarray(scenario.models()[0].home_pose, dtype=float)
    plan = scenario.trajectory
    out = {"refused": None, "wall_time_s": r.wall_time, "seed": scenario.seed,
           "payload_error": scenario.payload.error, "friction": scenario.plant.deviation.friction}
    out["stroke_use"] = _stroke_use(rows)
    if test == "pose":
        rests = rest_intervals(plan)[1:]  # the first: the start at P1
        targets = np.asarray(geo["poses"])[[1, 2, 3, 4, 0]]
        attained, attained_theta, stab, over = [], [], [], []
        approach_from = np.asarray(geo["poses"])[[0, 1, 2, 3, 4]]
        trace = None
        for k, (t0, t1) in enumerate(rests):
            inside = (t >= t0) & (t <= t1)
            window = (t >= t1 - geo["window"]) & (t <= t1)
            attained.append((pose[window, :2].mean(axis=0) - home[:2]).tolist())
            attained_theta.append(float(pose[window, 2].mean() - home[2]))
            err = np.linalg.norm(e[inside, :2], axis=1)
            outside = np.flatnonzero(err > geo["band"])
            stab.append(float(t[inside][outside[-1]] - t0) if outside.size else 0.0)
            u = targets[k] - approach_from[k]
            u = u / np.linalg.norm(u)
            over.append(float(max(0.0, np.max(e[inside, :2] @ u))))
            if k == 0 and cycle == 0:
                step = max(1, int(inside.sum() // TRACE_POINTS))
                trace = {"t": (t[inside][::step] - t0).tolist(), "e": err[::step].tolist()}
        out.update(attained=attained, attained_theta=attained_theta, stabilization=stab, overshoot=over, trace=trace)
    elif test == "corner":
        corners = np.asarray(geo["corners"])
        xy = pose[:, :2] - home[:2]
        cr, co, close = [], [], None
        for k in range(1, 4):  # the inner corners (the first and last are the start and stop)
            c = corners[k]
            d = np.linalg.norm(xy - c, axis=1)
            cr.append(float(d.min()))
            nxt = corners[k + 1] - c
            nxt = nxt / np.linalg.norm(nxt)
            normal = np.array([-nxt[1], nxt[0]])
            k0 = int(np.argmin(d))
            along = (xy[k0:] - c) @ nxt
            half = 0.5 * np.linalg.norm(corners[k + 1] - c)
            beyond = np.flatnonzero(along > half)
            seg = slice(0, beyond[0] if beyond.size else along.size)  # from the corner to the side's middle
            co.append(float(np.max(np.abs((xy[k0:][seg] - c) @ normal))))
            if k == 1:
                near = d < CLOSE_UP
                step = max(1, int(near.sum() // TRACE_POINTS))
                close = {"x": (xy[near, 0] - c[0])[::step].tolist(), "y": (xy[near, 1] - c[1])[::step].tolist()}
        out.update(round_off=cr, overshoot=co, close_up=close)
    else:
        moving = np.ones_like(t, dtype=bool)
        rests = rest_intervals(plan)
        for t0, t1 in rests:
            moving &= ~((t >= t0) & (t <= t1))
        xy = pose[:, :2] - home[:2]
        if geo["kind"] == "circle":
            dev = np.linalg.norm(xy - np.asarray(geo["center"]), axis=1) - geo["radius"]
        else:
            a, b = np.asarray(geo["start"]), np.asarray(geo["end"])
            d = (b - a) / np.linalg.norm(b - a)
            dev = (xy - a) @ np.array([-d[1], d[0]])
        step = max(1, int(moving.sum() // (2 * TRACE_POINTS)))
        out.update(t=t[moving][::step].tolist(), deviation=dev[moving][::step].tolist(),
                   peak=float(np.max(np.abs(dev[moving]))))
        if "cruise" in geo:  # the dynamic radial error at the full feed (the ramps left out)
            c0, c1 = geo["cruise"]
            cruise = (t >= c0) & (t <= c1)
            out.update(cruise_min=float(dev[cruise].min()), cruise_max=float(dev[cruise].max()))
    return out


# ----------------------------------------------------------------------------- the figures of merit


def pose_figures(results: list[dict], poses, dwell: float | None = None) -> dict:
    """AP, RP per pose and their maxima [m] (ISO 9283 7.2.1, 7.2.2, in the plane), the
    stabilization time and overshoot (their maxima over the cycles). A stabilization whose last
    sample outside the band is within :data:`UNSETTLED_MARGIN` of the dwell's end never settled:
    ``unsettled`` counts those (pose, cycle) pairs."""
    missing = sum(1 for r in results if r.get("missing"))
    results = [r for r in results if not r.get("missing")]
    ok = [r for r in results if not r.get("refused")]
    if not ok:
        return {"refused": [r["refused"] for r in results], "missing": missing}
    att = np.array([r["attained"] for r in ok])  # (cycles, 5, 2) in the P2..P5, P1 order
    commanded = np.asarray(poses)[[1, 2, 3, 4, 0]]
    bary = att.mean(axis=0)
    ap = np.linalg.norm(bary - commanded, axis=1)
    lij = np.linalg.norm(att - bary, axis=2)
    rp = lij.mean(axis=0) + 3.0 * (lij.std(axis=0, ddof=1) if len(ok) > 1 else 0.0)
    orientation = {}
    if all("attained_theta" in r for r in ok):
        # The orientation parts (ISO 9283 7.2.1, 7.2.2: AP_a, AP_b, AP_c and RP_a, RP_b, RP_c): in the
        # plane only c, the rotation about z, the plate's theta (commanded 0: theta held).
        theta = np.array([r["attained_theta"] for r in ok])  # (cycles, 5)
        ap_theta = theta.mean(axis=0)  # AP_c = c_bar - c_c, signed
        rp_theta = 3.0 * (theta.std(axis=0, ddof=1) if len(ok) > 1 else np.zeros(theta.shape[1]))  # RP_c = +-3 S_c
        orientation = {"AP_theta": ap_theta.tolist(), "RP_theta": rp_theta.tolist(),
                       "AP_theta_max": float(np.max(np.abs(ap_theta))), "RP_theta_max": float(rp_theta.max())}
    stab = np.array([r["stabilization"] for r in ok])
    over = np.array([r["overshoot"] for r in ok])
    unsettled = int(np.count_nonzero(stab >= dwell - UNSETTLED_MARGIN)) if dwell is not None else 0
    # The floor at rest: ||e_xy|| over the last FLOOR_WINDOW of cycle 0's first dwell (its trace).
    floor = {}
    trace = next((r.get("trace") for r in ok if r.get("trace")), None)
    if trace is not None:
        tt, ee = np.asarray(trace["t"]), np.asarray(trace["e"])
        late = tt >= tt[-1] - FLOOR_WINDOW
        floor = {"floor_rms": float(np.sqrt(np.mean(ee[late] ** 2))), "floor_peak": float(ee[late].max())}
    stroke = {}
    for r in ok:
        for name, v in (r.get("stroke_use") or {}).items():
            stroke[name] = max(stroke.get(name, 0.0), v)
    return {"cycles": len(ok), "AP": ap.tolist(), "RP": rp.tolist(), "AP_max": float(ap.max()),
            "stroke_use": stroke,
            "RP_max": float(rp.max()), "stabilization_max": float(stab.max()),
            "stabilization_mean": float(stab.mean()), "overshoot_max": float(over.max()),
            "unsettled": unsettled, "settle_count": int(stab.size), "missing": missing, **floor, **orientation,
            "refused": [r["refused"] for r in results if r.get("refused")]}


def path_figures(results: list[dict]) -> dict:
    """AT, RT [m] of one path at one speed: the cycles' mean contour error at each sample, its
    largest magnitude (AT), and the largest mean-plus-3-sigma spread about it (RT)."""
    missing = sum(1 for r in results if r.get("missing"))
    ok = [r for r in results if not r.get("refused") and not r.get("missing")]
    if not ok:
        return {"refused": [r["refused"] for r in results if r.get("refused")], "missing": missing}
    n = min(len(r["deviation"]) for r in ok)
    dev = np.array([r["deviation"][:n] for r in ok])
    mean = dev.mean(axis=0)
    at = float(np.max(np.abs(mean)))
    rt = None
    if len(ok) > 1:
        spread = np.abs(dev - mean)
        rt = float(np.max(spread.mean(axis=0) + 3.0 * spread.std(axis=0, ddof=1)))
    out = {"cycles": len(ok), "AT": at, "RT": rt, "peak": float(max(r["peak"] for r in ok)), "missing": missing,
           "refused": [r["refused"] for r in results if r.get("refused")]}
    if all("cruise_min" in r for r in ok):
        out.update(cruise_min=float(min(r["cruise_min"] for r in ok)),
                   cruise_max=float(max(r["cruise_max"] for r in ok)))
    return out


# ----------------------------------------------------------------------------- the study


def run_iso(out_dir, scenarios: dict, settings: IsoSettings = IsoSettings(), *, processes: int | None = 1,
            scheduler: str | None = None, resume: bool = False, progress: bool = False,
            report_only: bool = False) -> dict:
    """Runs the tests of every scenario (label -> Scenario) and writes the report in ``out_dir``.
    ``report_only``: runs nothing, reports what the journal holds (a run not in it is "missing":
    the figures count only the cycles that ran, and say how many are missing)."""
    from mami_drake.scenario import dump_scenario
    from mami_drake.studies.runner import Journal, map_journaled

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tasks = []
    for label, s in scenarios.items():
        (out / f"scenario_{label}.yaml").write_text(dump_scenario(s))
        tasks += iso_tasks(label, s, settings)
    # Cycle-major: every test's cycle 0 (of every scenario) before any cycle 1, so that a study
    # stopped part-way has the same cycles of every test (the sort is stable).
    tasks.sort(key=lambda task: task[2])
    params = {"settings": asdict(settings), "scenarios": {k: s.to_dict() for k, s in scenarios.items()}}
    if report_only:
        if not (out / JOURNAL).is_file():
            raise ValueError(f"--report-only: no journal {out / JOURNAL} to report from")
        with Journal(out / JOURNAL, "iso9283", params, resume=True) as book:
            results = [book.done.get(i, {"missing": True}) for i in range(len(tasks))]
    else:
        with Journal(out / JOURNAL, "iso9283", params, resume=resume) as book:
            results = map_journaled(_run_task, tasks, book, processes=processes, scheduler=scheduler,
                                    progress=progress, desc="iso9283", weight=_priority)
    summary = {"settings": asdict(settings), "scenarios": {}}
    for label in scenarios:
        mine = [(task, res) for task, res in zip(tasks, results, strict=True) if task[0] == label]
        geo = next(task[4] for task, _ in mine if task[1] == "pose")
        row = {"square": {"side": geo["side"], "poses": geo["poses"]}}
        row["pose_cycles"] = [{k: res.get(k) for k in ("seed", "payload_error", "friction", "refused")}
                              for task, res in mine if task[1] == "pose" and not res.get("missing")]
        row["pose"] = pose_figures([res for task, res in mine if task[1] == "pose"], geo["poses"], settings.dwell)
        for test in dict.fromkeys(task[1] for task, _ in mine if task[1] not in ("pose", "corner")):
            row[test] = path_figures([res for task, res in mine if task[1] == test])
            if test == "circle_fast":
                fast = next(task[4] for task, _ in mine if task[1] == test)
                row[test].update({k: fast[k] for k in ("feed", "target", "refusal")})
        if settings.fast_circle_feed is not None and "circle_fast" not in row:
            r_small = 0.5 * settings.small_circle_diameter
            row["circle_fast"] = {"feed": 0.0, "target": settings.fast_circle_feed,
                                  "refusal": fastest_circle_feed(scenarios[label], geo["center"], r_small, settings)[1]}
        corner = [res for task, res in mine if task[1] == "corner"][0]
        row["corner"] = ({"refused": corner.get("refused") or "not run"} if corner.get("refused") or
                         corner.get("missing") else
                         {"round_off_max": float(max(corner["round_off"])),
                          "overshoot_max": float(max(corner["overshoot"]))})
        row["wall_time_s"] = float(sum(res.get("wall_time_s", 0.0) for _, res in mine))
        summary["scenarios"][label] = row
    (out / "iso9283.json").write_text(json.dumps(summary, indent=1))
    (out / "iso9283.md").write_text(format_report(summary))
    _figures(out, tasks, results, summary)
    return summary


ABB_ANCHOR = {"RP": 37e-6, "linear position accuracy": 650e-6, "dynamic radial error": 250e-6}
"""An ABB IRB 1600 measured against ISO 9283 (Slamani, Nubiola, Bonev, Industrial Robot 39(1),
2012): unidirectional position repeatability better than 37 um, linear position accuracy better
than 650 um, dynamic radial errors up to about +-250 um on a small circle at 700 mm/s."""


def _um(v) -> str:
    return "-" if v is None else f"{1e6 * v:.3g}"


def _urad(v) -> str:
    return "-" if v is None else f"{1e6 * v:.3g}"


def format_report(summary: dict) -> str:
    """The table: one column per scenario, the ABB IRB 1600 anchor beside it."""
    st = summary["settings"]
    labels = list(summary["scenarios"])
    rows = [("test square side [mm]", [f"{1e3 * summary['scenarios'][k]['square']['side']:.4g}" for k in labels], "-")]

    def get(k, *path):
        d = summary["scenarios"][k]
        for p in path:
            if not isinstance(d, dict) or p not in d:
                return None
            d = d[p]
        return d

    def cycles(k):
        n, m = get(k, "pose", "cycles"), get(k, "pose", "missing")
        return f"{n} ({m} not run)" if m else str(n)

    rows.append(("pose cycles", [cycles(k) for k in labels], "-"))
    rows.append(("AP (max over P1..P5) [um]", [_um(get(k, "pose", "AP_max")) for k in labels], "-"))
    rows.append(("RP (max over P1..P5) [um]", [_um(get(k, "pose", "RP_max")) for k in labels], "< 37"))
    rows.append(("AP_theta, orientation (ISO AP_c; largest magnitude over P1..P5) [urad]",
                 [_urad(get(k, "pose", "AP_theta_max")) for k in labels], "-"))
    rows.append(("RP_theta, orientation (ISO RP_c = +-3 S_c; max over P1..P5) [urad]",
                 [_urad(get(k, "pose", "RP_theta_max")) for k in labels], "-"))
    band = f"{1e6 * st['band']:g}"
    def stab(k):
        v, n, m = get(k, "pose", "stabilization_max"), get(k, "pose", "unsettled"), get(k, "pose", "settle_count")
        if v is None:
            return "-"
        if n:
            return f"> {1e3 * st['dwell']:g} (outside at the dwell's end in {n} of {m})"
        return f"{1e3 * v:.4g}"

    rows.append((f"stabilization time to +-{band} um (max) [ms]", [stab(k) for k in labels], "-"))
    def stroke(k):
        use = get(k, "pose", "stroke_use")
        if not use or not any(use.values()):
            return "-"
        name = max(use, key=use.get)
        return f"{100 * use[name]:.3g} ({name})"

    rows.append(("micro stroke used in the pose moves (max over cycles; the joint) [%]",
                 [stroke(k) for k in labels], "-"))
    rows.append(("position overshoot (max) [um]", [_um(get(k, "pose", "overshoot_max")) for k in labels], "-"))
    rows.append((f"\\|\\|e_xy\\|\\| at rest, last {1e3 * FLOOR_WINDOW:g} ms of a dwell: RMS / peak [um]",
                 [f"{_um(get(k, 'pose', 'floor_rms'))} / {_um(get(k, 'pose', 'floor_peak'))}" for k in labels], "-"))
    tests = [t for t in summary["scenarios"][labels[0]] if "@" in t]
    for t in tests:
        name, frac = t.split("@")
        feed = 1e3 * st["rated_speed"] * float(frac)
        what = {"line": "diagonal line", "circle_large": f"{1e3 * st['large_circle_diameter']:g} mm circle",
                "circle_small": f"{1e3 * st['small_circle_diameter']:g} mm circle"}[name]
        anchor = "< 650 (linear position accuracy)" if name == "line" else "-"
        rows.append((f"AT {what} at {feed:g} mm/s [um]", [_um(get(k, t, "AT")) for k in labels], anchor))
        rows.append((f"RT {what} at {feed:g} mm/s [um]", [_um(get(k, t, "RT")) for k in labels], "-"))
    rows.append(("cornering round-off (max) [um]", [_um(get(k, "corner", "round_off_max")) for k in labels], "-"))
    rows.append(("cornering overshoot (max) [um]", [_um(get(k, "corner", "overshoot_max")) for k in labels], "-"))
    if st.get("fast_circle_feed") is not None:
        def fast(k):
            f = get(k, "circle_fast")
            if not f or not f.get("feed"):
                return "refused at any feed"
            refused = f.get("refused") or []
            if f.get("cruise_min") is None:
                n = len(refused) + (f.get("cycles") or 0)
                if not refused:
                    return "not run"
                return f"refused in the run at {1e3 * f['feed']:.3g} mm/s ({len(refused)} of {n})"
            text = f"{1e6 * f['cruise_min']:+.3g} / {1e6 * f['cruise_max']:+.3g} at {1e3 * f['feed']:.3g} mm/s"
            return text + (f" ({len(refused)} cycles refused)" if refused else "")

        rows.append((f"{1e3 * st['small_circle_diameter']:g} mm circle at {1e3 * st['fast_circle_feed']:g} mm/s or "
                     "the fastest the plan checks allow: dynamic radial error at the full feed, min / max [um]",
                     [fast(k) for k in labels], "+-250 (a small circle at 700 mm/s)"))
        rows.append(("AT / RT, that circle [um]",
                     [f"{_um(get(k, 'circle_fast', 'AT'))} / {_um(get(k, 'circle_fast', 'RT'))}" for k in labels], "-"))
    head = "| criterion | " + " | ".join(labels) + " | ABB IRB 1600 (Slamani et al. 2012) |"
    lines = [
        "# ISO 9283 tests, adapted to a planar manipulator",
        "",
        "Stated conditions: rated speed {:g} mm/s; pose moves at {:g} mm/s, {:g} m/s^2, {:g} m/s^3, dwell {:g} ms; "
        "attained pose averaged over the last {:g} ms of each dwell; band +-{} um on ||e_xy||; cycles differ in "
        "the end-point sensor's noise seed (seed {} + cycle), the payload (uniform in the law's declared set) and "
        "the friction (uniform in 1 +- {:g}). docs/iso9283.md.".format(
            1e3 * st["rated_speed"], 1e3 * st["pose_speed"], st["max_acceleration"], st["max_jerk"],
            1e3 * st["dwell"], 1e3 * st["measure_window"], band, st["seed"], st["friction_tolerance"]),
        "",
        head,
        "|" + "---|" * (len(labels) + 2),
    ]
    for name, values, anchor in rows:
        lines.append(f"| {name} | " + " | ".join(values) + f" | {anchor} |")
    lines += _comparison(summary)
    for k in labels:
        f = get(k, "circle_fast")
        if f and f.get("refusal"):
            lines.append(f"\n{k}: the {1e3 * st['small_circle_diameter']:g} mm circle at "
                         f"{1e3 * st['fast_circle_feed']:g} mm/s is refused up front: {f['refusal']}")
        if f and f.get("refused"):
            lines.append(f"\n{k}: the {1e3 * st['small_circle_diameter']:g} mm circle at {1e3 * f['feed']:.3g} mm/s "
                         f"is refused in the run: {f['refused'][0]}")
    refused = {k: summary["scenarios"][k]["pose"].get("refused") for k in labels}
    for k, v in refused.items():
        if v:
            lines.append(f"\n{k}: {len(v)} pose cycle(s) refused: {v[0]}")
    return "\n".join(lines) + "\n"


GOALS = {"RP": 0.5e-6, "AP": 1e-6, "stabilization": 20e-3, "AT": 2e-6}
"""The pair's (b) goals: RP <= 0.5 um, AP <= 1 um, stabilization to +-1 um <= 20 ms, AT on the
100 mm circle at 100 mm/s <= 2 um; and (b) at least RATIO_GOAL times better than (a) on each."""
RATIO_GOAL = 100.0


def _comparison(summary: dict) -> list[str]:
    """The "why a micro stage" table for each (NAME_macro_alone, NAME_macro_micro) pair of columns."""
    labels = list(summary["scenarios"])
    st = summary["settings"]
    out = []
    for a in labels:
        if not a.endswith("_macro_alone") or a.replace("_macro_alone", "_macro_micro") not in labels:
            continue
        b = a.replace("_macro_alone", "_macro_micro")
        sa, sb = summary["scenarios"][a], summary["scenarios"][b]
        circle = "circle_large@1"
        items = [
            ("RP [um]", sa["pose"].get("RP_max"), sb["pose"].get("RP_max"), GOALS["RP"], 1e6),
            ("AP [um]", sa["pose"].get("AP_max"), sb["pose"].get("AP_max"), GOALS["AP"], 1e6),
            (f"stabilization to +-{1e6 * st['band']:g} um [ms]",
             None if sa["pose"].get("unsettled") else sa["pose"].get("stabilization_max"),
             None if sb["pose"].get("unsettled") else sb["pose"].get("stabilization_max"), GOALS["stabilization"], 1e3),
            (f"AT, {1e3 * st['large_circle_diameter']:g} mm circle at {1e3 * st['rated_speed']:g} mm/s [um]",
             sa.get(circle, {}).get("AT"), sb.get(circle, {}).get("AT"), GOALS["AT"], 1e6),
        ]
        out += ["", f"## Why a micro stage: {a} (a) against {b} (b)", "",
                "| criterion | (a) | (b) | (a) / (b) | goal for (b) | met |", "|---|---|---|---|---|---|"]
        for name, va, vb, goal, scale in items:
            none = "never (outside the band at a dwell's end)" if name.startswith("stab") else "not run"
            fa = none if va is None else f"{scale * va:.3g}"
            fb = none if vb is None else f"{scale * vb:.3g}"
            ratio = "-" if va is None or vb is None or vb == 0 else f"{va / vb:.3g}"
            met = (vb is not None and vb <= goal) and (va is None or (vb > 0 and va / vb >= RATIO_GOAL))
            out.append(f"| {name} | {fa} | {fb} | {ratio} | <= {scale * goal:g}, and 100x (a) | "
                       f"{'yes' if met else 'no'} |")
    return out


def _ran(res: dict) -> bool:
    return not res.get("refused") and not res.get("missing")


def _column_name(label: str) -> str:
    """A column's name in the figures: (a) / (b) by the scenario's convention, else its label."""
    if label.endswith("_macro_alone"):
        return f"(a) macro robot alone ({label[: -len('_macro_alone')]})"
    if label.endswith("_macro_micro"):
        return f"(b) macro-micro pair ({label[: -len('_macro_micro')]})"
    return label


def _path_title(test: str, summary: dict) -> str:
    st = summary["settings"]
    if test == "circle_fast":
        feeds = {round(1e3 * (v.get("circle_fast") or {}).get("feed", 0.0)) for v in summary["scenarios"].values()}
        feed = " / ".join(f"{f:g}" for f in sorted(feeds))
        return (f"{1e3 * st['small_circle_diameter']:g} mm circle at {feed} mm/s (the fastest the plan checks "
                f"allow up to {1e3 * st['fast_circle_feed']:g} mm/s)")
    name, frac = test.split("@")
    what = {"line": "diagonal line", "circle_large": f"{1e3 * st['large_circle_diameter']:g} mm circle",
            "circle_small": f"{1e3 * st['small_circle_diameter']:g} mm circle"}[name]
    return f"{what} at {1e3 * st['rated_speed'] * float(frac):g} mm/s ({100 * float(frac):g} % of the rated speed)"


def _figures(out: Path, tasks, results, summary) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dpi = 150
    labels = list(summary["scenarios"])
    # The error along each path (cycle 0 of each path at each speed).
    paths = [t for t in summary["scenarios"][labels[0]] if "@" in t or t == "circle_fast"]
    paths = [t for t in paths if any(tn == t and _ran(res) for (_, tn, *_), res in zip(tasks, results, strict=True))]
    if paths:
        fig, axes = plt.subplots(len(paths), 1, figsize=(8, 2.3 * len(paths)), squeeze=False)
        for ax, test in zip(axes[:, 0], paths, strict=True):
            for (lab, tname, cyc, *_), res in zip(tasks, results, strict=True):
                if tname == test and cyc == 0 and _ran(res):
                    t = np.asarray(res["t"])
                    ax.plot(t - t[0], 1e6 * np.asarray(res["deviation"]), lw=0.7, label=_column_name(lab))
            ax.set_ylabel("contour error [\u00b5m]")
            ax.set_title(_path_title(test, summary), fontsize=9)
            ax.set_yscale("symlog", linthresh=1.0)
            ax.grid(True, alpha=0.3)
        axes[0, 0].legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("time from the path's start (cycle 0) [s]")
        fig.tight_layout()
        fig.savefig(out / "iso_paths.png", dpi=dpi)
        plt.close(fig)
    # The stabilization transient (cycle 0, the move P1 -> P2).
    band = summary["settings"]["band"]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for (lab, tname, cyc, *_), res in zip(tasks, results, strict=True):
        if tname == "pose" and cyc == 0 and _ran(res) and res.get("trace"):
            ax.semilogy(1e3 * np.asarray(res["trace"]["t"]), 1e6 * np.maximum(res["trace"]["e"], 1e-12), lw=0.7,
                        label=_column_name(lab))
    ax.axhline(1e6 * band, color="k", ls="--", lw=0.8, label=f"band \u00b1{1e6 * band:g} \u00b5m")
    ax.set_xlabel("time after the plan arrives at P2 (cycle 0) [ms]")
    ax.set_ylabel("position error $\\|e_{xy}\\|$ [\u00b5m]")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "iso_stabilization.png", dpi=dpi)
    plt.close(fig)
    # The cycles' scatter at each pose.
    fig, axes = plt.subplots(len(labels), 5, figsize=(13, 2.9 * len(labels)), squeeze=False)
    names = ["P2", "P3", "P4", "P5", "P1"]
    for i, lab in enumerate(labels):
        poses = np.asarray(summary["scenarios"][lab]["square"]["poses"])[[1, 2, 3, 4, 0]]
        att = np.array([res["attained"] for (la, tname, *_), res in zip(tasks, results, strict=True)
                        if la == lab and tname == "pose" and _ran(res)])
        for j in range(5):
            ax = axes[i, j]
            ax.plot(0.0, 0.0, "kx", ms=7, label="commanded")
            if att.size:
                d = 1e6 * (att[:, j] - poses[j])
                ax.plot(d[:, 0], d[:, 1], ".", ms=4, label=f"attained ({len(d)} cycles)")
                ax.plot(*d.mean(axis=0), "r+", ms=10, label="barycentre")
            ax.set_title(f"{names[j]}", fontsize=9)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(True, alpha=0.3)
            if j == 0:
                ax.set_ylabel(f"{_column_name(lab)}\ndy [\u00b5m]", fontsize=8)
            ax.set_xlabel("dx [\u00b5m]", fontsize=8)
            ax.tick_params(labelsize=7)
        axes[i, 0].legend(fontsize=6, loc="best")
    fig.tight_layout()
    fig.savefig(out / "iso_poses.png", dpi=dpi)
    plt.close(fig)
    # The corner in close-up (the rectangle's second corner).
    fig, axes = plt.subplots(1, len(labels), figsize=(4 * len(labels), 4), squeeze=False)
    for ax, lab in zip(axes[0], labels, strict=True):
        for (la, tname, *_), res in zip(tasks, results, strict=True):
            if la == lab and tname == "corner" and _ran(res) and res.get("close_up"):
                ax.plot(1e6 * np.asarray(res["close_up"]["x"]), 1e6 * np.asarray(res["close_up"]["y"]), lw=0.8,
                        label="attained")
        ax.plot([-1e6 * CLOSE_UP, 0, 0], [0, 0, 1e6 * CLOSE_UP], "k--", lw=0.8, label="commanded")
        corner = summary["scenarios"][lab].get("corner", {})
        reach = max(corner.get("round_off_max", 0.0), corner.get("overshoot_max", 0.0))
        half = min(1e6 * CLOSE_UP, max(CLOSE_UP_MIN, 4.0 * 1e6 * reach))  # [um] the window scales with the error
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_aspect("equal")
        ax.set_title(f"{_column_name(lab)}", fontsize=9)
        ax.set_xlabel("x - corner [\u00b5m]")
        ax.set_ylabel("y - corner [\u00b5m]")
        ax.legend(fontsize=7)
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "iso_corner.png", dpi=dpi)
    plt.close(fig)


# ----------------------------------------------------------------------------- the command


def add_parser(sub) -> None:
    """Registers ``mami-drake iso9283`` (cli.py calls this)."""
    from mami_drake.studies.command_line import add_engine_options

    p = sub.add_parser("iso9283", help="ISO 9283 tests adapted to a planar manipulator (DIR/iso9283.md)")
    p.add_argument("--scenario", action="append", required=True, metavar="FILE",
                   help="a scenario file (repeat for several columns of one table)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--short", action="store_true",
                   help="3 pose cycles, 2 cycles of each path at 100 %% only (a SHORT run; not the standard's)")
    p.add_argument("--cycles", type=int, default=None, help="pose cycles (default 30)")
    p.add_argument("--path-cycles", type=int, default=None, help="cycles of each path (default 10)")
    p.add_argument("--pose-speed", type=float, default=None,
                   help="[m/s] of the pose moves (default 0.5)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: the report of what DIR/iso9283.journal holds (an interrupted study's)")
    add_engine_options(p, resume=f"DIR/{JOURNAL}")
    p.set_defaults(func=_cmd_iso)


def _cmd_iso(args) -> int:
    import dataclasses

    from mami_drake.scenario import load_scenario
    from mami_drake.studies.command_line import CliError, writable_place

    settings = IsoSettings.short() if args.short else IsoSettings()
    for name in ("cycles", "path_cycles"):
        v = getattr(args, name)
        if v is not None:
            if v < 1:
                raise CliError(f"--{name.replace('_', '-')} must be at least 1, got {v}")
            settings = dataclasses.replace(settings, **{name: v})
    if args.pose_speed is not None:
        if not (args.pose_speed > 0 and args.pose_speed < float("inf")):
            raise CliError(f"--pose-speed must be a positive number of m/s, got {args.pose_speed}")
        settings = dataclasses.replace(settings, pose_speed=args.pose_speed)
    scenarios = {}
    for path in args.scenario:
        s = load_scenario(path)
        if not (s.endpoint.sensor.enabled):
            raise CliError(f"{path}: the ISO tests measure the plate with the end-point sensor (endpoint.sensor)")
        label = Path(path).stem
        if label in scenarios:
            raise CliError(f"--scenario {path} is given twice")
        scenarios[label] = s
    writable_place(args.out, what="--out", directory=True)
    summary = run_iso(args.out, scenarios, settings, processes=args.processes, scheduler=args.scheduler,
                      resume=args.resume, progress=True, report_only=args.report_only)
    print(format_report(summary), end="")
    print(f"iso9283: wrote {Path(args.out) / 'iso9283.md'}" + (" (SHORT runs)" if args.short else ""))
    return 0


def _main(argv=None) -> int:  # pragma: no cover - python -m entry
    import sys

    from mami_drake.studies.command_line import run_study_command

    return run_study_command("iso9283", add_parser, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())

