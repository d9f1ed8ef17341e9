"""The controller's cost per stage, before (the Python reference) and after (the compiled kernel),
inside the loop, and the paper run against its own torques replayed open loop.

Run by hand, in one process (ratios, not absolute times, are what carry across machines)::

    .venv/bin/python benchmarks/bench_controller.py [--repeats 7] [--duration 2.0]

Reported:

1. Per stage, one call at a mid-motion state (median of timed blocks, hot caches): the model
   step (both closures, task terms, I*, N), the law with its bounds, and the whole period
   (estimator, hold compensation where the law has them), Python vs compiled.
2. Inside the loop, over whole runs: the controller's computation per period (the kernel
   call, which writes the new discrete state in place) and the whole Python callback (the
   port reads and the kernel), median, p99 and p99.9; beside them the same percentiles of a
   fixed 20 us busy-wait on the same host (its noise floor: a tail percentile of the
   controller cannot be told apart below it).
3. The paper run (SAP at 1 ms, weighted robust controller, +20 % payload, every logger)
   against the same SAP plant driven open loop by that run's logged torques through a C++
   ``TrajectorySource`` (the replay baseline: same motion, so the same plant cost). Runs are
   interleaved (run, replay, run, replay, ...) and the median of the pairwise ratios reported,
   which cancels the host's slow drifts. For the three controller backends.
4. The exact plant: a 2 s run's wall time per backend, and the derivative evaluations.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from bench_model_step import machine_info  # benchmarks/ is on sys.path when run as a script

from mami_drake.control.laws import Adaptive, Robust
from mami_drake.control.sampled import SampledMamiController
from mami_drake.kernels import compiled as K
from mami_drake.mechanisms import load_mechanism
from mami_drake.simulation import Scenario, initial_closure, simulate
from mami_drake.trajectories import TrajectoryParameters
from mami_drake.warmup import warm_up


def per_call(fn, *, block: int = 2000, blocks: int = 7) -> float:
    """Median over ``blocks`` of the mean time per call of ``block`` calls [us]."""
    fn()
    out = []
    for _ in range(blocks):
        start = time.perf_counter()
        for _ in range(block):
            fn()
        out.append((time.perf_counter() - start) / block)
    return 1e6 * statistics.median(out)


def stages() -> list[tuple[str, float, float]]:
    nominal = Scenario().models()[0]
    true = nominal.with_payload_mass(1.2 * nominal.payload_mass)
    phi = np.array([0.05, -0.03, 0.02, 0.01, -0.01, 0.005])
    phidot = np.array([0.3, -0.2, 0.25, 0.1, -0.1, 0.05])
    rs = nominal.reduced_state(phi, phidot)
    xs = np.concatenate([rs.solution.q, rs.v])
    desired = TrajectoryParameters().evaluate(0.3, nominal.home_pose)
    ahead = TrajectoryParameters().evaluate(0.3005, nominal.home_pose)
    rows = []
    robust = SampledMamiController(settings=Robust(), model=nominal, true_model=true, period=1e-3)
    kernel = nominal.compiled_kernel()
    y0 = kernel.y_from_positions(rs.solution.q)
    MF, MI, LF, LI = robust.kernel
    out = K.model_step(MF, MI, phi, phidot, y0)
    rows.append(("model step (closures, G~, H~, I*, N)",
                 per_call(lambda: nominal.step(phi, phidot, rs.solution.q), block=300),
                 per_call(lambda: K.model_step(MF, MI, phi, phidot, y0))))
    args = (out[5], out[4], out[6], out[7], out[8], out[9], out[10], out[11], out[12])
    kernel_fn = Robust.kernel.function  # the law's one text, compiled (the Python column: interpreted)
    rows.append(("robust law and its bounds (kernel: compiled vs .py_func)",
                 per_call(lambda: kernel_fn.py_func(LF, LI, *args, desired, 0.0, 0.0), block=300),
                 per_call(lambda: kernel_fn(LF, LI, *args, desired, 0.0, 0.0))))
    mem = np.zeros(robust.memory_size)
    rows.append(("robust controller, whole period",
                 per_call(lambda: robust.python_period(0.3, xs, desired, None, mem), block=300),
                 per_call(lambda: robust.compute_period(0.3, xs, desired, None, mem))))
    adaptive = SampledMamiController(settings=Adaptive(), model=nominal, period=1e-3, hold=1e-3)
    mem = np.zeros(adaptive.memory_size)
    _, _, mem = adaptive.python_period(0.3, xs, desired, ahead, mem)  # a seen sample: the regression runs
    serial = load_mechanism("serial")
    skernel = serial.compiled_kernel()
    sphi = serial.phi0 + np.array([0.05, -0.03, 0.02, 0.01, -0.01, 0.005])
    shint = skernel.home_hint()
    rows.append(("serial type (generic, Drake-computed) model step",
                 per_call(lambda: serial.step(sphi, phidot), block=300),
                 per_call(lambda: K.model_step(skernel.MF, skernel.MI, sphi, phidot, shint))))
    rows.append(("adaptive + estimator + hold compensation, period",
                 per_call(lambda: adaptive.python_period(0.3, xs, desired, ahead, mem), block=200),
                 per_call(lambda: adaptive.compute_period(0.3, xs, desired, ahead, mem))))
    return rows


def in_loop(scenario: Scenario, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """Over ``runs`` runs of ``scenario``, for every update call: the controller's computation
    (the kernel call, which writes the new discrete state) and the whole callback (the port
    reads and the kernel) [us]."""
    kernel_times, update_times = [], []
    original = SampledMamiController._compiled_update

    def instrumented(self):
        kernel = self._control_period_into
        MF, MI, LF, LI = self.kernel
        state_eval, desired_eval = self.state_input.Eval, self.desired_input.Eval
        ahead_eval = None if self.desired_ahead_input is None else self.desired_ahead_input.Eval
        i_act, i_diag, i_mem = self._actuation_index, self._diagnostics_index, self._memory_index
        clock = time.perf_counter
        zero = np.zeros(self._n)

        def update(context, discrete_state):
            t0 = clock()
            xs, desired = state_eval(context), desired_eval(context)
            ahead = desired if ahead_eval is None else ahead_eval(context)
            value = discrete_state.get_mutable_value
            t1 = clock()
            kernel(MF, MI, LF, LI, context.get_time(), xs, desired, ahead, zero, value(i_act), value(i_diag),
                   value(i_mem))
            t2 = clock()
            kernel_times.append(t2 - t1)
            update_times.append(t2 - t0)

        return update

    SampledMamiController._compiled_update = instrumented
    try:
        for _ in range(runs):
            simulate(scenario)
    finally:
        SampledMamiController._compiled_update = original
    return 1e6 * np.array(kernel_times), 1e6 * np.array(update_times)


def spin_floor(samples: int = 20000, us: float = 20.0) -> np.ndarray:
    out = np.empty(samples)
    for i in range(samples):
        start = time.perf_counter()
        while time.perf_counter() - start < us * 1e-6:
            pass
        out[i] = time.perf_counter() - start
    return 1e6 * out


def replay_time(scenario: Scenario, log: dict) -> float:
    """The scenario's SAP plant driven by the run's logged torques (held over each period)."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import TrajectorySource
    from pydrake.trajectories import PiecewisePolynomial

    nominal, true = scenario.models()
    actuation = log["torque"][:, nominal.actuator_phi_indices]
    builder = DiagramBuilder()
    sap = true.AddToBuilder(builder, time_step=scenario.plant.time_step)
    source = builder.AddSystem(TrajectorySource(PiecewisePolynomial.ZeroOrderHold(log["t"], actuation.T)))
    builder.Connect(source.get_output_port(), sap.plant.get_actuation_input_port())
    simulator = Simulator(builder.Build())
    context = sap.plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    sap.plant.SetPositions(context, initial_closure(scenario, nominal).q)
    simulator.Initialize()
    start = time.perf_counter()
    simulator.AdvanceTo(scenario.motion.duration)
    return time.perf_counter() - start


