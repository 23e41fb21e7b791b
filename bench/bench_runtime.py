"""The occupancy decoder under torch eager, compiled by AOTInductor, and ONNX Runtime, side by side.

Usage: python bench/bench_runtime.py [--queries 2000,20000,200000,1000000] [--repeats 10] [--out runs/bench/runtime.json]

One scene of gacgn.data.synthetic.table_scene(seed=0) is encoded by the bundled occupancy network; each runtime then
decodes the same random query points (the network's normalised cube, some beyond it) and the median time of
`repeats` calls is printed per query count, with the largest difference from eager's occupancies:

  eager      ConvOccupancyNetwork.decode (torch, inference mode): what the checker ran before
  compiled   gacgn.nets.runtime.CompiledDecoder: the projected decoder compiled by AOTInductor (what the
             checker runs where a C++ compiler is found); its one-off compile time is printed
  onnx       the same projected decoder exported to ONNX (opset 17, the query count dynamic) and run by ONNX Runtime's
             CPU execution provider with ORT_ENABLE_ALL graph optimisations (needs the `bench` extra)

torch and ONNX Runtime use the same number of intra-op threads (--threads, default: the cores). Writes JSON.
"""

from __future__ import annotations

import argparse
import io
import os
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np
import torch

from gacgn.core.files import write_json_atomic
from gacgn.data import synthetic
from gacgn.nets.runtime import CompiledDecoder, EagerDecoder, ProjectedDecoder, project_planes
from gacgn.nets.weights import bundled_weights, load_occupancy_network, sha256_of
from gacgn.planning.backends import OCCUPANCY_WEIGHTS
from gacgn.planning.occupancy import OccupancyCollisionChecker


def onnx_session(model, threads: int):
    """An ONNX Runtime session of ProjectedDecoder(model), or None when onnxruntime is not installed."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    R, width = model.config.resolution, model.config.hidden * len(model.fc_z)
    buffer = io.BytesIO()
    torch.onnx.export(ProjectedDecoder(model).eval(), (torch.zeros(3 * R * R, width), torch.zeros(16, 3)), buffer,
                      input_names=["table", "queries"], output_names=["occupancy"], dynamic_axes={"queries": {0: "Q"}},
                      opset_version=17, dynamo=False)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", default="2000,20000,200000,1000000", help="query counts, comma-separated")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/runtime.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    path = bundled_weights(OCCUPANCY_WEIGHTS)
    model, _ = load_occupancy_network(path)
    sc = synthetic.table_scene(seed=0, resolution=(200, 150))
    checker = OccupancyCollisionChecker(path, runtime="eager")
    scene = checker.encode(sc.points_world, sc.T_world_camera[:3, 3])
    planes = scene.planes
    eager = EagerDecoder(model)
    with tempfile.TemporaryDirectory() as folder:  # a fresh compile, timed
        t0 = time.perf_counter()
        compiled = CompiledDecoder(model, sha256_of(path), pathlib.Path(folder))
        compile_s = time.perf_counter() - t0
        table = project_planes(model, planes)
        session = onnx_session(model, args.threads)
        table_np = table.numpy()
        rows = []
        rng = np.random.default_rng(0)
        for n in (int(x) for x in args.queries.split(",")):
            q = rng.uniform(-1.1, 1.1, (n, 3)).astype(np.float32)
            expected = eager.occupancy(planes, q)
            row = {"queries": n, "eager_ms": median_ms(lambda q=q: eager.occupancy(planes, q), args.repeats),
                   "compiled_ms": median_ms(lambda q=q: compiled.occupancy(table, q), args.repeats),
                   "compiled_max_diff": float(np.abs(compiled.occupancy(table, q) - expected).max())}
            if session is not None:
                run = lambda q=q: session.run(None, {"table": table_np, "queries": q})[0]  # noqa: E731
                row["onnx_ms"] = median_ms(run, args.repeats)
                row["onnx_max_diff"] = float(np.abs(run() - expected).max())
            rows.append(row)
    print(f"occupancy decoder, {args.threads} threads, median of {args.repeats} ({platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}); compile {compile_s:.1f} s once")
    print(f"{'queries':>9s}{'eager ms':>10s}{'compiled ms':>13s}{'x':>6s}{'onnx ms':>10s}{'x':>6s}{'max diff':>10s}")
    for r in rows:
        onnx = f"{r['onnx_ms']:10.1f}{r['eager_ms'] / r['onnx_ms']:6.2f}" if "onnx_ms" in r else f"{'-':>10s}{'-':>6s}"
        diff = max(r["compiled_max_diff"], r.get("onnx_max_diff", 0.0))
        print(f"{r['queries']:9d}{r['eager_ms']:10.1f}{r['compiled_ms']:13.1f}{r['eager_ms'] / r['compiled_ms']:6.2f}{onnx}{diff:10.1e}")
    if session is None:
        print("onnx: onnxruntime is not installed (pip install -e .[bench])")
    write_json_atomic(args.out, {"threads": args.threads, "repeats": args.repeats, "compile_s": compile_s, "torch": torch.__version__,
                                 "cpu_capability": torch.backends.cpu.get_cpu_capability(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
