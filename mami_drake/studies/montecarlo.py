"""Monte Carlo verification of Corollary 1 over the payload uncertainty and initial errors.

Each run draws a payload error uniform in [-R, R] (R = 0.2: the paper's +-20 %) and an
initial plate offset uniform in [-max, max] per axis, runs the scenario (weighted robust
controller by default) and checks its log with :func:`~mami_drake.analysis.check_lyapunov_log`:
V under its bound (Eq. 94) and ||eps|| under its envelope (Corollary 1).

Every run goes through :func:`~mami_drake.simulation.simulate`, the pipeline of every study
(scenario -> diagram -> run): the same up-front checks (initial offset, workspace, singular
poses, planned torque), the same payload step (``payload_step_time``), the same seeded noise.
The runs are split into chunks, each chunk a task of the study runner
(:mod:`mami_drake.studies.runner`: in this process, on an embedded Dask ``LocalCluster``, or on
the cluster at ``scheduler``). The planned motion is the same for every run, so it is checked
once, before any run (:func:`run_montecarlo` refuses a motion no run could follow).

Reproducibility: run i draws from ``np.random.default_rng(SeedSequence(seed, spawn_key=(i,)))``,
a stream fixed by (master seed, run index) alone, and its encoder noise (if any) is seeded by
:func:`run_seed` of the same pair. So a seed gives identical results whatever the engine, the
number of workers or the chunking.

Partial results: with ``journal=PATH`` every finished run is one line of PATH (JSON lines, see
:class:`~mami_drake.studies.runner.Journal`), written as its chunk finishes; ``resume=True``
keeps the runs PATH holds and runs only the others (the result is the uninterrupted run's).
Both plants are supported.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mami_drake.simulation import Scenario
from mami_drake.studies.comparison import scenario_dict
from mami_drake.studies.runner import RUN_ERRORS, Journal, engine, failure_text

__all__ = [
    "MonteCarloResult",
    "draw_run",
    "evaluate_run",
    "run_montecarlo",
    "run_scenario",
    "run_seed",
    "write_montecarlo",
]

DEFAULT_MAX_OFFSET = (0.005, 0.005, 0.01)
"""Initial offsets (dx [m], dy [m], dtheta [rad]) are drawn uniformly in +-these. At the default
s = 2e4 a 5 mm offset already gives V0 ~ 3, i.e. 25 x 1/(4 delta_m): both branches of Eq. (94)
are sampled (offsets near zero start inside {V <= 1/(4 delta_m)})."""


def run_seed(seed: int, index: int) -> int:
    """The 32-bit seed of run ``index`` under master ``seed`` (independent of the chunking)."""
    return int(np.random.SeedSequence(int(seed), spawn_key=(int(index),)).generate_state(1)[0])


def draw_run(
    seed: int, index: int, payload_range: float, max_offset
) -> tuple[float, tuple[float, float, float]]:
    """(payload_error, initial_offset) of run ``index``: uniform draws from its own stream."""
    rng = np.random.default_rng(run_seed(seed, index))
    payload = float(rng.uniform(-payload_range, payload_range))
    m = np.asarray(max_offset, dtype=float)
    offset = tuple(float(v) for v in rng.uniform(-m, m))
    return payload, offset


@dataclass
class MonteCarloResult:
    """Outcome of :func:`run_montecarlo`.

    Attributes:
        runs: one dict per run, ordered by index: index, seed, payload_error, initial_offset,
            inside (V bound and envelope both held), failed (text if the run raised),
            the check's margins, and t / eps_norm / envelope arrays for the figure.
        fraction_inside: fraction of runs with ``inside`` (failed runs count as outside).
        worst_envelope_margin: min over runs of min_k (envelope - ||eps||) [m, rad] (raw; at
            t0 it is >= 0 analytically, since ||eps0|| <= sqrt(2 V0 / lambda_min(P))).
        worst_relative_margin: min over runs of min_{k >= 1} (V_bound - V) / V_bound: the
            physical margin of Eq. (94) (at t0 the bound equals V0 exactly).
        worst_envelope_relative_margin: the same for the envelope, min_{k >= 1} of
            (envelope - ||eps||) / envelope.
    """

    seed: int
    n_runs: int
    payload_range: float
    max_offset: tuple[float, float, float]
    scenario: dict
    runs: list[dict] = field(default_factory=list)
    fraction_inside: float = 0.0
    worst_envelope_margin: float = float("nan")
    worst_relative_margin: float = float("nan")
    worst_envelope_relative_margin: float = float("nan")
    wall_time_s: float = 0.0

    def summary(self) -> dict:
        """Everything but the per-run arrays (JSON-serializable)."""
        d = asdict(self)
        arrays = ("t", "eps_norm", "envelope")
        d["runs"] = [{k: v for k, v in r.items() if k not in arrays} for r in self.runs]
        return d


# ----------------------------------------------------------------------------- workers


def run_scenario(base: Scenario, seed: int, index: int, payload_range: float, max_offset) -> Scenario:
    """The scenario of run ``index``: ``base`` with its drawn payload error and initial offset,
    seeded by :func:`run_seed` (the seed of its encoder noise, if any)."""
    payload, offset = draw_run(seed, index, payload_range, max_offset)
    return base.replace(payload={"error": payload}, motion={"initial_offset": list(offset)}, seed=run_seed(seed, index))


def evaluate_run(log: dict, scenario: Scenario) -> dict:
    """One run's Theorem 1 check (V bound and envelope), its margins and its figure arrays."""
    from mami_drake.analysis import check_lyapunov_log, eps_envelope, lyapunov_constants, v_bound

    check = check_lyapunov_log(log, scenario.gains)
    c = lyapunov_constants(scenario.gains)
    t = log["t"]
    eps_norm = np.linalg.norm(log["eps"], axis=1)
    env = eps_envelope(t, check.V0, t[0], c)
    vb = v_bound(t, check.V0, t[0], c.delta_m)
    d = check.as_dict()
    from mami_drake.verification.certificate import certificate_record

    d["certificate"] = certificate_record(log, scenario)  # docs/certificate.md
    d.update(
        inside=bool(check.holds and check.eps_envelope_holds),
        relative_margin=float(np.min((vb[1:] - log["V"][1:]) / vb[1:])),
        envelope_relative_margin=float(np.min((env[1:] - eps_norm[1:]) / env[1:])),
        peak_position_error=float(np.max(np.linalg.norm(log["e"][:, :2], axis=1))),
        t=t,
        eps_norm=eps_norm,
        envelope=env,
    )
    return d


