"""The 1 kHz period's cost: the compiled kernel alone, the update through Drake's System API, and
the floors they meet, interleaved in one process (issue "Fast enough to run a real stage",
Deliver 1).

Run by hand (not a test; the numbers are timings on a shared host)::

    .venv/bin/python benchmarks/bench_period.py [--rounds 7] [--duration 0.3] [--replay 3]

What is timed, each over every period of a ``--duration`` paper run (SAP at 1 ms, +20 %
payload; the states, desired motion and time of each period read from that run's log), in
``--rounds`` rounds, every case of a round interleaved period by period with the others so the
host's load falls on all of them alike; reported: the median over all calls [us] and, per
round, its median, so a drift shows:

- ``robust kernel``: the robust law's compiled period (``SampledMamiController``'s
  ``_control_period_into``: the model step with both closures, T^s + T^r with oracle bounds,
  V, the clipped actuation and the diagnostics written in place), called from Python with the
  controller's twelve arguments, as the update callback calls it;
- ``adaptive kernel``: the adaptive law's period with its payload estimator and hold
  compensation (three model steps, two law evaluations), its memory carried period to period;
- ``empty njit, 12 args``: a compiled function with the same twelve arguments that returns 0:
  the Python-to-numba call alone, the floor under a kernel called from Python;
- ``111 allocations, 12 args``: the same call making and freeing as many heap arrays (6 floats
  each) as the robust period does per call (counted by bench_period_allocations.py), with no
  other work: what the period's allocations cost by themselves (numba's ``NRT_MemInfo_alloc``,
  ``malloc``, ``free`` and the reference counts around each);
- ``64 sincos pairs, 12 args``: the same call computing as many (sin, cos) pairs as the robust
  period does on the paper run: 10 per closure residual (the plate's yaw and three angles of
  each leg) times 5 residuals (the actual closure converges in one Newton iteration from the
  measured q, the virtual one in two: 2 + 3), 4 for the warm start from q and 10 for the tree
  dynamics (one per joint turn, cached by joint), with no other work;
- ``robust update (System API)``: ``CalcForcedDiscreteVariableUpdate`` then
  ``SetDiscreteState`` on the controller's own context, its inputs fixed to the period's logged
  values (as a robot's loop calls it, bench_controller.robot_loop);
- ``trivial LeafSystem update``: the same two calls on bench_controller.TrivialController (the
  controller's ports and discrete state; its update reads both inputs and copies the logged
  torque: no computation);
- ``trivial + empty njit``: that trivial system whose update also calls the empty compiled
  function with the controller's twelve arguments (its two inputs, its three state vectors):
  the smallest thing that runs compiled code from a Python LeafSystem's update, the floor
  under the controller's update.

With ``--before PACKAGE`` the same kernel and System-API cases also run on another copy of the
package importable as ``PACKAGE`` (e.g. the previous commit's ``mami_drake`` renamed: see
docs/compiled_kernels.md), interleaved with these in the same process, so before / after is a
ratio measured side by side. Each package keeps its own numba cache directory.

With ``--replay N`` also the paper run over its replay (bench_controller.py section 3: the same
SAP plant driven by the run's logged torques, no controller, no logger; interleaved pairs,
median ratio), for the compiled backend, and its floor: the same run with the controller's
kernel replaced by a compiled lookup of the run's own torques (bench_controller.framework_floor:
the controller system, its ports, the desired motion and the loggers, without the law).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time

import numpy as np
from bench_controller import TrivialController, _diagnostics_rows, _velocities, applied_table, replay_time
from bench_model_step import machine_info
from numba import njit

from mami_drake.simulation import Scenario, simulate


@njit
def empty_period(MF, MI, LF, LI, t, xs, desired, ahead, noise, actuation, diagnostics, memory):
    """The kernel's signature, no work: the Python-to-numba call alone."""
    return 0


ALLOCATIONS = 111  # the robust period's heap arrays per call (benchmarks/bench_period_allocations.py)


