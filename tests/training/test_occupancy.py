"""Training the occupancy network (gacgn.training.occupancy) on the tiny dataset, and its checker."""

import numpy as np
import torch

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic


def test_occupancy_training_and_checker(trained, tmp_path):
    from gacgn.planning.occupancy import OccupancyCollisionChecker, gripper_query_points
    from gacgn.training.occupancy import OccupancyTrainConfig
    from gacgn.training.occupancy import train as train_occupancy

    root = trained[0]
    config = OccupancyTrainConfig(max_steps=2, batch_size=2, input_points=2000, queries_per_sample=512, validate_every=2, val_samples=1)
    summary = train_occupancy(root, tmp_path, config=config, progress=False)
    assert summary["steps"] == 2 and 0.0 <= summary["val"]["iou"] <= 1.0 and "iou_occluded" in summary["val"]
    blob = torch.load(tmp_path / "weights.pt", weights_only=True)
    assert 0.0 < blob["threshold"] < 1.0
    checker = OccupancyCollisionChecker(tmp_path / "weights.pt", runtime="eager")
    sc = synthetic.table_scene(seed=0, resolution=(120, 90))
    model = checker.encode(sc.points_world, sc.T_world_camera[:3, 3])
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 2, 3] = (0.05, 0.3, 0.6)
    result = model.check(poses, PRESETS["panda"], 0.08)
    assert result.in_collision.shape == (3,) and ((result.score >= 0) & (result.score <= 1)).all()
    q = gripper_query_points(PRESETS["panda"], 0.08)
    lo, hi = PRESETS["panda"].boxes(0.08)[:, 0].min(axis=0), PRESETS["panda"].boxes(0.08)[:, 1].max(axis=0)
    assert (q >= lo - 1e-9).all() and (q <= hi + 1e-9).all() and len(q) > 100


def test_occupancy_cli_takes_the_network_sizes(trained, tmp_path):
    from gacgn.training.cli import main

    root = trained[0]
    argv = ["occupancy", "--data", str(root), "--out", str(tmp_path), "--max-steps", "1", "--batch-size", "1"]
    assert main([*argv, "--hidden", "16", "--decoder-blocks", "1", "--quiet"]) == 0
    config = torch.load(tmp_path / "weights.pt", weights_only=True)["config"]
    assert config["hidden"] == 16 and config["decoder_blocks"] == 1 and config["channels"] == 32
