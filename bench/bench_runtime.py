"""Both networks' served parts under torch eager, AOTInductor, torch.compile and ONNX Runtime, side by side.

Usage: python bench/bench_runtime.py [--queries 2000,20000,200000,1000000] [--repeats 10] [--no-torch-compile]
       [--out runs/bench/runtime.json]

One scene of gacgn.data.synthetic.table_scene(seed=0) is encoded by the bundled occupancy network; each runtime then
decodes the same random query points (the network's normalised cube, some beyond it) and the median time of
`repeats` calls is printed per query count, with the largest difference from eager's occupancies:

  eager      ConvOccupancyNetwork.decode (torch, inference mode): what the checker ran before
  compiled   gacgn.nets.runtime.CompiledDecoder: the projected decoder compiled by AOTInductor (what the
             checker runs where a C++ compiler is found); its one-off compile time is printed
  torch.compile  the projected decoder under torch.compile (inductor, dynamic query count), compiled in-process at
             its first calls (timed apart: a first run compiles, later processes find inductor's on-disk cache)
  onnx       the same projected decoder exported to ONNX (opset 17, the query count dynamic) and run by ONNX Runtime's
             CPU execution provider with ORT_ENABLE_ALL graph optimisations (needs the `bench` extra)

Then the grasp network's encoder (gacgn.nets.grasp_network.GACGN.encode on the groupings of one scene, batch 1,
the config's static shapes) the same four ways: eager, compiled by AOTInductor (gacgn.nets.runtime.CompiledEncoder,
what the backend runs), torch.compile and ONNX Runtime; its outputs (contacts and features) against eager's.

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


def onnx_module_session(module: torch.nn.Module, example: tuple, input_names: list[str], output_names: list[str],
                        threads: int, dynamic_axes: dict | None = None):
    """An ONNX Runtime session (CPU execution provider, all graph optimisations, `threads` intra-op threads) of
    `module` exported on `example` (opset 17, the legacy exporter), or None when onnxruntime is not installed."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    buffer = io.BytesIO()
    with torch.inference_mode():
        torch.onnx.export(module.eval(), example, buffer, input_names=input_names, output_names=output_names,
                          dynamic_axes=dynamic_axes or {}, opset_version=17, dynamo=False)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])


def onnx_session(model, threads: int):
    """An ONNX Runtime session of ProjectedDecoder(model) (the query count dynamic), or None without onnxruntime."""
    R, width = model.config.resolution, model.config.hidden * len(model.fc_z)
    return onnx_module_session(ProjectedDecoder(model), (torch.zeros(3 * R * R, width), torch.zeros(16, 3)), ["table", "queries"],
                               ["occupancy"], threads, {"queries": {0: "Q"}})


def encoder_inputs() -> tuple[object, tuple[torch.Tensor, ...]]:
    """The bundled grasp network (fused, eval) and its encoder's inputs on one scene of
    gacgn.data.synthetic.table_scene(seed=0): xyz (1, N, 3) then the grouping's centre and group indices."""
    from gacgn.planning.learned import LearnedGraspGenerator
    from gacgn.planning.planner import Scene

    generator = LearnedGraspGenerator(bundled_weights("gacgn_grasp"), runtime="eager")
    sc = synthetic.table_scene(seed=0, resolution=(200, 150))
    net_input = generator.prepare(Scene(sc.points_world, sc.T_world_camera[:3, 3], sc.mask(0)), np.random.default_rng(0))
    g = net_input.grouping
    return generator._model, (torch.from_numpy(net_input.xyz)[None], *g.centres, *g.groups)


def encoder_rows(repeats: int, threads: int, folder: pathlib.Path | None, with_torch_compile: bool, aot: bool = True) -> dict:
    """The grasp encoder's median ms per runtime and each one's largest difference from eager's outputs, relative to
    the output's largest magnitude (aot False: without AOTInductor's compile, for the tests)."""
    from gacgn.nets.runtime import CompiledEncoder, _EncoderModule

    model, inputs = encoder_inputs()
    module = _EncoderModule(model).eval()
    levels = len(model.config.centres)
    grouping = grouping_of(inputs, levels)
    with torch.inference_mode():
        expected = [t.numpy() for t in model.encode(inputs[0], grouping)]
        runs = {"eager": lambda: model.encode(inputs[0], grouping)}
        out = {}
        if aot:
            t0 = time.perf_counter()
            compiled = CompiledEncoder(model, sha256_of(bundled_weights("gacgn_grasp")), folder)
            out["compile_s"] = time.perf_counter() - t0
            runs["compiled"] = lambda: compiled.encode(inputs[0], grouping)
        if with_torch_compile:
            traced = torch.compile(module, dynamic=False)
            t0 = time.perf_counter()
            traced(*inputs)
            out["torch_compile_s"] = time.perf_counter() - t0
            runs["torch.compile"] = lambda: traced(*inputs)
        names = ["xyz", *(f"centres{i}" for i in range(levels)), *(f"groups{i}" for i in range(levels))]
        session = onnx_module_session(module, inputs, names, ["contacts", "features"], threads)
        if session is not None:
            feeds = {n: t.numpy() for n, t in zip(names, inputs, strict=True)}
            used = {i.name for i in session.get_inputs()}  # the exporter drops inputs the graph does not read
            runs["onnx"] = lambda: [torch.from_numpy(a) for a in session.run(None, {k: v for k, v in feeds.items() if k in used})]
        for name, fn in runs.items():
            got = [t.numpy() for t in fn()]
            # relative to each output's largest magnitude: the features reach the hundreds
            out[name] = {"ms": median_ms(fn, repeats),
                         "max_diff": float(max(np.abs(g - e).max() / max(1.0, float(np.abs(e).max())) for g, e in zip(got, expected, strict=True)))}
    return out


