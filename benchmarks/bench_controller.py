"""The controller's cost per stage, before (the Python reference) and after (the compiled kernel),
inside the loop, and the paper run against its own torques replayed open loop.

Run by hand, in one process (ratios, not absolute times, are what carry across machines)::

    .venv/bin/python benchmarks/bench_controller.py [--repeats 7] [--duration 2.0]

Reported:

1. Per stage, one call at a mid-motion state (median of timed blocks, hot caches): the model
   step (both closures, task terms, I*, N), the law with its bounds, and the whole period
   (estimator, hold compensation where the law has them), Python vs compiled.
2. The controller's update against a trivial LeafSystem's (:class:`TrivialController`: the
   same ports, the same discrete state, the same periodic and forced updates, whose update
   reads its input ports and copies the run's logged torque of that sample into its state, no
   computation). Two ways, each interleaved controller / trivial, with the ratio of medians:
   in the simulator's loop (the paper run; the Python callback timed from its entry to its
   return: port reads and the kernel, which clips the torque itself; for the controller also
   the kernel call alone), and as a
   robot's loop calls it (``CalcForcedDiscreteVariableUpdate`` then ``SetDiscreteState`` on
   the system's own context with its inputs fixed to the run's logged values, timed from
   Python around the Drake call, so Drake's dispatch into Python is included). Beside them
   the percentiles of a fixed 20 us busy-wait on the same host (its noise floor: a tail
   percentile of the controller cannot be told apart below it).
3. The paper run (SAP at 1 ms, weighted robust controller, +20 % payload, every logger)
   against its replay baseline, which contains exactly: the same SAP plant (the
   MultibodyPlant and its SceneGraph, ``MacroMicroMechanism.AddToBuilder`` of the true
   payload, same time step), driven through its actuation input port by one C++
   ``TrajectorySource`` of a ``PiecewisePolynomial.ZeroOrderHold`` of the run's applied torque
   (the logged command clipped to the torque limits, actuator order) at the control instants;
   the same initial positions; no controller, no trajectory source, no hold, no logger; a
   default ``Simulator``, advanced over the same duration (timed like the run: AdvanceTo
   only). Same motion, so the same plant cost. Runs are interleaved (run, replay, run,
   replay, ...) and the median of the pairwise ratios reported, which cancels the host's slow
   drifts. For the three controller backends, then two floors in the run's own wiring: the
   controller with its kernel replaced by a compiled table lookup of the run's torques, and
   the trivial LeafSystem in the controller's place.
4. The exact plant: a 2 s run's wall time per backend, and the derivative evaluations.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from bench_model_step import machine_info  # benchmarks/ is on sys.path when run as a script
from pydrake.systems.framework import LeafSystem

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
    actuation = applied_table(scenario, log)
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


def applied_table(scenario: Scenario, log: dict) -> np.ndarray:
    """The run's applied torque at each logged instant, actuator order: the logged command
    (phi order) clipped to the torque limits, as the controller's actuation output."""
    nominal = scenario.models()[0]
    limits = scenario.torque_limits(nominal)
    applied = np.clip(log["torque"], -limits, limits)
    return np.ascontiguousarray(applied[:, nominal.actuator_phi_indices])


# Timing (the same order as the SampledMamiController's, docs/compiled_kernels.md): the SAP
# plant's step at t_k and the controller's update at t_k read the same state, so the plant
# applies over [t_k, t_k+1) the actuation held before the update of t_k; the loggers publish
# at t_k before it too. So row k of the log is what the plant applies from t_k, and the
# update of t_k writes row k + 1 (the initialization event writes row 0).
def table_row(t: float, period: float, rows: int) -> int:
    return min(int(round(t / period)) + 1, rows - 1)


