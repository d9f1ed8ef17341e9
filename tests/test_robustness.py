"""The robustness study's plant variations: only the plant (and the sensor) change, never the controller."""

import math

import pytest

from mami_drake.control.endpoint_stage import stage_from_scenario
from mami_drake.plants.actuated import scenario_actuation
from mami_drake.studies.microstage import macro_micro_scenario
from mami_drake.studies.robustness import TE_AMPLITUDE, VARIANTS, variant_scenarios


@pytest.fixture(scope="module")
def variants(tmp_path_factory):
    base = macro_micro_scenario("parallel").replace(motion={"duration": 0.3})
    folder = tmp_path_factory.mktemp("actuation")
    return base, dict(variant_scenarios(base, folder, variants=VARIANTS + ("te2_90",)))


def test_the_variants_change_the_plant_and_the_sensor_only(variants):
    base, scenarios = variants
    model = base.models()[0]
    nominal = stage_from_scenario(base, model)
    nj = scenario_actuation(base, model).joints
    assert TE_AMPLITUDE == pytest.approx(0.5 * math.pi / (180 * 60))  # 1 arcmin peak to peak
    assert TE_AMPLITUDE == pytest.approx(1.454e-4, rel=1e-3)
    for v, s in scenarios.items():
        stage = stage_from_scenario(s, model)
        # The controller keeps the nominal: the compensation, the loops (the harmonics its file names).
        assert stage.compensation == nominal.compensation, v
        assert stage.loop == nominal.loop and stage.centering == nominal.centering, v
        assert stage.loop.harmonics == ((0, 200.0), (1, 200.0), (2, 200.0)), v
        assert s.control == base.control and s.motion == base.motion, v
    for v, per_turn in (("te1", 1.0), ("te2", 2.0), ("te2_90", 2.0)):
        joints = scenario_actuation(scenarios[v], model).joints
        for j, (a, b) in enumerate(zip(joints[:3], nj[:3], strict=True)):
            te = a.transmission_error
            assert te.amplitudes == (TE_AMPLITUDE,) and te.harmonics == (per_turn,)
            assert te.phases[0] == pytest.approx(2 * math.pi * j / 3 + (0.5 * math.pi if v.endswith("_90") else 0.0))
            assert a.compliance == b.compliance and a.friction == b.friction
        assert joints[3:] == nj[3:]  # the micro joints untouched
    for v, k in (("stiff+30%", 1.3), ("stiff-30%", 0.7)):
        c = scenario_actuation(scenarios[v], model).joints[0].compliance
        assert c.stiffness == pytest.approx(tuple(k * x for x in nj[0].compliance.stiffness))
        assert c.limit_torques == pytest.approx(tuple(k * x for x in nj[0].compliance.limit_torques))
    f = scenario_actuation(scenarios["friction_x2"], model).joints[0].friction
    assert (f.coulomb, f.static, f.viscous) == pytest.approx(
        (2 * nj[0].friction.coulomb, 2 * nj[0].friction.static, 2 * nj[0].friction.viscous))
    assert stage_from_scenario(scenarios["noise_theta_10urad"], model).sensor.noise == (1e-6, 1e-6, 1e-5)
    assert nominal.sensor.noise == (1e-6, 1e-6, 2e-6)


def test_a_variant_file_is_a_scenario_that_loads_on_its_own(variants, tmp_path):
    """A variant is a whole scenario: written out and read back, it is the same run."""
    from mami_drake.scenario import dump_scenario, load_scenario

    _, scenarios = variants
    path = tmp_path / "te2.yaml"
    path.write_text(dump_scenario(scenarios["te2"]))
    assert load_scenario(path) == scenarios["te2"]


def test_an_unknown_variant_or_motion_is_refused(tmp_path):
    from mami_drake.studies.robustness import run_variants

    base = macro_micro_scenario("parallel")
    with pytest.raises(ValueError, match="unknown variant"):
        variant_scenarios(base, tmp_path, variants=("te3",))
    with pytest.raises(ValueError, match="unknown motion"):
        run_variants(tmp_path, bases={"parallel": base}, motions=("fast",))
    with pytest.raises(ValueError, match="macro-micro scenario"):
        variant_scenarios(base.replace(endpoint={"loop": {"enabled": False}, "centering": {"enabled": False},
                                                 "compensation": {"enabled": False}}), tmp_path)
