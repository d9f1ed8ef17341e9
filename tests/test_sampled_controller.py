"""The one-call-per-period wiring (SampledMamiController, C++ trajectory) against the previous
release's wiring (feedthrough MamiController, zero-order holds, Python trajectory source).

The three backends run the same sampled controller; their logs agree to rounding. Tolerances:
the plants integrate rounding-level differences of the torque (1e-14 relative, the kernel's
own solves and the Sine's cos(w t + phase) for 1 - cos(w t)) over 200 control periods; SAP's
convex solver then moves the state by ~1e-13 rad (measured 4e-13), well under 1e-10 rad.
"""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake.simulation import Scenario, build_diagram, simulate

CASES = {
    "SAP 1 ms, a sample per step (the paper run)": dict(),
    "SAP 0.5 ms under a 1 kHz hold": dict(plant={"time_step": 5e-4}),
    "exact plant, 1 kHz hold": dict(plant={"kind": "exact"}),
    "adaptive, SAP 0.5 ms, hold compensation": dict(control={"law": "adaptive"}, plant={"time_step": 5e-4}),
    "adaptive, exact plant, hold compensation": dict(control={"law": "adaptive"}, plant={"kind": "exact"}),
    "MAMI decomposition, exact plant": dict(control={"law": "mami_decomposition"}, plant={"kind": "exact"}),
}


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name, changes in CASES.items():
        base = Scenario(motion={"duration": 0.2}).replace(**changes)
        out[name] = {b: simulate(base.replace(control={"backend": b})).log for b in ("reference", "python", "compiled")}
    return out


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_logs_agree_with_the_reference_wiring(runs, case, backend):
    ref, log = runs[case]["reference"], runs[case][backend]
    np.testing.assert_array_equal(log["t"], ref["t"])
    # Every row, the last too: its law reads the desired motion past the run's end at the
    # hold's middle, which both sources evaluate alike (TrajectoryParameters.evaluate is the
    # C++ source's value; it held the pose there before, a 643 N m spike at t = 2 s).
    last = None
    np.testing.assert_allclose(log["phi"], ref["phi"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(log["u_d"], ref["u_d"], rtol=0, atol=1e-15)  # Sine vs 1 - cos: rounding
    scale = np.max(np.abs(ref["torque"]))
    np.testing.assert_allclose(log["torque"][:last], ref["torque"][:last], rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(log["eps"][:last], ref["eps"][:last], rtol=0, atol=1e-12)
    np.testing.assert_allclose(log["V"][:last], ref["V"][:last], rtol=1e-8, atol=1e-14)


def test_the_same_scenario_gives_identical_logs():
    s = Scenario(motion={"duration": 0.1}, control={"law": "adaptive"}, plant={"kind": "exact"})
    a, b = simulate(s).log, simulate(s).log
    for k in ("phi", "torque", "m_hat", "V"):
        np.testing.assert_array_equal(a[k], b[k])


@pytest.mark.parametrize("plant", ["sap", "exact"])
def test_the_controller_is_the_only_python_system_besides_the_exact_plant(plant):
    from pydrake.systems.framework import Diagram

    def leaves(diagram):
        """Every leaf system, inside sub-diagrams too (the factory's controller is a Diagram)."""
        for s in diagram.GetSystems():
            yield from (leaves(s) if isinstance(s, Diagram) else (s,))

    built = build_diagram(Scenario(plant={"kind": plant}))
    python = sorted(type(s).__name__ for s in leaves(built.diagram) if type(s).__module__.startswith("mami_drake"))
    assert python == (["SampledMamiController"] if plant == "sap" else ["ReducedPlant", "SampledMamiController"])


def test_one_python_call_per_control_period():
    from mami_drake.control import sampled

    calls = []
    real = sampled.SampledMamiController._update

    def counting(self, context, state):
        calls.append(context.get_time())
        return real(self, context, state)

    sampled.SampledMamiController._update = counting
    try:
        r = simulate(Scenario(plant={"kind": "exact"}, motion={"duration": 0.05}))
    finally:
        sampled.SampledMamiController._update = real
    # One update per period, at t_k = 0, 1 ms, ... (the run's last instant ends it).
    np.testing.assert_allclose(calls, r.log["t"][:-1], atol=1e-12)


def test_compiled_is_the_default_on_every_builtin_mechanism():
    for mechanism in ("parallel", "parallel-drake", "serial", "industrial"):
        built = build_diagram(Scenario(motion={"duration": 0.1}, mechanism=mechanism))
        c = built.sampled_controller
        assert c.backend == "compiled", (mechanism, c.kernel_unavailable_reason)


def test_serial_run_compiled_is_the_reference_run():
    s = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, motion={"amplitude": 0.05, "duration": 0.2},
                 mechanism="serial")
    ref = simulate(s.replace(control={"backend": "reference"})).log
    log = simulate(s).log
    np.testing.assert_allclose(log["phi"], ref["phi"], rtol=0, atol=1e-10)
    scale = np.max(np.abs(ref["torque"]))
    np.testing.assert_allclose(log["torque"], ref["torque"], rtol=0, atol=1e-10 * scale)


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="control.backend must be one of"):
        Scenario(control={"backend": "fast"})
