"""Planned motions beyond the paper's: waypoints, jerk-limited moves, lines, circles, rectangles,
raster scans and contours from a file (docs/motions.md).

Every kind is a config dataclass (a member of the scenario's ``motion`` union, YAML
``motion: !Circle {...}``; untagged, the paper's :class:`~mami_drake.scenario.MotionConfig`)
that :func:`make_motion` turns into a plan: :class:`~mami_drake.trajectories.TrajectoryParameters`
for the paper's motion (unchanged), a :class:`PlannedPath` for every other kind.

Units and orientation: positions are offsets from the mechanism's home pose (its model's zero
configuration for a user mechanism) in the task frame, x and y in metres, theta in radians
(counter-clockwise about +z positive); speeds in m/s (rad/s for theta), accelerations in
m/s^2, jerks in m/s^3. A circle runs counter-clockwise unless ``clockwise`` is set.

A :class:`PlannedPath` is one Drake ``PiecewisePolynomial`` of the pose (3 rows), quintic
Hermite segments through knots where the exact plan's position, velocity and acceleration
are known: a jerk-limited move is cubic between its phase boundaries, so it is represented
exactly; a curved path (circle, contour at a feed rate) is sampled at knots close enough that
the interpolation error is below :data:`KNOT_TOLERANCE` (1e-13 m). The diagram's source
is Drake's ``TrajectorySource`` (C++, derivative order 2: (u_d, u_d_dot, u_d_ddot)), which
holds the last pose with zero rates past the plan's end.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "MOTION_KINDS",
    "Waypoints",
    "PointToPoint",
    "Line",
    "Circle",
    "Rectangle",
    "Raster",
    "Contour",
    "JerkLimitedProfile",
    "PlannedPath",
    "MotionError",
    "make_motion",
    "add_motion_source",
]

MAX_KNOT_ANGLE = 0.02
"""[rad] The largest turn of a curved path between two knots of its quintic Hermite
representation. The interpolation error of a quintic Hermite segment of length h is at most
h^6 max|f^(6)| / 46080; on a circle of radius r, f^(6) ~ r (dphi/dt)^6, so the position error is
below r (0.02)^6 / 46080 = 1.4e-15 r: rounding, for any radius up to a metre."""
MAX_KNOT_SPACING = 0.02
"""[s] The longest time between two knots of a curved path (where it turns slowly: its start
and stop)."""
KNOT_TOLERANCE = 1e-13
"""[m] The largest miss of a curved path's quintic segment at its middle: a segment missing more
is halved. Needed where the profile's jerk is on: there the sixth derivative of r cos(phi(t))
holds 10 r (j / r)^2 (Faa di Bruno), 5e5 m/s^6 for j = 50 m/s^3 on r = 0.05 m, and a 20 ms
segment misses by 7e-10 m."""
MIN_KNOT_SPACING = 1e-5
"""[s] Segments are not halved below this (rounding dominates there)."""


MAX_PLAN_DURATION = 600.0
"""[s] The longest plan accepted (a run's longest, :data:`mami_drake.scenario.MAX_DURATION`): a
plan is refused before its knots are made."""


class MotionError(ValueError):
    """A planned motion's input is wrong (one line naming the field and the fault)."""


# ----------------------------------------------------------------------------- the configs


@dataclass
class Waypoints:
    """Poses at given times, interpolated by a ``PiecewisePolynomial`` through them."""

    times: list[float] = field(default_factory=lambda: [0.0, 1.0])
    """[s] Strictly increasing, the first 0."""
    poses: list[list[float]] = field(default_factory=lambda: [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    """(x [m], y [m], theta [rad]) offsets from home, one per time."""
    interpolation: str = "quintic"
    """"cubic" (C2 cubic spline, zero end rates) or "quintic" (C2 quintic, zero end rates and
    accelerations)."""
    duration: float | None = None
    """Simulated time [s]; None: the last waypoint's time."""
    initial_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The plate's pose at t = 0 off the plan's start (dx [m], dy [m], dtheta [rad])."""


@dataclass
class PointToPoint:
    """Straight moves from pose to pose, each rest to rest with a jerk-limited (S-curve) profile,
    a dwell at every pose (the first included)."""

    poses: list[list[float]] = field(default_factory=lambda: [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    """(x [m], y [m], theta [rad]) offsets from home; the plan starts at the first."""
    max_speed: float = 0.1
    """[m/s] along each move's straight line in (x, y)."""
    max_acceleration: float = 1.0
    """[m/s^2]."""
    max_jerk: float = 50.0
    """[m/s^3]."""
    max_angular_speed: float = 1.0
    """[rad/s] of theta; its acceleration and jerk limits scale with the ratios of the linear ones."""
    dwell: float = 0.1
    """[s] held at each pose."""
    duration: float | None = None
    """Simulated time [s]; None: the plan's end (its last dwell included)."""
    initial_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The plate's pose at t = 0 off the plan's start."""


@dataclass
class Line:
    """A straight line at a feed rate, with a jerk-limited start and stop."""

    start: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """(x [m], y [m], theta [rad]) offset from home."""
    end: list[float] = field(default_factory=lambda: [0.05, 0.0, 0.0])
    """(x [m], y [m], theta [rad]); theta moves with the path's fraction."""
    feed: float = 0.1
    """[m/s] the speed along the line once accelerated."""
    max_acceleration: float = 1.0
    """[m/s^2] along the line."""
    max_jerk: float = 50.0
    """[m/s^3]."""
    dwell: float = 0.1
    """[s] held before the start and after the stop."""
    duration: float | None = None
    """Simulated time [s]; None: the plan's end."""
    initial_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The plate's pose at t = 0 off the plan's start."""


@dataclass
class Circle:
    """A circle (or arc) at a feed rate, with a jerk-limited start and stop, theta held."""

    center: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """(x, y) [m] offset from home."""
    radius: float = 0.05
    """[m]."""
    start_angle: float = -0.5 * math.pi
    """[rad] of the start point seen from the centre, counter-clockwise from +x."""
    turns: float = 1.0
    """Turns (1: a full circle)."""
    clockwise: bool = False
    """Run clockwise (default: counter-clockwise)."""
    theta: float = 0.0
    """[rad] the plate's orientation, held."""
    feed: float = 0.1
    """[m/s] the tangential speed once accelerated."""
    max_acceleration: float = 1.0
    """[m/s^2] tangential (the centripetal feed^2 / radius comes on top)."""
    max_jerk: float = 50.0
    """[m/s^3] tangential."""
    dwell: float = 0.1
    """[s] held before the start and after the stop."""
    duration: float | None = None
    """Simulated time [s]; None: the plan's end."""
    initial_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The plate's pose at t = 0 off the plan's start."""


@dataclass
class Rectangle:
    """A rectangle, counter-clockwise from its lower-left corner, each side a jerk-limited move
    at the feed rate that stops at the corner (the programmed corner is sharp)."""

    center: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """(x, y) [m] offset from home."""
    width: float = 0.05
    """[m] along x."""
    height: float = 0.05
    """[m] along y."""
    theta: float = 0.0
    """[rad] held."""
    feed: float = 0.1
    """[m/s]."""
    max_acceleration: float = 1.0
    """[m/s^2]."""
    max_jerk: float = 50.0
    """[m/s^3]."""
    corner_dwell: float = 0.0
    """[s] held at each corner."""
    dwell: float = 0.1
    """[s] held before the start and after the last side."""
    duration: float | None = None
    """Simulated time [s]; None: the plan's end."""
    initial_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The plate's pose at t = 0 off the plan's start."""


@dataclass
class Raster:
    """A serpentine raster scan: lines along x at the feed rate, stepped along y between them."""

    start: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """(x, y) [m] offset from home of the first line's start."""
    length: float = 0.02
    """[m] of each scan line (the first runs toward +x, the next back)."""
    step: float = 0.002
    """[m] along y between lines (negative: toward -y)."""
    lines: int = 3
    """Scan lines."""
    theta: float = 0.0
    """[rad] held."""
    feed: float = 0.05
    """[m/s] on the scan lines (the step moves use the same limits)."""
    max_acceleration: float = 1.0
    """[m/s^2]."""
    max_jerk: float = 50.0
    """[m/s^3]."""
    line_dwell: float = 0.0
    """[s] held at each line's end."""
    dwell: float = 0.1
    """[s] held before the first line and after the last."""
    duration: float | None = None
    """Simulated time [s]; None: the plan's end."""
    initial_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The plate's pose at t = 0 off the plan's start."""


@dataclass
class Contour:
    """A contour from a CSV file: columns ``t,x,y,theta`` (a timed contour, interpolated like
    :class:`Waypoints`) or ``x,y,theta`` (a path, run at ``feed`` with a jerk-limited start and
    stop). A header row naming the columns is required; units as everywhere (s, m, rad)."""

    file: str = ""
    """The CSV file (relative to the scenario file's folder, or the working folder)."""
    feed: float | None = None
    """[m/s] along a path file's (x, y); None for a timed file."""
    max_acceleration: float = 1.0
    """[m/s^2] along the path (a path file)."""
    max_jerk: float = 50.0
    """[m/s^3] (a path file)."""
    max_speed: float = 1.0
    """[m/s] the fastest a timed file's samples may imply; faster is a jump in the file."""
    max_point_spacing: float = 0.01
    """[m] the largest distance between two points of a path file; farther is a jump."""
    dwell: float = 0.1
    """[s] held before the start and after the end (a path file)."""
    duration: float | None = None
    """Simulated time [s]; None: the plan's end."""
    initial_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The plate's pose at t = 0 off the plan's start."""


MOTION_KINDS = (Waypoints, PointToPoint, Line, Circle, Rectangle, Raster, Contour)
"""The planned-motion kinds besides the paper's (the scenario's ``motion`` union after
MotionConfig, in this order; YAML tags ``!Waypoints`` ...)."""


# ----------------------------------------------------------------------------- the profile


@dataclass(frozen=True)
class JerkLimitedProfile:
    """A rest-to-rest move of ``distance`` with its speed, acceleration and jerk bounded: the
    seven-phase double-S profile (constant jerk +j, 0, -j, 0, -j, 0, +j), with the cruise or the
    constant-acceleration phases dropped when the distance is too short to reach the limits
    (Biagiotti & Melchiorri, Trajectory Planning for Automatic Machines and Robots, 2008,
    section 3.4, with zero end speeds and accelerations)."""

    distance: float
    max_speed: float
    max_acceleration: float
    max_jerk: float

    def __post_init__(self):
        for name in ("distance", "max_speed", "max_acceleration", "max_jerk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise MotionError(f"{name} must be a positive finite number, got {v!r}")

    @functools.cached_property
    def phases(self) -> tuple[tuple[float, float], ...]:
        """((duration [s], jerk)) of the seven phases, zero-length ones dropped."""
        L, v, a, j = self.distance, self.max_speed, self.max_acceleration, self.max_jerk
        if v * j >= a * a:
            tj, ta = a / j, a / j + v / a
        else:
            tj = math.sqrt(v / j)
            ta = 2.0 * tj
        tv = L / v - ta
        if tv < 0.0:  # the top speed is not reached: no cruise
            tv = 0.0
            if L >= 2.0 * a**3 / j**2:  # the acceleration limit is reached
                tj = a / j
                ta = 0.5 * (tj + math.sqrt(tj * tj + 4.0 * L / a))
            else:
                tj = (0.5 * L / j) ** (1.0 / 3.0)
                ta = 2.0 * tj
        flat = max(ta - 2.0 * tj, 0.0)
        out = [(tj, j), (flat, 0.0), (tj, -j), (tv, 0.0), (tj, -j), (flat, 0.0), (tj, j)]
        return tuple((d, jk) for d, jk in out if d > 1e-12)

    @functools.cached_property
    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        """(times, states): the phase boundaries and (s, s_dot, s_ddot) there, integrated exactly
        (a cubic in each phase); the last state is set to (distance, 0, 0)."""
        times, states = [0.0], [(0.0, 0.0, 0.0)]
        for d, jk in self.phases:
            s, v, a = states[-1]
            states.append((s + v * d + a * d * d / 2.0 + jk * d**3 / 6.0, v + a * d + jk * d * d / 2.0, a + jk * d))
            times.append(times[-1] + d)
        states[-1] = (self.distance, 0.0, 0.0)
        return np.asarray(times), np.asarray(states)

    @property
    def duration(self) -> float:
        return float(self.knots[0][-1])

    def evaluate(self, tau: float) -> tuple[float, float, float, float]:
        """(s, s_dot, s_ddot, s_dddot) at tau (clamped to the move)."""
        times, states = self.knots
        if tau <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        if tau >= times[-1]:
            return self.distance, 0.0, 0.0, 0.0
        k = int(np.searchsorted(times, tau, side="right")) - 1
        d = tau - times[k]
        s, v, a = states[k]
        jk = self.phases[k][1]
        return (s + v * d + a * d * d / 2.0 + jk * d**3 / 6.0, v + a * d + jk * d * d / 2.0, a + jk * d, jk)


# ----------------------------------------------------------------------------- pieces


@dataclass(frozen=True)
class _Piece:
    """A stretch of the plan: its duration, its exact (p, v, a) at local time tau, the local knots
    where it must be sampled, and whether it curves (then knots are added, MAX_KNOT_*)."""

    duration: float
    exact: Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]
    knots: tuple[float, ...]
    curved: bool = False
    turn_rate: float = 0.0  # [rad/m] of a curved piece (1 / radius)
    length: float = 0.0


def _hold(pose, duration: float) -> _Piece:
    p = np.asarray(pose, dtype=float)
    z = np.zeros(3)
    return _Piece(float(duration), lambda tau: (p, z, z), (0.0, float(duration)))


def _straight(a, b, v, acc, jerk, angular_speed=None, what="move") -> _Piece:
    """A rest-to-rest straight move from pose a to pose b in (x, y, theta): the profile on the
    fraction sigma in [0, 1] with each limit the tighter of the linear one over the (x, y)
    length and (for theta) the angular one over |dtheta| (acceleration and jerk scaled alike)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    delta = b - a
    d_xy, d_th = float(np.hypot(delta[0], delta[1])), abs(float(delta[2]))
    if d_xy == 0.0 and d_th == 0.0:
        raise MotionError(f"the {what} from {a.tolist()} to {b.tolist()} has zero length")
    scale = math.inf if d_xy == 0.0 else 1.0 / d_xy
    if d_th > 0.0:
        w = v if angular_speed is None else angular_speed
        scale = min(scale, w / v / d_th)
    prof = JerkLimitedProfile(1.0, v * scale, acc * scale, jerk * scale)

    def exact(tau):
        s, sd, sdd, _ = prof.evaluate(tau)
        return a + s * delta, sd * delta, sdd * delta

    return _Piece(prof.duration, exact, tuple(float(t) for t in prof.knots[0]))


def _arc(center, radius, start_angle, sweep, theta, v, acc, jerk) -> _Piece:
    """A rest-to-rest arc of ``sweep`` [rad] (signed: positive counter-clockwise), tangential
    profile over its length."""
    c = np.asarray(center, dtype=float)
    length = abs(sweep) * radius
    prof = JerkLimitedProfile(length, v, acc, jerk)
    sign = 1.0 if sweep > 0 else -1.0

    def exact(tau):
        s, sd, sdd, _ = prof.evaluate(tau)
        phi = start_angle + sign * s / radius
        w, wd = sign * sd / radius, sign * sdd / radius
        cs, sn = math.cos(phi), math.sin(phi)
        p = np.array([c[0] + radius * cs, c[1] + radius * sn, theta])
        vel = np.array([-radius * w * sn, radius * w * cs, 0.0])
        a = np.array([-radius * wd * sn - radius * w * w * cs, radius * wd * cs - radius * w * w * sn, 0.0])
        return p, vel, a

    return _Piece(prof.duration, exact, tuple(float(t) for t in prof.knots[0]), curved=True,
                  turn_rate=1.0 / radius, length=length)


def _knot_times(piece: _Piece) -> np.ndarray:
    """A piece's local knot times: its own, each interval cut so a curved piece turns at most
    MAX_KNOT_ANGLE and lasts at most MAX_KNOT_SPACING between knots, then halved where the
    quintic through a segment's ends misses the exact pose at its middle (where the Hermite
    error kernel (t - t0)^3 (t - t1)^3 peaks) by more than KNOT_TOLERANCE."""
    base = np.asarray(piece.knots, dtype=float)
    if not piece.curved:
        return base
    grid = [base[:1]]
    for t0, t1 in zip(base[:-1], base[1:], strict=True):
        # Turned angle over the interval, bounded through the peak speed there.
        speeds = [float(np.linalg.norm(piece.exact(t)[1][:2])) for t in np.linspace(t0, t1, 9)]
        turn = max(speeds) * (t1 - t0) * piece.turn_rate
        n = max(1, int(math.ceil(turn / MAX_KNOT_ANGLE)), int(math.ceil((t1 - t0) / MAX_KNOT_SPACING)))
        grid.append(np.linspace(t0, t1, n + 1)[1:])
    grid = list(np.concatenate(grid))
    out = [grid[0]]
    stack = list(zip(grid[:-1], grid[1:], strict=True))[::-1]
    while stack:
        t0, t1 = stack.pop()
        (p0, v0, a0), (p1, v1, a1) = piece.exact(t0), piece.exact(t1)
        c = _hermite_coefficients(t1 - t0, p0, v0, a0, p1, v1, a1)
        mid = 0.5 * (t1 - t0)
        miss = float(np.max(np.abs(c @ (mid ** np.arange(6)) - piece.exact(t0 + mid)[0])))
        if miss > KNOT_TOLERANCE and t1 - t0 > MIN_KNOT_SPACING:
            stack.extend([(t0 + mid, t1), (t0, t0 + mid)])
        else:
            out.append(t1)
    return np.asarray(out)


# ----------------------------------------------------------------------------- the plan


def _hermite_coefficients(h, p0, v0, a0, p1, v1, a1) -> np.ndarray:
    """(rows, 6) coefficients (ascending powers of local time) of the quintic matching position,
    velocity and acceleration at both ends of a segment of length h."""
    dp = p1 - p0
    c3 = (20.0 * dp - (8.0 * v1 + 12.0 * v0) * h - (3.0 * a0 - a1) * h * h) / (2.0 * h**3)
    c4 = (-30.0 * dp + (14.0 * v1 + 16.0 * v0) * h + (3.0 * a0 - 2.0 * a1) * h * h) / (2.0 * h**4)
    c5 = (12.0 * dp - 6.0 * (v1 + v0) * h - (a0 - a1) * h * h) / (2.0 * h**5)
    return np.stack([p0, v0, a0 / 2.0, c3, c4, c5], axis=1)


def hermite_evaluate(times, p, v, a, t: float):
    """(p, v, a) at t of the quintic Hermite segments through the knots, in numpy (the reference
    Drake's PiecewisePolynomial of the same knots is tested against); clamped to the knots."""
    t = min(max(float(t), float(times[0])), float(times[-1]))
    k = min(max(int(np.searchsorted(times, t, side="right")) - 1, 0), len(times) - 2)
    c = _hermite_coefficients(times[k + 1] - times[k], p[k], v[k], a[k], p[k + 1], v[k + 1], a[k + 1])
    d = t - times[k]
    powers = d ** np.arange(6)
    pos = c @ powers
    vel = c[:, 1:] @ (np.arange(1, 6) * d ** np.arange(5))
    acc = c[:, 2:] @ (np.arange(2, 6) * np.arange(1, 5) * d ** np.arange(4))
    return pos, vel, acc


def _piecewise_quintic(times, p, v, a):
    """Drake's PiecewisePolynomial (3 x 1) of quintic Hermite segments through the knots."""
    from pydrake.polynomial import Polynomial
    from pydrake.trajectories import PiecewisePolynomial

    polys = []
    for k in range(len(times) - 1):
        c = _hermite_coefficients(times[k + 1] - times[k], p[k], v[k], a[k], p[k + 1], v[k + 1], a[k + 1])
        polys.append(np.array([[Polynomial(row)] for row in c], dtype=object))
    return PiecewisePolynomial(polys, [float(t) for t in times])


@dataclass(frozen=True)
class PlannedPath:
    """A planned motion as knots of a quintic Hermite ``PiecewisePolynomial`` (see the module).

    Attributes:
        times, positions, velocities, accelerations: the knots (positions relative to the
            origin, the mechanism's home pose).
        description: what a message names the plan by.
        exact: the plan's exact (p, v, a) at t (the reference the polynomial is tested against).
    """

    key: tuple
    description: str
    times: np.ndarray = field(compare=False, repr=False)
    positions: np.ndarray = field(compare=False, repr=False)
    velocities: np.ndarray = field(compare=False, repr=False)
    accelerations: np.ndarray = field(compare=False, repr=False)
    exact: Callable = field(compare=False, repr=False)
    run_duration: float | None = None

    @property
    def duration(self) -> float:
        """The plan's length [s] (its last dwell included): the window the up-front checks sample."""
        return float(self.times[-1])

    @property
    def start(self) -> np.ndarray:
        """The plan's first pose (relative to the origin)."""
        return self.positions[0].copy()

    def describe(self) -> str:
        return self.description

    def polynomial(self, origin=(0.0, 0.0, 0.0), shift: float = 0.0):
        """The pose as Drake's PiecewisePolynomial about ``origin``, at t + shift."""
        return _polynomial(self, tuple(float(x) for x in origin), float(shift))

    def evaluate(self, t: float, origin=(0.0, 0.0, 0.0), shift: float = 0.0) -> np.ndarray:
        """(u_d, u_d_dot, u_d_ddot) (9) at t + shift, the value of the diagram's source (computed
        by that source: one way of evaluating the plan, bit for bit). Before 0 and past the
        plan's end: the first or last pose, at rest."""
        context, port = _evaluator(self, tuple(float(x) for x in origin), float(shift))
        context.SetTime(float(t))
        return port.Eval(context).copy()

    def add_source(self, builder, origin, shifts: dict[str, float]) -> dict:
        """One ``TrajectorySource`` per output (name -> time shift) in ``builder``; returns
        name -> output port."""
        from pydrake.systems.primitives import TrajectorySource

        out = {}
        for name, shift in shifts.items():
            if not (math.isfinite(shift) and shift >= 0):
                raise ValueError(f"the time shift of {name} must be a non-negative finite time [s], got {shift!r}")
            source = builder.AddSystem(TrajectorySource(self.polynomial(origin, shift), 2, True))
            source.set_name(f"planned_motion_{name}")
            out[name] = source.get_output_port(0)
        return out


@functools.lru_cache(maxsize=64)
def _polynomial(plan: PlannedPath, origin: tuple, shift: float):
    p = plan.positions + np.asarray(origin)
    return _piecewise_quintic(plan.times - shift, p, plan.velocities, plan.accelerations)


@functools.lru_cache(maxsize=64)
def _evaluator(plan: PlannedPath, origin: tuple, shift: float):
    from pydrake.systems.framework import DiagramBuilder

    builder = DiagramBuilder()
    ports = plan.add_source(builder, origin, {"desired": shift})
    builder.ExportOutput(ports["desired"], "desired")
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    _KEEP[(plan, origin, shift)] = diagram
    return context, diagram.get_output_port(0)


_KEEP: dict = {}


def _plan_from_pieces(pieces: list[_Piece], key: tuple, description: str, run_duration) -> PlannedPath:
    total = sum(piece.duration for piece in pieces)
    if total > MAX_PLAN_DURATION:
        raise MotionError(f"{description} lasts {total:.4g} s, longer than the limit of {MAX_PLAN_DURATION:g} s "
                          "(raise the feed or the limits, or split it into runs)")
    times, p, v, a, owners = [], [], [], [], []
    t0 = 0.0
    for piece in pieces:
        local = _knot_times(piece)
        for k, tau in enumerate(local):
            if times and k == 0:
                continue  # the previous piece's last knot (both at rest, the same pose)
            pk, vk, ak = piece.exact(float(tau))
            times.append(t0 + float(tau))
            p.append(pk)
            v.append(vk)
            a.append(ak)
        owners.append((t0, piece))
        t0 += piece.duration
    times = np.asarray(times)
    keep = np.concatenate([[True], np.diff(times) > 1e-12])
    starts = np.array([o[0] for o in owners])

    def exact(t):
        k = max(0, int(np.searchsorted(starts, t, side="right")) - 1)
        s, piece = owners[k]
        return piece.exact(min(max(t - s, 0.0), piece.duration))

    return PlannedPath(key, description, times[keep], np.asarray(p)[keep], np.asarray(v)[keep],
                       np.asarray(a)[keep], exact, run_duration)


# ----------------------------------------------------------------------------- checks


def _finite(name: str, v, *, positive=False, nonnegative=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MotionError(f"motion.{name} must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise MotionError(f"motion.{name} must be positive, got {v!r}")
    if nonnegative and not v >= 0:
        raise MotionError(f"motion.{name} must be zero or positive, got {v!r}")
    return float(v)


def _vector(name: str, v, n: int) -> np.ndarray:
    ok = isinstance(v, (list, tuple)) and len(v) == n and all(
        not isinstance(x, bool) and isinstance(x, (int, float)) for x in v)
    if not ok or not np.all(np.isfinite(np.asarray(v, dtype=float))):
        what = "(x, y)" if n == 2 else "(x, y, theta)"
        raise MotionError(f"motion.{name} must be {n} finite numbers {what}, got {v!r}")
    return np.asarray(v, dtype=float)


def _limits(cfg, speed_name: str) -> tuple[float, float, float]:
    return (_finite(speed_name, getattr(cfg, speed_name), positive=True),
            _finite("max_acceleration", cfg.max_acceleration, positive=True),
            _finite("max_jerk", cfg.max_jerk, positive=True))


def _duration(cfg):
    if cfg.duration is None:
        return None
    return _finite("duration", cfg.duration, positive=True)


# ----------------------------------------------------------------------------- builders


def _timed(times, poses, interpolation: str, where: str):
    """Knots (t, p, v, a) of a C2 spline through timed poses: a cubic spline with zero end rates
    (Drake's CubicWithContinuousSecondDerivatives), or a quintic with the cubic's rates and
    accelerations at the inner knots and zero rates and accelerations at both ends."""
    from pydrake.trajectories import PiecewisePolynomial

    t = np.asarray(times, dtype=float)
    p = np.asarray(poses, dtype=float)
    if interpolation not in ("cubic", "quintic"):
        raise MotionError(f"{where}: interpolation must be 'cubic' or 'quintic', got {interpolation!r}")
    if len(t) < 2:
        raise MotionError(f"{where}: needs at least 2 poses, got {len(t)}")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise MotionError(f"{where}: times must increase strictly: times[{k}] = {t[k]:g} s is not after "
                          f"times[{k - 1}] = {t[k - 1]:g} s")
    if t[0] != 0.0:
        raise MotionError(f"{where}: the first time must be 0, got {t[0]:g} s")
    if len(t) == 2:  # Drake's C2 spline needs 3 samples; through 2 with zero end rates it is this cubic
        spline = PiecewisePolynomial.CubicHermite(t, p.T, np.zeros_like(p.T))
    else:
        zero = np.zeros((p.shape[1], 1))
        spline = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(t, p.T, zero, zero)
    v = np.array([spline.EvalDerivative(float(tk), 1)[:, 0] for tk in t])
    a = np.array([spline.EvalDerivative(float(tk), 2)[:, 0] for tk in t])
    v[0] = v[-1] = 0.0
    if interpolation == "quintic":
        a[0] = a[-1] = 0.0
    else:  # the cubic itself: its one-sided end accelerations
        a[0] = spline.EvalDerivative(float(t[0]), 2)[:, 0]
        a[-1] = spline.EvalDerivative(float(t[-1]), 2)[:, 0]

    if interpolation == "cubic":
        def exact(tt):
            tc = min(max(tt, t[0]), t[-1])
            return spline.value(tc)[:, 0], spline.EvalDerivative(tc, 1)[:, 0], spline.EvalDerivative(tc, 2)[:, 0]
    else:
        def exact(tt):
            return hermite_evaluate(t, p, v, a, tt)

    return t, p, v, a, exact


def _waypoints(cfg: Waypoints) -> PlannedPath:
    t = [_finite(f"times[{k}]", x) for k, x in enumerate(cfg.times)]
    poses = [_vector(f"poses[{k}]", x, 3) for k, x in enumerate(cfg.poses)]
    if len(t) != len(poses):
        raise MotionError(f"motion.times has {len(t)} entries but motion.poses {len(poses)}")
    t, p, v, a, exact = _timed(t, poses, cfg.interpolation, "motion")
    key = ("waypoints", tuple(t), tuple(map(tuple, p)), cfg.interpolation, _duration(cfg))
    desc = f"{len(t)} waypoints over {t[-1]:g} s ({cfg.interpolation})"
    return PlannedPath(key, desc, t, p, v, a, exact, _duration(cfg))


def _point_to_point(cfg: PointToPoint) -> PlannedPath:
    v, acc, jerk = _limits(cfg, "max_speed")
    w = _finite("max_angular_speed", cfg.max_angular_speed, positive=True)
    dwell = _finite("dwell", cfg.dwell, nonnegative=True)
    poses = [_vector(f"poses[{k}]", x, 3) for k, x in enumerate(cfg.poses)]
    if len(poses) < 2:
        raise MotionError(f"motion.poses needs at least 2 poses (a start and a target), got {len(poses)}")
    pieces = [_hold(poses[0], dwell)] if dwell > 0 else []
    for k in range(1, len(poses)):
        pieces.append(_straight(poses[k - 1], poses[k], v, acc, jerk, w, what=f"move to poses[{k}]"))
        if dwell > 0:
            pieces.append(_hold(poses[k], dwell))
    key = ("p2p", tuple(map(tuple, poses)), v, acc, jerk, w, dwell, _duration(cfg))
    desc = f"{len(poses) - 1} point-to-point moves (v {v:g} m/s, a {acc:g} m/s^2, j {jerk:g} m/s^3)"
    return _plan_from_pieces(pieces, key, desc, _duration(cfg))


def _line(cfg: Line) -> PlannedPath:
    v, acc, jerk = _limits(cfg, "feed")
    dwell = _finite("dwell", cfg.dwell, nonnegative=True)
    a, b = _vector("start", cfg.start, 3), _vector("end", cfg.end, 3)
    pieces = [_hold(a, dwell)] if dwell > 0 else []
    pieces.append(_straight(a, b, v, acc, jerk, what="line"))
    if dwell > 0:
        pieces.append(_hold(b, dwell))
    key = ("line", tuple(a), tuple(b), v, acc, jerk, dwell, _duration(cfg))
    length = float(np.hypot(*(b - a)[:2]))
    return _plan_from_pieces(pieces, key, f"a {1e3 * length:g} mm line at {1e3 * v:g} mm/s", _duration(cfg))


def _circle(cfg: Circle) -> PlannedPath:
    v, acc, jerk = _limits(cfg, "feed")
    dwell = _finite("dwell", cfg.dwell, nonnegative=True)
    c = _vector("center", cfg.center, 2)
    r = _finite("radius", cfg.radius, positive=True)
    turns = _finite("turns", cfg.turns, positive=True)
    a0 = _finite("start_angle", cfg.start_angle)
    th = _finite("theta", cfg.theta)
    sweep = (-1.0 if cfg.clockwise else 1.0) * 2.0 * math.pi * turns
    arc = _arc(c, r, a0, sweep, th, v, acc, jerk)
    start = arc.exact(0.0)[0]
    pieces = [_hold(start, dwell)] if dwell > 0 else []
    pieces.append(arc)
    if dwell > 0:
        pieces.append(_hold(arc.exact(arc.duration)[0], dwell))
    key = ("circle", tuple(c), r, a0, turns, bool(cfg.clockwise), th, v, acc, jerk, dwell, _duration(cfg))
    desc = f"a {2e3 * r:g} mm circle at {1e3 * v:g} mm/s"
    return _plan_from_pieces(pieces, key, desc, _duration(cfg))


def _corners_and_sides(cfg, v, acc, jerk):
    c = _vector("center", cfg.center, 2)
    w = _finite("width", cfg.width, positive=True)
    h = _finite("height", cfg.height, positive=True)
    th = _finite("theta", cfg.theta)
    corners = [np.array([c[0] + sx * w / 2, c[1] + sy * h / 2, th]) for sx, sy in
               ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))]
    return corners


def rectangle_corners(cfg: Rectangle) -> np.ndarray:
    """The rectangle's corners in the order it visits them (5: back to the first), (x, y, theta)."""
    return np.asarray(_corners_and_sides(cfg, *_limits(cfg, "feed")))


def _rectangle(cfg: Rectangle) -> PlannedPath:
    v, acc, jerk = _limits(cfg, "feed")
    dwell = _finite("dwell", cfg.dwell, nonnegative=True)
    corner_dwell = _finite("corner_dwell", cfg.corner_dwell, nonnegative=True)
    corners = _corners_and_sides(cfg, v, acc, jerk)
    pieces = [_hold(corners[0], dwell)] if dwell > 0 else []
    for k in range(1, 5):
        pieces.append(_straight(corners[k - 1], corners[k], v, acc, jerk, what=f"side {k}"))
        if k < 4 and corner_dwell > 0:
            pieces.append(_hold(corners[k], corner_dwell))
    if dwell > 0:
        pieces.append(_hold(corners[0], dwell))
    key = ("rectangle", tuple(corners[0]), tuple(corners[2]), v, acc, jerk, dwell, corner_dwell, _duration(cfg))
    desc = f"a {1e3 * cfg.width:g} x {1e3 * cfg.height:g} mm rectangle at {1e3 * v:g} mm/s"
    return _plan_from_pieces(pieces, key, desc, _duration(cfg))


def _raster(cfg: Raster) -> PlannedPath:
    v, acc, jerk = _limits(cfg, "feed")
    dwell = _finite("dwell", cfg.dwell, nonnegative=True)
    line_dwell = _finite("line_dwell", cfg.line_dwell, nonnegative=True)
    s = _vector("start", cfg.start, 2)
    length = _finite("length", cfg.length, positive=True)
    step = _finite("step", cfg.step)
    th = _finite("theta", cfg.theta)
    if isinstance(cfg.lines, bool) or not isinstance(cfg.lines, int) or cfg.lines < 1:
        raise MotionError(f"motion.lines must be a whole number of scan lines >= 1, got {cfg.lines!r}")
    if cfg.lines > 1 and step == 0.0:
        raise MotionError("motion.step must not be 0 with more than one scan line (the lines would coincide)")
    pose = np.array([s[0], s[1], th])
    pieces = [_hold(pose, dwell)] if dwell > 0 else []
    for k in range(cfg.lines):
        end = pose + np.array([length if k % 2 == 0 else -length, 0.0, 0.0])
        pieces.append(_straight(pose, end, v, acc, jerk, what=f"scan line {k + 1}"))
        pose = end
        if line_dwell > 0:
            pieces.append(_hold(pose, line_dwell))
        if k + 1 < cfg.lines:
            nxt = pose + np.array([0.0, step, 0.0])
            pieces.append(_straight(pose, nxt, v, acc, jerk, what=f"step {k + 1}"))
            pose = nxt
    if dwell > 0:
        pieces.append(_hold(pose, dwell))
    key = ("raster", tuple(s), length, step, cfg.lines, th, v, acc, jerk, dwell, line_dwell, _duration(cfg))
    desc = f"a raster of {cfg.lines} {1e3 * length:g} mm lines at {1e3 * v:g} mm/s"
    return _plan_from_pieces(pieces, key, desc, _duration(cfg))


def read_contour(path: str | Path) -> tuple[list[str], np.ndarray]:
    """(columns, rows) of a contour CSV file: a header ``t,x,y,theta`` or ``x,y,theta`` and rows of
    finite numbers.

    Raises:
        MotionError: the file is missing, has another header, a short row, a word or a NaN."""
    path = Path(path)
    if not path.is_file():
        raise MotionError(f"motion.file: contour file not found: {path}")
    lines = [ln.strip() for ln in path.read_text().splitlines()]
    lines = [(k + 1, ln) for k, ln in enumerate(lines) if ln and not ln.startswith("#")]
    if not lines:
        raise MotionError(f"{path}: the contour file is empty")
    header = [c.strip() for c in lines[0][1].split(",")]
    if header not in (["t", "x", "y", "theta"], ["x", "y", "theta"]):
        raise MotionError(f"{path}: the first row must be the header 't,x,y,theta' or 'x,y,theta', got {lines[0][1]!r}")
    rows = []
    for number, ln in lines[1:]:
        cells = [c.strip() for c in ln.split(",")]
        if len(cells) != len(header):
            raise MotionError(f"{path}:{number}: {len(cells)} values, the header names {len(header)}")
        try:
            values = [float(c) for c in cells]
        except ValueError:
            raise MotionError(f"{path}:{number}: not a number in {ln!r}") from None
        if not all(math.isfinite(x) for x in values):
            raise MotionError(f"{path}:{number}: a value is not finite (NaN or inf) in {ln!r}")
        rows.append(values)
    if len(rows) < 2:
        raise MotionError(f"{path}: a contour needs at least 2 rows, got {len(rows)}")
    return header, np.asarray(rows)


def _contour(cfg: Contour) -> PlannedPath:
    if not isinstance(cfg.file, str) or not cfg.file:
        raise MotionError("motion.file must name a CSV file (t,x,y,theta or x,y,theta)")
    header, rows = read_contour(cfg.file)
    stamp = os.stat(cfg.file).st_mtime_ns
    where = f"{cfg.file}"
    if header[0] == "t":
        if cfg.feed is not None:
            raise MotionError(f"{where}: a timed file (t,x,y,theta) takes no motion.feed (its times set the speed)")
        vmax = _finite("max_speed", cfg.max_speed, positive=True)
        t, p = rows[:, 0], rows[:, 1:]
        dt = np.diff(t)
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            k = int(bad[0]) + 1
            raise MotionError(f"{where}: times must increase strictly: data row {k + 1} is at {t[k]:g} s after "
                              f"{t[k - 1]:g} s")
        speed = np.hypot(*np.diff(p[:, :2], axis=0).T) / dt
        k = int(np.argmax(speed))
        if speed[k] > vmax:
            raise MotionError(f"{where}: a jump between data rows {k + 1} and {k + 2}: "
                              f"{1e3 * np.hypot(*(p[k + 1, :2] - p[k, :2])):.4g} mm in {1e3 * dt[k]:.4g} ms "
                              f"({speed[k]:.4g} m/s, above motion.max_speed {vmax:g} m/s)")
        t, p, v, a, exact = _timed(t - t[0], p, "quintic", where)
        key = ("contour", str(cfg.file), stamp, _duration(cfg))
        return PlannedPath(key, f"the contour {Path(cfg.file).name} ({len(t)} poses, {t[-1]:g} s)", t, p, v, a,
                           exact, _duration(cfg))
    if cfg.feed is None:
        raise MotionError(f"{where}: a path file (x,y,theta) needs motion.feed [m/s]")
    v, acc, jerk = _limits(cfg, "feed")
    dwell = _finite("dwell", cfg.dwell, nonnegative=True)
    gap = _finite("max_point_spacing", cfg.max_point_spacing, positive=True)
    seg = np.hypot(*np.diff(rows[:, :2], axis=0).T)
    k = int(np.argmax(seg))
    if seg[k] > gap:
        raise MotionError(f"{where}: a jump between data rows {k + 1} and {k + 2}: {1e3 * seg[k]:.4g} mm, above "
                          f"motion.max_point_spacing {1e3 * gap:g} mm")
    if np.any(seg == 0.0):
        k = int(np.flatnonzero(seg == 0.0)[0])
        raise MotionError(f"{where}: data rows {k + 1} and {k + 2} are the same point (a path file's points must "
                          "advance; give a timed file to dwell)")
    piece = _path_piece(rows, v, acc, jerk)
    pieces = [_hold(rows[0], dwell)] if dwell > 0 else []
    pieces.append(piece)
    if dwell > 0:
        pieces.append(_hold(piece.exact(piece.duration)[0], dwell))
    key = ("contour", str(cfg.file), stamp, v, acc, jerk, dwell, _duration(cfg))
    desc = f"the path {Path(cfg.file).name} ({len(rows)} points) at {1e3 * v:g} mm/s"
    return _plan_from_pieces(pieces, key, desc, _duration(cfg))


def _path_piece(rows: np.ndarray, v, acc, jerk) -> _Piece:
    """A path through points at a feed rate: a C2 cubic spline P(s) in the chord length s
    (Drake's CubicWithContinuousSecondDerivatives, not-a-knot ends: zero end slopes would stop
    the geometry, and a C1 spline would step the acceleration at every point), and s(t) the
    jerk-limited profile over the whole length: p = P(s), v = P' s_dot, a = P'' s_dot^2 + P' s_ddot."""
    from pydrake.trajectories import PiecewisePolynomial

    chord = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(rows[:, :2], axis=0).T))])
    if len(rows) >= 3:
        path = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(chord, rows.T, False)  # not-a-knot ends
    else:
        path = PiecewisePolynomial.FirstOrderHold(chord, rows.T)
    prof = JerkLimitedProfile(float(chord[-1]), v, acc, jerk)

    def exact(tau):
        s, sd, sdd, _ = prof.evaluate(tau)
        s = min(max(s, 0.0), float(chord[-1]))
        d1, d2 = path.EvalDerivative(s, 1)[:, 0], path.EvalDerivative(s, 2)[:, 0]
        return path.value(s)[:, 0], d1 * sd, d2 * sd * sd + d1 * sdd

    # Knots: the profile's phases and every point's passing time (the spline's own breaks).
    passing = [_time_at(prof, float(c)) for c in chord]
    knots = tuple(sorted(set([float(t) for t in prof.knots[0]] + passing)))
    # Curvature bound for the knot spacing: the turn of the polyline's segments per metre.
    heading = np.unwrap(np.arctan2(*np.diff(rows[:, :2], axis=0).T[::-1]))
    turn = np.abs(np.diff(heading)) / np.maximum(np.diff(chord)[1:], 1e-12) if len(heading) > 1 else np.zeros(1)
    return _Piece(prof.duration, exact, knots, curved=True, turn_rate=float(max(np.max(turn), 1.0)),
                  length=float(chord[-1]))