def framework_floor(scenario: Scenario, log: dict, repeats: int) -> float:
    """Median ratio to the replay of the same wiring with the law replaced by a table lookup of
    the run's own torques (so the motion, hence the plant's cost, is the same): what the Python
    controller system, its ports, the C++ trajectory and the loggers cost without the law."""
    from numba import njit

    nominal = scenario.models()[0]
    table = np.ascontiguousarray(log["torque"][:, nominal.actuator_phi_indices])
    period = scenario.control.period

    @njit
    def lookup(MF, MI, LF, LI, t, xs, desired, ahead, noise, actuation, diagnostics, memory):
        k = min(int(round(t / period)) + 1, table.shape[0] - 1)  # the run's torque of this step
        actuation[:] = table[k]
        return 0

    original = SampledMamiController._build_kernel

    def patched(self, *args, **kwargs):
        original(self, *args, **kwargs)
        self._control_period_into = lookup

    ratios = []
    SampledMamiController._build_kernel = patched
    try:
        check = simulate(scenario).log
        assert np.max(np.abs(check["phi"] - log["phi"])) < 1e-9, "the lookup does not replay the run"
        for _ in range(repeats):
            ratios.append(simulate(scenario).wall_time / replay_time(scenario, log))
    finally:
        SampledMamiController._build_kernel = original
    return statistics.median(ratios)


