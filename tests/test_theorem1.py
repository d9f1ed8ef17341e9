"""Theorem 1 and Corollary 1 verified on closed-loop runs of the weighted robust controller.

Every case is run on three plants:

* ``sap``: Drake's SAP MultibodyPlant at 1 kHz (loop closures by compliant constraints;
  the controller sampled at the plant's step). The theorem's hypotheses hold only
  approximately there (constraint compliance, sampling), so a violation would be a finding
  to report, not a bug; none is measured for these cases.
* ``exact_continuous``: :class:`~mami_drake.exact_plant.ReducedPlant` (Eq. 1 exactly)
  with the controller evaluated continuously and an error-controlled integrator (target
  accuracy 1e-8): every hypothesis of Theorem 1 holds, so the V bound must hold to
  integration accuracy.
* ``exact_sampled``: the same plant with the controller held by a 1 kHz zero-order hold.

For every run we assert: V(t) <= V_bound(t) (Eq. 94) at every logged sample, the
Corollary 1 envelope on ||eps||, and that the bound functions the controller used were
valid at every step (oracle: alpha <= lambda_min(S), alpha beta >= ||L^T Omega|| with the
true plant; interval: the same for every plate mass of the declared set, sampled at
m~ (1 + k r / 4), k = -4..4). Separately, Assumption 1 in the paper's own form (Eq. 107)
is shown to fail along the paper's run (docs/paper-errata.md §3.8).

The 15 runs are simulated once per session, spread over two spawned processes (~1 min).
"""

from __future__ import annotations

import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from mami_drake.analysis import check_lyapunov_log, lyapunov_constants, v_bound
from mami_drake.simulation import Scenario

# 1 s suffices for every claim here (the bound is checked at each sample; the transient of
# the offset case, time constants 1/5 and 1/10 s, is over by then).
DURATION = 1.0

OFFSET = (0.02, -0.015, 0.03)
"""Initial plate offset (dx, dy, dtheta) of the second-branch case. At s = 1e3 it gives
V0 = 4.77, 38 times 1/(4 delta_m) = 0.126: the branch V0 > 1/(4 delta_m) of Eq. (94) (and
epsilon_o > 1 of Eq. 92), where the bound decays from V0 instead of rising to its limit."""
OFFSET_Q_SCALE = 1e3

CASES = {
    "paper": Scenario(motion={"duration": DURATION}),  # section 3.4: +20 % payload, oracle bounds
    "offset": Scenario(motion={"duration": DURATION, "initial_offset": OFFSET}).with_law(q_scale=OFFSET_Q_SCALE),
    "minus20": Scenario(motion={"duration": DURATION}, payload={"error": -0.2}),
    "interval_plus20": Scenario(motion={"duration": DURATION}).with_law(bounds="interval"),
    "interval_minus20": Scenario(motion={"duration": DURATION}, payload={"error": -0.2}).with_law(bounds="interval"),
}
PLANTS = {
    "sap": dict(plant={"kind": "sap"}),
    "exact_continuous": dict(plant={"kind": "exact"}, control={"sampling": "continuous"}),
    "exact_sampled": dict(plant={"kind": "exact"}, control={"sampling": "sampled"}),
}

V_RTOL = {"sap": 0.0, "exact_continuous": 1e-6, "exact_sampled": 0.0}
"""Relative tolerance of the V bound per plant. Exact continuous plant: the integrator's
target accuracy is 1e-8 (a relative local error measure on the state); V is quadratic in
the state, so its error is ~2e-8 relative; 1e-6 leaves a factor 50 for the accumulation
over the run, and still fails on any real violation (the measured margins are >= 1e-3
relative after t0). SAP and the sampled plant carry no guarantee, so the bound is
asserted as stated (rtol 0; the floating-point atol of check_lyapunov_log only covers
t0, where V = V_bound exactly)."""

BOUND_RTOL = 1e-9
"""Relative tolerance of alpha <= lambda_min(S) and ||L^T Omega|| <= alpha beta. Both sides
are computed from the same matrices by backward-stable factorizations; cond(I*) ~ 3e3
(eigenvalues 0.011-36, docs/theorem1.md) makes their round-off ~1e-12 relative."""