@njit
def allocating_period(MF, MI, LF, LI, t, xs, desired, ahead, noise, actuation, diagnostics, memory):
    """The kernel's signature and its allocations, no arithmetic: ALLOCATIONS arrays of 6 floats
    made and freed one after another (each read once, so none is optimized away)."""
    s = 0.0
    for i in range(ALLOCATIONS):
        a = np.empty(6)
        a[0] = xs[i % xs.size]
        s += a[0]
    actuation[0] = s
    return 0


SINCOS = 64  # the robust period's (sin, cos) pairs per call on the paper run (see the docstring)


@njit
def trigonometric_period(MF, MI, LF, LI, t, xs, desired, ahead, noise, actuation, diagnostics, memory):
    """The kernel's signature and its trigonometry, no other work: SINCOS (sin, cos) pairs of
    distinct angles (each result used, so none is optimized away)."""
    s = 0.0
    a = xs[0]
    for _ in range(SINCOS):
        s += math.cos(a) + math.sin(a)
        a += 0.01
    actuation[0] = s
    return 0


class TrivialWithNjit(TrivialController):
    """TrivialController whose update also calls :func:`empty_period` with the controller's
    twelve arguments (its inputs and its state vectors)."""

    def __init__(self, controller, **kwargs):
        super().__init__(controller, **kwargs)
        self._args = controller.kernel
        self._zero = np.zeros(controller._n)

    def _update(self, context, discrete_state) -> None:
        xs = self.state_input.Eval(context)
        desired = self.desired_input.Eval(context)
        ahead = desired if self.desired_ahead_input is None else self.desired_ahead_input.Eval(context)
        value = discrete_state.get_mutable_value
        MF, MI, LF, LI = self._args
        empty_period(MF, MI, LF, LI, context.get_time(), xs, desired, ahead, self._zero, value(self._i_act),
                     value(self._i_diag), value(self._i_act))


def load() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _system_case(system, states, desired, times, ahead=None):
    """A closure timing one System-API update of ``system`` at period k [s]."""
    ctx = system.CreateDefaultContext()
    ports = [system.state_input.FixValue(ctx, states[0]), system.desired_input.FixValue(ctx, desired[0])]
    if system.desired_ahead_input is not None:
        ports.append(system.desired_ahead_input.FixValue(ctx, desired[0] if ahead is None else ahead[0]))
    system.ExecuteInitializationEvents(ctx)
    ds = system.AllocateDiscreteVariables()
    clock = time.perf_counter

    def call(k):
        ctx.SetTime(times[k])
        ports[0].GetMutableData().set_value(states[k])
        ports[1].GetMutableData().set_value(desired[k])
        t0 = clock()
        system.CalcForcedDiscreteVariableUpdate(ctx, ds)
        ctx.SetDiscreteState(ds)
        return clock() - t0

    return call


def _kernel_case(controller, states, desired, ahead, times, fn=None):
    """A closure timing one call of the controller's compiled period (or ``fn`` with its
    arguments) at period k, its memory carried from the previous call (reset at k = 1)."""
    MF, MI, LF, LI = controller.kernel
    kernel = controller._control_period_into if fn is None else fn
    n = controller._n
    from mami_drake.control.period import diagnostics_size

    act, diag = np.zeros(n), np.zeros(diagnostics_size(MI, LI))
    mem = np.zeros(controller.memory_size)
    noise = np.zeros(n)
    clock = time.perf_counter

    def call(k):
        if k == 1:
            mem[:] = 0.0
        xs, d, a = states[k], desired[k], ahead[k]
        t = float(times[k])
        t0 = clock()
        status = kernel(MF, MI, LF, LI, t, xs, d, a, noise, act, diag, mem)
        t1 = clock()
        assert status == 0
        return t1 - t0

    return call