def _run_one(base: Scenario, seed: int, index: int, payload_range: float, max_offset) -> dict:
    """Run ``index`` through :func:`~mami_drake.simulation.simulate` (every up-front check, the
    payload step, the seeded noise), or why it could not finish."""
    from mami_drake.simulation import simulate

    s = run_scenario(base, seed, index, payload_range, max_offset)
    head = dict(index=index, seed=s.seed, payload_error=s.payload.error, initial_offset=list(s.motion.initial_offset))
    try:
        result = simulate(s)
    except RUN_ERRORS as exc:  # a run that cannot finish is reported, not fatal
        return dict(head, inside=False, failed=failure_text(exc))
    d = evaluate_run(result.log, s)
    d.update(head, failed=None)
    return d


def _run_chunk(base: Scenario, seed: int, indices: list[int], payload_range: float, max_offset) -> list[dict]:
    """The runs ``indices``, one after the other (in a worker process)."""
    return [_run_one(base, seed, i, payload_range, max_offset) for i in indices]


# ----------------------------------------------------------------------------- driver


@dataclass(frozen=True)
class _ChunkTask:
    """A picklable call of :func:`_run_chunk` on one chunk of run indices."""

    base: Scenario
    seed: int
    payload_range: float
    max_offset: tuple

    def __call__(self, indices: list[int]) -> list[dict]:
        return _run_chunk(self.base, self.seed, indices, self.payload_range, self.max_offset)


