"""Monte Carlo of Corollary 1 (mami_drake.montecarlo): reproducibility and reporting."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mami_drake.analysis import lyapunov_constants
from mami_drake.simulation import Scenario
from mami_drake.studies.montecarlo import draw_run, run_montecarlo, run_seed, write_montecarlo

BASE = Scenario(motion={"duration": 0.3})  # 300 samples per run: the claims here do not need the full motion
RUNS = 5
SEED = 1234


@pytest.fixture(scope="module")
def two_processes(dask_cluster):
    """The study on a two-worker Dask cluster, reached through its scheduler's address."""
    return run_montecarlo(BASE, runs=RUNS, seed=SEED, scheduler=dask_cluster.scheduler_address, progress=False)


def test_draws_depend_on_seed_and_index_only():
    a = [draw_run(SEED, i, 0.2, (0.005, 0.005, 0.01)) for i in range(4)]
    b = [draw_run(SEED, i, 0.2, (0.005, 0.005, 0.01)) for i in (3, 2, 1, 0)][::-1]
    assert a == b  # no hidden state: order of drawing does not matter
    assert len({p for p, _ in a}) == 4  # distinct runs get distinct draws
    assert draw_run(SEED + 1, 0, 0.2, (0.005, 0.005, 0.01)) != a[0]
    assert run_seed(SEED, 0) != run_seed(SEED, 1)
    for p, off in a:
        assert -0.2 <= p <= 0.2 and np.all(np.abs(off) <= np.array([0.005, 0.005, 0.01]))


@pytest.mark.slow
def test_same_seed_same_results_whatever_the_engine_and_chunking(two_processes):
    # serial, in this process, two runs per task; the cluster used one per worker task
    one = run_montecarlo(BASE, runs=RUNS, seed=SEED, processes=1, chunk_size=2, progress=False)
    assert [r["index"] for r in two_processes.runs] == list(range(RUNS))
    for a, b in zip(two_processes.runs, one.runs, strict=True):
        assert a["payload_error"] == b["payload_error"] and a["initial_offset"] == b["initial_offset"]
        # deterministic simulation: bit-identical margins
        assert a["v_margin"] == b["v_margin"] and a["eps_envelope_margin"] == b["eps_envelope_margin"]
        np.testing.assert_array_equal(a["eps_norm"], b["eps_norm"])
    assert one.fraction_inside == two_processes.fraction_inside
    assert one.worst_relative_margin == two_processes.worst_relative_margin