def _controllers(pkg: str, duration: float):
    """The robust and the adaptive SampledMamiController of package ``pkg`` for the paper run
    (built with that package's numba cache directory in numba's config)."""
    import importlib

    import numba

    saved = numba.config.CACHE_DIR  # a package's import points numba's cache at its own directory
    jit = importlib.import_module(f"{pkg}.kernels.jit")
    numba.config.CACHE_DIR = str(jit.CACHE_DIRECTORY)
    try:
        Sc = importlib.import_module(f"{pkg}.simulation").Scenario
        make = importlib.import_module(f"{pkg}.controller").make_controller
        importlib.import_module(f"{pkg}.warmup").warm_up(laws=["robust", "adaptive"])
        paper = Sc(motion={"duration": duration})
        # Hold compensation needs a hold (the SAP step shorter than the control period), as in
        # bench_controller.py section 2; the kernel's cost does not depend on the plant's step.
        adaptive = paper.with_law("adaptive").replace(plant={"time_step": 5e-4})
        robust = make(paper).law  # the SampledMamiController (the LeafSystem) inside
        adapt = make(adaptive).law
    finally:
        numba.config.CACHE_DIR = saved
    assert robust.backend == "compiled" and adapt.backend == "compiled" and adapt.hold is not None
    return robust, adapt


def period_cases(duration: float, before: str | None = None):
    paper = Scenario(motion={"duration": duration})
    log = simulate(paper).log
    nominal = paper.models()[0]
    traj = paper.trajectory
    states = np.ascontiguousarray(np.column_stack([log["q"], _velocities(nominal, log)]))
    times = np.asarray(log["t"], dtype=float)
    desired = np.ascontiguousarray([traj.evaluate(t, nominal.home_pose) for t in times])
    hold = paper.control.period  # hold compensation: the law at the middle of the hold
    ahead = np.ascontiguousarray([traj.evaluate(t + 0.5 * hold, nominal.home_pose) for t in times])
    robust, adapt = _controllers("mami_drake", duration)
    table = applied_table(paper, log)
    kw = dict(actuation=table, diagnostics=_diagnostics_rows(robust, log), period=paper.control.period, offset=0.0)
    trivial = TrivialController(robust, **kw)
    trivial_njit = TrivialWithNjit(robust, **kw)
    cases = {
        "robust kernel": _kernel_case(robust, states, desired, desired, times),
        "adaptive kernel (estimator, hold comp.)": _kernel_case(adapt, states, desired, ahead, times),
        "empty njit, 12 args": _kernel_case(robust, states, desired, desired, times, fn=empty_period),
        f"{ALLOCATIONS} allocations, 12 args": _kernel_case(robust, states, desired, desired, times,
                                                         fn=allocating_period),
        f"{SINCOS} sincos pairs, 12 args": _kernel_case(robust, states, desired, desired, times,
                                                      fn=trigonometric_period),
        "robust update (System API)": _system_case(robust, states, desired, times),
        "trivial LeafSystem update": _system_case(trivial, states, desired, times),
        "trivial + empty njit": _system_case(trivial_njit, states, desired, times),
    }
    if before:
        robust_b, adapt_b = _controllers(before, duration)
        cases["robust kernel [before]"] = _kernel_case(robust_b, states, desired, desired, times)
        cases["adaptive kernel [before]"] = _kernel_case(adapt_b, states, desired, ahead, times)
        cases["robust update (System API) [before]"] = _system_case(robust_b, states, desired, times)
    return cases, times.size


def run_rounds(cases: dict, periods: int, rounds: int):
    for call in cases.values():  # warm: compile the empty function, touch every path
        for k in range(1, min(periods, 20)):
            call(k)
    per_round = {name: [] for name in cases}
    every = {name: [] for name in cases}
    for _ in range(rounds):
        got = {name: [] for name in cases}
        for k in range(1, periods):
            for name, call in cases.items():
                got[name].append(call(k))
        for name, v in got.items():
            per_round[name].append(1e6 * statistics.median(v))
            every[name].extend(v)
    return {name: 1e6 * np.array(v) for name, v in every.items()}, per_round