def pct(v: np.ndarray) -> str:
    return (f"median {np.median(v):6.1f}  p99 {np.percentile(v, 99):6.1f}  "
            f"p99.9 {np.percentile(v, 99.9):6.1f} us")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--duration", type=float, default=2.0)
    args = ap.parse_args()
    warm = warm_up()
    print(machine_info())
    print(f"command: python benchmarks/bench_controller.py --repeats {args.repeats} --duration {args.duration}")
    print(f"kernels loaded in {warm:.2f} s (numba cache)")
    print("\n1. per stage, one call [us]:          Python reference   compiled   speed-up")
    for label, before, after in stages():
        print(f"   {label:48s} {before:8.1f}      {after:7.1f}   {before / after:6.1f}x")
    paper = Scenario(motion={"duration": args.duration})
    print("\n2. inside the loop, every period of 3 runs: the controller's computation (the kernel call)")
    print("   and the whole Python callback (port reads + kernel):")
    adaptive = paper.with_law("adaptive").replace(plant={"time_step": 5e-4})
    for label, s in (("robust, SAP 1 ms", paper), ("adaptive + hold comp., SAP 0.5 ms", adaptive)):
        computation, callback = in_loop(s, 3)
        print(f"   {label:34s} computation {pct(computation)}")
        print(f"   {'':34s} callback    {pct(callback)}")
    print(f"   {'host floor, a fixed 20 us busy-wait':34s}             {pct(spin_floor())}")
    print("\n3. paper run / replay of its own torques (interleaved pairs, median ratio):")
    for backend in ("reference", "python", "compiled"):
        s = paper.replace(control={"backend": backend})
        log = simulate(s).log
        ratios, runs, replays = [], [], []
        for _ in range(args.repeats):
            w = simulate(s).wall_time
            r = replay_time(s, log)
            runs.append(w)
            replays.append(r)
            ratios.append(w / r)
        steps = args.duration / s.plant.time_step
        print(f"   {backend:9s}: run {1e6 * statistics.median(runs) / steps:6.1f} us/step, replay "
              f"{1e6 * statistics.median(replays) / steps:6.1f} us/step, ratio {statistics.median(ratios):.2f}")
    print(f"   the same wiring, the law replaced by a lookup of the run's torques: ratio "
          f"{framework_floor(paper, simulate(paper).log, args.repeats):.2f}")
    print("\n4. exact plant, 2 s paper run (RK3, accuracy 1e-8), wall time per backend:")
    exact = paper.replace(plant={"kind": "exact"})
    for backend in ("reference", "compiled"):
        s = exact.replace(control={"backend": backend})
        w = statistics.median(simulate(s).wall_time for _ in range(max(3, args.repeats // 2)))
        print(f"   {backend:9s}: {w:.3f} s")


if __name__ == "__main__":
    main()
