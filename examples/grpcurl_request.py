"""Print a ProposeGrasps or CheckCollision request as the JSON grpcurl reads (`-d @`), tensors as base64 bytes.

  python examples/grpcurl_request.py propose | \\
      grpcurl -plaintext -H 'x-request-id: demo-1' -d @ localhost:50051 gacgn.v1.GraspPlannerService/ProposeGrasps
  python examples/grpcurl_request.py check | \\
      grpcurl -plaintext -d @ localhost:50051 gacgn.v1.GraspPlannerService/CheckCollision

The scene: a 12 x 5 x 5 cm box on a table, seen from above by a camera at (0.45, -0.35, 0.45) m, in the world
frame. `propose` asks for three grippers at once (`grippers`) and two targets (`targets`: the box, moved 20 cm
along y, and a table patch, which no gripper can take); `check` asks for two gripper poses above the box, each at
its own opening (`opening_widths`). Needs only the client package (pip install ./client).
"""

import sys

import numpy as np
from gacgn_client import codec
from gacgn_client.pb import grasp_planner_pb2 as pb
from google.protobuf import json_format

rng = np.random.default_rng(0)
top = np.c_[rng.uniform(-0.06, 0.06, 600), rng.uniform(-0.025, 0.025, 600), np.full(600, 0.05)]
front = np.c_[rng.uniform(-0.06, 0.06, 300), np.full(300, -0.025), rng.uniform(0.0, 0.05, 300)]
table = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.0], (2500, 3))
table = table[(np.abs(table[:, 0]) > 0.06) | (np.abs(table[:, 1]) > 0.025)]
points = np.concatenate([top, front, table]).astype(np.float32)
box = np.arange(len(points)) < len(top) + len(front)
patch = ~box & (np.linalg.norm(points[:, :2] - (0.2, 0.2), axis=1) < 0.03)
camera = np.eye(4)
camera[:3, 3] = (0.45, -0.35, 0.45)
forward = -camera[:3, 3] / np.linalg.norm(camera[:3, 3])
right = np.cross(forward, [0.0, 0.0, 1.0])
right /= np.linalg.norm(right)
camera[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
move = np.eye(4)
move[1, 3] = 0.2

if sys.argv[1:] == ["propose"]:
    request = pb.ProposeGraspsRequest(
        points=codec.encode_tensor(points), points_frame=pb.POINTS_FRAME_WORLD, camera_pose=codec.encode_transform(camera),
        targets=[pb.Target(mask=codec.encode_tensor(box), target_transform=codec.encode_transform(move)),
                 pb.Target(mask=codec.encode_tensor(patch))],
        grippers=[pb.Gripper(preset=p) for p in ("panda", "panda_large", "robotiq_2f_140")],
        options=pb.ProposeOptions(max_grasps=3, seed=0),
    )
elif sys.argv[1:] == ["check"]:
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    poses[:, :3, :3] = np.diag([1.0, -1.0, -1.0])  # approach straight down
    poses[0, 2, 3], poses[1, 2, 3] = 0.25, 0.12  # 25 cm and 12 cm above the table
    request = pb.CheckCollisionRequest(
        points=codec.encode_tensor(points), points_frame=pb.POINTS_FRAME_WORLD, camera_pose=codec.encode_transform(camera),
        gripper=pb.Gripper(preset="panda"), poses=codec.encode_tensor(poses),
        opening_widths=codec.encode_tensor(np.array([0.08, 0.06])),
    )
else:
    sys.exit("usage: python examples/grpcurl_request.py propose|check")
print(json_format.MessageToJson(request))