def framework_floor(scenario: Scenario, log: dict, repeats: int) -> float:
    """Median ratio to the replay of the same wiring with the law replaced by a table lookup of
    the run's own torques (so the motion, hence the plant's cost, is the same): what the Python
    controller system, its ports, the C++ trajectory and the loggers cost without the law.
    The initialization event still runs the law (once, before the timed part)."""
    from numba import njit

    table = applied_table(scenario, log)
    period = scenario.control.period
    rows = table.shape[0]

    @njit
    def lookup(MF, MI, LF, LI, t, xs, desired, ahead, noise, actuation, diagnostics, memory):
        k = min(int(round(t / period)) + 1, rows - 1)  # table_row
        actuation[:] = table[k]
        return 0

    original = SampledMamiController._compiled_update

    def patched(self):
        real = self._control_period_into
        self._control_period_into = lookup  # the periodic update only; not the initialization
        try:
            return original(self)
        finally:
            self._control_period_into = real

    ratios = []
    SampledMamiController._compiled_update = patched
    try:
        check = simulate(scenario).log
        assert np.max(np.abs(check["phi"] - log["phi"])) < 1e-9, "the lookup does not replay the run"
        for _ in range(repeats):
            ratios.append(simulate(scenario).wall_time / replay_time(scenario, log))
    finally:
        SampledMamiController._compiled_update = original
    return statistics.median(ratios)


class TrivialController(LeafSystem):
    """The issue's baseline: a LeafSystem with the controller's ports, discrete state and
    events, whose update does no computation: it reads its input ports (as the controller
    does) and copies the run's logged torque of that sample (and its diagnostics row) into
    its state, so a run with it in the controller's place has the same motion.

    .. pydrake_system::

        name: TrivialController
        input_ports:
        - state
        - desired
        - desired_ahead (when the controller has it)
        output_ports:
        - actuation
        - diagnostics
    """

    def __init__(self, controller: SampledMamiController, *, actuation: np.ndarray, diagnostics: np.ndarray,
                 period: float, offset: float, timer: list | None = None):
        super().__init__()
        n, size = actuation.shape[1], diagnostics.shape[1]
        self._table = actuation
        self._diag = diagnostics
        self._period = period
        self.controller = controller  # its layout (diagnostics_slices) and models, for the log
        self.state_input = self.DeclareVectorInputPort("state", controller.state_input.size())
        self.desired_input = self.DeclareVectorInputPort("desired", controller.desired_input.size())
        self.desired_ahead_input = None
        if controller.desired_ahead_input is not None:
            self.desired_ahead_input = self.DeclareVectorInputPort("desired_ahead",
                                                                   controller.desired_ahead_input.size())
        self.encoder_noise_input = None
        self.applied_torque_input = None
        self.endpoint_regression_input = None
        self._actuation_state = self.DeclareDiscreteState(actuation[0])
        self._diagnostics_state = self.DeclareDiscreteState(diagnostics[0])
        self._i_act, self._i_diag = int(self._actuation_state), int(self._diagnostics_state)
        self._timer = timer
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)
        self.actuation_output = self.DeclareStateOutputPort("actuation", self._actuation_state)
        self.diagnostics_output = self.DeclareStateOutputPort("diagnostics", self._diagnostics_state)
        assert n == controller.actuation_output.size() and size == controller.diagnostics_output.size()

    def diagnostics_slices(self):
        return self.controller.diagnostics_slices()

    def _update(self, context, discrete_state) -> None:
        t0 = time.perf_counter()
        self.state_input.Eval(context)
        self.desired_input.Eval(context)
        if self.desired_ahead_input is not None:
            self.desired_ahead_input.Eval(context)
        k = table_row(context.get_time(), self._period, self._table.shape[0])
        discrete_state.get_mutable_value(self._i_act)[:] = self._table[k]
        discrete_state.get_mutable_value(self._i_diag)[:] = self._diag[k]
        if self._timer is not None:
            self._timer.append(time.perf_counter() - t0)