MASS_STEPS = np.arange(-4, 5)
"""k of the plate masses m~ (1 + k r / 4) at which the interval set is checked."""


def _analyse(key: tuple[str, str]) -> dict:
    """Runs one case on one plant and evaluates the bound functions at every logged state.

    Module-level so that a spawned worker can unpickle it.
    """
    from mami_drake.control.common import commanded_acceleration
    from mami_drake.mechanisms.parallel.dynamics import MamiModel
    from mami_drake.mechanisms.parallel.geometry import ModelParameters
    from mami_drake.simulation import simulate

    case, plant = key
    s = CASES[case].replace(**PLANTS[plant])
    res = simulate(s)
    log = res.log
    nominal = MamiModel(ModelParameters())
    m_nom = nominal.payload_mass
    if s.control.law.bounds == "interval":
        masses = m_nom * (1.0 + MASS_STEPS * s.control.law.relative_mass_uncertainty / 4.0)
    else:
        masses = np.array([m_nom * (1.0 + s.payload.error)])
    plants = [MamiModel(ModelParameters(plate_mass=float(m))) for m in masses]
    n = len(log["t"])
    lam_min_s = np.empty((len(masses), n))
    lt_omega = np.empty((len(masses), n))
    alpha_107 = np.empty(n)
    lam_sym = np.empty(n)
    sigma_norm = np.empty(n)
    for k in range(n):
        phidot = log["phidot"][k]
        step = nominal.step(log["phi"][k], phidot, hint=log["q"][k])
        desired = s.trajectory.evaluate(float(log["t"][k]))
        sigma = commanded_acceleration(step, desired, s.gains)
        sigma_norm[k] = np.linalg.norm(sigma)
        L = np.linalg.cholesky(step.inertia)
        for j, pm in enumerate(plants):
            I_true, N_true = pm.dynamics.evaluate(step.actual, phidot)
            dI = I_true - step.inertia
            dN = N_true - step.bias
            Iinv_L = np.linalg.solve(I_true, L)
            lam_min_s[j, k] = np.linalg.eigvalsh(L.T @ Iinv_L)[0]
            omega = -np.linalg.solve(I_true, dI @ sigma + dN)  # Eq. (73)
            lt_omega[j, k] = np.linalg.norm(L.T @ omega)
            if j == len(plants) - 1:
                # the paper's form (Eqs. 69-70, 107) with the true plant: I + Gamma, Gamma = -sym(I^-1 dI)
                IinvdI = np.linalg.solve(I_true, dI)
                m = np.eye(6) - 0.5 * (IinvdI + IinvdI.T)
                radii = np.sum(np.abs(m), axis=1) - np.abs(np.diag(m))
                alpha_107[k] = np.min(np.diag(m) - radii)
                lam_sym[k] = np.linalg.eigvalsh(m)[0]
    return dict(
        log=log,
        metrics=res.metrics,
        masses=masses,
        lam_min_s=lam_min_s,
        lt_omega=lt_omega,
        alpha_107=alpha_107,
        lam_sym=lam_sym,
        sigma_norm=sigma_norm,
    )


KEYS = [(c, p) for c in CASES for p in PLANTS]


@pytest.fixture(scope="module")
def runs() -> dict:
    # The expensive runs (exact continuous plant) first, so that the two workers finish together.
    order = sorted(KEYS, key=lambda k: k[1] != "exact_continuous")
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = dict(zip(order, pool.map(_analyse, order), strict=True))
    return results


def _ids(keys):
    return [f"{c}-{p}" for c, p in keys]


