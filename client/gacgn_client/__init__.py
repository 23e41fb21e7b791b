"""Python client of the GACGN grasp-planning service (needs only grpcio, protobuf and numpy)."""

from gacgn_client.client import (
    BestGripper,
    CollisionCheck,
    GraspPlannerClient,
    GraspSet,
    GripperPlan,
    ManyPlans,
    TargetPlans,
    gripper_message,
    robot_message,
)
from gacgn_client.errors import GraspPlannerError

__all__ = [
    "BestGripper",
    "CollisionCheck",
    "GraspPlannerClient",
    "GraspPlannerError",
    "GraspSet",
    "GripperPlan",
    "ManyPlans",
    "TargetPlans",
    "gripper_message",
    "robot_message",
]
__version__ = "0.1.0"