def _with_trivial(scenario: Scenario, log: dict, timer: list | None):
    """A context manager: simulate() builds the TrivialController in the law's place (inside the
    factory's controller diagram, which calls ``make_law``)."""
    import contextlib

    import mami_drake.controller as factory

    table = applied_table(scenario, log)

    @contextlib.contextmanager
    def swapped():
        original = factory.make_law

        def make(s, **kwargs):
            real = original(s, **kwargs)
            return TrivialController(real, actuation=table, diagnostics=_diagnostics_rows(real, log),
                                     period=s.control.period, offset=kwargs.get("offset", 0.0), timer=timer)

        factory.make_law = make
        try:
            yield
        finally:
            factory.make_law = original

    return swapped()


def _diagnostics_rows(controller: SampledMamiController, log: dict) -> np.ndarray:
    """The log's diagnostics fields back in the controller's diagnostics vector layout."""
    slices = controller.diagnostics_slices()
    size = max(sl.stop for sl in slices.values())
    out = np.zeros((log["t"].size, size))
    for name, sl in slices.items():
        out[:, sl] = np.asarray(log[name]).reshape(log["t"].size, -1)
    return out


def trivial_floor(scenario: Scenario, log: dict, repeats: int) -> float:
    """Median ratio to the replay of the run's own wiring with the TrivialController in the
    controller's place (what a Python LeafSystem with these ports costs in Drake's loop)."""
    ratios = []
    with _with_trivial(scenario, log, None):
        check = simulate(scenario).log
        assert np.max(np.abs(check["phi"] - log["phi"])) < 1e-9, "the trivial system does not replay the run"
        for _ in range(repeats):
            ratios.append(simulate(scenario).wall_time / replay_time(scenario, log))
    return statistics.median(ratios)


def update_against_trivial(scenario: Scenario, runs: int):
    """In the simulator's loop, interleaved (controller run, trivial run) x runs: every
    update's callback time for the controller (and its kernel call alone) and for the
    trivial system [us]."""
    log = simulate(scenario).log
    computation, callback, trivial = [], [], []
    for _ in range(runs):
        c, cb = in_loop(scenario, 1)
        computation.append(c)
        callback.append(cb)
        timer: list = []
        with _with_trivial(scenario, log, timer):
            simulate(scenario)
        trivial.append(1e6 * np.array(timer))
    return np.concatenate(computation), np.concatenate(callback), np.concatenate(trivial)


def robot_loop(scenario: Scenario, runs: int) -> tuple[np.ndarray, np.ndarray]:
    """As a robot's loop calls the update: on the system's own context, its inputs fixed to
    the run's logged state and desired motion of each period, ``CalcForcedDiscreteVariableUpdate``
    then ``SetDiscreteState``, timed around those two Drake calls [us]; controller and trivial
    system interleaved period by period."""
    from mami_drake.controller import make_law

    log = simulate(scenario).log
    controller = make_law(scenario)  # the factory's law: the system a robot's 1 kHz loop updates
    nominal = scenario.models()[0]
    table = applied_table(scenario, log)
    trivial = TrivialController(controller, actuation=table, diagnostics=_diagnostics_rows(controller, log),
                                period=scenario.control.period, offset=0.0)
    traj = scenario.trajectory
    states = np.column_stack([log["q"], _velocities(nominal, log)])
    desired = np.array([traj.evaluate(t, nominal.home_pose) for t in log["t"]])
    systems = []
    for system in (controller, trivial):
        ctx = system.CreateDefaultContext()
        ports = [system.state_input.FixValue(ctx, states[0]), system.desired_input.FixValue(ctx, desired[0])]
        if system.desired_ahead_input is not None:
            ports.append(system.desired_ahead_input.FixValue(ctx, desired[0]))
        system.ExecuteInitializationEvents(ctx)
        systems.append((system, ctx, ports, system.AllocateDiscreteVariables(), []))
    clock = time.perf_counter
    for _ in range(runs):
        for k in range(1, log["t"].size):
            for system, ctx, ports, ds, times in systems:
                ctx.SetTime(log["t"][k])
                ports[0].GetMutableData().set_value(states[k])
                ports[1].GetMutableData().set_value(desired[k])
                t0 = clock()
                system.CalcForcedDiscreteVariableUpdate(ctx, ds)
                ctx.SetDiscreteState(ds)
                times.append(clock() - t0)
    return 1e6 * np.array(systems[0][4]), 1e6 * np.array(systems[1][4])


