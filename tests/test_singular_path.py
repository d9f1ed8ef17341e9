"""The hard case "a trajectory through a near-singular pose" (issue 11, part 4).

Along +y the plate moves toward the pose where leg 1 stretches straight and G_l loses rank
(1/kappa(G_l) falls from 0.70 at home to 0 at y = 1.02 m, inside the workspace until there).
A plan that keeps 1/kappa above MIN_INVERSE_CONDITION is run and survived; one that passes
below it is refused up front, before anything is built, with one line naming the time, the
pose and the conditioning.
"""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.control.laws import Adaptive, Robust
from mami_drake.mechanisms import load_mechanism
from mami_drake.mechanisms.base import ClosureError
from mami_drake.simulation import Scenario, check_before_run, simulate
from mami_drake.trajectories import (
    MIN_INVERSE_CONDITION,
    NearSingularMotion,
    check_planned_torque,
    check_workspace,
    planned_conditioning,
)

ALONG_Y = [0.0, 1.0, 0.0]
NEAR = Scenario(plant={"kind": "exact"},
                motion={"amplitude": 0.4, "frequency": 0.35, "duration": 1.6, "path_direction": ALONG_Y})
"""Out to y = 0.8 m at t = 1.43 s (1/kappa 0.075) and a little back; its feedforward is within
the limits (191 of 250 N m macro, 6.9 of 8 N m micro)."""
PAST = Scenario(plant={"kind": "exact"},
                motion={"amplitude": 0.46, "frequency": 0.25, "duration": 2.0, "path_direction": ALONG_Y})
"""Out to y = 0.92 m (1/kappa 0.025), still inside the workspace and within the torque limits."""


def test_the_threshold_keeps_the_torque_authority_on_every_scanned_line():
    # MIN_INVERSE_CONDITION's argument: along eight lines from home to the workspace's edge, the
    # macro torque that accelerates the plate at the paper's peak 1.48 m/s^2 in its weakest
    # direction stays within the 250 N m limit wherever 1/kappa >= the threshold, and reaches
    # the limit on half the lines further out (so the threshold is not vacuous).
    m = load_mechanism("parallel")
    a_ref = 0.15 * (2 * np.pi * 0.5) ** 2
    angles = np.linspace(0.0, np.pi, 61)
    unit = np.stack([np.cos(angles), np.sin(angles)])
    limit = m.default_torque_limits[0]
    crossings = []
    for d in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1)]:
        d = np.array([*d, 0.0]) / np.linalg.norm(d)
        worst_above, crossed = 0.0, None
        for a in np.arange(0.0, 1.6, 0.004):
            try:
                sol = m.inverse(m.home_pose + a * d)
                step = m.step(sol.phi, np.zeros(m.n_phi), sol)
            except ClosureError:
                break
            s = np.linalg.svd(step.actual.G_l, compute_uv=False)
            torque = a_ref * np.max(np.abs(step.inertia[:3, :3] @ np.linalg.inv(step.actual.G_l)[:, :2] @ unit))
            if s[-1] / s[0] >= MIN_INVERSE_CONDITION:
                worst_above = max(worst_above, torque)
            if crossed is None and torque > limit:
                crossed = s[-1] / s[0]
        assert worst_above < limit, d
        if crossed is not None:
            crossings.append(crossed)
    assert len(crossings) >= 4  # +x, -x, +y, -(x + y); the others reach the edge first at this step
    assert max(crossings) < MIN_INVERSE_CONDITION  # 0.051 (+x): the threshold sits above it


def test_the_near_path_is_above_the_threshold_and_the_past_one_below():
    m = load_mechanism("parallel")
    _, _, near = planned_conditioning(m, NEAR.trajectory)
    _, _, past = planned_conditioning(m, PAST.trajectory)
    assert near[0] == pytest.approx(0.7014, abs=1e-3)  # home
    assert MIN_INVERSE_CONDITION < near.min() < 0.08  # comes near: 0.075
    assert past.min() < 0.5 * MIN_INVERSE_CONDITION  # 0.025
    # Only the conditioning refuses PAST: it is inside the workspace and within the torque limits.
    check_workspace(m, PAST.trajectory)
    check_planned_torque(m, PAST.trajectory, PAST.torque_limits(m))
    with pytest.raises(NearSingularMotion, match=r"t=2 s.*inverse condition number of G_l 0\.025"):
        check_before_run(PAST)


@pytest.mark.parametrize("law", [Robust(bounds="interval"), Adaptive()], ids=["robust", "adaptive"])
def test_the_near_singular_path_is_survived_on_the_exact_plant(law):
    r = simulate(NEAR.with_law(law))
    e = np.linalg.norm(r.log["e"][:, :2], axis=1)
    # On the paper's path the same laws peak at 0.88 mm (robust, interval bounds) and 8.4 um
    # (adaptive) (docs/simulation.md, the fault table); near the singular pose the error stays within 1.5 times
    # those, unsaturated, with the small joints far inside their +-0.5 rad range.
    bound = {"robust": 1.5 * 0.88e-3, "adaptive": 1.5 * 8.4e-6}[law.name]
    assert np.all(np.isfinite(e)) and e.max() < bound, e.max()
    assert r.metrics["time_in_saturation_s"] == 0.0
    assert r.metrics["peak_small_joint_excursion"] < 0.05


def test_cli_refuses_the_past_path_up_front_in_one_line(tmp_path, capsys):
    argv = ["simulate", "--plant", "exact", "--path-direction", "0,1,0", "--amplitude", "0.46", "--frequency", "0.25",
            "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("mami-drake: error: the planned motion"), err
    assert "near a singular pose at t=2 s" in err and "inverse condition number of G_l 0.0252" in err
    assert "below 0.06" in err
    assert not (tmp_path / "out").exists()


def test_a_scenario_file_selects_the_path(tmp_path, capsys):
    path = tmp_path / "s.yaml"
    path.write_text("plant: {kind: exact}\n"
                    "motion: {path_direction: [0.0, 1.0, 0.0], amplitude: 0.46, frequency: 0.25}\n")
    assert main(["simulate", "--scenario", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "singular pose" in capsys.readouterr().err
