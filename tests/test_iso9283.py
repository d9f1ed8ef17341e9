"""The ISO 9283 study's geometry and figures of merit (mami_drake/studies/iso9283.py), without
simulating: the test square and its poses, the cycles' draws, the rests a pose run is measured
in, and AP/RP/AT/RT against their definitions on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake.mechanisms import load_mechanism
from mami_drake.motions import PointToPoint, make_motion
from mami_drake.scenario import load_scenario
from mami_drake.studies.iso9283 import (
    IsoSettings,
    iso_poses,
    iso_tasks,
    path_figures,
    pose_figures,
    rest_intervals,
    test_square,
)
from mami_drake.trajectories import check_workspace

test_square.__test__ = False  # a function of the module, not a test


@pytest.mark.parametrize("mechanism", ["parallel", "industrial"])
def test_the_test_square_is_reachable_and_no_larger_than_stated(mechanism):
    model = load_mechanism(mechanism)
    settings = IsoSettings()
    center, side = test_square(model, settings)
    assert 0.0 < side <= settings.max_side
    # Its corners (the margin's worth inside what was found) are reachable: a plan through them passes.
    h = 0.5 * side
    corners = [[x, y, 0.0] for x, y in ((-h, -h), (h, -h), (h, h), (-h, h), (-h, -h))]
    check_workspace(model, make_motion(PointToPoint(poses=corners, dwell=0.0)))


def test_the_five_poses_are_the_centre_and_the_diagonals_at_ten_percent():
    poses = iso_poses([0.01, -0.02], 0.2)
    np.testing.assert_array_equal(poses[0], [0.01, -0.02])
    corner = np.array([0.01 - 0.1, -0.02 - 0.1])
    diagonal = np.hypot(0.2, 0.2)
    # P2 is 10 % of the diagonal in from its corner, on the diagonal.
    assert np.hypot(*(poses[1] - corner)) == pytest.approx(0.1 * diagonal, rel=1e-12)
    assert len({tuple(np.round(p, 12)) for p in poses}) == 5


def test_a_pose_run_rests_at_each_pose_once():
    cfg = PointToPoint(poses=[[0, 0, 0], [0.01, 0, 0], [0.01, 0.01, 0], [0, 0, 0]], dwell=0.1)
    rests = rest_intervals(make_motion(cfg))
    assert len(rests) == 4
    assert all(t1 - t0 == pytest.approx(0.1, abs=1e-12) for t0, t1 in rests)


def test_the_cycles_differ_in_seed_payload_and_friction_within_the_stated_sets():
    base = load_scenario("models/scenarios/parallel_macro_micro.yaml")
    settings = IsoSettings(cycles=6, path_cycles=1, path_speeds=(1.0,), fast_circle_feed=None)
    tasks = [t for t in iso_tasks("b", base, settings) if t[1] == "pose"]
    r = base.control.law.relative_mass_uncertainty
    seeds = [t[3].seed for t in tasks]
    payloads = [t[3].payload.error for t in tasks]
    frictions = [t[3].plant.deviation.friction for t in tasks]
    assert len(set(seeds)) == 6 and len(set(payloads)) == 6 and len(set(frictions)) == 6
    assert all(abs(p) <= r for p in payloads)
    assert all(abs(f - 1.0) <= settings.friction_tolerance for f in frictions)
    assert all(t[3].payload_within_declared_set for t in tasks)
    # Same settings, same tasks (reproducible draws).
    again = [t for t in iso_tasks("b", base, settings) if t[1] == "pose"]
    assert [t[3] for t in again] == [t[3] for t in tasks]


def test_the_fast_circle_is_the_fastest_the_plan_checks_pass_with_a_whole_turn_at_full_feed():
    from mami_drake.motions import make_motion
    from mami_drake.run import check_motion
    from mami_drake.studies.iso9283 import _fast_circle, fastest_circle_feed
    from mami_drake.trajectories import InfeasibleMotion

    base = load_scenario("models/scenarios/parallel_macro_micro.yaml")
    settings = IsoSettings(fast_circle_resolution=0.02)
    radius = 0.5 * settings.small_circle_diameter
    feed, refusal = fastest_circle_feed(base, [0.0, 0.0], radius, settings)
    # 700 mm/s on a 5 mm radius is 98 m/s^2 centripetal: refused, in one line naming the torque.
    assert 0.0 < feed < settings.fast_circle_feed and "needs" in refusal and "\n" not in refusal
    check_motion(base.replace(motion=_fast_circle([0.0, 0.0], radius, feed, settings)[0]))
    faster = feed + settings.fast_circle_resolution * settings.fast_circle_feed
    with pytest.raises(InfeasibleMotion):
        check_motion(base.replace(motion=_fast_circle([0.0, 0.0], radius, faster, settings)[0]))
    # Its cruise is at the full feed and at least one whole turn long.
    motion, (c0, c1) = _fast_circle([0.0, 0.0], radius, feed, settings)
    plan = make_motion(motion)
    for t in np.linspace(c0, c1, 7):
        _, v, _ = plan.exact(t)
        assert np.hypot(v[0], v[1]) == pytest.approx(feed, rel=1e-9)
    assert (c1 - c0) * feed >= 2.0 * np.pi * radius * (1.0 - 1e-12)


def test_ap_and_rp_follow_their_definitions():
    rng = np.random.default_rng(5)
    poses = iso_poses([0.0, 0.0], 0.1)
    commanded = poses[[1, 2, 3, 4, 0]]
    bias = rng.normal(scale=2e-6, size=(5, 2))
    cycles = [{"attained": (commanded + bias + rng.normal(scale=1e-7, size=(5, 2))).tolist(),
               "stabilization": [0.01] * 5, "overshoot": [0.0] * 5} for _ in range(30)]
    fig = pose_figures(cycles, poses)
    att = np.array([c["attained"] for c in cycles])
    for j in range(5):  # ISO 9283 7.2.1 and 7.2.2, written out
        bary = att[:, j].mean(axis=0)
        assert fig["AP"][j] == pytest.approx(np.hypot(*(bary - commanded[j])), rel=1e-12)
        lj = np.hypot(*(att[:, j] - bary).T)
        assert fig["RP"][j] == pytest.approx(lj.mean() + 3 * lj.std(ddof=1), rel=1e-12)
    # The bias is AP, the scatter RP: AP ~ |bias| (2.8 um expected), RP ~ 0.1 um x (1.25 + 3 x 0.65).
    assert fig["AP_max"] > 5 * fig["RP_max"]
    assert "AP_theta" not in fig  # runs without the orientation: no orientation parts, not zeros


@pytest.mark.parametrize("seed", [3, 4])
def test_the_orientation_parts_of_ap_and_rp_follow_their_definitions(seed):
    rng = np.random.default_rng(seed)
    poses = iso_poses([0.0, 0.0], 0.1)
    commanded = poses[[1, 2, 3, 4, 0]]
    bias = rng.normal(scale=5e-6, size=5)  # [rad] per pose; the commanded theta is 0 (theta held)
    bias[2] = -4e-5  # the largest magnitude, negative: AP_theta_max is |AP_c|, AP_c keeps its sign
    cycles = [{"attained": commanded.tolist(), "attained_theta": (bias + rng.normal(scale=1e-6, size=5)).tolist(),
               "stabilization": [0.01] * 5, "overshoot": [0.0] * 5} for _ in range(30)]
    fig = pose_figures(cycles, poses)
    theta = np.array([c["attained_theta"] for c in cycles])
    for j in range(5):  # ISO 9283 7.2.1: AP_c = c_bar - c_c; 7.2.2: RP_c = +-3 S_c, S_c with n - 1
        assert fig["AP_theta"][j] == pytest.approx(theta[:, j].mean(), rel=1e-12)
        s_c = np.sqrt(np.sum((theta[:, j] - theta[:, j].mean()) ** 2) / (len(cycles) - 1))
        assert fig["RP_theta"][j] == pytest.approx(3.0 * s_c, rel=1e-12)
    assert fig["AP_theta"][2] < 0 and fig["AP_theta_max"] == pytest.approx(-fig["AP_theta"][2], rel=1e-12)
    # The 30-cycle mean of the 1 urad scatter is within 1 urad of the bias (5.5 sigma of the mean).
    np.testing.assert_allclose(fig["AP_theta"], bias, atol=1e-6)
    # RP_theta ~ 3 urad (3 x the 1 urad scatter): S_c of 30 draws is within 40 % of sigma (> 3 sigma of its spread).
    assert 1.8e-6 < fig["RP_theta_max"] < 4.2e-6
    # The position parts are untouched by the orientation: every cycle at the commanded position.
    # (the mean of 30 equal floats is that float to within rounding, 1e-16 of 0.04 m)
    assert fig["AP_max"] == pytest.approx(0.0, abs=1e-15) and fig["RP_max"] == pytest.approx(0.0, abs=1e-15)


def test_at_is_the_mean_contour_error_and_rt_its_spread():
    rng = np.random.default_rng(2)
    t = np.linspace(0.0, 1.0, 500)
    mean = 3e-6 * np.sin(2 * np.pi * t)
    runs = [{"deviation": (mean + rng.normal(scale=1e-7, size=t.size)).tolist(), "peak": 0.0} for _ in range(10)]
    fig = path_figures(runs)
    # AT: 3 um plus the 10-cycle mean's noise (1e-7 / sqrt(10) x ~3.5 sigma at the worst of 500 samples).
    assert fig["AT"] == pytest.approx(3e-6, abs=2e-7)
    assert 1e-7 < fig["RT"] < 1e-6  # mean |dev| + 3 sigma of a 0.1 um scatter: ~0.3-0.5 um
    assert path_figures(runs[:1])["RT"] is None


def _summary(a_rp, b_rp, b_unsettled=0):
    settings = IsoSettings()
    from dataclasses import asdict

    def row(rp, unsettled):
        return {"square": {"side": 0.2, "poses": iso_poses([0, 0], 0.2).tolist()},
                "pose": {"cycles": 3, "AP_max": rp / 2, "RP_max": rp, "stabilization_max": 0.01,
                         "unsettled": unsettled, "settle_count": 15, "missing": 0},
                "circle_large@1": {"AT": rp, "RT": rp}, "corner": {"round_off_max": rp, "overshoot_max": rp}}

    return {"settings": asdict(settings), "scenarios": {"p_macro_alone": row(a_rp, 15),
                                                        "p_macro_micro": row(b_rp, b_unsettled)}}


def test_the_comparison_says_met_only_for_the_goal_and_the_hundredfold():
    from mami_drake.studies.iso9283 import format_report

    text = format_report(_summary(a_rp=100e-6, b_rp=0.4e-6))
    rp = next(line for line in text.splitlines() if line.startswith("| RP [um]"))
    assert rp.endswith("| yes |") and "| 250 |" in rp  # 100 / 0.4
    # A (b) under the goal but less than 100x better than (a) misses.
    rp = next(line for line in format_report(_summary(a_rp=20e-6, b_rp=0.4e-6)).splitlines()
              if line.startswith("| RP [um]"))
    assert rp.endswith("| no |")
    # A stabilization that never settles is said so, and misses.
    text = format_report(_summary(a_rp=100e-6, b_rp=0.4e-6, b_unsettled=2))
    st = next(line for line in text.splitlines() if line.startswith("| stabilization to"))
    assert "never" in st and st.endswith("| no |")


@pytest.mark.parametrize(("argv", "message"), [
    (["--cycles", "0"], "--cycles must be at least 1"),
    (["--pose-speed", "-1"], "--pose-speed must be a positive number"),
    (["--report-only"], "no journal"),
])
def test_bad_iso_options_are_one_line(tmp_path, capsys, argv, message):
    from mami_drake.cli import main

    rc = main(["iso9283", "--scenario", "models/scenarios/parallel_macro_micro.yaml", "--out", str(tmp_path / "o"),
               *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and "\n" not in err


class _Interrupted(Exception):
    """What the test raises in place of a Ctrl-C, after some runs (KeyboardInterrupt would stop pytest)."""


@pytest.mark.slow
def test_an_interrupted_iso_study_resumes_to_the_uninterrupted_report(tmp_path, monkeypatch):
    import json

    from mami_drake.studies import iso9283

    # A small study (a 4 mm square, 2 mm circles at 20 mm/s, short dwells) on the macro alone
    # with ideal actuators: every kind of task, 2 cycles of each, in seconds of simulated time.
    base = load_scenario("models/scenarios/parallel_macro_alone.yaml").replace(
        plant={"actuation": "ideal"}, endpoint={"compensation": {"enabled": False}})
    settings = IsoSettings(cycles=2, path_cycles=2, path_speeds=(1.0,), rated_speed=0.02, max_side=0.004, dwell=0.03,
                           measure_window=0.005, large_circle_diameter=0.004, small_circle_diameter=0.002,
                           rectangle=(0.004, 0.002), fast_circle_feed=0.05)
    scenarios = {"small": base}
    full = iso9283.run_iso(tmp_path / "full", scenarios, settings)
    n = len(iso9283.iso_tasks("small", base, settings))
    real, ran = iso9283._run_task, []

    def stops_after_three(task):
        if len(ran) == 3:
            raise _Interrupted
        ran.append((task[1], task[2]))
        return real(task)

    monkeypatch.setattr(iso9283, "_run_task", stops_after_three)
    with pytest.raises(_Interrupted):
        iso9283.run_iso(tmp_path / "part", scenarios, settings)
    journal = (tmp_path / "part" / iso9283.JOURNAL).read_text().splitlines()
    assert len(journal) == 1 + 3  # the header and the three runs that finished
    done = {json.loads(line)["index"] for line in journal[1:]}
    first = list(ran)
    ran.clear()

    def counts(task):
        ran.append((task[1], task[2]))
        return real(task)

    monkeypatch.setattr(iso9283, "_run_task", counts)
    resumed = iso9283.run_iso(tmp_path / "part", scenarios, settings, resume=True)
    # Only the runs the interruption left were run, each once; the three finished ones were not.
    assert len(ran) == n - 3 and not set(ran) & set(first) and len(set(ran)) == len(ran)
    after = (tmp_path / "part" / iso9283.JOURNAL).read_text().splitlines()
    assert after[:4] == journal and {json.loads(line)["index"] for line in after[4:]} == set(range(n)) - done

    def numbers(summary):  # every figure but the runs' wall time
        return json.loads(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "wall_time_s"}
                                      for k, v in summary["scenarios"].items()}))

    assert numbers(resumed) == numbers(full)
    assert (tmp_path / "part" / "iso9283.md").read_text() == (tmp_path / "full" / "iso9283.md").read_text()
    assert "circle_fast" in resumed["scenarios"]["small"] and resumed["scenarios"]["small"]["pose"]["cycles"] == 2


def test_the_runs_start_with_the_pose_cycles_and_end_with_the_slowest_feed():
    from mami_drake.studies.iso9283 import _priority

    tests = ["line@0.1", "corner", "circle_large@1", "pose", "circle_fast", "line@0.5", "circle_small@1"]
    tasks = [(label, test, cycle, None, None) for label in ("a", "b") for test in tests for cycle in range(3)
             if test != "corner" or cycle == 0]
    order = sorted(tasks, key=lambda t: -_priority(t))  # the runner starts the heaviest weight first
    kinds = [t[1] for t in order]
    assert kinds[:6] == ["pose"] * 6 and kinds[6:8] == ["corner"] * 2 and kinds[-6:] == ["line@0.1"] * 6
    assert max(i for i, k in enumerate(kinds) if k.endswith("@1")) < min(i for i, k in enumerate(kinds)
                                                                         if k == "line@0.5")
    # Within a test the cycles go in order, the scenarios interleaved: a part-way study has the
    # same cycles of (a) and (b).
    assert [(t[0], t[2]) for t in order[:6]] == [("a", 0), ("b", 0), ("a", 1), ("b", 1), ("a", 2), ("b", 2)]
