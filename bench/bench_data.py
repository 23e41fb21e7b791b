"""Dataset generation speed and size: runs `gacgn-data generate` and reports samples per minute and MiB.

Usage: python bench/bench_data.py [--out data/default] [--scenes 200] [--views 10] [--json runs/bench/data.json]

With the defaults this generates the default dataset (the README's figure). An interrupted run
resumes; the timing then covers only the last stretch, so the report says whether it resumed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

from gacgn.data.dataset import DatasetConfig, generate


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    base = DatasetConfig()
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("data/default"))
    parser.add_argument("--scenes", type=int, default=base.scenes)
    parser.add_argument("--views", type=int, default=base.views)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--json", type=pathlib.Path, default=pathlib.Path("runs/bench/data.json"))
    args = parser.parse_args(argv)
    config = dataclasses.replace(base, scenes=args.scenes, views=args.views)
    resumed = (args.out / "scenes").exists() and any((args.out / "scenes").iterdir())
    t0 = time.perf_counter()
    manifest = generate(args.out, config, workers=args.workers, progress=True)
    minutes = (time.perf_counter() - t0) / 60
    samples = sum(manifest["samples"].values())
    result = {
        "scenes": args.scenes,
        "views": args.views,
        "samples": samples,
        "samples_per_split": manifest["samples"],
        "objects": manifest["objects"]["ok"],
        "minutes": round(minutes, 2),
        "samples_per_minute": round(samples / minutes, 1) if minutes > 0 else None,
        "object_label_minutes": round(manifest["seconds"]["objects"] / 60, 2),
        "disk_mib": round(manifest["bytes"] / 2**20, 1),
        "resumed": resumed,
        "workers": args.workers or os.cpu_count(),
    }
    print(json.dumps(result, indent=2))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