@pytest.mark.slow
@pytest.mark.parametrize("key", KEYS, ids=_ids(KEYS))
def test_v_bound_and_envelope_hold(runs, key):
    case, plant = key
    s = CASES[case]
    log = runs[key]["log"]
    check = check_lyapunov_log(log, s.gains, rtol=V_RTOL[plant])
    assert check.holds, check.as_dict()
    assert check.eps_envelope_holds, check.as_dict()
    # After t0 the margin is physical, not round-off: V stays a fixed fraction below the bound.
    c = lyapunov_constants(s.gains)
    t = log["t"]
    vb = v_bound(t, check.V0, t[0], c.delta_m)
    rel = (vb[1:] - log["V"][1:]) / vb[1:]
    late = t[1:] >= 0.1
    print(f"{case}-{plant}: min relative margin {rel.min():.3g} (t > 0: first sample {rel[0]:.3g}), "
          f"after 0.1 s {rel[late].min():.3g}; eps envelope margin {check.eps_envelope_margin:.3g} m")
    assert rel.min() > 0.0
    assert rel[late].min() > 1e-2
    # The logged V is the V of the logged errors (the controller's own P, Eq. 141).
    assert check.v_log_mismatch < 1e-12
    if plant == "exact_continuous":
        # Eq. (161) itself holds along the exact continuous run (finite differences at 1 ms
        # err by O(h^2 V''') ~ 1e-6 of V; the measured slack is >= 0.07).
        assert check.dvdt_margin > 0.0 and check.dvdt_fraction == 1.0, check.as_dict()


@pytest.mark.slow
@pytest.mark.parametrize("plant", list(PLANTS))
def test_offset_case_starts_on_the_second_branch_and_decays(runs, plant):
    s = CASES["offset"]
    c = lyapunov_constants(s.gains)
    check = check_lyapunov_log(runs[("offset", plant)]["log"], s.gains, rtol=V_RTOL[plant])
    # V0 > 1/(4 delta_m): the branch where the bound decays from V0 (measured 37.8 v_ult)
    assert check.V0 > 10.0 * c.v_ultimate
    assert check.V_max == pytest.approx(check.V0, rel=1e-9)  # V never rises above its start
    # after 1 s V has fallen below its own bound's value by a factor >= 5 (bound: 6.1 v_ult,
    # measured V: 0.84 v_ult on the exact plant)
    assert check.V_final < 0.2 * v_bound(s.motion.duration, check.V0, 0.0, c.delta_m)


@pytest.mark.slow
@pytest.mark.parametrize("key", KEYS, ids=_ids(KEYS))
def test_bound_functions_valid_at_every_step(runs, key):
    case, _ = key
    s = CASES[case]
    r = runs[key]
    alpha = r["log"]["alpha"]
    beta = r["log"]["beta"]
    assert np.all(alpha > 0.0) and np.all(beta >= 0.0)
    # Assumption 1 (weighted form): alpha <= lambda_min(S), S = L^T I^-1 L, for every plant of the set
    worst_s = np.min(r["lam_min_s"] - alpha[None, :] * (1.0 - BOUND_RTOL))
    assert worst_s >= 0.0, worst_s
    # Assumption 2: alpha beta >= ||L^T Omega||, Omega = -I^-1 (dI Sigma + dN) (Eq. 73)
    ab = alpha * beta
    worst_o = np.min(ab[None, :] * (1.0 + BOUND_RTOL) + 1e-12 - r["lt_omega"])
    assert worst_o >= 0.0, worst_o
    if s.control.law.bounds == "interval":
        np.testing.assert_allclose(alpha, 1.0 / (1.0 + s.control.law.relative_mass_uncertainty), rtol=1e-15)
        # the set's bounds are conservative, not void: the true plant uses a fraction of them
        true_k = 4 if s.payload.error > 0 else -4
        j = int(np.flatnonzero(MASS_STEPS == true_k)[0])
        busy = ab > 1e-9
        use = r["lt_omega"][j][busy] / ab[busy]
        print(f"{key}: ||L^T Omega|| / (alpha beta) of the true plant in [{use.min():.3f}, {use.max():.3f}]")
        assert 0.05 < np.max(use) < 1.0