def _velocities(model, log: dict) -> np.ndarray:
    """The plant's generalized velocities at the logged states (from phi, phidot)."""
    return np.array([model.reduced_state(p, pd).v for p, pd in zip(log["phi"], log["phidot"], strict=True)])


def pct(v: np.ndarray) -> str:
    return (f"median {np.median(v):6.1f}  p99 {np.percentile(v, 99):6.1f}  "
            f"p99.9 {np.percentile(v, 99.9):6.1f} us")


def ratio_line(label: str, controller: np.ndarray, trivial: np.ndarray) -> str:
    return (f"   {label:34s} controller median {np.median(controller):6.1f} us, trivial {np.median(trivial):5.1f} us: "
            f"{np.median(controller) / np.median(trivial):4.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--sections", default="1234", help="which sections to run, e.g. 23")
    args = ap.parse_args()
    warm = warm_up()
    print(machine_info())
    print(f"command: python benchmarks/bench_controller.py --repeats {args.repeats} --duration {args.duration} "
          f"--sections {args.sections}")
    print(f"kernels loaded in {warm:.2f} s (numba cache)")
    paper = Scenario(motion={"duration": args.duration})
    if "1" in args.sections:
        print("\n1. per stage, one call [us]:          Python reference   compiled   speed-up")
        for label, before, after in stages():
            print(f"   {label:48s} {before:8.1f}      {after:7.1f}   {before / after:6.1f}x")
    if "2" in args.sections:
        print("\n2. the update, every period of 3 runs of each, interleaved: the controller's (its kernel call alone,")
        print("   the whole Python callback: port reads + kernel, which clips) and the trivial LeafSystem's callback:")
        adaptive = paper.with_law("adaptive").replace(plant={"time_step": 5e-4})
        for label, s in (("robust, SAP 1 ms", paper), ("adaptive + hold comp., SAP 0.5 ms", adaptive)):
            computation, callback, trivial = update_against_trivial(s, 3)
            print(f"   {label:34s} computation {pct(computation)}")
            print(f"   {'':34s} callback    {pct(callback)}")
            print(f"   {'':34s} trivial     {pct(trivial)}")
            print(ratio_line("  callback / trivial", callback, trivial))
        print(f"   {'host floor, a fixed 20 us busy-wait':34s}             {pct(spin_floor())}")
        print("   as a robot's loop calls it (CalcForcedDiscreteVariableUpdate + SetDiscreteState, from Python):")
        for label, s in (("robust", paper), ("adaptive + hold comp.", adaptive)):
            controller, trivial = robot_loop(s, 3)
            print(f"   {label:34s} controller  {pct(controller)}")
            print(f"   {'':34s} trivial     {pct(trivial)}")
            print(ratio_line("  controller / trivial", controller, trivial))
    if "3" in args.sections:
        print("\n3. paper run / its replay baseline (see the module docstring; interleaved pairs, median ratio):")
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
        log = simulate(paper).log
        print(f"   the same wiring, the law replaced by a compiled lookup of the run's torques: ratio "
              f"{framework_floor(paper, log, args.repeats):.2f}")
        print(f"   the same wiring, the trivial LeafSystem in the controller's place: ratio "
              f"{trivial_floor(paper, log, args.repeats):.2f}")
    if "4" in args.sections:
        print("\n4. exact plant, 2 s paper run (RK3, accuracy 1e-8), wall time per backend:")
        exact = paper.replace(plant={"kind": "exact"})
        for backend in ("reference", "compiled"):
            s = exact.replace(control={"backend": backend})
            w = statistics.median(simulate(s).wall_time for _ in range(max(3, args.repeats // 2)))
            print(f"   {backend:9s}: {w:.3f} s")


if __name__ == "__main__":
    main()
