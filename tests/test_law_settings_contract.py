"""The law settings' optional members are declared once (LawSettingsBase), not probed."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import pytest

from mami_drake.control.laws import LAWS, Adaptive, Robust, Stabilizing
from mami_drake.control.laws.base import LawSettingsBase, register_law


def test_every_registered_law_has_the_whole_settings_contract():
    for name, cls in LAWS.items():
        assert issubclass(cls, LawSettingsBase), name
        settings = cls()
        assert cls.kernel is None or callable(cls.kernel.function), name
        assert settings.bounds in (None, "oracle", "interval"), name
        assert settings.form in (None, "weighted", "paper"), name
        assert settings.estimates_payload == hasattr(settings, "make_estimator"), name


def test_the_defaults_are_neutral_and_a_law_overrides_them():
    assert (Stabilizing().bounds, Stabilizing().form, Stabilizing().estimates_payload) == (None, None, False)
    assert (Robust().bounds, Robust().form) == ("oracle", "weighted")  # its fields
    assert Robust(bounds="interval", form="paper").bounds == "interval"
    assert Adaptive().estimates_payload and Adaptive().bounds is None
    # class attributes of the base, not dataclass fields: a scenario's YAML does not grow them
    assert "bounds" not in {f.name for f in dataclasses.fields(Stabilizing)}


def test_register_law_refuses_settings_without_the_base():
    @dataclasses.dataclass(frozen=True)
    class Stray:
        name: ClassVar[str] = "stray_law_without_base"

    with pytest.raises(TypeError, match="LawSettingsBase"):
        register_law(Stray)
    assert "stray_law_without_base" not in LAWS


def test_the_payload_set_is_declared_once_and_none_for_a_law_without_one():
    assert Stabilizing().relative_mass_uncertainty is None  # the base's neutral default
    assert Robust().relative_mass_uncertainty == Adaptive().relative_mass_uncertainty == 0.2  # their fields
    for name, cls in LAWS.items():
        s = cls()
        declares = s.bounds == "interval" or s.estimates_payload
        assert not declares or 0.0 < s.relative_mass_uncertainty < 1.0, name


@pytest.mark.parametrize("law, changes", [
    ("adaptive", {"lambdas": (8.0, 8.0, 8.0, 4.0, 4.0, 4.0), "q_scale": 1e3, "relative_mass_uncertainty": 0.3}),
    ("robust", {"lambdas": (12.0, 11.0, 10.0, 6.0, 5.0, 4.0), "q_scale": 5e4, "relative_mass_uncertainty": 0.1}),
    ("resolved_acceleration", {"lambda_e": 7.0, "lambda_virtual": 3.0}),
])
def test_the_certificate_reads_the_laws_own_gains(law, changes):
    """What the certificate is computed for comes from the law's ``feedback_gains`` and its
    declared set, never from a default standing in for a missing field."""
    from mami_drake.simulation import Scenario
    from mami_drake.verification.certificate import settings_from_scenario

    s = Scenario().with_law(law, **changes)
    c = settings_from_scenario(s)
    gains = s.control.law.feedback_gains(3)
    assert c.lambdas == tuple(gains.lambdas) and c.q_scale == gains.q_scale
    assert c.relative_mass_uncertainty == changes.get("relative_mass_uncertainty")
    if law == "resolved_acceleration":
        assert c.lambdas == (7.0,) * 3 + (3.0,) * 3


def test_a_new_law_packs_and_reads_its_own_parameters_without_touching_shared_code():
    """A law defined outside the package (here) with a float and an int of its own: its module
    packs them (``LawKernel.parameters``) and its kernel reads them by its own names; nothing in
    params.py or period.py names them. The law scales T^s by its float and, when its int is 1,
    adds its float again: T = (g + flag g) T^s."""
    import numpy as np

    from mami_drake.control.common import augmented, stabilizing
    from mami_drake.control.gains import FeedbackGains
    from mami_drake.control.laws.base import KernelLaw
    from mami_drake.control.laws.params import LI_NDIAG, LawKernel, law_lambdas, law_own, law_own_int
    from mami_drake.kernels.jit import OK, njit
    from mami_drake.mechanisms import load_mechanism

    GAIN, FLAG = 0, 0  # its own float 0 and int 0

    @njit(cache=False)
    def scaled_kernel(LF, LI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius):
        m = U.size // 2
        x = augmented(U, Ud, desired, m)
        ok, T, sigma = stabilizing(law_lambdas(LF, m), Gt, H, inertia, bias, x, desired, m)
        g = law_own(LF, m, GAIN)
        return OK, (g + law_own_int(LI, FLAG) * g) * T, np.zeros(LI[LI_NDIAG]), np.zeros(0), 0.0

    @dataclasses.dataclass
    class Scaled(LawSettingsBase):
        name: ClassVar[str] = "scaled_stabilizing_plugin"
        gain: float = 0.5
        doubled: bool = True
        kernel: ClassVar = LawKernel(
            scaled_kernel, parameters=lambda s, model, true: ((s.gain,), (1 if s.doubled else 0,)))

        def feedback_gains(self, task_dim):
            return FeedbackGains()

    model = load_mechanism("parallel")
    rng = np.random.default_rng(7)
    phi = model.phi0 + rng.uniform(-0.02, 0.02, model.n_phi)
    step = model.step(phi, rng.normal(scale=0.2, size=model.n_phi))
    desired = rng.normal(scale=0.01, size=3 * model.task_dim)
    reference = KernelLaw(Stabilizing(), model)(step, desired, 0.0).torque
    for gain, doubled in ((0.5, True), (2.0, False)):
        torque = KernelLaw(Scaled(gain=gain, doubled=doubled), model)(step, desired, 0.0).torque
        # The same T^s times an exact power-of-two factor: equal to the bit.
        np.testing.assert_array_equal(torque, (gain * (2 if doubled else 1)) * reference)
