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
