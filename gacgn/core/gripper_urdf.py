"""The generated parallel-jaw hand as URDF: a palm and two prismatic box fingers built from a GripperSpec.

Gripper base frame (gacgn.core.grippers): a palm box z in [0, palm_height] centred on the z axis, two box
fingers of the spec's thickness, width and depth whose inner faces sit at x = -q and x = +q (q = half the
opening, one prismatic joint each, closing along -x / +x), from z = palm_height to palm_height + finger_depth.
Lengths in metres. The benchmark mounts it on the Panda arm (gacgn_sim_eval.robot); the data's shake test and
the ground-truth checks load it floating (gripper_urdf).
"""

from __future__ import annotations

import pathlib
import tempfile

import pybullet as p

from gacgn.core.grippers import GripperSpec

FINGER_FRICTION = 1.0
FINGER_FORCE = 70.0
"""Newtons per finger joint when closing (the Panda hand grips with 70 N continuous force)."""


def _box(name: str, size: tuple[float, float, float], xyz: tuple[float, float, float], rgba: str) -> str:
    s = " ".join(f"{v:.5f}" for v in size)
    o = " ".join(f"{v:.5f}" for v in xyz)
    return (
        f'<visual><origin xyz="{o}"/><geometry><box size="{s}"/></geometry>'
        f'<material name="{name}"><color rgba="{rgba}"/></material></visual>'
        f'<collision><origin xyz="{o}"/><geometry><box size="{s}"/></geometry></collision>'
    )


def gripper_links(g: GripperSpec, parent: str, mount_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> str:
    """URDF links and joints of the generated hand, attached to `parent` (the flange) turned by mount_rpy."""
    rpy = " ".join(f"{v:.9f}" for v in mount_rpy)
    z_finger = g.palm_height + 0.5 * g.finger_depth
    finger = (g.finger_thickness, g.finger_width, g.finger_depth)
    q_lo, q_hi = 0.5 * g.min_width, 0.5 * g.max_width
    inertia = '<inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>'
    contact = f'<contact><lateral_friction value="{FINGER_FRICTION}"/><spinning_friction value="0.1"/><friction_anchor/></contact>'
    return f"""
  <joint name="gripper_mount" type="fixed">
    <parent link="{parent}"/><child link="gripper_base"/><origin rpy="{rpy}" xyz="0 0 0"/>
  </joint>
  <link name="gripper_base">
    <inertial><origin xyz="0 0 {0.5 * g.palm_height:.5f}"/><mass value="0.8"/>{inertia}</inertial>
    {_box("palm", (g.palm_width, g.palm_depth, g.palm_height), (0.0, 0.0, 0.5 * g.palm_height), "0.8 0.8 0.8 1")}
  </link>
  <link name="finger_left">
    {contact}<inertial><origin xyz="{-0.5 * g.finger_thickness:.5f} 0 {z_finger:.5f}"/><mass value="0.05"/>{inertia}</inertial>
    {_box("finger", finger, (-0.5 * g.finger_thickness, 0.0, z_finger), "0.3 0.3 0.3 1")}
  </link>
  <link name="finger_right">
    {contact}<inertial><origin xyz="{0.5 * g.finger_thickness:.5f} 0 {z_finger:.5f}"/><mass value="0.05"/>{inertia}</inertial>
    {_box("finger", finger, (0.5 * g.finger_thickness, 0.0, z_finger), "0.3 0.3 0.3 1")}
  </link>
  <joint name="finger_left_joint" type="prismatic">
    <parent link="gripper_base"/><child link="finger_left"/><origin xyz="0 0 0"/><axis xyz="-1 0 0"/>
    <limit effort="{FINGER_FORCE}" lower="{q_lo:.5f}" upper="{q_hi:.5f}" velocity="0.2"/>
  </joint>
  <joint name="finger_right_joint" type="prismatic">
    <parent link="gripper_base"/><child link="finger_right"/><origin xyz="0 0 0"/><axis xyz="1 0 0"/>
    <limit effort="{FINGER_FORCE}" lower="{q_lo:.5f}" upper="{q_hi:.5f}" velocity="0.2"/>
  </joint>
"""


def gripper_urdf(gripper: GripperSpec) -> str:
    """The generated hand alone (a floating body whose base is the gripper base frame), for ground-truth checks."""
    links = gripper_links(gripper, "mount")
    return '<robot name="gripper"><link name="mount"><inertial><mass value="0.01"/><inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial></link>' + links + "</robot>\n"


def load_urdf_text(text: str, client: int, **kwargs) -> int:
    """Load URDF `text` into PyBullet `client` (through a temporary file, removed after); returns the body id."""
    with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as f:
        f.write(text)
        path = f.name
    try:
        return p.loadURDF(path, physicsClientId=client, **kwargs)
    finally:
        pathlib.Path(path).unlink(missing_ok=True)