@pytest.mark.slow
@pytest.mark.parametrize("case", ["paper", "minus20"])
def test_assumption_1_fails_in_the_paper_form_along_the_run(runs, case):
    # docs/paper-errata.md §3.8: with the paper's I + Gamma (Eqs. 69-70) the Gerschgorin alpha of Eq. (107)
    # is negative along the paper's run: the literal T^r would be positive feedback. Evaluated
    # with the oracle (true plant) at the weighted robust run's logged states (SAP, 1 s).
    r = runs[(case, "sap")]
    a107 = r["alpha_107"]
    lam = r["lam_sym"]
    msg = (
        f"alpha(Eq. 107) in [{a107.min():.3f}, {a107.max():.3f}], "
        f"lambda_min(sym(I + Gamma)) in [{lam.min():.3f}, {lam.max():.3f}]"
    )
    print(f"{case}: {msg}")
    assert np.all(a107 < 0.0), msg
    # and the Gerschgorin bound is not merely loose: the symmetric part itself is indefinite
    # somewhere along the run (then no alpha > 0 exists at all)
    assert lam.min() < 0.0, msg
    # whereas the weighted form's alpha is positive at the same states (Assumption 1 restored)
    assert np.all(r["lam_min_s"] > 0.5)


def test_offset_choice_is_on_the_second_branch():
    # The numbers behind OFFSET: V0 = x0^T P x0 / 2 with x0 = (eps0, 0), eps0 = (u0 - u_d, u0 - u_d):
    # the plate is displaced and the small joints are at nominal, so e = e_bar at t0.
    c = lyapunov_constants(CASES["offset"].gains)
    eps0 = np.array(OFFSET * 2)
    x0 = np.concatenate([eps0, np.zeros(6)])
    v0 = float(c.lyapunov_value(x0))
    assert v0 / c.v_ultimate == pytest.approx(37.785, rel=1e-3)
    # at the default s = 2e4 the same offset would be 20x further out (V scales with s)
    assert lyapunov_constants(Scenario().gains).lyapunov_value(x0) == pytest.approx(20.0 * v0, rel=1e-12)
    assert math.isfinite(v0)


# ------------------------------------------------------------------ mami-drake check


def _synthetic_log(v_factor: float):
    """A log whose V is v_factor times its bound at t > 0 (decaying from V0 = 20 v_ult)."""
    g = Scenario().gains
    c = lyapunov_constants(g)
    t = np.linspace(0.0, 0.5, 51)
    x0 = np.zeros(12)
    x0[0] = 1.0
    x0 *= math.sqrt(20.0 * c.v_ultimate / c.lyapunov_value(x0))
    vb = v_bound(t, c.lyapunov_value(x0), 0.0, c.delta_m)
    scale = np.sqrt(vb / c.lyapunov_value(x0))
    scale[1:] *= math.sqrt(v_factor)
    xs = scale[:, None] * x0
    return {"t": t, "eps": xs[:, :6], "eps_dot": xs[:, 6:]}


def test_cli_check_prints_margins_and_exit_codes(tmp_path, capsys):
    from mami_drake.cli import CHECK_VIOLATED_EXIT, main

    good = tmp_path / "good.npz"
    np.savez(good, **_synthetic_log(0.5))
    assert main(["check", str(good)]) == 0
    out = capsys.readouterr().out
    assert "V bound (Eq. 94)" in out and "eps envelope" in out and "holds" in out
    bad = tmp_path / "violating.npz"
    np.savez(bad, **_synthetic_log(1.5))  # V = 1.5 x its bound after t0
    assert main(["check", str(bad)]) == CHECK_VIOLATED_EXIT
    assert "VIOLATED" in capsys.readouterr().out
    # the same log checked with another s is another V: the options reach the check
    assert main(["check", str(bad), "--q-scale", "2e3"]) in (0, CHECK_VIOLATED_EXIT)
    assert "s = 2000" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("content", "args", "message"),
    [
        (b"not a zip", [], "not an .npz archive"),
        (None, [], "no such file"),
        ("missing_eps", [], "no field 'eps'"),
        ("ok", ["--lambdas", "1,2"], "expected 6 comma-separated numbers"),
        ("ok", ["--q-scale", "-3"], "q_scale"),
    ],
)
def test_cli_check_bad_input_one_line_exit_2(tmp_path, capsys, content, args, message):
    from mami_drake.cli import main

    path = tmp_path / "log.npz"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content == "missing_eps":
        np.savez(path, t=np.arange(3.0))
    elif content == "ok":
        np.savez(path, **_synthetic_log(0.5))
    assert main(["check", str(path), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
