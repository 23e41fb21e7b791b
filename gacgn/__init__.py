"""Gripper-Aware GraspNet: grasp planning for any parallel-jaw gripper from a single-view point cloud.

Conventions used throughout the library: metres and radians; 4x4 homogeneous
transforms named T_parent_child; point clouds are (N, 3) arrays whose frame is
named by the variable (points_world, points_camera). The grasp and gripper
frames are documented in gacgn.grippers and proto/gacgn/v1/grasp_planner.proto.
"""

__version__ = "0.1.0"
