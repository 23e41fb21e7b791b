"""Training throughput on one machine: 1 process against `--nproc` data-parallel processes, same global batch.

Usage: python bench/bench_training.py --data DIR [--model grasp] [--steps 12] [--batch-size 2] [--nproc 2]
                                      [--repeats 2] [--out runs/bench/training.json]

Runs `gacgn-train`'s training (gacgn.training.cli.run_training, the code `--nproc` runs) of the default network
from scratch for `--steps` steps into a fresh folder per setting, alternating the settings `--repeats` times so
that machine noise hits them alike, and times the steps after the first two (process start, the first batch's
allocations and gloo's rendezvous excluded) from the runs' metrics.jsonl. Prints steps and samples per minute per
setting and the ratio to one process, and writes JSON with the commit and the dataset's manifest version.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

from gacgn.core.files import read_jsonl, write_json_atomic
from gacgn.nets.grasp_network import NetworkConfig
from gacgn.nets.occupancy_network import OccupancyConfig
from gacgn.training.cli import run_training
from gacgn.training.grasp import TrainConfig
from gacgn.training.occupancy import OccupancyTrainConfig

WARM_STEPS = 2
"""Steps left out of the timing."""


def timed_run(model: str, nproc: int, data: pathlib.Path, out: pathlib.Path, steps: int, batch_size: int,
              global_batchnorm: bool = True) -> dict:
    """One run of `steps` steps; seconds per step over the steps after WARM_STEPS, and the wall time in all."""
    if model == "grasp":
        network, config = NetworkConfig(), TrainConfig(max_steps=steps, minutes=1e4, batch_size=batch_size, validate_every=10**9,
                                                      checkpoint_every=10**9, val_samples=0, global_batchnorm=global_batchnorm)
    else:
        network, config = OccupancyConfig(), OccupancyTrainConfig(max_steps=steps, minutes=1e4, batch_size=batch_size,
                                                                 validate_every=10**9, checkpoint_every=10**9, val_samples=0)
    t0 = time.perf_counter()
    run_training(model, nproc, data, out, network, config, False)
    wall = time.perf_counter() - t0
    rows = read_jsonl(out / "metrics.jsonl")
    seconds = [r["seconds"] for r in rows]
    per_step = (seconds[-1] - seconds[WARM_STEPS - 1]) / (len(seconds) - WARM_STEPS)
    return {"seconds_per_step": per_step, "wall_s": wall, "final_loss": rows[-1]["total"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, type=pathlib.Path)
    parser.add_argument("--model", choices=("grasp", "occupancy"), default="grasp")
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--batch-size", type=int, default=2, help="the global batch (each of --nproc processes computes its share)")
    parser.add_argument("--nproc", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2, help="runs per setting, alternating")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/training.json"))
    args = parser.parse_args(argv)
    if args.steps <= WARM_STEPS + 1:
        parser.error(f"--steps {args.steps}: must be more than {WARM_STEPS + 1} (the first {WARM_STEPS} are not timed)")
    if args.batch_size % args.nproc:
        parser.error(f"--batch-size {args.batch_size} is not a multiple of --nproc {args.nproc}")
    settings = {"1 process": (1, True), f"{args.nproc} processes": (args.nproc, True)}
    if args.model == "grasp":
        settings[f"{args.nproc}, local BN"] = (args.nproc, False)
    runs: dict[str, list[dict]] = {name: [] for name in settings}
    with tempfile.TemporaryDirectory() as tmp:
        # The training split alone (a link), so that no run ends with a validation of the held-out splits.
        train_only = pathlib.Path(tmp) / "data"
        (train_only / "samples").mkdir(parents=True)
        (train_only / "samples" / "train").symlink_to((args.data / "samples" / "train").resolve())
        for repeat in range(args.repeats):
            for i, (name, (nproc, global_bn)) in enumerate(settings.items()):
                out = pathlib.Path(tmp) / f"{i}_{repeat}"
                runs[name].append(timed_run(args.model, nproc, train_only, out, args.steps, args.batch_size, global_bn))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    manifest = args.data / "manifest.json"
    version = json.loads(manifest.read_text()).get("version", "?") if manifest.exists() else "?"
    rows = {}
    for name, results in runs.items():
        per_step = statistics.median(r["seconds_per_step"] for r in results)
        rows[name] = {"seconds_per_step": per_step, "steps_per_min": 60.0 / per_step,
                      "samples_per_min": 60.0 * args.batch_size / per_step, "runs": results}
    base = rows["1 process"]["steps_per_min"]
    print(f"gacgn-train {args.model}, default network, global batch {args.batch_size}, {args.steps} steps per run "
          f"(first {WARM_STEPS} untimed), {args.repeats} runs per setting alternating; data {args.data} ({version}); "
          f"commit {commit}, {os.cpu_count()} CPUs")
    print(f"{'setting':14s}{'s/step':>9s}{'steps/min':>11s}{'samples/min':>13s}{'x':>7s}")
    for name, r in rows.items():
        print(f"{name:14s}{r['seconds_per_step']:9.2f}{r['steps_per_min']:11.1f}{r['samples_per_min']:13.1f}{r['steps_per_min'] / base:7.2f}")
    write_json_atomic(args.out, {"benchmark": "training", "model": args.model, "commit": commit, "data": str(args.data),
                                 "data_version": version, "batch_size": args.batch_size, "steps": args.steps,
                                 "repeats": args.repeats, "cpus": os.cpu_count(), "settings": rows,
                                 "train_config": dataclasses.asdict(TrainConfig()) if args.model == "grasp" else None})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
