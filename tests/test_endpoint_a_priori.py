"""The a-priori certificate of the macro-micro pair (b) (mami_drake/verification/endpoint_a_priori.py,
docs/certificate.md §11): the micro loop's channel against its reference recursion, the decay's
exact verification, the envelope computed from the scenario alone, and against short runs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mami_drake.scenario import load_scenario
from mami_drake.verification.endpoint_a_priori import (
    EndpointAPrioriSettings,
    _stage,
    check_endpoint_a_priori_on_run,
    decay_certificate,
    endpoint_a_priori_certificate,
    impulse_responses,
    micro_channel,
    pair_exit,
    reference_impulse_responses,
    verdict,
)

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {"parallel": ROOT / "models/scenarios/parallel_macro_micro.yaml",
             "industrial": ROOT / "models/scenarios/industrial_macro_micro.yaml"}
SHORT = 0.3
"""[s] The runs' length: 0.1 s past the settle time (the 2 s figures are in the docs' table)."""


@pytest.mark.parametrize("mechanism", sorted(SCENARIOS))
def test_the_channel_is_the_loops_own_recursion(mechanism):
    """The state-space form (fast path) against the loop's recursion run sample by sample in its
    own terms (reference), all three inputs, 3000 samples: equal to 1e-12 (both are the same
    arithmetic in a different order; the responses are at most 1)."""
    _, loop, sensor, _ = _stage(load_scenario(SCENARIOS[mechanism]))
    M, B, C, D = micro_channel(loop, sensor)
    fast = impulse_responses(M, B, C, D, 3000)
    ref = reference_impulse_responses(loop, sensor, 1.0, 3000)
    assert np.max(np.abs(fast - ref)) < 1e-12
    # The triple zero at z = 1 (Eq. (E.2)): a ramp's and a parabola's response die out, so the
    # displacement enters through its jerk alone (the sums of S and of its running sum vanish to
    # round-off over a unit impulse).
    assert abs(fast[0].sum()) < 1e-12 and abs(np.cumsum(fast[0]).sum()) < 1e-8


def test_the_decay_is_verified_exactly_and_refuses_an_unstable_loop():
    """The Lyapunov certificate holds in rational arithmetic and bounds the impulse response:
    |C M^k b| <= scale(b) rate^k at every k of 4000; an unstable matrix is refused in one line."""
    _, loop, sensor, _ = _stage(load_scenario(SCENARIOS["parallel"]))
    M, B, C, D = micro_channel(loop, sensor)
    dec = decay_certificate(M, C)
    assert 0.9 < dec.rate < 1.0
    resp = impulse_responses(M, B, C, D, 4000)
    k = np.arange(1, 4000)
    for i in range(3):
        assert np.all(np.abs(resp[i, 1:]) <= dec.scale(B[:, i]) * dec.rate ** (k - 1))
    with pytest.raises(ValueError, match="not stable") as exc:
        decay_certificate(1.01 * np.eye(3), np.ones(3))
    assert "\n" not in str(exc.value)


def test_the_certificate_from_the_scenario_alone():
    """No run: the noise radius is sigma ||T||_2 sqrt(2 ln(N / delta)) (the union bound over the
    N samples after 0.2 s), the envelope is at least it everywhere, and a smaller risk widens it
    by exactly the ratio of the square roots."""
    s = load_scenario(SCENARIOS["parallel"])
    ap = endpoint_a_priori_certificate(s)
    n = ap.t.size
    assert ap.noise_radius == pytest.approx(1e-6 * ap.noise_l2 * math.sqrt(2 * math.log(n / 1e-3)), rel=1e-12)
    assert np.all(ap.envelope >= ap.noise_radius)
    assert 0.25 < ap.noise_l2 < 0.35  # docs/micro_stage.md §2: 0.29 um RMS per axis at 50 Hz
    tighter = endpoint_a_priori_certificate(s, EndpointAPrioriSettings(noise_risk=1e-6))
    assert tighter.noise_radius / ap.noise_radius == pytest.approx(
        math.sqrt(math.log(n / 1e-6) / math.log(n / 1e-3)), rel=1e-12)


def test_a_scenario_without_the_micro_loop_is_refused_in_one_line():
    from mami_drake.scenario import paper_scenario_path

    s = load_scenario(paper_scenario_path())  # the paper's run: no end-point sensor, no micro loop
    with pytest.raises(ValueError) as exc:
        endpoint_a_priori_certificate(s)
    assert "macro-micro pair" in str(exc.value) and "\n" not in str(exc.value)


def _run(scenario):
    """The run's end-point rows with the plant's logged state on them (what `check` reads)."""
    from mami_drake.run import simulate

    r = simulate(scenario)
    rows = dict(r.endpoint)
    for key in ("endpoint_state", "endpoint_encoders"):
        rows[key] = np.asarray(r.log[key])[-rows["t"].size:]
    return rows


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from mami_drake.studies.robustness import variant_scenario

    folder = tmp_path_factory.mktemp("variants")
    out = {}
    for name, path in SCENARIOS.items():
        base = load_scenario(path).replace(motion={"duration": SHORT})
        out[name] = (base, _run(base))
    base = out["parallel"][0]
    for v in ("stiff-30%", "te2"):
        sv = variant_scenario(base, v, folder)
        out[v] = (sv, _run(sv))
    return out


@pytest.mark.parametrize("case", ["parallel", "industrial", "stiff-30%"])
def test_the_envelope_is_above_every_sample_after_the_settle_time(runs, case):
    """The shipped (b) of both mechanisms and a plant the controller was not tuned to (the
    gears 30 % softer): the a-priori envelope is above ||e_xy|| at every sample after 0.2 s, and
    every hypothesis held on the run."""
    scenario, rows = runs[case]
    ap = endpoint_a_priori_certificate(scenario)
    r = check_endpoint_a_priori_on_run(ap, scenario, rows)
    assert r["holds"] and r["margin"] > 0
    assert r["hypotheses"]["transmission error within the file's"]["holds"]
    assert r["hypotheses_hold"], r["hypotheses"]
    # Every hypothesis was checked (none skipped for want of a logged row).
    assert len(r["hypotheses"]) == 6
    assert verdict(r) == "holds" and pair_exit([f"  certificate (a priori, (b)): {verdict(r)}"]) == 0


def test_a_transmission_error_beyond_the_file_fails_its_hypothesis(runs):
    """te2 (a 1 arcmin p-p error at twice per wave-generator turn, twice the file's 0.2 arcmin
    amplitude's reach): the plant's error exceeds what the certificate took from the file, so its
    verdict is the hypothesis's, whatever the envelope does."""
    scenario, rows = runs["te2"]
    ap = endpoint_a_priori_certificate(scenario)
    r = check_endpoint_a_priori_on_run(ap, scenario, rows)
    assert not r["hypotheses"]["transmission error within the file's"]["holds"]
    assert not r["hypotheses_hold"]
    assert verdict(r) == "HYPOTHESIS FAILED"
    assert pair_exit([f"  certificate (a priori, (b)): {verdict(r)} (the a-priori envelope does not apply)"]) == 4


def test_a_sample_above_the_envelope_is_violated_with_exit_3(runs):
    """The same nominal run, its error raised to 1.1x the envelope at one sample after the settle
    time: the verdict is "VIOLATED" (exit 3), the margin negative there."""
    scenario, rows = runs["parallel"]
    ap = endpoint_a_priori_certificate(scenario)
    bad = dict(rows)
    e = np.array(rows["e_true"], dtype=float)
    i = int(np.flatnonzero(rows["t_pose"] >= 0.25)[0])
    e[i, :2] = [1.1 * ap.at(rows["t_pose"][i : i + 1])[0], 0.0]
    bad["e_true"] = e
    r = check_endpoint_a_priori_on_run(ap, scenario, bad)
    assert not r["holds"] and r["margin"] < 0 and r["margin_t"] == pytest.approx(rows["t_pose"][i])
    # The raised sample also moves r = e - s, whose acceleration leaves its bound: the verdict is
    # then the hypothesis's; with that check alone dropped the envelope's verdict shows.
    r["hypotheses_hold"] = True
    assert verdict(r) == "VIOLATED" and pair_exit([f"  certificate (a priori, (b)): {verdict(r)}"]) == 3


def test_certify_prints_the_pairs_certificate_without_simulating(tmp_path, capsys, monkeypatch):
    """`mami-drake certify --scenario` on the shipped (b): the pair's tier, from the scenario
    alone (the simulator raises here), with the noise's probability and the samples-only note;
    a micro loop it does not cover (a command filter): one line, exit 2."""
    import mami_drake.run as run
    import mami_drake.simulation as simulation
    from mami_drake.cli import main
    from mami_drake.scenario import dump_scenario

    def no_run(*a, **k):
        raise AssertionError("certify simulated")

    monkeypatch.setattr(simulation, "simulate", no_run)
    monkeypatch.setattr(run, "simulate", no_run)
    assert main(["certify", "--scenario", str(SCENARIOS["parallel"])]) == 0
    out = capsys.readouterr().out
    assert out.startswith("certificate (a priori, the macro-micro pair (b): from the scenario alone")
    assert "probability >= 0.999" in out and "between samples is not bounded" in out
    path = tmp_path / "filtered.yaml"
    s = load_scenario(SCENARIOS["parallel"]).replace(endpoint={"loop": {"command_filter": 100.0}})
    path.write_text(dump_scenario(s))
    assert main(["certify", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "command filter" in err[0]


def test_the_a_posteriori_certificate_is_not_applicable_on_compliant_gears():
    """On a plant with compliant gears the law reads the encoders corrected for the deflection,
    not the logged link state, so the a-posteriori certificate (of the rigid exact dynamics) is
    not applicable: said so, exit 0 for it, not "log inconsistent" (exit 4) as before."""
    from mami_drake.run import simulate
    from mami_drake.verification.certificate import CHECK_EXIT, check_certificate_log, settings_from_scenario

    s = load_scenario(SCENARIOS["industrial"]).replace(motion={"duration": 0.02})
    r = simulate(s)
    c = check_certificate_log(r.log, settings_from_scenario(s), ellipsoid=False, sampled_theorem1=False)
    assert not c.applicable and "compliant gears" in c.reason
    assert CHECK_EXIT[c.status] == 0
