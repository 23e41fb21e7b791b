"""Data-parallel training (gacgn.training.distributed): two CPU processes over gloo give the run of one process with
the same global batch (up to summation order), for both networks; their checkpoints resume; the CLI's checks."""

import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from gacgn.core.files import read_jsonl
from gacgn.nets.grasp_network import GACGN
from gacgn.nets.occupancy_network import OccupancyConfig
from gacgn.training.cli import main, run_training
from gacgn.training.distributed import World
from gacgn.training.grasp import TrainConfig
from gacgn.training.occupancy import OccupancyTrainConfig
from tests.training.conftest import SMALL

GRASP = TrainConfig(max_steps=1, minutes=60, validate_every=1000, val_samples=1, checkpoint_every=1, batch_size=2)
OCCUPANCY_NET = OccupancyConfig(resolution=16, channels=8, hidden=16, encoder_blocks=1, decoder_blocks=1, unet_depth=2)
OCCUPANCY = OccupancyTrainConfig(max_steps=3, minutes=60, validate_every=1000, val_samples=1, checkpoint_every=1, batch_size=2,
                                 input_points=2000, queries_per_sample=256)


def _weights(run) -> dict[str, torch.Tensor]:
    return torch.load(run / "weights.pt", map_location="cpu", weights_only=True)["state_dict"]


def _losses(run) -> dict[str, list[float]]:
    rows = read_jsonl(run / "metrics.jsonl")
    return {k: [r[k] for r in rows] for k in rows[0] if k not in ("seconds",)}


def test_two_processes_train_the_grasp_network_as_one(trained, tmp_path):
    """One step of the same global batch on one process and on two (one sample each): the same loss parts, the
    same BatchNorm running statistics, the same update, up to float32 rounding. Rounding alone moves this network's
    losses by up to 1e-4 (float32 against float64 on one process; torch's own BatchNorm sums less exactly than
    GlobalBatchNorm1d), and Adam's first step is +-lr by the gradient's sign, so weights whose gradient is at rounding
    level may go the other way. The bounds are set from what breaking each global part does (measured): with a
    process's own BatchNorm statistics the losses move by 1-8 %, 67 % of the weights step the other way and running
    statistics by 0.2; with its own dropout masks 0.3-1.3 %, 13 % and 8e-4; with means over its own positives
    0.1-0.3 % and 3.4 %; rounding gives at most 9e-5, 1.0 % and 7e-5."""
    root = trained[0]
    run_training("grasp", 1, root, tmp_path / "one", SMALL, GRASP, False)
    run_training("grasp", 2, root, tmp_path / "two", SMALL, GRASP, False)
    one, two = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert one["step"] == two["step"] == [1]
    for key in one:
        np.testing.assert_allclose(one[key], two[key], rtol=3e-4, err_msg=key)
    a, b = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    assert a.keys() == b.keys()
    torch.manual_seed(GRASP.seed)
    start = GACGN(SMALL).state_dict()
    differing = moved = total = 0
    for name in a:
        if name.endswith(("running_mean", "running_var")):
            torch.testing.assert_close(a[name], b[name], rtol=0.0, atol=2e-4, msg=name)
        elif name.endswith("num_batches_tracked"):
            assert int(a[name]) == int(b[name]) == 1, name
        else:
            moved += int(((a[name] - start[name]).abs() > 0.5 * GRASP.learning_rate).sum())
            differing += int(((a[name] - b[name]).abs() > 0.5 * GRASP.learning_rate).sum())
            total += a[name].numel()
    assert moved / total > 0.99, f"only {moved} of {total} weights moved"
    assert differing / total < 0.02, f"{differing} of {total} weights took another step"
    assert json.loads((tmp_path / "two" / "validation.json").read_text())["processes"] == 2


def test_local_batchnorm_normalises_each_share_apart(trained, tmp_path):
    """--local-batchnorm: plain DDP, each process's BatchNorm statistics its own share's (not one process's run)."""
    root = trained[0]
    run_training("grasp", 1, root, tmp_path / "one", SMALL, GRASP, False)
    run_training("grasp", 2, root, tmp_path / "local", SMALL, dataclasses.replace(GRASP, global_batchnorm=False), False)
    assert np.isfinite(_losses(tmp_path / "local")["total"]).all()
    a, b = _weights(tmp_path / "one"), _weights(tmp_path / "local")
    apart = max(float((a[k] - b[k]).abs().max()) for k in a if k.endswith("running_var"))
    assert apart > 1e-2


def test_two_processes_train_the_occupancy_network_as_one(trained, tmp_path):
    """Three steps (no BatchNorm or dropout here, and every sample has as many queries): the same losses and weights."""
    root = trained[0]
    run_training("occupancy", 1, root, tmp_path / "one", OCCUPANCY_NET, OCCUPANCY, False)
    run_training("occupancy", 2, root, tmp_path / "two", OCCUPANCY_NET, OCCUPANCY, False)
    one, two = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert one["step"] == two["step"] == [1, 2, 3]
    np.testing.assert_allclose(one["total"], two["total"], rtol=1e-4)
    a, b = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=1e-3, atol=2 * OCCUPANCY.learning_rate, msg=name)


def test_a_killed_distributed_run_resumes_to_the_uninterrupted_one(trained, tmp_path):
    """Both processes SIGKILLed mid-way (after a checkpoint, steps left), then resumed: bit for bit the uninterrupted
    two-process run (the batches, dropout masks and learning rate by step)."""
    root = trained[0]
    config = dataclasses.replace(GRASP, max_steps=6, checkpoint_every=2)
    run_training("grasp", 2, root, tmp_path / "whole", SMALL, config, False)
    killed = tmp_path / "killed"
    code = ("import pathlib, dataclasses; from gacgn.training.cli import run_training; "
            "from tests.training.test_distributed import GRASP; from tests.training.conftest import SMALL; "
            f"run_training('grasp', 2, pathlib.Path({str(root)!r}), pathlib.Path({str(killed)!r}), SMALL, "
            "dataclasses.replace(GRASP, max_steps=6, checkpoint_every=2), False)")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=str(pathlib.Path(__file__).resolve().parents[2]), start_new_session=True)
    metrics = killed / "metrics.jsonl"
    end = time.monotonic() + 300
    while time.monotonic() < end and not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (killed / "checkpoint.pt").exists() and not (killed / "weights.pt").exists()
    run_training("grasp", 2, root, killed, SMALL, config, False)
    assert _losses(tmp_path / "whole") == _losses(killed)
    assert _losses(killed)["step"] == [1, 2, 3, 4, 5, 6]
    a, b = _weights(tmp_path / "whole"), _weights(killed)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_the_global_batch_must_split_evenly():
    with pytest.raises(ValueError, match="batch_size 3 is not a multiple of the 2 training processes"):
        World(rank=0, size=2).shard(3)
    assert list(World(rank=1, size=2).shard(4)) == [2, 3]


def test_cli_refuses_a_batch_that_does_not_split(trained, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["grasp", "--data", str(trained[0]), "--out", str(tmp_path / "r"), "--batch-size", "3", "--nproc", "2"])
    assert "--batch-size 3 is not a multiple of --nproc 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["occupancy", "--data", str(trained[0]), "--out", str(tmp_path / "r"), "--nproc", "0"])
    assert "--nproc 0: must be at least 1" in capsys.readouterr().err