def grouping_of(inputs: tuple[torch.Tensor, ...], levels: int):
    """The Grouping of encoder_inputs' index tensors."""
    from gacgn.nets.grasp_network import Grouping

    return Grouping(list(inputs[1:1 + levels]), list(inputs[1 + levels:]))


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
    parser.add_argument("--no-torch-compile", dest="torch_compile", action="store_false",
                        help="leave torch.compile out (its in-process compiles take a minute or more here)")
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
        dynamic = None
        if args.torch_compile:
            dynamic = torch.compile(ProjectedDecoder(model).eval(), dynamic=True)
            t0 = time.perf_counter()
            with torch.inference_mode():
                for n in (16, 2000):  # the first call compiles, the second the dynamic shape
                    dynamic(table, torch.zeros(n, 3))
            torch_compile_s = time.perf_counter() - t0
        rows = []
        rng = np.random.default_rng(0)
        for n in (int(x) for x in args.queries.split(",")):
            q = rng.uniform(-1.1, 1.1, (n, 3)).astype(np.float32)
            expected = eager.occupancy(planes, q)
            row = {"queries": n, "eager_ms": median_ms(lambda q=q: eager.occupancy(planes, q), args.repeats),
                   "compiled_ms": median_ms(lambda q=q: compiled.occupancy(table, q), args.repeats),
                   "compiled_max_diff": float(np.abs(compiled.occupancy(table, q) - expected).max())}
            if dynamic is not None:
                def tc(q=q):
                    with torch.inference_mode():
                        return dynamic(table, torch.from_numpy(q)).numpy()
                row["torch_compile_ms"] = median_ms(tc, args.repeats)
                row["torch_compile_max_diff"] = float(np.abs(tc() - expected).max())
            if session is not None:
                run = lambda q=q: session.run(None, {"table": table_np, "queries": q})[0]  # noqa: E731
                row["onnx_ms"] = median_ms(run, args.repeats)
                row["onnx_max_diff"] = float(np.abs(run() - expected).max())
            rows.append(row)
        encoder = encoder_rows(args.repeats, args.threads, pathlib.Path(folder), args.torch_compile)
    print(f"occupancy decoder, {args.threads} threads, median of {args.repeats} ({platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}); compile {compile_s:.1f} s once")
    if dynamic is not None:
        print(f"torch.compile: {torch_compile_s:.1f} s in-process at its first calls (inductor's on-disk cache, if warm, included)")
    print(f"{'queries':>9s}{'eager ms':>10s}{'compiled ms':>13s}{'x':>6s}{'t.compile ms':>14s}{'x':>6s}{'onnx ms':>10s}{'x':>6s}{'max diff':>10s}")
    for r in rows:
        tc = (f"{r['torch_compile_ms']:14.1f}{r['eager_ms'] / r['torch_compile_ms']:6.2f}" if "torch_compile_ms" in r
              else f"{'-':>14s}{'-':>6s}")
        onnx = f"{r['onnx_ms']:10.1f}{r['eager_ms'] / r['onnx_ms']:6.2f}" if "onnx_ms" in r else f"{'-':>10s}{'-':>6s}"
        diff = max(r["compiled_max_diff"], r.get("onnx_max_diff", 0.0), r.get("torch_compile_max_diff", 0.0))
        print(f"{r['queries']:9d}{r['eager_ms']:10.1f}{r['compiled_ms']:13.1f}{r['eager_ms'] / r['compiled_ms']:6.2f}{tc}{onnx}{diff:10.1e}")
    print(f"grasp encoder (batch 1, the config's shapes), median of {args.repeats}; AOTInductor compile {encoder['compile_s']:.1f} s once"
          + (f", torch.compile {encoder['torch_compile_s']:.1f} s at its first call" if "torch_compile_s" in encoder else ""))
    print(f"{'runtime':>14s}{'ms':>9s}{'x eager':>9s}{'rel diff':>10s}")
    for name in ("eager", "compiled", "torch.compile", "onnx"):
        if name in encoder:
            r = encoder[name]
            print(f"{name:>14s}{r['ms']:9.1f}{encoder['eager']['ms'] / r['ms']:9.2f}{r['max_diff']:10.1e}")
    if session is None:
        print("onnx: onnxruntime is not installed (pip install -e .[bench])")
    write_json_atomic(args.out, {"threads": args.threads, "repeats": args.repeats, "compile_s": compile_s, "torch": torch.__version__,
                                 "cpu_capability": torch.backends.cpu.get_cpu_capability(), "rows": rows, "encoder": encoder})
    return 0


if __name__ == "__main__":
    sys.exit(main())