def _time_at(prof: JerkLimitedProfile, s: float) -> float:
    """The time the profile reaches s (bisection on the monotone s(t))."""
    lo, hi = 0.0, prof.duration
    if s <= 0.0:
        return lo
    if s >= prof.distance:
        return hi
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if prof.evaluate(mid)[0] < s:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# ----------------------------------------------------------------------------- the factory


_BUILDERS = {Waypoints: _waypoints, PointToPoint: _point_to_point, Line: _line, Circle: _circle,
             Rectangle: _rectangle, Raster: _raster, Contour: _contour}


def _config_key(cfg) -> tuple:
    import dataclasses

    def frozen(v):
        if isinstance(v, list):
            return tuple(frozen(x) for x in v)
        return v

    key = (type(cfg).__name__, *(frozen(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)))
    if isinstance(cfg, Contour) and isinstance(cfg.file, str) and cfg.file and Path(cfg.file).is_file():
        key += (os.stat(cfg.file).st_mtime_ns,)
    return key


def make_motion(config):
    """The plan of a motion config: :class:`~mami_drake.trajectories.TrajectoryParameters` for the
    paper's :class:`~mami_drake.scenario.MotionConfig` (exactly as before), a :class:`PlannedPath`
    for every other kind (cached per config's values).

    Raises:
        MotionError: one line naming the field and what is wrong.
    """
    from mami_drake.trajectories import TrajectoryParameters

    if type(config) in _BUILDERS:
        try:
            return _cached_plan(_config_key(config), config)
        except TypeError as exc:  # an unhashable value a hand-made config may hold
            raise MotionError(f"motion ({type(config).__name__}): {exc}") from None
    m = config
    return TrajectoryParameters(m.amplitude, m.frequency, m.duration, tuple(m.path_direction))


_PLANS: dict = {}


def _cached_plan(key: tuple, config) -> PlannedPath:
    plan = _PLANS.get(key)
    if plan is None:
        plan = _BUILDERS[type(config)](config)
        if len(_PLANS) >= 32:
            _PLANS.clear()
        _PLANS[key] = plan
    return plan


def add_motion_source(builder, plan, origin, shifts: dict[str, float]) -> dict:
    """The planned motion's source in a diagram (the sampled wiring's, C++ systems): name -> the
    output port of (u_d, u_d_dot, u_d_ddot) (9) at t + shift. The paper's plan is
    :class:`~mami_drake.trajectories.PaperTrajectorySource` (unchanged), any other a
    ``TrajectorySource`` per shift (:meth:`PlannedPath.add_source`)."""
    from mami_drake.trajectories import PaperTrajectorySource, TrajectoryParameters

    if isinstance(plan, TrajectoryParameters):
        return PaperTrajectorySource(builder, plan, origin, shifts).outputs
    return plan.add_source(builder, origin, shifts)
