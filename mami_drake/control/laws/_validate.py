"""Checks shared by the law settings' ``__post_init__``."""

from __future__ import annotations

import math

__all__ = ["positive"]


def positive(owner: object, *names: str) -> None:
    """Each named field of ``owner`` is a positive finite number, or a ValueError naming it."""
    for name in names:
        v = getattr(owner, name)
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{type(owner).__name__}.{name} must be a positive finite number, got {v!r}")
