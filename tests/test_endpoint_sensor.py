"""The end-point sensor: latency, seeded noise, resolution, dropouts, and its settings' checks."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from mami_drake.control.endpoint_sensor import NOISE_BLOCK, EndpointSensor, EndpointSensorSettings
from mami_drake.control.micro_loop import EndpointLoopSettings
from mami_drake.mechanisms import load_mechanism


@pytest.fixture(scope="module")
def model():
    return load_mechanism("parallel")


def _sensor_diagram(model, settings, seed=3):
    """The sensor reading a constant plant state (the home pose moved by 1 mm in x)."""
    sol = model.inverse(model.home_pose + np.array([1e-3, 0.0, 0.0]))
    xs = np.concatenate([sol.q, np.zeros(model.num_velocities)])
    b = DiagramBuilder()
    src = b.AddSystem(ConstantVectorSource(xs))
    sensor = b.AddSystem(EndpointSensor(settings=settings, model=model, seed=seed))
    b.Connect(src.get_output_port(), sensor.state_input)
    return b.Build(), sensor, sol.pose


@pytest.mark.parametrize("bad, match", [
    (dict(latency=0.0), "whole number"),
    (dict(latency=1.5e-4), "whole number"),
    (dict(period=0.0), "period"),
    (dict(noise=(1e-6, 1e-6)), "noise"),
    (dict(noise=(1e-6, -1.0, 0.0)), "noise"),
    (dict(resolution=(np.nan, 0.0, 0.0)), "resolution"),
    (dict(dropouts=((0.1, 0.0),)), "dropouts"),
    (dict(dropouts=((0.1,),)), "dropouts"),
])
def test_bad_settings_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        EndpointSensorSettings(**bad)


def test_a_reader_sees_the_reading_of_one_latency_ago(model):
    """Each sample's noise differs, so the delivered noise names the sample it came from: at
    the sample instant t_k (before the sensor's own update) the output is sample k - D's."""
    st = EndpointSensorSettings(period=1e-4, latency=3e-4, noise=(1e-6, 2e-6, 3e-6), resolution=(0.0, 0.0, 0.0))
    diagram, sensor, true_pose = _sensor_diagram(model, st)
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    sim.Initialize()
    sctx = sensor.GetMyContextFromRoot(ctx)
    D = st.delay_samples
    assert D == 3
    for k in range(D, 12):
        # Just before t_k the sensor has sampled t_0 ... t_(k-1); its output is sample k-1-(D-1).
        sim.AdvanceTo(k * st.period - 1e-9)
        got = sensor.pose_output.Eval(sctx)
        want = true_pose + sensor.noise(k - D)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
        np.testing.assert_allclose(sensor.true_pose_output.Eval(sctx), true_pose, rtol=0, atol=1e-15)


def test_noise_is_a_function_of_seed_and_sample_alone(model):
    st = EndpointSensorSettings(noise=(1e-6, 1e-6, 2e-6))
    a = EndpointSensor(settings=st, model=model, seed=7)
    b = EndpointSensor(settings=st, model=model, seed=7)
    c = EndpointSensor(settings=st, model=model, seed=8)
    ks = [0, 5, NOISE_BLOCK + 2, 3, 2 * NOISE_BLOCK - 1]
    # b asks in another order (crossing blocks back and forth): the same values.
    first = [a.noise(k) for k in ks]
    second = [b.noise(k) for k in reversed(ks)][::-1]
    for x, y in zip(first, second, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.noise(5), c.noise(5))
    # Its statistics: the declared standard deviation per axis (4096 samples: 2.2 % standard
    # error of a standard deviation; 5 of them allowed).
    block = np.array([a.noise(k) for k in range(NOISE_BLOCK)])
    np.testing.assert_allclose(block.std(axis=0), st.noise, rtol=5 * 0.022)


def test_resolution_rounds_each_axis():
    st = EndpointSensorSettings(resolution=(1e-6, 0.0, 1e-3))
    np.testing.assert_array_equal(st.quantize([1.4e-6, 1.23456e-7, 2.6e-3]), [1e-6, 1.23456e-7, 3e-3])


def test_a_dropout_holds_the_last_reading_and_says_so(model):
    st = EndpointSensorSettings(noise=(1e-6, 1e-6, 1e-6), dropouts=((5e-4, 3e-4),))
    diagram, sensor, _ = _sensor_diagram(model, st)
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    sim.Initialize()
    sctx = sensor.GetMyContextFromRoot(ctx)
    seen = []
    for k in range(1, 12):
        sim.AdvanceTo(k * st.period - 1e-9)
        seen.append((float(sensor.valid_output.Eval(sctx)[0]), sensor.pose_output.Eval(sctx).copy()))
    # Samples 5, 6, 7 were dropped; they reach the reader one sample later (latency 1).
    valid = [v for v, _ in seen]
    assert valid == [1, 1, 1, 1, 1, 0, 0, 0, 1, 1, 1]
    for i in (5, 6, 7):
        np.testing.assert_array_equal(seen[i][1], seen[4][1])
    assert not np.array_equal(seen[8][1], seen[4][1])


@pytest.mark.parametrize("kwargs, match", [
    ({"sensor": 1}, "endpoint.sensor"),
    ({"loop": "micro"}, "endpoint.loop"),
    ({"locked_group": "arm"}, "locked_group"),
    ({"plant_actuation": 3}, "plant_actuation"),
    ({"centering": "macro"}, "endpoint.centering"),
    ({"loop": None, "centering": EndpointLoopSettings(joints="macro")}, "needs the end-point loop"),
])
def test_a_bad_endpoint_stage_is_refused(kwargs, match):
    from mami_drake.control.endpoint_stage import EndpointStage

    with pytest.raises(ValueError, match=match):
        EndpointStage(**kwargs)


def test_an_endpoint_stage_needs_the_sampled_wiring():
    from mami_drake.control.endpoint_stage import EndpointStage
    from mami_drake.diagram import build_diagram
    from mami_drake.simulation import Scenario

    with pytest.raises(ValueError, match="sampled wiring"):
        build_diagram(Scenario(plant={"kind": "exact"}, control={"backend": "reference"}, motion={"duration": 0.3}),
                      endpoint=EndpointStage())
