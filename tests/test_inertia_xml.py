"""One link-mass override for SDF and URDF (mechanisms/inertia_xml.py)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from mami_drake.mechanisms.inertia_xml import set_link_mass


def _error(msg):
    return ValueError(msg)


def test_sdf_mass_and_inertia_scale_together():
    link = ET.fromstring("<link name='p'><inertial><mass>2</mass>"
                         "<inertia><ixx>0.5</ixx><iyy>1</iyy><izz>4</izz></inertia></inertial></link>")
    set_link_mass(link, 3.0, urdf=False, what="link 'p'", error=_error)
    assert float(link.find("inertial/mass").text) == 3.0
    assert [float(e.text) for e in link.find("inertial/inertia")] == [0.75, 1.5, 6.0]


def test_sdf_default_inertia_is_written_scaled():
    link = ET.fromstring("<link name='p'><inertial><mass>2</mass></inertial></link>")
    set_link_mass(link, 4.0, urdf=False, what="link 'p'", error=_error)
    assert {e.tag: float(e.text) for e in link.find("inertial/inertia")} == {"ixx": 2.0, "iyy": 2.0, "izz": 2.0}


def test_urdf_attributes_scale():
    link = ET.fromstring("<link name='p'><inertial><mass value='1'/>"
                         "<inertia ixx='1' iyy='2' izz='3' ixy='0' ixz='0' iyz='0'/></inertial></link>")
    set_link_mass(link, 2.0, urdf=True, what="link 'p'", error=_error)
    assert float(link.find("inertial/mass").get("value")) == 2.0
    assert float(link.find("inertial/inertia").get("izz")) == 6.0


@pytest.mark.parametrize(
    "xml, urdf, match",
    [
        ("<link name='p'/>", False, "link 'p' has no <inertial><mass> to override"),
        ("<link name='p'><inertial><mass>0</mass></inertial></link>", False, "non-positive mass 0.0"),
        ("<link name='p'><inertial><mass>abc</mass></inertial></link>", False, "mass must be a finite number"),
        ("<link name='p'><inertial><mass value='1'/></inertial></link>", True, "has no <inertial><inertia>"),
        ("<link name='p'><inertial><mass value='1'/><inertia ixx='nan'/></inertial></link>", True,
         "inertia ixx must be a finite number"),
    ],
)
def test_malformed_links_are_refused_through_the_callers_error(xml, urdf, match):
    with pytest.raises(ValueError, match=match):
        set_link_mass(ET.fromstring(xml), 1.0, urdf=urdf, what="link 'p'", error=_error)
