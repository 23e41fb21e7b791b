"""The long jobs' throughput on one machine: 1 and 2 local workers against Ray's actors, side by side.

Usage: python bench/bench_scaleout.py [--scenes 4] [--views 2] [--trials 4] [--workers 2] [--out runs/bench/scaleout.json]

Each setting generates the same small dataset into its own empty folder (`gacgn-data generate` with fewer label
pairs and shake tests per object than the default, so that a run takes minutes: labelling dominates a small
dataset) and runs the same pick-and-place trials (the Panda, the geometric method) against one server started
here; settings: the local process pool with 1 worker, with `--workers` workers, and a local Ray instance
(`ray_address="local"`) with `--workers` actors, whose start is timed apart. Prints samples per minute and trials
per minute per setting (and each against the 1-worker pool), and writes JSON with the commit.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from gacgn.core.files import write_json_atomic
from gacgn.data.dataset import DatasetConfig, generate
from gacgn.data.labels import LabelConfig
from gacgn.data.physics import PhysicsConfig
from gacgn_server.launch import serve_until_ready
from gacgn_sim_eval.runner import BenchmarkConfig, read_records, run


def ray_start_s(workers: int) -> float:
    """Seconds to start a local Ray instance with `workers` CPUs and stop it (what a local --ray run adds)."""
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False, object_store_memory=100 * 2**20)
    ray.shutdown()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--trials", type=int, default=4, help="valid trials of the benchmark per setting")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/scaleout.json"))
    args = parser.parse_args(argv)
    data_config = DatasetConfig(scenes=args.scenes, views=args.views, labels=LabelConfig(num_pairs=4000),
                                physics=PhysicsConfig(samples=20))
    bench_config = BenchmarkConfig(trials=args.trials, grippers=("panda",), methods=("geometric",), proposals=20)
    settings = {"pool, 1 worker": (1, ""), f"pool, {args.workers} workers": (args.workers, ""),
                f"Ray, {args.workers} actors": (args.workers, "local")}
    rows = {}
    proc, server = serve_until_ready(timeout=600)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for name, (workers, ray_address) in settings.items():
                folder = pathlib.Path(tmp) / name.replace(" ", "_").replace(",", "")
                t0 = time.perf_counter()
                manifest = generate(folder / "data", data_config, workers=workers, progress=False, ray_address=ray_address)
                data_min = (time.perf_counter() - t0) / 60
                t0 = time.perf_counter()
                run(server, folder / "sim", dataclasses.replace(bench_config, workers=workers, ray_address=ray_address), progress=False)
                sim_min = (time.perf_counter() - t0) / 60
                records = read_records(folder / "sim" / "trials.jsonl")
                samples = sum(manifest["samples"].values())
                rows[name] = {"workers": workers, "ray": bool(ray_address), "samples": samples, "data_minutes": data_min,
                              "samples_per_minute": samples / data_min, "objects_labelled": manifest["objects"]["ok"],
                              "trials": len(records), "sim_minutes": sim_min, "trials_per_minute": len(records) / sim_min}
        start = ray_start_s(args.workers)
    finally:
        proc.terminate()
        proc.wait(30)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    base = next(iter(rows.values()))
    print(f"{args.scenes} scenes x {args.views} views (4,000 pairs, 20 shake tests per object); {args.trials} Panda trials, "
          f"geometric; commit {commit}, {os.cpu_count()} CPUs")
    print(f"{'setting':20s}{'samples':>8s}{'objects':>8s}{'min':>7s}{'samples/min':>12s}{'x':>6s}{'trials':>7s}{'min':>7s}"
          f"{'trials/min':>11s}{'x':>6s}")
    for name, r in rows.items():
        print(f"{name:20s}{r['samples']:8d}{r['objects_labelled']:8d}{r['data_minutes']:7.2f}{r['samples_per_minute']:12.1f}"
              f"{r['samples_per_minute'] / base['samples_per_minute']:6.2f}{r['trials']:7d}{r['sim_minutes']:7.2f}"
              f"{r['trials_per_minute']:11.1f}{r['trials_per_minute'] / base['trials_per_minute']:6.2f}")
    print(f"a local Ray instance starts and stops in {start:.1f} s (in each Ray row's minutes)")
    write_json_atomic(args.out, {"benchmark": "scaleout", "commit": commit, "scenes": args.scenes, "views": args.views,
                                 "trials": args.trials, "rows": rows, "ray_start_s": start})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
