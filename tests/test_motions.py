"""The planned motions (mami_drake/motions.py, docs/motions.md): the paper's motion through the
one factory is the old plan bit for bit; every other kind's Drake PiecewisePolynomial matches its
exact plan and its own finite differences; the jerk-limited profile keeps its limits; the
up-front checks work on every kind; bad input is one line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mami_drake.mechanisms import ClosureError, load_mechanism
from mami_drake.motions import (
    KNOT_TOLERANCE,
    Circle,
    Contour,
    JerkLimitedProfile,
    Line,
    PlannedPath,
    PointToPoint,
    Raster,
    Rectangle,
    Waypoints,
    add_motion_source,
    make_motion,
)
from mami_drake.run import check_motion
from mami_drake.scenario import MotionConfig, Scenario, ScenarioError, dump_scenario, scenario_from_text
from mami_drake.trajectories import (
    InfeasibleMotion,
    PaperTrajectorySource,
    TrajectoryParameters,
    check_planned_torque,
    check_workspace,
)

KINDS = {
    "waypoints_quintic": Waypoints(times=[0.0, 0.4, 1.1, 1.6], poses=[[0, 0, 0], [0.01, 0.02, 0.05],
                                                                        [0.03, -0.01, 0.0], [0.0, 0.0, 0.0]]),
    "waypoints_cubic": Waypoints(times=[0.0, 0.4, 1.1, 1.6], poses=[[0, 0, 0], [0.01, 0.02, 0.05],
                                                                      [0.03, -0.01, 0.0], [0.0, 0.0, 0.0]],
                                 interpolation="cubic"),
    "point_to_point": PointToPoint(poses=[[0, 0, 0], [0.02, 0.01, 0.02], [0.0005, 0.0, 0.0]], dwell=0.05),
    "line": Line(start=[0.0, 0.0, 0.0], end=[0.04, 0.03, 0.01], feed=0.08),
    "circle": Circle(radius=0.03, feed=0.1, turns=1.25),
    "small_circle_cw": Circle(radius=0.004, feed=0.02, clockwise=True, max_jerk=200.0),
    "rectangle": Rectangle(width=0.04, height=0.02, corner_dwell=0.02),
    "raster": Raster(length=0.01, step=-0.001, lines=4, line_dwell=0.01),
}


@pytest.mark.parametrize("t_shift", [0.0, 5e-4])
def test_the_papers_motion_through_the_factory_is_the_old_plan_bit_for_bit(t_shift):
    # The factory returns the very plan the scenario built before (TrajectoryParameters), and its
    # diagram source is PaperTrajectorySource: equal, not close.
    config = MotionConfig()
    plan = make_motion(config)
    old = TrajectoryParameters(config.amplitude, config.frequency, config.duration, tuple(config.path_direction))
    assert plan == old and type(plan) is TrajectoryParameters
    assert Scenario().trajectory == old
    from pydrake.systems.framework import DiagramBuilder

    home = load_mechanism("parallel").home_pose
    outputs = {}
    for name, build in (("new", lambda b: add_motion_source(b, plan, home, {"d": t_shift})),
                        ("old", lambda b: PaperTrajectorySource(b, old, home, {"d": t_shift}).outputs)):
        builder = DiagramBuilder()
        builder.ExportOutput(build(builder)["d"], "d")
        diagram = builder.Build()
        outputs[name] = (diagram, diagram.CreateDefaultContext())
    for t in np.random.default_rng(3).uniform(0.0, 2.5, 50):
        values = []
        for diagram, context in outputs.values():
            context.SetTime(float(t))
            values.append(diagram.get_output_port(0).Eval(context))
        np.testing.assert_array_equal(values[0], values[1])
        np.testing.assert_array_equal(values[0], old.evaluate(float(t), home, t_shift))


@pytest.mark.parametrize("name", list(KINDS))
def test_the_polynomial_matches_the_exact_plan(name):
    # Straight moves are cubic between knots and a quintic Hermite segment reproduces a cubic:
    # rounding only. Curved ones are cut until a segment misses its exact middle by less than
    # KNOT_TOLERANCE (1e-13 m); the Hermite error kernel (t - t0)^3 (t - t1)^3 peaks there, so
    # 1e-12 m bounds the position anywhere. The k-th derivative of the error scales as miss / h^k
    # with h >= 1e-3 s where the profile is smooth: 1e-9 m/s and 1e-6 m/s^2 (the laws' use of
    # the acceleration: 1e-6 m/s^2 x 36 kg is a micronewton).
    plan = make_motion(KINDS[name])
    assert isinstance(plan, PlannedPath)
    ts = np.concatenate([plan.times, np.random.default_rng(7).uniform(0.0, plan.duration, 400)])
    for t in ts:
        got = plan.evaluate(float(t))
        p, v, a = plan.exact(float(t))
        np.testing.assert_allclose(got[:3], p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[3:6], v, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got[6:], a, rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", list(KINDS))
def test_the_rates_are_the_positions_finite_differences(name):
    # Central differences at step d away from every knot: truncation d^2 |u'''| / 6 (the jerk,
    # <= 200 m/s^3 here: 3e-9 m/s at d = 1e-5 s) plus rounding eps |u| / d (2e-12): 1e-7 m/s.
    # The acceleration from the velocities the same way, its truncation d^2 |u''''| / 6 with the
    # snap of a curved path ~ (v^2/r) (v/r)^2 plus jerk terms: 1e-5 m/s^2 holds it with room.
    plan = make_motion(KINDS[name])
    d = 1e-5
    rng = np.random.default_rng(11)
    ts = rng.uniform(d, plan.duration - d, 300)
    ts = [t for t in ts if np.min(np.abs(plan.times - t)) > 2 * d]
    for t in ts:
        lo, mid, hi = plan.evaluate(t - d), plan.evaluate(t), plan.evaluate(t + d)
        np.testing.assert_allclose((hi[:3] - lo[:3]) / (2 * d), mid[3:6], rtol=0, atol=1e-7)
        np.testing.assert_allclose((hi[3:6] - lo[3:6]) / (2 * d), mid[6:], rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", list(KINDS))
def test_the_plan_is_continuous_and_rests_at_both_ends(name):
    # Position, velocity and acceleration continuous at every knot (one-sided values 1e-9 s
    # apart differ by at most the next derivative x 1e-9: jerk 200 m/s^3 -> 2e-7 m/s^2); the
    # plan starts and ends at rest (a quintic's zero end accelerations; a cubic's are its own).
    plan = make_motion(KINDS[name])
    for t in plan.times[1:-1]:
        before, after = plan.evaluate(float(t) - 1e-9), plan.evaluate(float(t) + 1e-9)
        np.testing.assert_allclose(before, after, rtol=0, atol=1e-6)
    for t in (0.0, plan.duration):  # the polynomial's rounding at a knot: 1e-12 m/s
        np.testing.assert_allclose(plan.evaluate(t)[3:6], 0.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(plan.evaluate(plan.duration + 1.0)[3:], 0.0)  # held past the end
    np.testing.assert_array_equal(plan.evaluate(plan.duration + 1.0)[:3], plan.evaluate(plan.duration)[:3])


CASES = [
    (1.0, 0.1, 1.0, 50.0),  # cruise at the speed limit, acceleration limit reached
    (0.002, 0.1, 1.0, 50.0),  # too short for the speed or the acceleration limit
    (0.015, 0.1, 1.0, 50.0),  # acceleration limit reached, no cruise
    (0.3, 0.1, 10.0, 50.0),  # v j < a^2: the acceleration limit is never reached
]


@pytest.mark.parametrize("case", CASES)
def test_the_jerk_limited_profile_keeps_its_limits(case):
    # A limit is kept to rounding (1e-12 relative) and the move ends at its distance at rest; the
    # phase durations are the double-S solution, so one limit is met with equality in each case
    # (top speed, or peak acceleration, or the jerk phases' lengths).
    L, v, a, j = case
    prof = JerkLimitedProfile(L, v, a, j)
    ts = np.linspace(0.0, prof.duration, 4001)
    s, sd, sdd, sddd = np.array([prof.evaluate(float(t)) for t in ts]).T
    assert np.max(sd) <= v * (1 + 1e-12) and np.max(np.abs(sdd)) <= a * (1 + 1e-12)
    assert np.max(np.abs(sddd)) <= j * (1 + 1e-12)
    assert prof.evaluate(prof.duration) == (L, 0.0, 0.0, 0.0)
    _, states = prof.knots
    assert abs(states[-2][0] + 0.0 - L) < 1e-12 * max(L, 1.0) + abs(states[-2][1]) * prof.phases[-1][0]
    assert np.all(np.diff(s) >= -1e-15)  # monotone
    # The profile is fast: a bang-bang of the binding limit would not be shorter by a factor > 2.
    lower = max(L / v, 2 * math.sqrt(L / a), 2 * (2 * L / j) ** (1 / 3))
    assert lower <= prof.duration <= 2.0 * lower


@pytest.mark.parametrize("seed", range(5))
def test_a_straight_move_keeps_the_task_limits(seed):
    rng = np.random.default_rng(seed)
    target = np.concatenate([rng.uniform(-0.03, 0.03, 2), rng.uniform(-0.1, 0.1, 1)])
    cfg = PointToPoint(poses=[[0.0, 0.0, 0.0], target.tolist()], max_speed=0.05, max_acceleration=0.5,
                       max_jerk=20.0, max_angular_speed=0.2, dwell=0.0)
    plan = make_motion(cfg)
    ts = np.linspace(0.0, plan.duration, 3001)
    d = np.array([plan.evaluate(float(t)) for t in ts])
    # 1e-9: the polynomial's rounding on top of the exact profile's limits.
    assert np.max(np.hypot(d[:, 3], d[:, 4])) <= 0.05 + 1e-9
    assert np.max(np.hypot(d[:, 6], d[:, 7])) <= 0.5 + 1e-9
    assert np.max(np.abs(d[:, 5])) <= 0.2 + 1e-9
    np.testing.assert_allclose(d[-1, :3], target, rtol=0, atol=1e-15)


def test_a_circle_is_round_at_its_feed():
    cfg = Circle(center=[0.01, -0.02], radius=0.05, feed=0.1, dwell=0.0)
    plan = make_motion(cfg)
    ts = np.linspace(0.0, plan.duration, 2001)
    d = np.array([plan.evaluate(float(t)) for t in ts])
    r = np.hypot(d[:, 0] - 0.01, d[:, 1] + 0.02)
    np.testing.assert_allclose(r, 0.05, rtol=0, atol=1e-12)  # KNOT_TOLERANCE, rounded up
    speed = np.hypot(d[:, 3], d[:, 4])
    assert abs(np.max(speed) - 0.1) < 1e-9
    assert KNOT_TOLERANCE <= 1e-12


def test_a_timed_contour_file_is_the_same_plan_as_its_waypoints(tmp_path):
    cfg = KINDS["waypoints_quintic"]
    rows = "\n".join(f"{t},{p[0]},{p[1]},{p[2]}" for t, p in zip(cfg.times, cfg.poses, strict=True))
    (tmp_path / "c.csv").write_text("t,x,y,theta\n" + rows + "\n")
    contour = make_motion(Contour(file=str(tmp_path / "c.csv")))
    way = make_motion(cfg)
    for t in np.linspace(0.0, way.duration, 101):
        np.testing.assert_array_equal(contour.evaluate(float(t)), way.evaluate(float(t)))


def test_a_path_file_runs_at_its_feed(tmp_path):
    # A quarter circle of 20 mm radius as 41 points, at 50 mm/s.
    phi = np.linspace(0.0, 0.5 * math.pi, 41)
    rows = "\n".join(f"{0.02 * math.cos(a) - 0.02},{0.02 * math.sin(a)},0" for a in phi)
    (tmp_path / "p.csv").write_text("x,y,theta\n" + rows + "\n")
    plan = make_motion(Contour(file=str(tmp_path / "p.csv"), feed=0.05, dwell=0.0))
    d = np.array([plan.evaluate(float(t)) for t in np.linspace(0.0, plan.duration, 1001)])
    speed = np.hypot(d[:, 3], d[:, 4])
    # The spline's parameter is the chord length, 0.04 % off the arc length on 2.25 deg chords:
    # the speed along the path within 0.1 % of the feed.
    assert np.max(speed) <= 0.05 * 1.001
    np.testing.assert_allclose(d[-1, :2], [-0.02, 0.02], rtol=0, atol=1e-15)
    r = np.hypot(d[:, 0] + 0.02, d[:, 1])
    assert np.max(np.abs(r - 0.02)) < 1e-6  # the spline between points on the circle


@pytest.mark.parametrize("name", list(KINDS))
def test_the_up_front_checks_run_on_every_kind(name):
    s = Scenario(plant={"kind": "exact"}, motion=KINDS[name])
    check_motion(s)  # workspace, conditioning and planned torque: all pass on these small motions
    assert s.duration == pytest.approx(make_motion(KINDS[name]).duration)
    np.testing.assert_allclose(s.initial_offset, make_motion(KINDS[name]).start, rtol=0, atol=0)


def test_a_circle_outside_the_workspace_is_refused_naming_the_time():
    model = load_mechanism("parallel")
    with pytest.raises(ClosureError, match=r"leaves the workspace at t="):
        check_workspace(model, make_motion(Circle(radius=1.5, feed=0.5)))


def test_a_move_too_violent_for_the_actuators_is_refused():
    model = load_mechanism("parallel")
    plan = make_motion(PointToPoint(poses=[[0, 0, 0], [0.1, 0.1, 0]], max_speed=3.0, max_acceleration=300.0,
                                    max_jerk=1e5))
    with pytest.raises(InfeasibleMotion, match=r"the planned motion needs .* N m at"):
        check_planned_torque(model, plan, Scenario().torque_limits(model))


@pytest.mark.parametrize("name", list(KINDS))
def test_every_kind_goes_through_yaml_and_back(name):
    s = Scenario(motion=KINDS[name])
    text = dump_scenario(s)
    assert f"motion: !{type(KINDS[name]).__name__}" in text
    back = scenario_from_text(text)
    assert back == s and back.trajectory == s.trajectory


def test_the_papers_motion_stays_untagged_in_yaml():
    text = dump_scenario(Scenario())
    assert "motion:\n  amplitude: 0.15\n" in text
    assert isinstance(scenario_from_text("motion: {duration: 1.0}").motion, MotionConfig)


BAD = [
    ("!Waypoints {times: [0, 1, 0.5], poses: [[0,0,0],[0.01,0,0],[0,0,0]]}", "times must increase strictly"),
    ("!Waypoints {times: [0, 1], poses: [[0,0,0]]}", "motion.times has 2 entries but motion.poses 1"),
    ("!Waypoints {times: [0, 1], poses: [[0,0,0],[0,0,0]], interpolation: linear}", "interpolation must be"),
    ("!PointToPoint {max_speed: 0}", "motion.max_speed must be positive"),
    ("!PointToPoint {max_jerk: 0}", "motion.max_jerk must be positive"),
    ("!PointToPoint {poses: [[0,0,0],[0,0,0]]}", "has zero length"),
    ("!Line {feed: 0}", "motion.feed must be positive"),
    ("!Line {max_acceleration: -1}", "motion.max_acceleration must be positive"),
    ("!Circle {radius: .nan}", "motion.radius must be a finite number"),
    ("!Circle {center: [0, 0, 0]}", "motion.center must be 2 finite numbers"),
    ("!Rectangle {width: 0}", "motion.width must be positive"),
    ("!Raster {lines: 0}", "motion.lines must be a whole number"),
    ("!Raster {step: 0}", "motion.step must not be 0"),
    ("!Circle {duration: 0}", "motion.duration must be a positive finite number"),
    ("!Circle {feed: 1.0e-9}", "longer than the limit"),
    ("!Spiral {}", "unknown tag !Spiral"),
    ("!Circle {frequency: 1}", "unknown field(s) ['frequency']"),
]


@pytest.mark.parametrize(("motion", "message"), BAD)
def test_bad_motion_is_one_line(motion, message):
    with pytest.raises(ScenarioError) as err:
        scenario_from_text(f"motion: {motion}")
    text = str(err.value)
    assert message in text and "\n" not in text


CSV_BAD = [
    ("t,x,y,theta\n0,0,0,0\n0.1,0.001,0,0\n0.1,0.002,0,0\n", {}, "times must increase strictly: data row 3"),
    ("t,x,y,theta\n0,0,0,0\n0.1,nan,0,0\n", {}, ":3: a value is not finite"),
    ("t,x,y,theta\n0,0,0,0\n0.01,0.5,0,0\n", {}, "a jump between data rows 1 and 2"),
    ("x,y,theta\n0,0,0\n0.001,0,0\n0.5,0,0\n", {"feed": 0.1}, "a jump between data rows 2 and 3"),
    ("x,y,theta\n0,0,0\n0.001,0,0\n", {}, "needs motion.feed"),
    ("t,x,y,theta\n0,0,0,0\n0.1,0.001,0,0\n", {"feed": 0.1}, "takes no motion.feed"),
    ("time,x,y\n0,0,0\n", {}, "the first row must be the header"),
    ("t,x,y,theta\n0,0,0,0\n0.1,0.001,0\n", {}, ":3: 3 values, the header names 4"),
    ("t,x,y,theta\n0,0,0,0\n0.1,abc,0,0\n", {}, ":3: not a number"),
]


@pytest.mark.parametrize(("text", "fields", "message"), CSV_BAD)
def test_a_bad_contour_file_is_one_line(tmp_path, text, fields, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    extra = "".join(f", {k}: {v}" for k, v in fields.items())
    with pytest.raises(ScenarioError) as err:
        scenario_from_text(f"motion: !Contour {{file: '{path}'{extra}}}")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_missing_contour_file_is_one_line():
    with pytest.raises(ScenarioError, match="contour file not found"):
        scenario_from_text("motion: !Contour {file: /nonexistent/c.csv, feed: 0.1}")


def test_the_cli_refuses_a_bad_motion_in_one_line(tmp_path, capsys):
    from mami_drake.cli import main

    rc = main(["simulate", "--motion", "!Line {feed: 0}", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "motion.feed must be positive" in err and "\n" not in err
    rc = main(["simulate", "--motion", "!Line {}", "--amplitude", "0.1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--amplitude does not apply to the Line motion" in err


def test_a_contour_file_is_read_relative_to_its_scenario(tmp_path):
    from mami_drake.scenario import load_scenario

    (tmp_path / "c.csv").write_text("x,y,theta\n0,0,0\n0.005,0,0\n0.01,0.001,0\n")
    (tmp_path / "s.yaml").write_text("motion: !Contour {file: c.csv, feed: 0.02}\n")
    s = load_scenario(tmp_path / "s.yaml")
    assert s.motion.file == str((tmp_path / "c.csv").resolve())
    assert s.trajectory.duration > 0.5  # 10 mm at 20 mm/s plus two dwells


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_a_run_follows_the_plan_its_log_records(backend):
    # The diagram's source is the plan's own evaluation: the logged u_d equals plan.evaluate at
    # the logged times bit for bit (both wirings), the run starts at the plan's start and lasts
    # the plan's length, and the plate arrives (within 5 % of the 18 mm line: the robust law at a
    # +20 % payload error keeps a tracking error of a tenth of a millimetre, not zero).
    from mami_drake.run import simulate

    motion = Line(start=[0.005, 0.0, 0.0], end=[0.02, 0.01, 0.0], feed=0.05, dwell=0.02)
    s = Scenario(plant={"kind": "exact"}, motion=motion, control={"backend": backend})
    r = simulate(s)
    plan, home = s.trajectory, s.models()[0].home_pose
    t, u_d = r.log["t"], r.log["u_d"]
    assert t[-1] == pytest.approx(plan.duration, abs=s.control.period)
    expected = np.array([plan.evaluate(float(tk), home)[:3] for tk in t])
    np.testing.assert_array_equal(u_d, expected)
    np.testing.assert_allclose(r.log["u"][0], home + plan.start, rtol=0, atol=1e-9)  # the closure's tolerance
    length = float(np.hypot(0.015, 0.01))
    assert np.linalg.norm(r.log["u"][-1, :2] - u_d[-1, :2]) < 0.05 * length
