"""Writes ``models/serial/mami_serial.sdf`` (the serial-type MAMI manipulator) from SerialGeometry.

Run from the repository root: ``python tools/generate_serial_model.py``. The committed file
is this script's output; ``tests/test_serial_model.py`` regenerates it and checks it matches.

The serial type of W. Cho, "Control of a High Precision Macro-Micro Robotic Manipulator
System" (Fig. 1 shows it beside the parallel type): a planar 3R macro arm carrying a planar
3R micro wrist that carries the payload plate, all in a horizontal plane. Every joint is
zero at home: each link's SDF pose is its home pose, so the plant's default configuration
is the home pose.

The script depends on numpy only (not on the ``mami_drake`` package). Besides the SDF it
evaluates the design's conditioning with its own planar kinematics (``design_margins``);
the numbers go into the file's opening comment, and the tests recompute them with Drake.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "models" / "serial" / "mami_serial.sdf"

# The paper's desired motion (section 3.4): x_d = x_0 + A (1 - cos 2 pi f t), same in y,
# theta_d = theta_0, over T seconds. The plate goes up to 2A along the +x, +y diagonal and back.
PATH_AMPLITUDE = 0.15  # A [m]
PATH_FREQUENCY = 0.5  # f [Hz]
PATH_DURATION = 2.0  # T [s]: one period


@dataclass(frozen=True)
class SerialGeometry:
    """The serial-type MAMI manipulator: every value of ``models/serial/mami_serial.sdf``.

    Angles of the home pose: the first macro angle is macro_link_1's direction from world +x;
    every other one is a link's turn from the link before it (counter-clockwise positive).
    """

    # Macro arm: decreasing lengths as in most serial arms (reach 2.4 m, the parallel model's
    # 1 m large links for the longest); the 2R part (1.0, 0.8) reaches 0.2..1.8 m.
    macro_link_lengths: tuple[float, float, float] = (1.0, 0.8, 0.6)  # [m]
    # Thin uniform bars of one section, 30 kg/m: heavier per metre than the parallel model's
    # 20 kg/m large links, since each serial link carries the rest of the arm as a cantilever.
    macro_link_masses: tuple[float, float, float] = (30.0, 24.0, 18.0)  # [kg]
    # Micro wrist: the paper's small-link length (section 3.4: 5 cm), thin uniform bars.
    micro_link_lengths: tuple[float, float, float] = (0.05, 0.05, 0.05)  # [m]
    micro_link_masses: tuple[float, float, float] = (1.0, 1.0, 1.0)  # [kg]: light, high bandwidth
    # Payload plate, uniform thin square, centre of mass at the tip of micro_link_3.
    plate_side: float = 0.2  # [m]
    # Plate with its payload: arms of 1.3-1.75 m reach are rated 12.5-20 kg (e.g. UR10e, UR20),
    # SCARAs of 1 m 10-20 kg; 15 kg is ~1/5 of the 72 kg macro arm, the parallel model's ratio
    # (30 kg on 120 kg of large links).
    plate_mass: float = 15.0  # [kg]
    # Home pose. Elbow at 90 deg (G_l is singular iff the macro joints are collinear, i.e.
    # macro_joint_2's bend is 0 or 180 deg); macro_link_3 turned back by 90 deg more. The arm
    # points along -x, so the paper's +x,+y path draws the wrist in towards the base: the elbow
    # opens from 90 to 124 deg, away from both singular bends.
    macro_home_deg: tuple[float, float, float] = (180.0, 90.0, 90.0)
    # Wrist bends of 90 deg each (G_s is singular iff the micro joints are collinear, i.e.
    # micro_joint_2's bend is 0 or 180 deg): the wrist is three sides of a 5 cm square.
    micro_home_deg: tuple[float, float, float] = (90.0, 90.0, 90.0)
    # Plate pose at home (x_0, y_0 [m], theta_0 [deg]): the world origin, as in the parallel
    # model; the base point follows from it (``base_point``).
    plate_home: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Micro range |phi_s - phi_s0| <= this [rad]: micro_joint_2's bend stays within
    # 90 +- 28.6 deg, >= 61 deg away from collinear (the parallel model's margin).
    micro_joint_limit: float = 0.5
    # Visual sections (box width = height) [m]; no collision geometry.
    macro_link_widths: tuple[float, float, float] = (0.05, 0.045, 0.04)
    micro_link_width: float = 0.012
    plate_thickness: float = 0.01

    @property
    def lengths(self) -> np.ndarray:
        """All six link lengths, macro then micro (micro_link_3: micro_joint_3 to plate centre)."""
        return np.array(self.macro_link_lengths + self.micro_link_lengths, dtype=float)

    @property
    def home_turns(self) -> np.ndarray:
        """The six home angles [rad] (the first absolute, the rest relative)."""
        return np.radians(np.array(self.macro_home_deg + self.micro_home_deg, dtype=float))

    @property
    def base_point(self) -> np.ndarray:
        """macro_joint_1's axis in the world [m], so that the plate is at ``plate_home`` at home."""
        chain = chain_pose(self, np.zeros(6), base=np.zeros(2))
        return np.array(self.plate_home[:2]) - chain["plate"]


