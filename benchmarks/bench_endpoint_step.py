"""One 10 kHz step of the whole macro-micro controller (b), driven outside a simulator, against
the smallest thing that hits the same floor, interleaved in one process (issue "Fast enough to
run a real stage", Deliver 2).

Run by hand (not a test; the numbers are timings on a shared host)::

    .venv/bin/python benchmarks/bench_endpoint_step.py [--mechanism parallel] [--rounds 5] [--steps 2000]

or through pytest: ``.venv/bin/python -m pytest -q -m benchmark benchmarks/bench_endpoint_step.py -s``.

The controller is :func:`mami_drake.controller.make_controller` of the shipped (b) scenario
(``models/scenarios/<mechanism>_macro_micro.yaml``: the adaptive law at 1 kHz with its payload
estimator on the end-point regression, the macro compensation, the centring loop and the 10 kHz
micro loop with its harmonic transmission-error cancellation), with ``control.desired_motion:
input`` so that every input is the caller's. Its inputs are those of a plant that follows the
planned motion ``--steps`` samples from t = 0.3 s: the encoders the inverse kinematics of u_d(t)
(its rate by a central difference), the end-point reading u_d(t - L) plus a 1 um, 30 Hz ripple
(so the observer and the harmonics have an error to act on), always valid, stamped t - L.

What is timed per 10 kHz sample k (time k h), from Python around the Drake calls:

- ``(b) by hand``: ``SetTime``, the inputs set, ``CalcForcedDiscreteVariableUpdate`` and
  ``SetDiscreteState`` on the controller's own context (docs/controller.md, "A loop by hand"),
  then ``actuation`` evaluated (what a robot's loop sends to its drives);
- ``(b) in a Simulator``: the same controller as the root of a ``Simulator`` with its inputs
  fixed, advanced by one sample (``AdvanceTo(k h)``: its periodic events), then ``actuation``;
- ``trivial by hand`` / ``trivial in a Simulator``: :class:`TrivialStep`, a Python LeafSystem
  with the controller's input ports, a discrete state of the same total size, a 10 kHz periodic
  and a forced update that read every input and copy one into the state, and a state output
  port; the same calls. The floor of any Python system driven this way;
- ``stage kernel alone``: the fused stage's compiled sample (``kernels.endpoint.stage_step``)
  called from Python with the sample's inputs on private copies of its state: the compiled share
  of the stage's update (the law's 1 kHz kernel is timed in bench_period.py).

Reported: median, p99 and p99.9 [us] over every sample of every round, the per-round medians
(a drift shows), the real-time margin (p99.9 against the 100 us period), the ratio of each
case's median to its trivial floor's, and ``uptime``. Every case runs interleaved sample by
sample with the others, so the host's load falls on all of them alike.
"""

from __future__ import annotations

import argparse
import subprocess
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, LeafSystem

RIPPLE = 1e-6
"""[m] The reading's ripple about the planned pose (the observer's error to act on)."""
RIPPLE_HZ = 30.0
START = 0.3
"""[s] The first sample's time: mid-motion, the joints moving (the harmonics' learning is on)."""
WARM_UP = 50
"""Samples run once before the timed rounds (numba loads its compiled functions at first call)."""


def load() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


class TrivialStep(LeafSystem):
    """The controller's input ports (same names and sizes), one discrete state of the
    controller's total discrete size, a periodic update every ``period`` and a forced one, each
    reading every input and copying the encoders into the state; an output of the state's head
    the size of ``actuation``. No computation: the floor of a Python system in this loop.

    .. pydrake_system::

        name: TrivialStep
        input_ports:
        - encoders
        - endpoint_pose
        - endpoint_valid
        - endpoint_stamp
        - desired
        - desired_ahead (when the controller has it)
        output_ports:
        - actuation
    """

    def __init__(self, controller, period: float):
        super().__init__()
        self._inputs = []
        for name in ("encoders", "endpoint_pose", "endpoint_valid", "endpoint_stamp", "desired", "desired_ahead"):
            if controller.HasInputPort(name):
                port = controller.GetInputPort(name)
                self._inputs.append(self.DeclareVectorInputPort(name, port.size()))
        self.encoders_input, self.endpoint_pose_input, self.endpoint_valid_input, self.endpoint_stamp_input = \
            self._inputs[:4]
        self.desired_input = self._inputs[4]
        self.desired_ahead_input = self._inputs[5] if len(self._inputs) > 5 else None
        ctx = controller.CreateDefaultContext()
        size = sum(ctx.get_discrete_state(i).size() for i in range(ctx.num_discrete_state_groups()))
        self._nx = self.encoders_input.size()
        self._n = controller.actuation_output.size()
        self._state = self.DeclareDiscreteState(max(size, self._nx))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)
        self.actuation_output = self.DeclareVectorOutputPort(
            "actuation", BasicVector(self._n),
            lambda c, o: o.SetFromVector(c.get_discrete_state(self._state).value()[: self._n]),
            {self.discrete_state_ticket(self._state)})

    def _update(self, context, discrete_state) -> None:
        xs = self._inputs[0].Eval(context)
        for port in self._inputs[1:]:
            port.Eval(context)
        discrete_state.get_mutable_value(int(self._state))[: self._nx] = xs


