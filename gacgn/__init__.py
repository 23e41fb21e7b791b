"""Gripper-Aware GraspNet: grasp planning for any parallel-jaw gripper from a single-view point cloud.

Conventions used throughout the library: metres and radians; 4x4 homogeneous
transforms named T_parent_child; point clouds are (N, 3) arrays whose frame is
named by the variable (points_world, points_camera). The grasp and gripper
frames are documented in gacgn.core.grippers and proto/gacgn/v1/grasp_planner.proto.

Layers (ARCHITECTURE.md; tests/test_layers.py keeps imports pointing down):
  gacgn.core      errors, atomic files, transforms, point clouds, grippers
  gacgn.nets      PointNet++, the grasp and occupancy networks, the bundled weights
  gacgn.planning  the planner pipeline, collision checkers, backends and their registry
  gacgn.data      objects, labels, simulated scenes, the dataset
  gacgn.training  the training loops (gacgn-train)
The public API of planning is re-exported here: `from gacgn import plan_grasps, PRESETS`.
"""

__version__ = "0.1.0"

from gacgn.core.errors import InvalidInput
from gacgn.core.grippers import PRESETS, GripperSpec
from gacgn.planning.backends import Registry, default_registry
from gacgn.planning.planner import GraspCandidates, PlannedGrasps, PlanOptions, PlanResult, Scene, plan_grasps

__all__ = [
    "PRESETS",
    "GraspCandidates",
    "GripperSpec",
    "InvalidInput",
    "PlanOptions",
    "PlanResult",
    "PlannedGrasps",
    "Registry",
    "Scene",
    "default_registry",
    "plan_grasps",
]
