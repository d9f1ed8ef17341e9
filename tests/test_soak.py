"""A 60 s soak: the paper's motion repeated 30 times on SAP at 1 ms (the default controller)."""

from __future__ import annotations

import resource

import numpy as np
import pytest

from mami_drake.simulation import Scenario, simulate

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def soak():
    return simulate(Scenario(motion={"duration": 60.0}))


def test_the_error_stays_bounded(soak):
    """The motion is 2 s periodic (x_d = A (1 - cos 2 pi f t)): every period's peak error stays
    within 10 % of the first full period's, whatever the transient (measured: they agree to 1e-3)."""
    log = soak.log
    e = np.linalg.norm(log["e"][:, :2], axis=1)
    period = np.round(log["t"] / 2.0).astype(int)
    peaks = np.array([e[(period == k)].max() for k in range(1, 30)])
    assert np.all(peaks <= 1.1 * peaks[0]), peaks / peaks[0]
    assert np.all(np.isfinite(log["torque"]))


def test_the_sap_loop_closure_does_not_drift(soak):
    """SAP closes the loops with a compliance: the opening follows the load, it does not grow."""
    model = soak.scenario.models()[1]
    q, t = soak.log["q"], soak.log["t"]
    opening = np.array([model.closure_residual(x) for x in q[::50]])
    ts = t[::50]
    first, last = opening[ts < 10.0].max(), opening[ts > 50.0].max()
    assert last <= 1.5 * first, (first, last)
    assert first < 1e-4  # 0.1 mm: SAP's compliance at 1 ms (measured ~1e-6 m)


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


def test_the_log_grows_with_the_duration_and_memory_stays_flat(soak):
    """Within a run, memory grows by the log and nothing else: the resident set, sampled by a
    simulator monitor, grows from t = 20 s to t = 60 s by about what 40 s of log rows take."""
    from mami_drake.simulation import build_diagram, make_simulator, set_initial_state

    assert len(soak.log["t"]) == 60001  # one sample per control period
    s = Scenario(motion={"duration": 60.0})
    built = build_diagram(s)
    simulator = make_simulator(built, s)
    set_initial_state(built, simulator.get_mutable_context(), s)
    rss = {}

    def monitor(context):
        t = context.get_time()
        for mark in (20.0, 60.0):
            if mark not in rss and t >= mark - 1e-9:
                rss[mark] = _rss_bytes()
        from pydrake.systems.framework import EventStatus

        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    simulator.Initialize()
    simulator.AdvanceTo(60.0)
    row = sum(lg.FindLog(simulator.get_context()).data().shape[0] for lg in built.loggers.values()) * 8
    log_growth = 40_000 * row  # 40 s of rows at 1 kHz, every logger
    grown = rss[60.0] - rss[20.0]
    # The C++ logs grow by doubling their buffers, so up to twice the rows may be resident.
    assert grown < 2.0 * log_growth + 4 * 2**20, (grown, log_growth)