def replay_ratios(duration: float, repeats: int) -> tuple[float, float]:
    """(paper run / replay, the same run with its kernel replaced by a compiled lookup of the
    run's torques / replay): medians of interleaved pairs (bench_controller.framework_floor)."""
    from bench_controller import framework_floor

    paper = Scenario(motion={"duration": duration})
    log = simulate(paper).log
    ratios = []
    for _ in range(repeats):
        ratios.append(simulate(paper).wall_time / replay_time(paper, log))
    return statistics.median(ratios), framework_floor(paper, log, repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--duration", type=float, default=0.3)
    ap.add_argument("--replay", type=int, default=0, help="paper-run / replay pairs (0: skip)")
    ap.add_argument("--replay-duration", type=float, default=2.0)
    ap.add_argument("--before", default=None, help="another copy of the package, by its import name")
    args = ap.parse_args()
    print(machine_info())
    print(f"command:  python {' '.join(sys.argv)}")
    import mami_drake

    print(f"package:  {os.path.dirname(mami_drake.__file__)} (the code timed)")
    print(f"load before: {load()}")
    cases, periods = period_cases(args.duration, args.before)
    every, per_round = run_rounds(cases, periods, args.rounds)
    print(f"load after:  {load()}")
    print(f"\n{periods - 1} periods x {args.rounds} rounds, interleaved period by period [us]:")
    print(f"   {'case':42s} {'median':>7s} {'p90':>7s} {'p99':>7s}   per-round medians")
    for name, v in every.items():
        rounds = " ".join(f"{x:5.1f}" for x in per_round[name])
        print(f"   {name:42s} {np.median(v):7.2f} {np.percentile(v, 90):7.2f} {np.percentile(v, 99):7.2f}   {rounds}")
    med = {name: float(np.median(v)) for name, v in every.items()}
    print("\nratios of medians (one run):")
    print(f"   robust kernel / empty njit call            {med['robust kernel'] / med['empty njit, 12 args']:6.2f}")
    alloc = med[f"{ALLOCATIONS} allocations, 12 args"] - med["empty njit, 12 args"]
    print(f"   {ALLOCATIONS} allocations alone (over the empty call)      {alloc:6.2f} us "
          f"({alloc / (med['robust kernel'] - med['empty njit, 12 args']):.0%} of the robust kernel's own time)")
    trig = med[f"{SINCOS} sincos pairs, 12 args"] - med["empty njit, 12 args"]
    print(f"   {SINCOS} sincos pairs alone (over the empty call)       {trig:6.2f} us "
          f"({trig / (med['robust kernel'] - med['empty njit, 12 args']):.0%} of the robust kernel's own time)")
    print(f"   robust update / trivial update             "
          f"{med['robust update (System API)'] / med['trivial LeafSystem update']:6.2f}")
    print(f"   robust update / trivial + empty njit       "
          f"{med['robust update (System API)'] / med['trivial + empty njit']:6.2f}")
    print(f"   robust update - trivial + empty njit       "
          f"{med['robust update (System API)'] - med['trivial + empty njit']:6.2f} us (vs robust kernel - empty "
          f"njit {med['robust kernel'] - med['empty njit, 12 args']:.2f} us)")
    if args.before:
        ratio = med["robust kernel [before]"] / med["robust kernel"]
        print(f"   before / after, robust kernel              {ratio:6.2f}")
        print(f"   before / after, adaptive kernel            "
              f"{med['adaptive kernel [before]'] / med['adaptive kernel (estimator, hold comp.)']:6.2f}")
        print(f"   before / after, robust update (System API) "
              f"{med['robust update (System API) [before]'] / med['robust update (System API)']:6.2f}")
    if args.replay:
        run, trivial = replay_ratios(args.replay_duration, args.replay)
        print(f"\npaper run ({args.replay_duration} s, compiled) / its replay: {run:.2f}; the same run with the "
              f"kernel replaced by a compiled lookup of its torques / replay: {trivial:.2f} ({args.replay} "
              f"interleaved pairs each; load {load()})")


if __name__ == "__main__":
    main()