def run_montecarlo(
    base: Scenario | None = None,
    *,
    runs: int,
    seed: int = 0,
    processes: int | None = None,
    scheduler: str | None = None,
    payload_range: float = 0.2,
    max_offset=DEFAULT_MAX_OFFSET,
    chunk_size: int | None = None,
    progress: bool = True,
    journal: str | Path | None = None,
    resume: bool = False,
) -> MonteCarloResult:
    """``runs`` random runs of ``base`` (payload error and initial offset drawn per run).

    Args:
        processes: local Dask workers (None: one per core; 1 without ``scheduler``: in this
            process); ignored with ``scheduler``.
        scheduler: the address of an existing Dask scheduler (``tcp://host:8786``).
        chunk_size: runs per task (run one after the other; default: up to 8, with at
            least four tasks per worker of the cluster). Results do not depend on it.
        journal: a JSON-lines file that receives every run as it finishes.
        resume: keep the runs ``journal`` already holds (it must hold this study: same scenario,
            seed, runs, payload range and offsets) and run the others.

    Raises:
        ValueError: runs < 1, processes < 1, payload_range outside [0, 1), a negative or
            non-finite max_offset, a law without Theorem 1's augmented error, a resume of
            another study.
        ClosureError, NearSingularMotion, InfeasibleMotion: the planned motion leaves the
            workspace, passes near a singular pose or needs more torque than the limits allow
            (:func:`~mami_drake.simulation.check_motion`, before any run).
    """
    base = base or Scenario()
    if not (isinstance(runs, int) and runs >= 1):
        raise ValueError(f"runs must be a positive integer, got {runs!r}")
    if processes is not None and (isinstance(processes, bool) or not (isinstance(processes, int) and processes >= 1)):
        raise ValueError(f"processes must be a positive integer, got {processes!r}")
    if not (0.0 <= payload_range < 1.0):
        raise ValueError(f"payload_range must be in [0, 1), got {payload_range!r}")
    mo = np.asarray(max_offset, dtype=float)
    if mo.shape != (3,) or not np.all(np.isfinite(mo)) or np.any(mo < 0):
        raise ValueError(f"max_offset must be 3 finite non-negative numbers, got {max_offset!r}")
    if not base.control.law.augmented_error_law:
        raise ValueError(f"the Monte Carlo checks Theorem 1, which the {base.control.law.name} law does not claim")
    max_offset = tuple(float(v) for v in mo)
    from mami_drake.simulation import check_motion

    # One planned motion for every run: refused here, naming the cause, not once per run.
    check_motion(base)
    params = dict(scenario=scenario_dict(base), seed=int(seed), runs=runs, payload_range=float(payload_range),
                  max_offset=list(max_offset))
    start = time.perf_counter()
    book = Journal(journal, "montecarlo", params, resume=resume) if journal is not None else None
    try:
        done: dict[int, dict] = dict(book.done) if book else {}
        todo = [i for i in range(runs) if i not in done]

        def finished(_k, chunk):
            for d in chunk:
                done[d["index"]] = d
                if book:
                    book.record(d["index"], d)

        # no cluster for a study that has at most one run left
        with engine(processes=1 if len(todo) <= 1 and scheduler is None else processes,
                    scheduler=scheduler) as eng:
            size = chunk_size or max(1, min(8, -(-len(todo) // (4 * eng.workers))))
            chunks = [todo[k : k + size] for k in range(0, len(todo), size)]
            eng.map(
                _ChunkTask(base, seed, payload_range, max_offset), chunks, progress=progress, desc="monte carlo",
                unit="run", count=len, initial=len(done), on_result=finished,
            )
    finally:
        if book:
            book.close()
    ordered = [done[i] for i in range(runs)]
    ok = [r for r in ordered if not r.get("failed")]

    def worst(key):
        return float(min(r[key] for r in ok)) if ok else float("nan")

    return MonteCarloResult(
        seed=int(seed),
        n_runs=runs,
        payload_range=float(payload_range),
        max_offset=max_offset,
        scenario=scenario_dict(base),
        runs=ordered,
        fraction_inside=float(np.mean([bool(r["inside"]) for r in ordered])),
        worst_envelope_margin=worst("eps_envelope_margin"),
        worst_relative_margin=worst("relative_margin"),
        worst_envelope_relative_margin=worst("envelope_relative_margin"),
        wall_time_s=time.perf_counter() - start,
    )


def _controller_text(scenario: dict) -> str:
    c = scenario["control"]["law"]
    text = {"robust": "robust controller", "adaptive": "adaptive controller"}.get(c["law"], f"{c['law']} controller")
    if c.get("form") == "paper":
        text += " (paper's form)"
    if c.get("bounds"):
        text += f", {c['bounds']} bounds"
    return text


def _plant_text(scenario: dict) -> str:
    rate = 1.0 / scenario["control"]["period"]
    if scenario["plant"]["kind"] == "exact":
        return f"exact plant, {rate:g} Hz controller"
    return f"SAP plant h = {scenario['plant']['time_step']:g} s, {rate:g} Hz controller"


def _offset_text(max_offset) -> str:
    dx, dy, dth = max_offset
    return f"{1e3 * dx:g} mm, {1e3 * dy:g} mm, {dth:g} rad"


def write_montecarlo(result: MonteCarloResult, out_dir: str | Path) -> list[Path]:
    """DIR/montecarlo.json (summary), DIR/montecarlo.md and DIR/montecarlo_envelopes.png."""
    from mami_drake.viz.plotting import envelope_ensemble_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    js = out / "montecarlo.json"
    js.write_text(json.dumps(result.summary(), indent=2, default=float))
    ok = [r for r in result.runs if not r.get("failed")]
    fig = envelope_ensemble_figure(
        [dict(t=r["t"], eps_norm=r["eps_norm"], envelope=r["envelope"], inside=r["inside"]) for r in ok],
        out / "montecarlo_envelopes.png",
        title=(
            f"{_controller_text(result.scenario)}, {_plant_text(result.scenario)}\n"
            f"{result.n_runs} runs, payload error U(±{result.payload_range:.0%}), "
            f"offsets U(±{_offset_text(result.max_offset)}), "
            f"seed {result.seed}: {result.fraction_inside:.1%} inside"
        ),
    )
    failed = [r for r in result.runs if r.get("failed")]
    lines = [
        "# Monte Carlo of Corollary 1",
        "",
        f"- runs: {result.n_runs} (seed {result.seed}), {len(failed)} failed",
        f"- payload error uniform in +-{result.payload_range:.0%}; "
        f"initial offset uniform in +-{result.max_offset}",
        f"- fraction inside the envelope (V bound and ||eps|| envelope at every sample): "
        f"{result.fraction_inside:.4f}",
        f"- worst envelope margin: {result.worst_envelope_margin:.4g} m (raw, over all samples)",
        f"- worst relative V margin after t0: {result.worst_relative_margin:.4g}",
        f"- worst relative envelope margin after t0: {result.worst_envelope_relative_margin:.4g}",
        f"- certificate, a posteriori (docs/certificate.md): {_count_status(ok, 'holds')} hold, "
        f"{_count_status(ok, 'violated')} violated, {_count_status(ok, 'hypothesis failed')} hypothesis failed, "
        f"{_count_status(ok, 'log inconsistent')} log inconsistent, "
        f"{_count_status(ok, 'not applicable')} not applicable",
        "",
    ] + [f"- run {r['index']} failed: {r['failed']}" for r in failed]
    md = out / "montecarlo.md"
    md.write_text("\n".join(lines) + "\n")
    return [js, md, fig]


def _count_status(rows, status: str) -> int:
    """How many runs' certificates have ``status`` (a record without one, "not computed", counts as
    not applicable)."""
    def of(r):
        c = r.get("certificate", {})
        return c.get("status", "not applicable" if c.get("holds") is None else
                     ("holds" if c["holds"] else "violated"))
    return sum(of(r) == status for r in rows)
