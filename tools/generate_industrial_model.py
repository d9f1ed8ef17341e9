"""Writes ``models/industrial/industrial_scara_stage.sdf`` from IndustrialGeometry.

Run from the repository root: ``python tools/generate_industrial_model.py``. The committed
file is this script's output; ``tests/test_industrial_model.py`` regenerates it and checks
that it matches.

An industrial-type macro-micro manipulator in a horizontal plane: a SCARA-like macro robot
(three revolute joints about the vertical: shoulder, elbow and the quill's rotation; the
SCARA's vertical axis is left out, the task is planar) carrying a flexure-guided XY + theta
micro stage (two prismatic joints and one revolute joint, each on a flexure with its own
stiffness; the stiffness and damping are in ``mechanism.yaml``), with the payload plate on
top. Every joint is zero at home: each link's SDF pose is its home pose. The values, and
where each comes from, are in ``docs/industrial_mechanism.md`` and beside each field below.

The script depends on numpy only (not on the ``mami_drake`` package). It evaluates the
design's conditioning along the paper's motion with its own planar kinematics
(``design_margins``); the numbers go into the file's opening comment, and the tests
recompute them with Drake.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "models" / "industrial" / "industrial_scara_stage.sdf"

# The paper's desired motion (section 3.4), which this robot follows unchanged:
# x_d = x_0 + A (1 - cos 2 pi f t), same in y, theta_d = theta_0, over T seconds.
PATH_AMPLITUDE = 0.15  # A [m]
PATH_FREQUENCY = 0.5  # f [Hz]
PATH_DURATION = 2.0  # T [s]


@dataclass(frozen=True)
class IndustrialGeometry:
    """Every value of ``models/industrial/industrial_scara_stage.sdf`` (SI units)."""

    # --- the SCARA (macro). A mid-size SCARA of 700 mm reach (the 10 kg payload class):
    # inner arm 0.4 m, outer arm 0.3 m between joint axes.
    arm_lengths: tuple[float, float] = (0.4, 0.3)  # [m]
    # Moving masses: inner arm with the elbow's motor and strain-wave gear 12 kg; outer arm
    # with the quill (ball-screw spline) and its two motors 8 kg; the quill's rotating part
    # with the stage's fixed base 3 kg. The whole 10 kg-class SCARA weighs ~45-50 kg, most of
    # it in the base and shoulder column, which do not move.
    arm_masses: tuple[float, float] = (12.0, 8.0)  # [kg]
    # Centre of mass along each arm from its proximal joint: the elbow's motor sits at the
    # inner arm's distal end, the quill's motors near the outer arm's.
    arm_com: tuple[float, float] = (0.22, 0.18)  # [m]
    # Rotational inertia about each arm's centre of mass and the vertical [kg m^2]: a box of
    # the arm's length and a 0.12 m (inner) / 0.10 m (outer) width, m (L^2 + w^2) / 12.
    arm_widths: tuple[float, float] = (0.12, 0.10)  # [m]
    quill_mass: float = 3.0  # [kg]: the quill's rotating part and the stage's base frame
    quill_radius: float = 0.08  # [m]: a disc of this radius for its inertia, m r^2 / 2
    # --- the flexure XY + theta stage (micro), on the quill, centred on the quill's axis.
    # Moving masses of a voice-coil flexure stage of this size: X carriage (carries Y and
    # theta), Y carriage (carries theta), theta rotor [kg].
    carriage_masses: tuple[float, float, float] = (0.8, 0.6, 0.3)
    carriage_side: float = 0.15  # [m]: square carriages, for their inertia m a^2 / 6
    rotor_radius: float = 0.05  # [m]
    # Stroke: +-1 mm in x and y, +-5 mrad in theta (a voice-coil flexure stage's class:
    # +-0.1 to +-5 mm; the flexure's elastic limit sets it).
    stroke_xy: float = 1.0e-3  # [m]
    stroke_theta: float = 5.0e-3  # [rad]
    # --- the plate (payload) on the rotor: tool, fixture and part; a 0.12 m square.
    plate_mass: float = 2.0  # [kg]: within the class's 5 kg rated / 10 kg maximum load
    plate_side: float = 0.12  # [m]
    # --- actuator limits (the model's effort limits, applied per joint): the SCARA's joint
    # torques [N m] (shoulder, elbow, quill): the maximum output torques of its strain-wave
    # servo actuators, CHA-25A / CHA-20A / CHA-14A class (models/industrial/
    # scara_strain_wave.actuation.yaml; docs/industrial_mechanism.md); the stage's voice-coil
    # peak forces [N] (x, y) and its rotary voice coil's peak torque [N m].
    macro_effort: tuple[float, float, float] = (157.0, 56.0, 18.0)
    micro_effort: tuple[float, float, float] = (100.0, 100.0, 2.0)
    # --- the home pose: elbow bent 90 deg; the plate at the world origin, 0.5 m from the
    # shoulder's axis, in the direction 155 deg from world +x as seen from the shoulder
    # (chosen so that the paper's path keeps the elbow within 81.6-97 deg; see
    # design_margins); the quill turned so that the stage's x axis is world +x.
    elbow_home_deg: float = 90.0
    plate_direction_deg: float = 155.0
    link_height: float = 0.05  # [m]: visual boxes; no collision geometry

    @property
    def reach_home(self) -> float:
        L1, L2 = self.arm_lengths
        e = math.radians(self.elbow_home_deg)
        return math.hypot(L1 + L2 * math.cos(e), L2 * math.sin(e))

    @property
    def home_angles(self) -> np.ndarray:
        """(shoulder's link direction, elbow turn, quill turn) at home [rad]."""
        L1, L2 = self.arm_lengths
        e = math.radians(self.elbow_home_deg)
        a1 = math.radians(self.plate_direction_deg) - math.atan2(L2 * math.sin(e), L1 + L2 * math.cos(e))
        return np.array([a1, e, -(a1 + e)])

    @property
    def base_point(self) -> np.ndarray:
        """The shoulder's axis in the world, so that the plate is at the origin at home."""
        d = math.radians(self.plate_direction_deg)
        return -self.reach_home * np.array([math.cos(d), math.sin(d)])


def _e(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def macro_points(geometry: IndustrialGeometry, q_l) -> dict:
    """Joint axes (shoulder, elbow, quill) and link directions at macro angles q_l (0 = home)."""
    L1, L2 = geometry.arm_lengths
    angles = np.cumsum(geometry.home_angles + np.asarray(q_l, dtype=float))
    j1 = geometry.base_point
    j2 = j1 + L1 * _e(angles[0])
    j3 = j2 + L2 * _e(angles[1])
    return dict(joints=np.array([j1, j2, j3]), angles=angles)


def path_offsets(samples: int = 401) -> np.ndarray:
    t = np.linspace(0.0, PATH_DURATION, samples)
    return PATH_AMPLITUDE * (1.0 - np.cos(2.0 * math.pi * PATH_FREQUENCY * t))


def design_margins(geometry: IndustrialGeometry, samples: int = 401) -> dict:
    """The elbow's bend and sigma_min of G_l along the paper's path (stage at nominal, theta
    fixed: the quill's axis, which is the plate's centre, translates with the plate)."""
    L1, L2 = geometry.arm_lengths
    base = geometry.base_point
    elbows, sigmas = [], []
    for s in path_offsets(samples):
        t = np.array([s, s]) - base
        c = (t @ t - L1**2 - L2**2) / (2 * L1 * L2)
        if abs(c) > 1.0:
            raise ValueError(f"path offset {s} m is out of reach")
        e = math.acos(c)
        a1 = math.atan2(t[1], t[0]) - math.atan2(L2 * math.sin(e), L1 + L2 * math.cos(e))
        j2 = base + L1 * _e(a1)
        p = base + t
        # Columns (v_x, v_y, w_z) of the plate for the three revolute joints.
        r = np.array([p - base, p - j2, p - p])
        G_l = np.vstack([-r[:, 1], r[:, 0], np.ones(3)])
        elbows.append(math.degrees(e))
        sigmas.append(np.linalg.svd(G_l, compute_uv=False)[-1])
    return dict(elbow_deg=(min(elbows), max(elbows)), path_sigma_l=min(sigmas))


def _fmt(x: float) -> str:
    return f"{0.0 if abs(x) < 1e-14 else x:.15g}"


def _g(x: float) -> str:
    return f"{x:.3g}"


def _pose(xy, yaw: float, z: float = 0.0) -> str:
    return f"{_fmt(xy[0])} {_fmt(xy[1])} {_fmt(z)} 0 0 {_fmt(math.atan2(math.sin(yaw), math.cos(yaw)))}"


def _link(name, xy, yaw, mass, com_x, izz, visual_size, visual_x, color, z=0.0) -> str:
    # In-plane inertias: half the polar one (a thin body), enough for a planar model whose
    # joints never tilt it (they keep the triangle inequality).
    ixx = izz / 2.0
    return f"""    <link name="{name}">
      <pose>{_pose(xy, yaw)}</pose>
      <inertial>
        <pose>{_fmt(com_x)} 0 0 0 0 0</pose>
        <mass>{_fmt(mass)}</mass>
        <inertia>
          <ixx>{_fmt(ixx)}</ixx><iyy>{_fmt(ixx)}</iyy><izz>{_fmt(izz)}</izz>
          <ixy>0</ixy><ixz>0</ixz><iyz>0</iyz>
        </inertia>
      </inertial>
      <visual name="{name}_visual">
        <pose>{_fmt(visual_x)} 0 {_fmt(z)} 0 0 0</pose>
        <geometry><box><size>{visual_size}</size></box></geometry>
        <material><diffuse>{color}</diffuse></material>
      </visual>
    </link>
"""


def _joint(name, kind, parent, child, axis, lower=None, upper=None, effort=None) -> str:
    limit = ""
    if lower is not None or effort is not None:
        parts = []
        if lower is not None:
            parts.append(f"<lower>{_fmt(lower)}</lower><upper>{_fmt(upper)}</upper>")
        if effort is not None:
            parts.append(f"<effort>{_fmt(effort)}</effort>")
        limit = "\n        <limit>" + "".join(parts) + "</limit>"
    return f"""    <joint name="{name}" type="{kind}">
      <parent>{parent}</parent>
      <child>{child}</child>
      <axis>
        <xyz>{axis}</xyz>{limit}
      </axis>
    </joint>
"""


HEADER = """<?xml version="1.0"?>
<!--
  industrial_scara_stage.sdf: an industrial-type macro-micro manipulator, a SCARA-like
  macro robot carrying a flexure-guided XY + theta micro stage, in a horizontal plane.
  GENERATED by tools/generate_industrial_model.py from IndustrialGeometry: edit that,
  rerun it. Values and their sources: docs/industrial_mechanism.md.

  Topology: a tree, no loop closures: world - scara_link_1 (scara_joint_1, shoulder) -
  scara_link_2 (scara_joint_2, elbow) - quill (scara_joint_3, the quill's rotation) -
  stage_x_carriage (stage_x, prismatic along the quill's x) - stage_y_carriage (stage_y,
  prismatic along its y) - stage_rotor (stage_theta, revolute) = plate (fixed).
  Revolute axes along +z; gravity along -z does no work. Every joint is actuated;
  actuator order = phi: scara_joint_1..3 (phi_l), stage_x, stage_y, stage_theta (phi_s,
  nominal 0). Every link's pose is its home pose (the zero configuration is home).
  The stage's flexure stiffness and damping: models/industrial/mechanism.yaml.

  Values:
    arms {L} m between axes, {m} kg, centre of mass {com} m from the proximal axis,
      I_zz about it {izz} kg m^2; quill {mq} kg; stage carriages {mc} kg (x, y, theta);
      plate {mp} kg, side {side} m;
    home: elbow bent {elbow} deg, the plate at the world origin {reach} m from the
      shoulder's axis at ({bx}, {by}) m; the stage's x axis along world +x.
    paper path: x, y += A (1 - cos 2 pi f t), A = {A} m, f = {f} Hz, over {T} s, theta
      fixed, stage at nominal: the elbow's bend stays within {e0}-{e1} deg and
      sigma_min(G_l) >= {sig} (G_l's rows v_x, v_y [m/rad], w_z [rad/rad]).
    stroke: stage_x, stage_y +-{sxy} m, stage_theta +-{sth} rad (joint limits);
    effort limits: scara joints {em} N m; stage {es} (N, N, N m).
-->
"""


def build_sdf(geometry: IndustrialGeometry) -> str:
    g = geometry
    margins = design_margins(g)
    home = macro_points(g, np.zeros(3))
    L1, L2 = g.arm_lengths
    izz = [m * (L**2 + w**2) / 12.0 for m, L, w in zip(g.arm_masses, g.arm_lengths, g.arm_widths, strict=True)]
    out = [
        HEADER.format(
            L=" / ".join(_g(x) for x in g.arm_lengths),
            m=" / ".join(_g(x) for x in g.arm_masses),
            com=" / ".join(_g(x) for x in g.arm_com),
            izz=" / ".join(_g(x) for x in izz),
            mq=_g(g.quill_mass),
            mc=" / ".join(_g(x) for x in g.carriage_masses),
            mp=_g(g.plate_mass),
            side=_g(g.plate_side),
            elbow=_g(g.elbow_home_deg),
            reach=_g(g.reach_home),
            bx=_g(g.base_point[0]),
            by=_g(g.base_point[1]),
            A=_g(PATH_AMPLITUDE),
            f=_g(PATH_FREQUENCY),
            T=_g(PATH_DURATION),
            e0=_g(margins["elbow_deg"][0]),
            e1=_g(margins["elbow_deg"][1]),
            sig=_g(margins["path_sigma_l"]),
            sxy=_g(g.stroke_xy),
            sth=_g(g.stroke_theta),
            em=" / ".join(_g(x) for x in g.macro_effort),
            es=" / ".join(_g(x) for x in g.micro_effort),
        ),
        '<sdf version="1.9">\n  <model name="industrial_scara_stage">\n',
    ]
    h = g.link_height
    out.append(_link("scara_link_1", home["joints"][0], home["angles"][0], g.arm_masses[0], g.arm_com[0], izz[0],
                     f"{_fmt(L1)} {_fmt(g.arm_widths[0])} {_fmt(h)}", L1 / 2, "0.9 0.9 0.92 1"))
    out.append(_joint("scara_joint_1", "revolute", "world", "scara_link_1", "0 0 1", effort=g.macro_effort[0]))
    out.append(_link("scara_link_2", home["joints"][1], home["angles"][1], g.arm_masses[1], g.arm_com[1], izz[1],
                     f"{_fmt(L2)} {_fmt(g.arm_widths[1])} {_fmt(h)}", L2 / 2, "0.8 0.8 0.85 1", z=h))
    out.append(_joint("scara_joint_2", "revolute", "scara_link_1", "scara_link_2", "0 0 1", effort=g.macro_effort[1]))
    q_izz = g.quill_mass * g.quill_radius**2 / 2.0
    out.append(_link("quill", home["joints"][2], home["angles"][2], g.quill_mass, 0.0, q_izz,
                     f"{_fmt(2 * g.quill_radius)} {_fmt(2 * g.quill_radius)} {_fmt(h / 2)}", 0.0, "0.3 0.3 0.35 1",
                     z=-h))
    out.append(_joint("scara_joint_3", "revolute", "scara_link_2", "quill", "0 0 1", effort=g.macro_effort[2]))
    a = g.carriage_side
    yaw = home["angles"][2]
    mx, my, mr = g.carriage_masses
    out.append(_link("stage_x_carriage", home["joints"][2], yaw, mx, 0.0, mx * a**2 / 6.0,
                     f"{_fmt(a)} {_fmt(a)} 0.01", 0.0, "0.2 0.5 0.8 1", z=-1.5 * h))
    out.append(_joint("stage_x", "prismatic", "quill", "stage_x_carriage", "1 0 0",
                      -g.stroke_xy, g.stroke_xy, g.micro_effort[0]))
    out.append(_link("stage_y_carriage", home["joints"][2], yaw, my, 0.0, my * (0.9 * a) ** 2 / 6.0,
                     f"{_fmt(0.9 * a)} {_fmt(0.9 * a)} 0.01", 0.0, "0.3 0.6 0.9 1", z=-1.5 * h - 0.01))
    out.append(_joint("stage_y", "prismatic", "stage_x_carriage", "stage_y_carriage", "0 1 0",
                      -g.stroke_xy, g.stroke_xy, g.micro_effort[1]))
    r = g.rotor_radius
    out.append(_link("stage_rotor", home["joints"][2], yaw, mr, 0.0, mr * r**2 / 2.0,
                     f"{_fmt(2 * r)} {_fmt(2 * r)} 0.01", 0.0, "0.85 0.2 0.2 1", z=-1.5 * h - 0.02))
    out.append(_joint("stage_theta", "revolute", "stage_y_carriage", "stage_rotor", "0 0 1",
                      -g.stroke_theta, g.stroke_theta, g.micro_effort[2]))
    s = g.plate_side
    out.append(_link("plate", home["joints"][2], yaw, g.plate_mass, 0.0, g.plate_mass * s**2 / 6.0,
                     f"{_fmt(s)} {_fmt(s)} 0.008", 0.0, "0.85 0.65 0.2 0.7", z=-1.5 * h - 0.03))
    out.append("""    <joint name="plate_mount" type="fixed">
      <parent>stage_rotor</parent>
      <child>plate</child>
    </joint>
    <!-- The end effector: the plate's centre, where an end-point sensor measures its pose. -->
    <frame name="end_effector" attached_to="plate">
      <pose>0 0 0 0 0 0</pose>
    </frame>
""")
    out.append("  </model>\n</sdf>\n")
    return "".join(out)


def main() -> None:
    OUTPUT.parent.mkdir(parents=True, exist_ok=True)
    OUTPUT.write_text(build_sdf(IndustrialGeometry()))


if __name__ == "__main__":
    main()
