"""Physical model of the spacecraft–UR5 system: one source of truth for every parameter.

Everything the simulation, the kinematics and the tests need about the robot lives here:
the bus (paper, Table 1), the UR5 (CB3) standard DH table and its link inertial parameters
(Universal Robots' published values; the docs' physics page lists them), and primitive collision geometry. The URDF in
``envs/assets/space_manipulator.urdf`` is *generated* from this module
(``python -m envs.space_manipulator.model``) and a test checks that the committed file matches.

Frames
------
* Bus frame B: origin at the bus centre of mass, axes along the cube edges.
* Arm base frame A (= UR5 "base" in DH): at ``MOUNT_POS`` in B, axes parallel to B (z out of the
  top face of the cube).
* DH frame i (i = 1..6): standard Denavit–Hartenberg frames of the UR5; DH frame 6 is the flange
  (``tool0``), which is the end-effector frame of the environment.
* URDF link i frame L_i: DH frame i-1 rotated by the joint angle q_i about its z axis, so that the
  URDF joint i rotates about z of its own frame. DH frame i = L_i · D_i with the constant
  ``D_i = Tz(d_i) Tx(a_i) Rx(alpha_i)``. Centres of mass, inertias and shapes below are given in DH
  frame i and converted by ``D_i`` when the URDF is written.

Inertias: the public table gives cylinder approximations (two equal moments and one about the
cylinder axis, the third value). We put that axis along the physical axis of the link:
the joint-2 axis for the shoulder, the link direction (DH x) for the upper arm and forearm, and
the joint axis carried by the link for the three wrist links.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import List, Sequence, Tuple

import numpy as np

# --------------------------------------------------------------------------------------------
# Bus (paper, Table 1)
# --------------------------------------------------------------------------------------------
BUS_MASS = 100.0  # kg
BUS_INERTIA = (41.6, 52.9, 52.9)  # kg m^2, about the bus centre of mass, bus axes
BUS_SIZE = 1.2  # m, cube edge
MOUNT_POS = (0.0, -0.4, 0.6)  # m, arm base in the bus frame (top face of the cube)
BUS_TORQUE_LIMIT = 0.1  # N m per axis (paper, section 3.2.2)

# Solar panels: geometry only (their mass is part of the 100 kg bus). One boom and one panel on
# each side along the bus x axis, at mid height.
PANEL_SIZE = (1.6, 0.8, 0.03)  # m (x, y, z) of each panel
BOOM_LENGTH = 0.2  # m, gap between the bus face and the panel's inner edge
BOOM_RADIUS = 0.02

# --------------------------------------------------------------------------------------------
# UR5 (CB3), standard DH (Universal Robots' published table)
# --------------------------------------------------------------------------------------------
DH_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
DH_A = (0.0, -0.42500, -0.39225, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
LINK_NAMES = (
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
# Paper, Table 1: (±2π, ±2π, ±2π, ±π, ±π, ±π) rad, ±2 rad/s.
JOINT_LIMITS = np.array([2 * math.pi] * 3 + [math.pi] * 3)
JOINT_VELOCITY_LIMIT = 2.0  # rad/s
# UR5 joint effort limits (N m); the default "kinematic" actuation uses 100x these (see robot.py).
UR5_EFFORT_LIMITS = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
# A common UR "home": upper arm up, forearm horizontal, wrist pointing down (used by the
# predecessor method as its initial configuration).
HOME_JOINT_ANGLES = np.array([math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0, 0.0])

# Masses (kg), centres of mass in DH frame i (m), principal moments (kg m^2) as
# (I_perp, I_perp, I_axis) and the DH-frame axis (0=x, 1=y, 2=z) of the cylinder axis.
UR5_BASE_MASS = 4.0
LINK_MASSES = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)
LINK_COMS = (
    (0.0, -0.02561, 0.00193),
    (0.2125, 0.0, 0.11336),
    (0.15, 0.0, 0.0265),
    (0.0, -0.0018, 0.01634),
    (0.0, 0.0018, 0.01634),
    (0.0, 0.0, -0.001159),
)
LINK_MOMENTS = (
    (0.014972, 0.014972, 0.010406),
    (0.133886, 0.133886, 0.015107),
    (0.031217, 0.031217, 0.004095),
    (0.0020139, 0.0020139, 0.0021942),
    (0.0018310, 0.0018310, 0.0021942),
    (8.06e-5, 8.06e-5, 1.32e-4),
)
# Shoulder: joint-2 axis (DH z1). Upper arm, forearm: link direction (DH x). Wrist 1: joint-4
# axis (= DH y4), wrist 2: joint-5 axis (= DH y5 up to sign), wrist 3: joint-6 axis (DH z6).
LINK_CYLINDER_AXIS = (2, 0, 0, 1, 1, 2)

# UR5 base (the fixed housing under joint 1): a solid cylinder of radius 0.06 m and height
# 0.086 m is our approximation (no public inertia); its centre of mass at half height.
UR5_BASE_RADIUS = 0.06
UR5_BASE_HEIGHT = 0.086


def _cylinder_inertia(mass: float, radius: float, height: float) -> Tuple[float, float, float]:
    i_perp = mass * (3 * radius**2 + height**2) / 12.0
    return (i_perp, i_perp, mass * radius**2 / 2.0)


UR5_BASE_INERTIA = _cylinder_inertia(UR5_BASE_MASS, UR5_BASE_RADIUS, UR5_BASE_HEIGHT)
UR5_BASE_COM = (0.0, 0.0, UR5_BASE_HEIGHT / 2)


def link_inertia_diagonal(i: int) -> np.ndarray:
    """Diagonal inertia of link ``i`` (0-based) in DH frame i+1 axes, about its centre of mass."""
    i_perp, _, i_axis = LINK_MOMENTS[i]
    diag = np.full(3, i_perp)
    diag[LINK_CYLINDER_AXIS[i]] = i_axis
    return diag


# --------------------------------------------------------------------------------------------
# Homogeneous transforms
# --------------------------------------------------------------------------------------------
def rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def dh_offset(i: int) -> np.ndarray:
    """Constant transform D_i = Tz(d_i) Tx(a_i) Rx(alpha_i) from URDF link frame L_i to DH frame i."""
    t = np.eye(4)
    t[:3, :3] = rot_x(DH_ALPHA[i])
    t[:3, 3] = (DH_A[i], 0.0, DH_D[i])
    return t


def matrix_to_rpy(r: np.ndarray) -> Tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:  # gimbal lock: put everything in roll
        return (math.atan2(-r[1, 2], r[1, 1]), pitch, 0.0)
    return (math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0]))


# --------------------------------------------------------------------------------------------
# Collision / visual geometry
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Capsule:
    """A capsule spanning ``start`` to ``end`` (outer extent, caps included) with a radius.

    The segment between the cap centres is the span shortened by the radius at both ends, so
    the capsule fits inside the cylinder of the same span and radius. Capsules keep collision
    queries exact and cheap (segment distances), for PyBullet and the batched backend alike.
    """

    start: Tuple[float, float, float]
    end: Tuple[float, float, float]
    radius: float

    def segment(self) -> Tuple[np.ndarray, np.ndarray]:
        a, b = np.asarray(self.start, float), np.asarray(self.end, float)
        span = np.linalg.norm(b - a)
        axis = (b - a) / span
        inset = min(self.radius, span / 2)
        return a + inset * axis, b - inset * axis

    def origin(self) -> Tuple[np.ndarray, np.ndarray]:
        """Centre and rotation whose z axis runs from ``start`` to ``end``."""
        a, b = np.asarray(self.start, float), np.asarray(self.end, float)
        axis = (b - a) / np.linalg.norm(b - a)
        helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
        x = np.cross(helper, axis)
        x /= np.linalg.norm(x)
        rot = np.column_stack([x, np.cross(axis, x), axis])
        return (a + b) / 2, rot

    @property
    def length(self) -> float:
        """Length of the segment between the cap centres (URDF ``<capsule length>``)."""
        p, q = self.segment()
        return float(np.linalg.norm(q - p))


@dataclass(frozen=True)
class Box:
    center: Tuple[float, float, float]
    size: Tuple[float, float, float]


# Arm link shapes, in DH frame i. The UR5 links are offset along the joint axes (shoulder
# offset 0.136 m, elbow offset 0.1197 m) which the DH table folds into d4; the shapes keep the
# offsets so that the arm can fold without its links interpenetrating, as the real arm can.
LINK_SHAPES: Tuple[Tuple[Capsule, ...], ...] = (
    (  # shoulder: joint-2 housing along z1, and the column above the base
        Capsule((0, 0, -0.06), (0, 0, 0.14), 0.06),
        Capsule((0, -0.05, 0), (0, 0, 0), 0.06),
    ),
    (  # upper arm: tube at the shoulder offset, elbow housing along z2
        Capsule((0.425, 0, 0.136), (0.0, 0, 0.136), 0.05),
        Capsule((0, 0, 0.06), (0, 0, 0.186), 0.05),
    ),
    (  # forearm: elbow housing, tube at the elbow offset, wrist-1 housing along z3
        Capsule((0.39225, 0, -0.03), (0.39225, 0, 0.06), 0.05),
        Capsule((0.39225, 0, 0.0165), (0.0, 0, 0.0165), 0.04),
        Capsule((0, 0, -0.03), (0, 0, 0.05), 0.045),
    ),
    (Capsule((0, -0.05, 0), (0, 0.045, 0), 0.045),),  # wrist 1, along the joint-4 axis
    (Capsule((0, -0.04, 0), (0, 0.05, 0), 0.04),),  # wrist 2, along the joint-5 axis
    (Capsule((0, 0, -0.06), (0, 0, 0.0), 0.04),),  # wrist 3 and flange, along the joint-6 axis
)
UR5_BASE_SHAPE = Capsule((0, 0, 0), (0, 0, UR5_BASE_HEIGHT), UR5_BASE_RADIUS)


def bus_shapes() -> List[object]:
    """Bus cube, two booms and two solar panels, in the bus frame."""
    half = BUS_SIZE / 2
    shapes: List[object] = [Box((0.0, 0.0, 0.0), (BUS_SIZE,) * 3)]
    for sign in (1.0, -1.0):
        shapes.append(Capsule((sign * half, 0, 0), (sign * (half + BOOM_LENGTH), 0, 0), BOOM_RADIUS))
        cx = sign * (half + BOOM_LENGTH + PANEL_SIZE[0] / 2)
        shapes.append(Box((cx, 0.0, 0.0), PANEL_SIZE))
    return shapes


# --------------------------------------------------------------------------------------------
# Per-link inertial data in URDF link frames (what PyBullet should hold after loading)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Inertial:
    mass: float
    com: np.ndarray  # centre of mass in the URDF link frame
    rot: np.ndarray  # inertial-frame axes in the URDF link frame
    diag: np.ndarray  # principal moments about the centre of mass

    def inertia_in_link_frame(self) -> np.ndarray:
        return self.rot @ np.diag(self.diag) @ self.rot.T


def link_inertials() -> List[Inertial]:
    """Inertials of [bus, ur5_base, link 1..6] in their URDF link frames."""
    out = [
        Inertial(BUS_MASS, np.zeros(3), np.eye(3), np.array(BUS_INERTIA)),
        Inertial(UR5_BASE_MASS, np.array(UR5_BASE_COM), np.eye(3), np.array(UR5_BASE_INERTIA)),
    ]
    for i in range(6):
        d = dh_offset(i)
        com = d[:3, :3] @ np.array(LINK_COMS[i]) + d[:3, 3]
        out.append(Inertial(LINK_MASSES[i], com, d[:3, :3].copy(), link_inertia_diagonal(i)))
    return out


SYSTEM_MASS = BUS_MASS + UR5_BASE_MASS + sum(LINK_MASSES)


# --------------------------------------------------------------------------------------------
# URDF writer
# --------------------------------------------------------------------------------------------
def _fmt(values: Sequence[float]) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _origin(xyz: Sequence[float], rot: np.ndarray | None = None) -> str:
    rpy = matrix_to_rpy(rot) if rot is not None else (0.0, 0.0, 0.0)
    return f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'


def _geometry_xml(shape: object, frame: np.ndarray, material: str) -> List[str]:
    """Visual + collision elements of ``shape`` given in ``frame`` (4x4, owning link frame)."""
    if isinstance(shape, Capsule):
        c, r = shape.origin()
        geom = f'<capsule radius="{shape.radius:.9g}" length="{shape.length:.9g}"/>'
    else:
        assert isinstance(shape, Box)
        c, r = np.asarray(shape.center, float), np.eye(3)
        geom = f'<box size="{_fmt(shape.size)}"/>'
    xyz = frame[:3, :3] @ c + frame[:3, 3]
    rot = frame[:3, :3] @ r
    origin = _origin(xyz, rot)
    return [
        f"    <visual>{origin}<geometry>{geom}</geometry><material name=\"{material}\"/></visual>",
        f"    <collision>{origin}<geometry>{geom}</geometry></collision>",
    ]


def _inertial_xml(inertial: Inertial) -> str:
    ixx, iyy, izz = inertial.diag
    return (
        f"    <inertial>{_origin(inertial.com, inertial.rot)}<mass value=\"{inertial.mass:.9g}\"/>"
        f'<inertia ixx="{ixx:.9g}" ixy="0" ixz="0" iyy="{iyy:.9g}" iyz="0" izz="{izz:.9g}"/></inertial>'
    )


def build_urdf() -> str:
    """The URDF text of the whole system (bus = floating base link, arm below it)."""
    inertials = link_inertials()
    eye = np.eye(4)
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Generated by `python -m envs.space_manipulator.model`; do not edit by hand. -->",
        '<robot name="space_manipulator">',
        '  <material name="gold"><color rgba="0.85 0.65 0.2 1"/></material>',
        '  <material name="panel"><color rgba="0.1 0.2 0.5 1"/></material>',
        '  <material name="grey"><color rgba="0.7 0.7 0.75 1"/></material>',
        '  <material name="blue"><color rgba="0.3 0.5 0.8 1"/></material>',
        '  <link name="bus">',
        _inertial_xml(inertials[0]),
    ]
    for k, shape in enumerate(bus_shapes()):
        material = "gold" if k == 0 else ("grey" if isinstance(shape, Capsule) else "panel")
        lines += _geometry_xml(shape, eye, material)
    lines += ["  </link>", '  <link name="ur5_base">', _inertial_xml(inertials[1])]
    lines += _geometry_xml(UR5_BASE_SHAPE, eye, "grey")
    lines += [
        "  </link>",
        '  <joint name="mount_joint" type="fixed"><parent link="bus"/><child link="ur5_base"/>'
        f"{_origin(MOUNT_POS)}</joint>",
    ]
    parent = "ur5_base"
    parent_offset = eye
    for i in range(6):
        d = dh_offset(i)
        lines += [f'  <link name="{LINK_NAMES[i]}">', _inertial_xml(inertials[i + 2])]
        for shape in LINK_SHAPES[i]:
            lines += _geometry_xml(shape, d, "blue" if i % 2 else "grey")
        lines.append("  </link>")
        lim = JOINT_LIMITS[i]
        lines.append(
            f'  <joint name="{JOINT_NAMES[i]}" type="revolute"><parent link="{parent}"/>'
            f'<child link="{LINK_NAMES[i]}"/>{_origin(parent_offset[:3, 3], parent_offset[:3, :3])}'
            f'<axis xyz="0 0 1"/><limit lower="{-lim:.9g}" upper="{lim:.9g}" '
            f'effort="{UR5_EFFORT_LIMITS[i]:.9g}" velocity="{JOINT_VELOCITY_LIMIT:.9g}"/>'
            '<dynamics damping="0" friction="0"/></joint>'
        )
        parent, parent_offset = LINK_NAMES[i], d
    # The flange frame (DH frame 6) as its own massless link, under ur_description's name, for
    # URDF consumers (SPART, Pinocchio, planners); it carries no shape and no mass.
    lines += [
        '  <link name="tool0"><inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0"/>'
        '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>',
        f'  <joint name="flange_joint" type="fixed"><parent link="{LINK_NAMES[5]}"/><child link="tool0"/>'
        f"{_origin(parent_offset[:3, 3], parent_offset[:3, :3])}</joint>",
    ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


ASSET_DIR = Path(__file__).resolve().parent.parent / "assets"
URDF_PATH = ASSET_DIR / "space_manipulator.urdf"


def main() -> None:  # pragma: no cover - a maintenance command
    URDF_PATH.write_text(build_urdf())
    print(f"wrote {URDF_PATH}")


if __name__ == "__main__":  # pragma: no cover
    main()