def _e(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def chain_pose(geometry: SerialGeometry, q, base=None) -> dict:
    """Planar forward kinematics at joint angles q (macro 1..3, micro 1..3; 0 = home).

    Returns the six joint points ``joints`` (6, 2), the link directions ``angles`` (6), the
    plate centre ``plate`` (2) and its yaw ``theta`` [rad].
    """
    base = geometry.base_point if base is None else np.asarray(base, dtype=float)
    angles = np.cumsum(geometry.home_turns + np.asarray(q, dtype=float))
    points = [base]
    for length, angle in zip(geometry.lengths, angles, strict=True):
        points.append(points[-1] + length * _e(angle))
    theta = math.radians(geometry.plate_home[2]) + float(np.sum(q))
    return dict(joints=np.array(points[:6]), angles=angles, plate=points[6], theta=theta)


def task_jacobian(joints: np.ndarray, plate: np.ndarray) -> np.ndarray:
    """Rows (w_z, v_x, v_y) of the plate frame, one column per revolute joint at ``joints``."""
    r = plate - joints
    return np.vstack([np.ones(len(joints)), -r[:, 1], r[:, 0]])


def path_offsets(samples: int = 401) -> np.ndarray:
    """The paper's plate displacement (dx = dy) [m] at ``samples`` times over the duration."""
    t = np.linspace(0.0, PATH_DURATION, samples)
    return PATH_AMPLITUDE * (1.0 - np.cos(2.0 * math.pi * PATH_FREQUENCY * t))


def macro_inverse(geometry: SerialGeometry, displacement) -> np.ndarray:
    """Macro joint angles (offsets from home) moving the plate by ``displacement`` at fixed yaw.

    The micro joints stay at nominal and the yaw is fixed, so macro_link_3 keeps its
    direction and macro_joint_3's axis translates with the plate: a 2R problem for the first
    two links, on the home pose's elbow branch. Raises ValueError out of reach.
    """
    home = chain_pose(geometry, np.zeros(6))
    L1, L2 = geometry.macro_link_lengths[:2]
    target = home["joints"][2] + np.asarray(displacement, dtype=float) - home["joints"][0]
    c = (target @ target - L1**2 - L2**2) / (2 * L1 * L2)
    if abs(c) > 1.0:
        raise ValueError(f"plate displacement {displacement} is out of the macro arm's reach")
    elbow = math.copysign(math.acos(c), math.sin(geometry.home_turns[1]))
    a1 = math.atan2(target[1], target[0]) - math.atan2(L2 * math.sin(elbow), L1 + L2 * math.cos(elbow))
    a3 = home["angles"][2]
    turns = np.array([a1, elbow, a3 - a1 - elbow])
    q = turns - geometry.home_turns[:3]
    return (q + math.pi) % (2 * math.pi) - math.pi


def design_margins(geometry: SerialGeometry, samples: int = 401) -> dict:
    """Conditioning at home and along the paper's path (micro joints at nominal)."""
    home = chain_pose(geometry, np.zeros(6))
    J = task_jacobian(home["joints"], home["plate"])
    G_l, G_s = J[:, :3], J[:, 3:]
    path_sigma_l, path_sigma_s, elbows = [], [], []
    for s in path_offsets(samples):
        q_l = macro_inverse(geometry, (s, s))
        pose = chain_pose(geometry, np.concatenate([q_l, np.zeros(3)]))
        J = task_jacobian(pose["joints"], pose["plate"])
        path_sigma_l.append(np.linalg.svd(J[:, :3], compute_uv=False)[-1])
        path_sigma_s.append(np.linalg.svd(J[:, 3:], compute_uv=False)[-1])
        elbows.append(geometry.home_turns[1] + q_l[1])
    return dict(
        cond_l=np.linalg.cond(G_l),
        cond_s=np.linalg.cond(G_s),
        # w_z scaled by the micro link length: the wrist's conditioning in its own units.
        cond_s_scaled=np.linalg.cond(np.diag([geometry.micro_link_lengths[0], 1.0, 1.0]) @ G_s),
        det_l=abs(np.linalg.det(G_l)),
        det_s=abs(np.linalg.det(G_s)),
        sigma_l=np.linalg.svd(G_l, compute_uv=False)[-1],
        sigma_s=np.linalg.svd(G_s, compute_uv=False)[-1],
        path_sigma_l=min(path_sigma_l),
        path_sigma_s=min(path_sigma_s),
        elbow_deg=(math.degrees(min(elbows)), math.degrees(max(elbows))),
    )


def _fmt(x: float) -> str:
    return f"{0.0 if abs(x) < 1e-14 else x:.15g}"


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def _pose(xy, yaw: float) -> str:
    return f"{_fmt(xy[0])} {_fmt(xy[1])} 0 0 0 {_fmt(_wrap(yaw))}"


def _g(x: float) -> str:
    return f"{x:.3g}"


HEADER = """<?xml version="1.0"?>
<!--
  mami_serial.sdf: the serial-type macro-micro (MAMI) manipulator of
  W. Cho, "Control of a High Precision Macro-Micro Robotic Manipulator System"
  (Fig. 1 shows it beside the parallel type of models/mami_parallel.sdf; the paper
  gives numbers for the parallel type only, section 3.4, so the serial values below
  are chosen in their spirit, each with its reason).
  GENERATED by tools/generate_serial_model.py from SerialGeometry: edit that, rerun it.

  Sketch at home, default SerialGeometry (horizontal plane, x right, y up, z up;
  gravity along -z does no work on these joints). J1..J3 macro joints, M1..M3
  micro joints, P plate centre; not to scale (the translucent plate covers the wrist):

     J2 o<=========================o J1 base (macro_joint_1), fixed
        |      macro_link_1
        |
        | macro_link_2                          wrist, enlarged:
        v                                           M3 o<====o M2
     J3 o=====================>o M1                    |     ^   micro_link_2 (top),
            macro_link_3                               v     |   _1 (right), _3 (left)
                                                       P     o M1
                                    (P lies on macro_link_3, one micro link before M1)

  Topology: a tree, no loop closures, world - macro_link_1 - macro_link_2 -
  macro_link_3 - micro_link_1 - micro_link_2 - micro_link_3 = plate (fixed joint
  plate_mount). Six revolute joints, every one about +z and actuated; mobility 6.
  Actuators (declaration order = plant actuator order = phi):
    0 macro_joint_1, 1 macro_joint_2, 2 macro_joint_3   (phi_l)
    3 micro_joint_1, 4 micro_joint_2, 5 micro_joint_3   (phi_s, nominal phi_s0 = 0)

  Frames: every link frame sits at the link's proximal joint with +x along the
  link. Each link's pose below is its HOME pose, so the zero configuration is home
  (micro joints at nominal). The plate frame is the end effector: its origin is the
  plate's centre of mass, at the tip of micro_link_3; its +x is world +x at home.

  Values (the reasons are also beside each field of SerialGeometry):
    macro links {Lm} m, {mm} kg: thin uniform bars of one section
      ({rho} kg/m), centre of mass at mid-length; decreasing lengths as in most
      serial arms, the longest the parallel model's 1 m large link; heavier per
      metre than its 20 kg/m links: a serial link is a cantilever carrying the
      rest of the arm;
    micro links {Ls} m (the paper's 5 cm small links), {ms} kg,
      thin uniform bars: light and short, the high-bandwidth stage;
    plate: uniform thin square, side {side} m, {mp} kg with its payload: arms of
      1.3-1.75 m reach are rated 12.5-20 kg, and {ratio} % of the {arm} kg macro arm is
      near the parallel model's 25 % (30 kg on 120 kg of large links); polar inertia
      m a^2/6 = {izz} kg m^2, so its rotational inertia scales with its mass;
    home: macro_link_1 along {a1} deg from world +x, then turns of {macro_turns} deg at
      macro_joint_2 / _3 and {micro_turns} deg at micro_joint_1 / _2 / _3;
      plate at ({x0}, {y0}) m, theta_0 = {th0} deg (the world origin, as in the
      parallel model); base point J1 at ({bx}, {by}) m.
      G_l (G_s), the Jacobian of the plate's (w_z, v_x, v_y) w.r.t. the macro
      (micro) joints, is singular iff the macro (micro) joint axes are collinear,
      i.e. iff macro_joint_2's (micro_joint_2's) bend is 0 or 180 deg: both are
      bent 90 deg. At home cond(G_l) = {cond_l}, cond(G_s) = {cond_s} in SI units (G_s's
      translation rows are ~5 cm/rad against 1 rad/rad for w_z: no 5 cm wrist gets
      below ~49; with w_z scaled by the micro link length, cond = {cond_s_scaled});
      |det G_l| / |det G_s| = {det_ratio} (the ratio of the joint triangles' areas).
    paper path: x, y += A (1 - cos 2 pi f t), A = {A} m, f = {f} Hz, over {T} s,
      theta fixed, micro at nominal. The arm points along -x, so the path draws
      the wrist towards the base and macro_joint_2's bend opens from {elb0} to
      {elb1} deg; over the path min sigma(G_l) = {path_l} and min sigma(G_s) = {path_s}
      (the wrist only translates).
    micro joints: range +-{lim} rad about nominal, so micro_joint_2's bend stays
      >= {margin} deg away from collinear (the parallel model's margin); macro
      joints: no position limits (links stacked in z may turn fully); no joint
      has an effort limit.
-->
"""


def _list(values) -> str:
    return " / ".join(_g(v) for v in values)


def header(geometry: SerialGeometry) -> str:
    g = geometry
    m = design_margins(g)
    base = g.base_point
    arm = sum(g.macro_link_masses)
    return HEADER.format(
        Lm=_list(g.macro_link_lengths),
        mm=_list(g.macro_link_masses),
        rho=_g(g.macro_link_masses[0] / g.macro_link_lengths[0]),
        Ls=_list(g.micro_link_lengths),
        ms=_list(g.micro_link_masses),
        side=_g(g.plate_side),
        mp=_g(g.plate_mass),
        ratio=f"{100 * g.plate_mass / arm:.0f}",
        arm=_g(arm),
        izz=_g(g.plate_mass * g.plate_side**2 / 6.0),
        a1=_g(g.macro_home_deg[0]),
        macro_turns=_list(g.macro_home_deg[1:]),
        micro_turns=_list(g.micro_home_deg),
        x0=_g(g.plate_home[0]),
        y0=_g(g.plate_home[1]),
        th0=_g(g.plate_home[2]),
        bx=_g(base[0]),
        by=_g(base[1]),
        cond_l=_g(m["cond_l"]),
        cond_s=_g(m["cond_s"]),
        cond_s_scaled=_g(m["cond_s_scaled"]),
        det_ratio=_g(m["det_l"] / m["det_s"]),
        A=_g(PATH_AMPLITUDE),
        f=_g(PATH_FREQUENCY),
        T=_g(PATH_DURATION),
        elb0=_g(m["elbow_deg"][0]),
        elb1=_g(m["elbow_deg"][1]),
        path_l=_g(m["path_sigma_l"]),
        path_s=_g(m["path_sigma_s"]),
        lim=_fmt(g.micro_joint_limit),
        margin=_g(90 - math.degrees(g.micro_joint_limit)),
    )


def _bar_link(name: str, xy, yaw: float, mass: float, length: float, width: float, color: str) -> str:
    i = mass * length**2 / 12.0  # thin uniform bar along x, about its centre of mass
    return f"""    <link name="{name}">
      <pose>{_pose(xy, yaw)}</pose>
      <inertial>
        <pose>{_fmt(length / 2)} 0 0 0 0 0</pose>
        <mass>{_fmt(mass)}</mass>
        <inertia>
          <ixx>0</ixx><iyy>{_fmt(i)}</iyy><izz>{_fmt(i)}</izz>
          <ixy>0</ixy><ixz>0</ixz><iyz>0</iyz>
        </inertia>
      </inertial>
      <visual name="{name}_visual">
        <pose>{_fmt(length / 2)} 0 0 0 0 0</pose>
        <geometry><box><size>{_fmt(length)} {_fmt(width)} {_fmt(width)}</size></box></geometry>
        <material><diffuse>{color}</diffuse></material>
      </visual>
    </link>
"""


def _revolute(name: str, parent: str, child: str, limit: float | None = None) -> str:
    lim = ""
    if limit is not None:
        lim = f"\n        <limit><lower>{_fmt(-limit)}</lower><upper>{_fmt(limit)}</upper></limit>"
    return f"""    <joint name="{name}" type="revolute">
      <parent>{parent}</parent>
      <child>{child}</child>
      <axis>
        <xyz>0 0 1</xyz>{lim}
      </axis>
    </joint>
"""


MACRO_COLORS = ("0.25 0.4 0.8 1", "0.35 0.55 0.9 1", "0.25 0.4 0.8 1")
MICRO_COLORS = ("0.85 0.2 0.2 1", "0.95 0.35 0.3 1", "0.85 0.2 0.2 1")
PLATE_COLOR = "0.85 0.65 0.2 0.6"  # gold, translucent: the wrist under it stays visible


def build_sdf(geometry: SerialGeometry) -> str:
    home = chain_pose(geometry, np.zeros(6))
    out = [header(geometry), '<sdf version="1.9">\n  <model name="mami_serial">\n']
    parent = "world"
    for k in range(6):
        group, i = ("macro", k + 1) if k < 3 else ("micro", k - 2)
        name = f"{group}_link_{i}"
        if k < 3:
            mass, width, color = geometry.macro_link_masses[k], geometry.macro_link_widths[k], MACRO_COLORS[k]
        else:
            mass, width, color = (
                geometry.micro_link_masses[k - 3],
                geometry.micro_link_width,
                MICRO_COLORS[k - 3],
            )
        out.append(
            _bar_link(name, home["joints"][k], home["angles"][k], mass, geometry.lengths[k], width, color)
        )
        limit = geometry.micro_joint_limit if k >= 3 else None
        out.append(_revolute(f"{group}_joint_{i}", parent, name, limit))
        parent = name
    m, a = geometry.plate_mass, geometry.plate_side
    izz = m * a**2 / 6.0  # uniform thin square about its normal
    ixx = izz / 2.0  # and about each in-plane axis through the centre
    out.append(f"""    <link name="plate">
      <pose>{_pose(home["plate"], home["theta"])}</pose>
      <inertial>
        <mass>{_fmt(m)}</mass>
        <inertia>
          <ixx>{_fmt(ixx)}</ixx><iyy>{_fmt(ixx)}</iyy><izz>{_fmt(izz)}</izz>
          <ixy>0</ixy><ixz>0</ixz><iyz>0</iyz>
        </inertia>
      </inertial>
      <visual name="plate_visual">
        <geometry><box><size>{_fmt(a)} {_fmt(a)} {_fmt(geometry.plate_thickness)}</size></box></geometry>
        <material><diffuse>{PLATE_COLOR}</diffuse></material>
      </visual>
    </link>
    <joint name="plate_mount" type="fixed">
      <parent>micro_link_3</parent>
      <child>plate</child>
    </joint>
""")
    out.append("  </model>\n</sdf>\n")
    return "".join(out)


def main() -> None:
    OUTPUT.parent.mkdir(parents=True, exist_ok=True)
    OUTPUT.write_text(build_sdf(SerialGeometry()))


if __name__ == "__main__":
    main()
