"""`gacgn-sim-eval`: run the pick-and-place benchmark against a server and write its report.

  gacgn-sim-eval run [--server HOST:PORT] [--out runs/sim_eval] [--trials 60] [--grippers a,b] [--methods m,n]
                     [--workers N] [--seed S] [--quick] [--objects DIR [--objects DIR2]] [--object-scale S]
                     [--finger-speed M_S|unbounded] [--release gentle|wide] [--opening-margin M]
                     [--start-without-target]
  gacgn-sim-eval report [--out runs/sim_eval] [--allow-mixed]
  gacgn-sim-eval compare --before DIR --after DIR --output FILE [--trials 60]
  gacgn-sim-eval trial [--server HOST:PORT] [--index I] [--gripper G] [--method M] [--gif PATH] [--gui] [--speed X]
                       [--finger-speed M_S|unbounded] [--release gentle|wide] [--start-without-target]
  gacgn-sim-eval labels [--out runs/label_physics] [--split test] [--count 30] [--samples 200] [--workers N]

Without --server, a `gacgn-server` is started on a free loopback port for the run. A rerun with
the same --out resumes: finished trials are kept and skipped.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shlex
import sys
import time

from gacgn_server.launch import serve_until_ready
from gacgn_sim_eval.methods import METHODS
from gacgn_sim_eval.report import MixedVersions, write_report
from gacgn_sim_eval.runner import GRIPPERS, BenchmarkConfig, read_records, run
from gacgn_sim_eval.trial import RELEASES, TrialConfig


def _finger_speed(text: str) -> float | None:
    """--finger-speed's value: m/s per finger in (0, 2], or `unbounded` (None: PyBullet's unbounded position motor)."""
    if text == "unbounded":
        return None
    try:
        speed = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected m/s in (0, 2] or 'unbounded', got {text!r}") from None
    if not 0.0 < speed <= 2.0:
        raise argparse.ArgumentTypeError(f"must lie in (0, 2] m/s, got {speed}")
    return speed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gacgn-sim-eval", description="PyBullet pick-and-place benchmark")
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run or resume the benchmark")
    r.add_argument("--server", default="", help="HOST:PORT of a running server (default: start one)")
    r.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/sim_eval"))
    r.add_argument("--trials", type=int, default=BenchmarkConfig().trials, help="trials per cell")
    r.add_argument("--grippers", default=",".join(GRIPPERS))
    r.add_argument("--methods", default=",".join(METHODS))
    r.add_argument("--workers", type=int, default=0, help="processes, or Ray actors with --ray (default: all cores)")
    r.add_argument("--ray", default="", metavar="ADDRESS",
                   help="run the trials as Ray actors: 'local', 'auto' (this machine's cluster) or a cluster's address; "
                        "--server must then be reachable from every node and --out one shared path")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--quick", action="store_true", help="2 valid trials per cell and 20 grasps per call, for CI")
    r.add_argument("--opening-margin", type=float, default=None,
                   help="m per finger beyond each grasp's width that the planners open, in [0, 0.1] (default: the planner's)")
    r.add_argument("--start-without-target", action="store_true",
                   help="the planners' start check leaves the target out of its learned occupancy, its observed points still "
                        "tested (ProposeOptions.target_in_start false; default: the planner's, the target in)")
    r.add_argument("--finger-speed", type=_finger_speed, default=TrialConfig.finger_speed,
                   help="m/s per finger while the fingers close, then a squeeze with the full force (default: "
                        f"{TrialConfig.finger_speed}, the Panda hand's speed); 'unbounded': PyBullet's unbounded position "
                        "motor, the protocol of runs before 2026-12-18")
    r.add_argument("--release", choices=RELEASES, default="gentle",
                   help="how the fingers let go of the placed object: gentle (2 cm per finger beyond their hold, at the "
                        "Panda hand's 0.05 m/s; the default) or wide (fully open, unbounded: the protocol of runs before it)")
    r.add_argument("--objects", type=pathlib.Path, action="append", default=[],
                   help="a folder of .obj / .stl / .ply meshes to draw the scenes' objects from (repeatable)")
    r.add_argument("--object-scale", type=float, default=1.0, help="metres per mesh unit of --objects (0.001 for millimetres)")
    r.add_argument("--allow-mixed", action="store_true", help="report records of several versions in one table (the header says so)")
    r.add_argument("--quiet", action="store_true")
    rep = sub.add_parser("report", help="write report.md and the charts from trials.jsonl")
    rep.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/sim_eval"))
    rep.add_argument("--trials", type=int, default=BenchmarkConfig().trials)
    rep.add_argument("--allow-mixed", action="store_true", help="report records of several versions in one table (the header says so)")
    cmp = sub.add_parser("compare", help="two runs on the same scenes side by side (e.g. before and after a change)")
    cmp.add_argument("--before", type=pathlib.Path, required=True, help="a run folder or its trials.jsonl")
    cmp.add_argument("--after", type=pathlib.Path, required=True, help="a run folder or its trials.jsonl")
    cmp.add_argument("--trials", type=int, default=BenchmarkConfig().trials)
    cmp.add_argument("--output", type=pathlib.Path, required=True, help="the markdown file to write")
    t = sub.add_parser("trial", help="run one trial in this process, to watch it (--gui) or record it (--gif)")
    t.add_argument("--server", default="", help="HOST:PORT of a running server (default: start one)")
    t.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/sim_eval"), help="its cache/ is shared with run")
    t.add_argument("--index", type=int, default=0, help="trial number (the same scene as in run)")
    t.add_argument("--gripper", default=GRIPPERS[0], choices=GRIPPERS)
    t.add_argument("--method", default="gacgn", choices=list(METHODS))
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--release", choices=RELEASES, default="gentle", help="how the fingers let go of the placed object (as run's)")
    t.add_argument("--finger-speed", type=_finger_speed, default=TrialConfig.finger_speed,
                   help="m/s per finger while the fingers close, or 'unbounded' (as run's)")
    t.add_argument("--start-without-target", action="store_true", help="the start check leaves the target's occupancy out (as run's)")
    t.add_argument("--gif", type=pathlib.Path, default=None, help="write the executed grasps as an animated GIF")
    t.add_argument("--gui", action="store_true", help="show the trial in the PyBullet GUI (needs a display)")
    t.add_argument("--speed", type=float, default=1.0, help="GUI playback speed (x real time)")
    lab = sub.add_parser("labels", help="execute label grasps in PyBullet (shake test): the share that holds, today's labels vs before the pad check")
    lab.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/label_physics"))
    lab.add_argument("--split", default="test", choices=("train", "val", "test"))
    lab.add_argument("--count", type=int, default=30, help="objects, every category in turn")
    lab.add_argument("--samples", type=int, default=200, help="labels executed per object and label setting")
    lab.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    command = "gacgn-sim-eval " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    if args.command == "report":
        config = dataclasses.replace(BenchmarkConfig(), trials=args.trials)
        try:
            report = write_report(args.out, read_records(args.out / "trials.jsonl"), config, command, allow_mixed=args.allow_mixed)
        except MixedVersions as e:
            parser.error(str(e))
        print(f"wrote {report}")
        return 0
    if args.command == "compare":
        from gacgn_sim_eval.report import write_comparison

        def records(p: pathlib.Path) -> list[dict]:
            return read_records(p / "trials.jsonl" if p.is_dir() else p)

        print(f"wrote {write_comparison(records(args.before), records(args.after), args.trials, args.output, command)}")
        return 0
    if args.command == "trial":
        return _trial(args, parser)
    if args.command == "labels":
        from gacgn.data.physics import PhysicsConfig
        from gacgn_sim_eval.label_physics import run_label_physics

        config = dataclasses.replace(PhysicsConfig(), samples=args.samples)
        summary = run_label_physics(args.out, args.split, args.count, config, args.workers)
        print(f"holds: pads {summary['pads']['overall']['share']:.3f}, before {summary['before']['overall']['share']:.3f}; "
              f"wrote {args.out / 'report.md'}")
        return 0
    unknown = set(args.methods.split(",")) - set(METHODS)
    if unknown:
        parser.error(f"unknown methods {sorted(unknown)}; known: {list(METHODS)}")
    config = dataclasses.replace(
        BenchmarkConfig(),
        trials=2 if args.quick else args.trials,
        grippers=tuple(args.grippers.split(",")),
        methods=tuple(args.methods.split(",")),
        workers=args.workers,
        ray_address=args.ray,
        seed=args.seed,
        proposals=20 if args.quick else BenchmarkConfig().proposals,
        objects=tuple(str(d) for d in args.objects),
        object_scale=args.object_scale,
        trial=dataclasses.replace(BenchmarkConfig().trial, finger_speed=args.finger_speed, **RELEASES[args.release]),
        opening_margin=args.opening_margin,
        target_in_start=False if args.start_without_target else None,
    )
    for d in args.objects:
        if not d.is_dir():
            parser.error(f"--objects {d}: not a folder")
    if args.object_scale <= 0:
        parser.error(f"--object-scale must be > 0, got {args.object_scale}")
    if args.opening_margin is not None and not 0.0 <= args.opening_margin <= 0.1:
        parser.error(f"--opening-margin must lie in [0, 0.1] m, got {args.opening_margin}")
    proc = None
    server = args.server
    if not server:
        proc, server = serve_until_ready(timeout=600)
    try:
        t0 = time.perf_counter()
        records = run(server, args.out, config, progress=not args.quiet, command=command)
        try:
            report = write_report(args.out, records, config, command, allow_mixed=args.allow_mixed)
        except MixedVersions as e:
            parser.error(str(e))
        print(f"{len(records)} records in {args.out / 'trials.jsonl'}; {time.perf_counter() - t0:.0f} s; wrote {report}")
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)
    return 0


def _trial(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import json
    import os

    from gacgn_sim_eval.runner import watch_trial

    if args.gui and not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        parser.error("--gui needs a display (DISPLAY is not set); record the trial with --gif PATH instead")
    trial = dataclasses.replace(BenchmarkConfig().trial, finger_speed=args.finger_speed, **RELEASES[args.release])
    config = dataclasses.replace(BenchmarkConfig(), seed=args.seed, trial=trial,
                                 target_in_start=False if args.start_without_target else None)
    proc = None
    server = args.server
    if not server:
        proc, server = serve_until_ready(timeout=600)
    try:
        record = watch_trial(server, args.out, config, args.index, args.gripper, args.method, gif=args.gif, gui=args.gui, speed=args.speed)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)
    grasps = record.get("grasps", [])
    summary = ("trial", "gripper", "method", "target", "status", "reason", "proposed", "latency_ms", "coverage", "failure", "gif", "gif_frames")
    print(json.dumps({k: record[k] for k in summary if k in record}))
    for i, g in enumerate(grasps):
        twin = ", as its 180 deg twin" if g["flipped"] else ""
        print(f"grasp {i}: width {g['width']:.3f} m{twin}, " + ("success" if g["success"] else f"failed: {g['failure']} {g['stage']}".rstrip())
              + (f" ({100 * g['position_error']:.1f} cm, {g['angle_error_deg']:.0f} deg from the goal; set down "
                 f"{100 * g['placed_position_error']:.1f} cm, {g['placed_angle_error_deg']:.0f} deg from it; moved in the hand "
                 f"{100 * g['carry_shift']:.1f} cm, {g['carry_turn_deg']:.0f} deg in the carry and {100 * g['place_shift']:.1f} cm, "
                 f"{g['place_turn_deg']:.0f} deg in the place; fingers opened from {100 * g['held_opening']:.1f} to {100 * g['released_opening']:.1f} cm"
                 + ("; the hand still held it after the retreat)" if g["held_after_retreat"] else ")")
                 if g["executed"] and g["failure"] in ("", "misplaced") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