def inputs(scenario, model, steps: int, h: float, latency: float) -> dict:
    """Per sample k (time START + k h): the encoders (a plant on the planned motion), the desired
    motion (and ahead by half the law's period), the reading and its stamp."""
    traj, home = scenario.trajectory, model.home_pose
    dt = 1e-6

    def phi_at(t):
        return np.asarray(model.inverse(traj.evaluate(t, home)[:3]).phi, dtype=float)

    out = {k: [] for k in ("t", "encoders", "desired", "ahead", "pose", "stamp")}
    half = 0.5 * scenario.control.period
    for k in range(steps + 1):
        t = START + k * h
        phi = phi_at(t)
        phidot = (phi_at(t + dt) - phi_at(t - dt)) / (2 * dt)
        rs = model.reduced_state(phi, phidot)
        out["t"].append(t)
        out["encoders"].append(np.concatenate([rs.solution.q, rs.v]))
        out["desired"].append(traj.evaluate(t, home))
        out["ahead"].append(traj.evaluate(t + half, home))
        ripple = RIPPLE * np.sin(2 * np.pi * RIPPLE_HZ * (t - latency)) * np.array([1.0, -0.5, 0.0])
        out["pose"].append(traj.evaluate(t - latency, home)[:3] + ripple)
        out["stamp"].append([t - latency])
    return {k: np.array(v) for k, v in out.items()}


class Driver:
    """One system and one way to drive it (by hand, or a Simulator), sample by sample."""

    def __init__(self, system, data, *, simulator: bool):
        self.system = system
        self.data = data
        self.simulator = simulator
        self.restart()

    def _ports(self, ctx):
        s = self.system
        names = [("encoders_input", "encoders"), ("endpoint_pose_input", "pose"),
                 ("endpoint_valid_input", None), ("endpoint_stamp_input", "stamp"),
                 ("desired_input", "desired"), ("desired_ahead_input", "ahead")]
        ports = []
        for attr, key in names:
            port = getattr(s, attr)
            if port is None:
                continue
            value = port.FixValue(ctx, [1.0] if key is None else self.data[key][0])
            if key is not None:
                ports.append((value, self.data[key]))
        return ports

    def restart(self) -> None:
        s, d = self.system, self.data
        if self.simulator:
            self.sim = Simulator(s)
            self.ctx = self.sim.get_mutable_context()
            self.ctx.SetTime(d["t"][0])
            self.ports = self._ports(self.ctx)
            self.sim.Initialize()
        else:
            self.ctx = s.CreateDefaultContext()
            self.ctx.SetTime(d["t"][0])
            self.ports = self._ports(self.ctx)
            s.ExecuteInitializationEvents(self.ctx)
            self.state = self.ctx.get_discrete_state().Clone()
        self.actuation = s.actuation_output

    def step(self, k: int) -> float:
        """Sample k: the inputs set, the update, the actuation read; the wall time [s] of it all."""
        clock = time.perf_counter
        ctx = self.ctx
        t = self.data["t"][k]
        t0 = clock()
        for value, rows in self.ports:
            value.GetMutableData().set_value(rows[k])
        if self.simulator:
            self.sim.AdvanceTo(t)
        else:
            ctx.SetTime(t)
            self.system.CalcForcedDiscreteVariableUpdate(ctx, self.state)
            ctx.SetDiscreteState(self.state)
        self.actuation.Eval(ctx)
        return clock() - t0


class StageKernel:
    """The fused stage's compiled sample alone (``kernels.endpoint.stage_step``), called from Python
    on private copies of the stage's state with the sample's inputs and the law's torque held at
    its initial value: what the stage's update spends in compiled code, without Drake."""

    def __init__(self, controller, data):
        self.controller = controller
        self.step_system = controller.stage_step
        self.data = data
        self.restart()

    def restart(self) -> None:
        c, d = self.controller, self.data
        ctx = c.CreateDefaultContext()
        ctx.SetTime(d["t"][0])
        Driver._ports(self, ctx)  # the same fixed inputs
        c.ExecuteInitializationEvents(ctx)
        sc = self.step_system.GetMyContextFromRoot(ctx)
        self.state = [a.copy() for a in self.step_system._states(lambda g: sc.get_discrete_state(g).value())]
        self.law = c.law.actuation_output.Eval(c.law.GetMyContextFromRoot(ctx)).copy()

    @property
    def system(self):
        return self.controller

    def step(self, k: int) -> float:
        from mami_drake.kernels.endpoint import stage_step

        st, d = self.step_system, self.data
        clock = time.perf_counter
        t0 = clock()
        stage_step(*st._args, st.max_lead, st.max_age, d["t"][k], d["encoders"][k], self.law, d["desired"][k],
                   d["pose"][k], 1.0, d["stamp"][k][0], *self.state)
        return clock() - t0


