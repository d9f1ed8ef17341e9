"""Overriding a link's mass in a model file's XML (SDF or URDF), its inertia scaled with it.

Both the parallel mechanism's SDF loader (its ``ModelParameters`` masses) and the generic
mechanism's loader (a description's payload mass) change a link's mass before Drake parses
the file; this is the one implementation. Uniform density and a fixed centre of mass: the
whole spatial inertia scales by mass / old mass.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Callable

__all__ = ["set_link_mass"]


def set_link_mass(link: ET.Element, mass: float, *, urdf: bool, what: str,
                  error: Callable[[str], Exception]) -> None:
    """Sets ``link``'s ``<inertial><mass>`` to ``mass`` and scales its inertia with it.

    SDF: ``<mass>`` text and ``<inertia>`` children (a missing ``<inertia>`` is SDF's default,
    ixx = iyy = izz = 1, written out scaled); URDF: ``value`` and the ``ixx``... attributes.
    ``what`` names the link in messages; ``error(message)`` makes the exception raised for a
    missing element, a non-finite number or a non-positive old mass.
    """

    def number(text, name: str) -> float:
        try:
            value = float((text or "").strip())
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise error(f"{what} {name} must be a finite number, got {text!r}")
        return value

    inertial = link.find("inertial")
    mass_el = None if inertial is None else inertial.find("mass")
    if mass_el is None:
        raise error(f"{what} has no <inertial><mass> to override")
    old = number(mass_el.get("value") if urdf else mass_el.text, "mass")
    if not old > 0:
        raise error(f"{what} has non-positive mass {old}")
    scale = mass / old
    inertia_el = inertial.find("inertia")
    if urdf:
        if inertia_el is None:
            raise error(f"{what} has no <inertial><inertia>")
        mass_el.set("value", repr(float(mass)))
        for key, text in list(inertia_el.attrib.items()):
            inertia_el.set(key, repr(number(text, f"inertia {key}") * scale))
        return
    mass_el.text = repr(float(mass))
    if inertia_el is None:  # SDF's default inertia: ixx = iyy = izz = 1
        inertia_el = ET.SubElement(inertial, "inertia")
        for key in ("ixx", "iyy", "izz"):
            ET.SubElement(inertia_el, key).text = "1"
    for el in inertia_el:
        el.text = repr(number(el.text, f"inertia <{el.tag}>") * scale)
