"""The robustness study's plant variations: only the plant (and the sensor) change, never the controller."""

import math

import pytest

from mami_drake.studies.robustness import TE_AMPLITUDE, VARIANTS, variant_cases


@pytest.fixture(scope="module")
def cases():
    return {v: (s, stage, case) for v, s, stage, case in variant_cases(duration=0.3, variants=VARIANTS + ("te2_90",))}


def test_the_variants_change_the_plant_and_the_sensor_only(cases):
    _, nominal, _ = cases["nominal"]
    assert TE_AMPLITUDE == pytest.approx(0.5 * math.pi / (180 * 60))  # 1 arcmin peak to peak
    assert TE_AMPLITUDE == pytest.approx(1.454e-4, rel=1e-3)
    for s, stage, case in cases.values():
        # The controller keeps the nominal: the compensation, the loops (the harmonics its file names).
        assert stage.compensation == nominal.compensation
        assert stage.loop == nominal.loop and stage.centering == nominal.centering
        assert stage.loop.harmonics == ((0, 200.0), (1, 200.0), (2, 200.0))
        assert s == cases["nominal"][0] and case.sensor == stage.sensor
    nj = nominal.plant_actuation.joints
    for v, per_turn in (("te1", 1.0), ("te2", 2.0), ("te2_90", 2.0)):
        joints = cases[v][1].plant_actuation.joints
        for j, (a, b) in enumerate(zip(joints[:3], nj[:3], strict=True)):
            te = a.transmission_error
            assert te.amplitudes == (TE_AMPLITUDE,) and te.harmonics == (per_turn,)
            assert te.phases[0] == pytest.approx(2 * math.pi * j / 3 + (0.5 * math.pi if v.endswith("_90") else 0.0))
            assert a.compliance == b.compliance and a.friction == b.friction
    for v, k in (("stiff+30%", 1.3), ("stiff-30%", 0.7)):
        c = cases[v][1].plant_actuation.joints[0].compliance
        assert c.stiffness == pytest.approx(tuple(k * x for x in nj[0].compliance.stiffness))
        assert c.limit_torques == pytest.approx(tuple(k * x for x in nj[0].compliance.limit_torques))
    f = cases["friction_x2"][1].plant_actuation.joints[0].friction
    assert (f.coulomb, f.static, f.viscous) == pytest.approx(
        (2 * nj[0].friction.coulomb, 2 * nj[0].friction.static, 2 * nj[0].friction.viscous))
    assert cases["noise_theta_10urad"][1].sensor.noise == (1e-6, 1e-6, 1e-5)
    assert nominal.sensor.noise == (1e-6, 1e-6, 2e-6)


def test_an_unknown_variant_or_motion_is_refused():
    with pytest.raises(ValueError, match="unknown variant"):
        variant_cases(duration=0.3, variants=("te3",))
    with pytest.raises(ValueError, match="unknown motion"):
        variant_cases(duration=0.3, motion="fast")