def controller_for(mechanism: str):
    from mami_drake.controller import make_controller
    from mami_drake.studies.microstage import macro_micro_scenario

    s = macro_micro_scenario(mechanism).replace(control={"desired_motion": "input"})
    return s, make_controller(s)


def run(mechanism: str = "parallel", rounds: int = 5, steps: int = 2000) -> dict:
    s, controller = controller_for(mechanism)
    _, controller2 = controller_for(mechanism)
    model = controller.model
    h = s.endpoint.loop.period
    data = inputs(s, model, steps, h, s.endpoint.sensor.latency)
    cases = {
        "(b) by hand": Driver(controller, data, simulator=False),
        "(b) in a Simulator": Driver(controller2, data, simulator=True),
        "trivial by hand": Driver(TrivialStep(controller, h), data, simulator=False),
        "trivial in a Simulator": Driver(TrivialStep(controller, h), data, simulator=True),
    }
    if controller.stage_step is not None:
        cases["stage kernel alone"] = StageKernel(controller_for(mechanism)[1], data)
    times = {name: [] for name in cases}
    per_round = {name: [] for name in cases}
    for k in range(1, min(steps, WARM_UP) + 1):  # every compiled function loaded, every cache allocated
        for drv in cases.values():
            drv.step(k)
    for _ in range(rounds):
        for drv in cases.values():
            drv.restart()
        block = {name: [] for name in cases}
        for k in range(1, steps + 1):
            for name, drv in cases.items():
                block[name].append(drv.step(k))
        for name in cases:
            times[name] += block[name]
            per_round[name].append(1e6 * float(np.median(block[name])))
    return {"times": times, "per_round": per_round, "mechanism": mechanism, "steps": steps, "rounds": rounds,
            "period_us": 1e6 * h, "law_every": round(s.control.period / h)}


def report(res: dict, uptime: str) -> str:
    lines = [f"(b) controller step, {res['mechanism']}: {res['rounds']} rounds x {res['steps']} samples, "
             f"period {res['period_us']:g} us", f"uptime: {uptime}",
             f"{'case':28s} {'median':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>8s}  per-round medians [us]"]
    stats = {}
    for name, ts in res["times"].items():
        a = 1e6 * np.asarray(ts)
        stats[name] = (np.median(a), np.percentile(a, 99), np.percentile(a, 99.9), a.max())
        rounds = " ".join(f"{v:.1f}" for v in res["per_round"][name])
        lines.append(f"{name:28s} {stats[name][0]:8.1f} {stats[name][1]:8.1f} {stats[name][2]:8.1f} "
                     f"{stats[name][3]:8.0f}  {rounds}")
    for how in ("by hand", "in a Simulator"):
        b, t = stats[f"(b) {how}"], stats[f"trivial {how}"]
        lines.append(f"(b) / trivial {how}: median {b[0] / t[0]:.2f}x, p99 {b[1] / t[1]:.2f}x")
    # The law's instants (every model period) against the other samples: where the tail comes from.
    every = res["law_every"]
    for name in ("(b) by hand", "trivial by hand"):
        a = 1e6 * np.asarray(res["times"][name]).reshape(res["rounds"], res["steps"])
        law = a[:, every - 1 :: every].ravel()
        rest = np.delete(a, np.s_[every - 1 :: every], axis=1).ravel()
        lines.append(f"{name}: at the law's instants median {np.median(law):.1f}, p99 {np.percentile(law, 99):.1f}; "
                     f"between them median {np.median(rest):.1f}, p99 {np.percentile(rest, 99):.1f}, "
                     f"p99.9 {np.percentile(rest, 99.9):.1f} us")
    pcts = (50, 90, 95, 98, 99, 99.5, 99.9)
    for name in ("(b) by hand", "trivial by hand"):
        a = 1e6 * np.asarray(res["times"][name])
        lines.append(f"{name} percentiles " + ", ".join(f"p{p:g} {np.percentile(a, p):.0f}" for p in pcts))
    b = stats["(b) by hand"]
    lines.append(f"real-time margin by hand: p99.9 {b[2]:.1f} us of the {res['period_us']:g} us period "
                 f"({res['period_us'] / b[2]:.2f}x)")
    return "\n".join(lines)


@pytest.mark.benchmark
@pytest.mark.parametrize("mechanism", ["parallel", "industrial"])
def test_bench_endpoint_step(mechanism):
    print()
    print(report(run(mechanism, rounds=3, steps=1000), load()))


def main() -> None:
    from bench_model_step import machine_info  # benchmarks/ is on sys.path when run as a script

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mechanism", default="parallel")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=2000)
    a = p.parse_args()
    print(machine_info())
    print(report(run(a.mechanism, a.rounds, a.steps), load()))


if __name__ == "__main__":
    main()