@pytest.mark.slow
def test_fraction_and_margins_are_reported(two_processes, tmp_path):
    r = two_processes
    c = lyapunov_constants(BASE.gains)
    # The weighted robust controller meets Theorem 1's assumptions: every run stays inside
    # (SAP at 1 kHz; measured relative V margins after t0 >= 1e-3).
    assert r.fraction_inside == 1.0
    assert all(not run["failed"] for run in r.runs)
    assert r.worst_relative_margin > 0.0 and r.worst_envelope_margin > 0.0
    # the random offsets really vary V0 (both branches of Eq. 94 are possible)
    v0 = np.array([run["V0"] for run in r.runs])
    assert v0.max() > c.v_ultimate and np.ptp(v0) > 0.0
    # each run's V0 is that of its drawn offset: the initial state reached the simulation
    # (V0 is a function of the initial state and the gains only: the same to rounding)
    from mami_drake.analysis import check_lyapunov_log
    from mami_drake.simulation import simulate

    run = r.runs[int(np.argmax(v0))]
    alone = BASE.replace(payload={"error": run["payload_error"]},
                         motion={"initial_offset": tuple(run["initial_offset"])}, seed=run["seed"])
    assert check_lyapunov_log(simulate(alone).log, alone.gains).V0 == pytest.approx(run["V0"], rel=1e-12)
    assert run["V0"] > 1e6 * check_lyapunov_log(simulate(BASE.replace(motion={"duration": 0.01})).log, BASE.gains).V0
    paths = write_montecarlo(r, tmp_path)
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
    summary = json.loads((tmp_path / "montecarlo.json").read_text())
    assert summary["fraction_inside"] == r.fraction_inside and len(summary["runs"]) == RUNS
    assert "worst_envelope_margin" in summary


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(runs=0), "runs"),
        (dict(runs=2, processes=0), "processes"),
        (dict(runs=2, payload_range=1.5), "payload_range"),
        (dict(runs=2, max_offset=(0.1, -0.1, 0.0)), "max_offset"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        run_montecarlo(BASE, progress=False, **kwargs)


@pytest.mark.slow
def test_exact_plant_runs_start_from_their_drawn_offsets(two_processes):
    # Every run starts at its own drawn offset on either plant: V0 equals the SAP run's V0
    # for the same draw (same closure, at rest).
    exact = run_montecarlo(BASE.replace(plant={"kind": "exact"}), runs=2, seed=SEED, processes=1, progress=False)
    assert exact.fraction_inside == 1.0 and all(not run["failed"] for run in exact.runs)
    for a, b in zip(exact.runs, two_processes.runs[:2], strict=True):
        assert a["initial_offset"] == b["initial_offset"]
        np.testing.assert_allclose(a["V0"], b["V0"], rtol=1e-9)


def test_exact_plant_runs_use_the_scenarios_integrator_settings():
    # One simulator config for every study: a coarse accuracy changes the exact plant's
    # Monte Carlo run (it was silently ignored before); the fine one matches simulate().
    from mami_drake.simulation import simulate

    base = BASE.replace(plant={"kind": "exact"}, motion={"duration": 0.1})
    coarse = base.replace(simulator={"accuracy": 1e-2})  # Drake's SimulatorConfig, changed in part
    fine = run_montecarlo(base, runs=1, seed=SEED, processes=1, progress=False).runs[0]
    rough = run_montecarlo(coarse, runs=1, seed=SEED, processes=1, progress=False).runs[0]
    assert not np.array_equal(fine["eps_norm"], rough["eps_norm"])
    payload, offset = draw_run(SEED, 0, 0.2, (0.005, 0.005, 0.01))
    ref = simulate(base.replace(payload={"error": payload}, motion={"initial_offset": offset}))
    # The same run through simulate(): same integrator, same settings, same samples.
    np.testing.assert_allclose(fine["eps_norm"], np.linalg.norm(ref.log["eps"], axis=1), rtol=1e-9, atol=1e-12)


def test_a_payload_step_is_applied_in_every_run():
    # Monte Carlo runs through simulate(): the plant's payload changes at payload_step_time
    # (it was ignored before, while the log claimed the step). Run 0 with the step equals
    # simulate() of the same draw with the step, bit for bit, and equals the run without
    # the step up to the step's time only.
    from mami_drake.simulation import simulate

    step_time = 0.1
    base = BASE.replace(motion={"duration": 0.2})
    stepped = base.replace(payload={"step_time": step_time, "step": 0.2})
    with_step = run_montecarlo(stepped, runs=1, seed=SEED, processes=1, progress=False).runs[0]
    without = run_montecarlo(base, runs=1, seed=SEED, processes=1, progress=False).runs[0]
    payload, offset = draw_run(SEED, 0, 0.2, (0.005, 0.005, 0.01))
    ref = simulate(stepped.replace(payload={"error": payload}, motion={"initial_offset": offset}, seed=run_seed(SEED,
        0)))
    np.testing.assert_array_equal(with_step["eps_norm"], np.linalg.norm(ref.log["eps"], axis=1))
    # the log's truth steps at step_time, by the drawn payload times (1 + 0.2)
    m0 = ref.log["payload_mass_true"]
    np.testing.assert_array_equal(ref.log["payload_mass_true_at"][ref.log["t"] >= step_time], m0 * 1.2)
    t = with_step["t"]
    before, after = t < step_time, t > step_time + 0.01
    np.testing.assert_array_equal(with_step["eps_norm"][before], without["eps_norm"][before])
    # a 6 kg step on a plate moving at ~1 m/s^2 moves the error well above rounding
    assert np.max(np.abs(with_step["eps_norm"][after] - without["eps_norm"][after])) > 1e-6


def test_a_motion_no_run_can_follow_is_refused_before_any_run():
    from mami_drake.trajectories import InfeasibleMotion

    with pytest.raises(InfeasibleMotion, match="limit 1 N m"):
        run_montecarlo(BASE.replace(limits={"torque_macro": 1.0}), runs=2, seed=SEED, processes=1, progress=False)
