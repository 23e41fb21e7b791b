"""Planning a synthetic scene with the geometric backend and the observed-point checker, for the planning tests."""

from __future__ import annotations

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.planning.collision import PointCloudCollisionChecker
from gacgn.planning.geometric import GeometricGraspGenerator
from gacgn.planning.planner import PlanOptions, PlanResult, Scene, plan_grasps


def plan(sc: synthetic.SyntheticScene, obj: int, gripper: str, **options) -> tuple[Scene, PlanResult]:
    """(scene, result) of planning object `obj` of `sc` for the preset `gripper`, T_target the identity."""
    scene = Scene.create(sc.points_world, sc.mask(obj), sc.T_world_camera[:3, 3])
    result = plan_grasps(
        scene, np.eye(4), PRESETS[gripper], GeometricGraspGenerator(), PointCloudCollisionChecker(), PlanOptions(**options)
    )
    return scene, result
