"""Parallel-jaw gripper geometry and the one table of gripper presets.

Base frame (see the diagram in proto/gacgn/v1/grasp_planner.proto): origin on
the mounting flange, +z the approach (towards the fingertips), +x the closing
axis, +y = z x x. The palm occupies z in [0, palm_height]; the fingers run from
the palm face z = palm_height to the fingertips z = palm_height + finger_depth,
their inner faces at x = +-opening / 2. The grasp (TCP) frame has the same axes
and sits at the midpoint of the two contacts, `tcp_offset(d)` in front of the base.

An optional `body_mesh` (gacgn.core.gripper_mesh.BodyMesh, base frame) adds rigid geometry the boxes do not
cover (a wrist camera, the real palm shape); the collision checkers test it with the boxes.

The simulator's gripper models (sim_eval) are generated from PRESETS, so the
simulated and the requested gripper never disagree.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from gacgn.core.errors import InvalidInput
from gacgn.core.gripper_mesh import BodyMesh

CONTACT_FRACTIONS = (0.75, 0.9)
"""Insertions tried in turn: contacts at this fraction of the finger depth from the palm face (or
deeper when the grasp needs it). 0.75 grips with most of the pad; 0.9 puts the contacts near the
fingertips, for grasps whose fingers would otherwise reach into the table or a neighbour."""


@dataclass(frozen=True)
class GripperSpec:
    """A parallel-jaw gripper. All lengths in metres."""

    name: str
    finger_depth: float
    """Usable finger length, palm face to fingertip, along +z."""
    min_width: float
    """Smallest opening between the pads along x."""
    max_width: float
    """Largest opening between the pads along x."""
    finger_width: float
    """Finger (pad) size along y."""
    finger_thickness: float
    """Each finger's size along x."""
    palm_width: float
    """Palm size along x."""
    palm_depth: float
    """Palm size along y."""
    palm_height: float
    """Palm size along z: base (flange) to palm face."""
    body_mesh: BodyMesh | None = None
    """Optional closed mesh rigidly attached to the base (base frame), checked with the boxes. To let it
    replace the palm box, make palm_width and palm_depth a few millimetres (palm_height still places the
    fingers)."""

    def validate(self, field: str = "gripper") -> GripperSpec:
        """Check every size is finite and positive (min_width >= 0) and min_width <= max_width. Returns self."""
        for f in dataclasses.fields(self):
            if f.name in ("name", "body_mesh"):  # a BodyMesh is validated when created
                continue
            value = getattr(self, f.name)
            if not np.isfinite(value):
                raise InvalidInput(f"{field}.{f.name}", f"must be finite, got {value}", "NON_FINITE")
            if f.name == "min_width":
                if value < 0:
                    raise InvalidInput(f"{field}.{f.name}", f"must be >= 0 m, got {value}", "NON_POSITIVE_SIZE")
            elif value <= 0:
                raise InvalidInput(f"{field}.{f.name}", f"must be > 0 m, got {value}", "NON_POSITIVE_SIZE")
            if value > 2.0:
                raise InvalidInput(f"{field}.{f.name}", f"{value} m is larger than 2 m", "SIZE_TOO_LARGE")
        if self.min_width > self.max_width:
            raise InvalidInput(
                f"{field}.min_width",
                f"min_width {self.min_width} m is larger than max_width {self.max_width} m",
                "MIN_WIDTH_ABOVE_MAX",
            )
        return self

    def contact_offset(self, required_depth: np.ndarray | float, fraction: float = CONTACT_FRACTIONS[0]) -> np.ndarray:
        """Distance s (m) from the palm face to the contacts along +z, per grasp.

        s = min(finger_depth, max(required_depth, fraction * finger_depth)): contacts that far along
        the fingers, deeper when the grasp needs more depth. required_depth: (K,) or scalar.
        """
        d = np.asarray(required_depth, dtype=np.float64)
        return np.minimum(self.finger_depth, np.maximum(d, fraction * self.finger_depth))

    def tcp_offset(self, required_depth: np.ndarray | float, fraction: float = CONTACT_FRACTIONS[0]) -> np.ndarray:
        """Distance (m) from the base origin to the TCP along +z: palm_height + contact_offset."""
        return self.palm_height + self.contact_offset(required_depth, fraction)

    def boxes(self, opening: float) -> np.ndarray:
        """Axis-aligned boxes of the gripper in its base frame at `opening` (m): (3, 2, 3) = [palm, left, right] x [min, max] x xyz."""
        half = 0.5 * opening
        fw = 0.5 * self.finger_width
        z0, z1 = self.palm_height, self.palm_height + self.finger_depth
        t = self.finger_thickness
        return np.array(
            [
                [[-0.5 * self.palm_width, -0.5 * self.palm_depth, 0.0], [0.5 * self.palm_width, 0.5 * self.palm_depth, z0]],
                [[-half - t, -fw, z0], [-half, fw, z1]],
                [[half, -fw, z0], [half + t, fw, z1]],
            ]
        )

    def bounding_radius(self, opening: float) -> tuple[np.ndarray, float]:
        """Centre (3,) in the base frame and radius (m) of a sphere containing the gripper at `opening`."""
        boxes = self.boxes(opening)
        lo, hi = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
        if self.body_mesh is not None:
            lo, hi = np.minimum(lo, self.body_mesh.bounds[0]), np.maximum(hi, self.body_mesh.bounds[1])
        centre = 0.5 * (lo + hi)
        return centre, float(np.linalg.norm(hi - centre))

    def as_dict(self) -> dict[str, float | str]:
        """The name and the box sizes by field name (the body mesh, if any, is left out)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "body_mesh"}


# The Panda hand's sizes come from pybullet_data's franka_panda model (palm face at z = 0.066,
# fingertips at about 0.112, usable depth about 0.046 m, hand collision box about 0.204 x 0.063 m).
# panda_large doubles the stroke and finger length. robotiq_2f_140: 140 mm stroke, 28 x 66 mm pads,
# 0.195 m from flange to fingertip.
PRESETS: dict[str, GripperSpec] = {
    "panda": GripperSpec(
        name="panda",
        finger_depth=0.046,
        min_width=0.0,
        max_width=0.08,
        finger_width=0.021,
        finger_thickness=0.012,
        palm_width=0.204,
        palm_depth=0.063,
        palm_height=0.066,
    ),
    "panda_large": GripperSpec(
        name="panda_large",
        finger_depth=0.092,
        min_width=0.0,
        max_width=0.16,
        finger_width=0.021,
        finger_thickness=0.012,
        palm_width=0.284,
        palm_depth=0.063,
        palm_height=0.066,
    ),
    "robotiq_2f_140": GripperSpec(
        name="robotiq_2f_140",
        finger_depth=0.066,
        min_width=0.0,
        max_width=0.14,
        finger_width=0.028,
        finger_thickness=0.016,
        palm_width=0.15,
        palm_depth=0.075,
        palm_height=0.129,
    ),
}


def preset(name: str, field: str = "gripper.preset") -> GripperSpec:
    """The preset gripper called `name`. Raises InvalidInput naming `field` for an unknown name."""
    try:
        return PRESETS[name]
    except KeyError:
        raise InvalidInput(field, f"unknown gripper preset {name!r}; known: {sorted(PRESETS)}", "UNKNOWN_PRESET") from None


def base_poses(T_world_tcp: np.ndarray, gripper: GripperSpec, depths: np.ndarray, fraction: float = CONTACT_FRACTIONS[0]) -> np.ndarray:
    """Gripper base poses of grasps: T_world_tcp (K, 4, 4) TCP poses, depths (K,) the finger depth each grasp needs, m
    -> T_world_base (K, 4, 4) = T_world_tcp @ Trans(0, 0, -gripper.tcp_offset(depths, fraction)) (the planner's
    insertion; fraction: CONTACT_FRACTIONS)."""
    offsets = gripper.tcp_offset(depths, fraction)
    T_tcp_base = np.repeat(np.eye(4)[None], len(offsets), axis=0)
    T_tcp_base[:, 2, 3] = -offsets
    return T_world_tcp @ T_tcp_base
