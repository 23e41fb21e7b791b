"""`gacgn-train`: train the models on a generated dataset and bundle the weights with a model card.

  gacgn-train grasp --data DIR --out runs/grasp [--minutes 90] [--batch-size 2] [--label-filter panda]
                    [--seed 0] [--network-like W.pt] [--no-width-bins] [--init-from RUN/checkpoint.pt]
                    [--nproc 1] [--bundle gacgn_grasp]
  gacgn-train occupancy --data DIR --out runs/occupancy [--minutes 60] [--nproc 1] [--bundle gacgn_occupancy]
  gacgn-train evaluate --weights W.pt --data DIR [--label-filter panda] [--out metrics.json]
                    the grasp metrics of any weights on a dataset's val and test samples (before / after)

Training resumes from OUT/checkpoint.pt. --nproc N trains data-parallel on N local processes (each computes
1/N of every --batch-size global batch; gacgn.training.distributed); on several machines start it with
torchrun instead (`torchrun --nnodes M --nproc-per-node N --rdzv-endpoint HOST:PORT -m gacgn.training.cli grasp ...`). With --bundle NAME the final weights are copied to
gacgn/weights/NAME.pt with a model card NAME.md (data version, the exact command, metrics, sha256).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import shlex
import sys

import torch

from gacgn.core.files import copy_atomic
from gacgn.core.grippers import PRESETS
from gacgn.nets.grasp_network import NetworkConfig, parameter_count
from gacgn.nets.occupancy_network import OccupancyConfig
from gacgn.nets.weights import WEIGHTS_DIR, pin_checksum, sha256_of
from gacgn.training.distributed import from_environment, launch
from gacgn.training.grasp import TrainConfig, train
from gacgn.training.occupancy import OccupancyTrainConfig


def write_model_card(name: str, weights: pathlib.Path, data: pathlib.Path, summary: dict, command: str, notes: str) -> pathlib.Path:
    """NAME.md next to the bundled weights."""
    manifest = json.loads((data / "manifest.json").read_text()) if (data / "manifest.json").exists() else {}
    from gacgn.nets.weights import load_network

    params = parameter_count(load_network(weights))
    val, test = summary.get("val", {}), summary.get("test", {})

    def row(key: str) -> str:
        fmt = lambda v: "n/a" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))  # noqa: E731
        return f"| {key} | {fmt(val.get(key))} | {fmt(test.get(key))} |"

    keys = (
        "samples", "contact_ap", "top50_precision", "object_top50_precision", "baseline_cos_median", "width_mae_m", "depth_mae_m",
        "approach_top1_accuracy", "width_mae_given_baseline_m", "depth_mae_given_baseline_m", "approach_top1_given_baseline",
        "panda_fit_precision", "panda_fit_recall", "top50_quality",
    )
    text = "\n".join(
        [
            f"# Model card: {name}",
            "",
            notes,
            "",
            f"- weights: `gacgn/weights/{name}.pt` ({weights.stat().st_size / 2**20:.1f} MiB, {params:,} parameters), "
            "loaded with `torch.load(weights_only=True)`",
            f"- sha256: `{sha256_of(weights)}`",
            f"- data: `{data}` ({manifest.get('version', '?')}, samples {manifest.get('samples', '?')}, "
            f"config seed {manifest.get('config', {}).get('seed', '?')}; regenerate with `gacgn-data generate --out {data}`)",
            f"- training: {summary.get('steps')} steps in {summary.get('minutes')} min on this machine's CPU",
            f"- command: `{command}`",
            *_started_from(summary.get("train_config", {}).get("init_from", ""), summary.get("init_from_sha256", "")),
            "",
            "Held-out metrics (val: held-out scenes of val objects, test: of test objects), computed by",
            "`gacgn.training.grasp.validate` at the end of training: contact AP of the confidence against label",
            "positives at the prediction points; top-50 precision: share of the 50 most confident points that are",
            "label positives (within 1 cm of a label contact), over the scene and per object (`object_`);",
            "width / depth MAE on positives; approach top-1: the best bin is a valid approach; each end to end",
            "(cylinders around the predicted baseline) and given the label's baseline; Panda fit: of the positives",
            "the backend would offer the Panda (width likely within 0-7.5 cm), the share whose label width fits",
            "(precision), and of those whose label fits, the share offered (recall).",
            "",
            "| metric | val | test |",
            "|---|---|---|",
            *[row(k) for k in keys],
            "",
            f"Training configuration: `{json.dumps(summary.get('train_config', {}))}`",
            "",
        ]
    )
    card = WEIGHTS_DIR / f"{name}.md"
    card.write_text(text)
    return card


def _started_from(init_from: str, sha256: str = "") -> list[str]:
    """Card lines naming the run a fine-tuned model started from (its sha256 when recorded, its validation.json
    when there is one)."""
    if not init_from:
        return []
    path = pathlib.Path(init_from)
    summary_path = path.parent / "validation.json"
    line = f"- started from: `{init_from}`{f' (sha256 {sha256[:12]})' if sha256 else ''} (every tensor whose name and shape match)"
    if summary_path.exists():
        first = json.loads(summary_path.read_text())
        line += (
            f", a run of {first.get('steps')} steps in {first.get('minutes')} min with training configuration "
            f"`{json.dumps(first.get('train_config', {}))}`"
        )
    return [line]


def _bundle(args: argparse.Namespace, argv: list[str] | None) -> tuple[pathlib.Path, str]:
    """Copy OUT/weights.pt to gacgn/weights/NAME.pt; returns it and the exact command line."""
    WEIGHTS_DIR.mkdir(exist_ok=True)
    target = WEIGHTS_DIR / f"{args.bundle}.pt"
    copy_atomic(args.out / "weights.pt", target)
    pin_checksum(target)
    return target, "gacgn-train " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))


def _trainer(kind: str):
    """The train function of "grasp" or "occupancy" (both take data, out, network config, config, progress, world)."""
    if kind == "grasp":
        return train
    from gacgn.training.occupancy import train as train_occupancy

    return train_occupancy


def _process_share(kind: str, *args: object) -> None:
    """One of --nproc's processes: its share of the run (gacgn.training.distributed.launch)."""
    _trainer(kind)(*args, world=from_environment())


def run_training(kind: str, nproc: int, data: pathlib.Path, out: pathlib.Path, network: object, config: object, progress: bool) -> dict | None:
    """Train on this process, on `nproc` local ones it spawns, or (under torchrun) as this process's share; returns
    the run's summary where this process is rank 0, None elsewhere."""
    world = from_environment()
    if world is not None:
        summary = _trainer(kind)(data, out, network, config, progress, world=world)
        return summary if world.is_main else None
    if nproc > 1:
        launch(nproc, _process_share, kind, data, out, network, config, progress)
        return json.loads((out / "validation.json").read_text())
    return _trainer(kind)(data, out, network, config, progress)


def _check_processes(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.nproc < 1:
        parser.error(f"--nproc {args.nproc}: must be at least 1")
    if args.batch_size % args.nproc:
        parser.error(f"--batch-size {args.batch_size} is not a multiple of --nproc {args.nproc} (each process computes an equal share)")


def _occupancy(args: argparse.Namespace, argv: list[str] | None) -> int:
    config = dataclasses.replace(OccupancyTrainConfig(), minutes=args.minutes, max_steps=args.max_steps, batch_size=args.batch_size, seed=args.seed)
    sizes = {k: getattr(args, k) for k in ("resolution", "channels", "hidden", "encoder_blocks", "decoder_blocks", "unet_depth")}
    model_config = OccupancyConfig(**{k: v for k, v in sizes.items() if v is not None})
    summary = run_training("occupancy", args.nproc, args.data, args.out, model_config, config, not args.quiet)
    if summary is None:
        return 0
    print(json.dumps({k: summary[k] for k in ("steps", "minutes", "val", "test")}, indent=2))
    if args.bundle:
        target, command = _bundle(args, argv)
        manifest = json.loads((args.data / "manifest.json").read_text()) if (args.data / "manifest.json").exists() else {}
        val, test = summary["val"], summary["test"]
        keys = ("samples", "threshold", "iou", "accuracy", "iou_occluded", "accuracy_occluded", "occupied_fraction")
        def cell(v: object) -> str:
            return f"{v:.3f}" if isinstance(v, float) else str(v)

        rows = [f"| {k} | {cell(val.get(k, 'n/a'))} | {cell(test.get(k, 'n/a'))} |" for k in keys]
        card = WEIGHTS_DIR / f"{args.bundle}.md"
        card.write_text("\n".join([
            f"# Model card: {args.bundle}",
            "",
            f"Convolutional occupancy network (3 x {model_config.resolution}^2 planes, {model_config.channels} channels, decoder "
            f"{model_config.decoder_blocks} x {model_config.hidden}) on single-view scene clouds: the learned",
            "collision checker. Occupancy of the table and the objects visible from the camera, occluded parts included.",
            "",
            f"- weights: `gacgn/weights/{args.bundle}.pt` ({target.stat().st_size / 2**20:.1f} MiB), `torch.load(weights_only=True)`",
            f"- sha256: `{sha256_of(target)}`",
            f"- data: `{args.data}` ({manifest.get('version', '?')}, samples {manifest.get('samples', '?')})",
            f"- training: {summary['steps']} steps in {summary['minutes']} min on this machine's CPU",
            f"- command: `{command}`",
            "",
            "Held-out metrics (`gacgn.training.occupancy.validate`; the threshold maximises val IoU; occluded = query points",
            "the camera did not see as free space):",
            "",
            "| metric | val | test |",
            "|---|---|---|",
            *rows,
            "",
            f"Network configuration: `{json.dumps(model_config.as_dict())}`",
            "",
            f"Loss and validation curves: `{args.out}/loss.png` (copied to docs/figures/occupancy_loss.png for the README).",
            "",
        ]))
        print(f"bundled {target} and {card}")
    return 0


def _network_of(weights: pathlib.Path) -> NetworkConfig:
    """The NetworkConfig saved in grasp weights (a `torch.save` dict with a "config" entry)."""
    if not weights.is_file():
        raise SystemExit(f"--network-like: no weights file at {weights}")
    blob = torch.load(weights, map_location="cpu", weights_only=True)
    if "config" not in blob:
        raise SystemExit(f"--network-like: {weights} holds no network config (not grasp weights)")
    return NetworkConfig.from_dict(blob["config"])


def _evaluate(args: argparse.Namespace) -> int:
    """gacgn-train evaluate: validate() of the weights on the val and test samples, printed as JSON."""
    from gacgn.data.samples import sample_paths
    from gacgn.nets.weights import load_network
    from gacgn.training.grasp import validate

    if not args.weights.is_file():
        print(f"gacgn-train evaluate: --weights {args.weights}: no such file", file=sys.stderr)
        return 2
    if args.label_filter and args.label_filter not in PRESETS:
        print(f"gacgn-train evaluate: --label-filter {args.label_filter!r}: not a gripper preset ({', '.join(PRESETS)})", file=sys.stderr)
        return 2
    model = load_network(args.weights)
    config = dataclasses.replace(TrainConfig(), label_filter=args.label_filter)
    result = {"weights": str(args.weights), "sha256": sha256_of(args.weights), "data": str(args.data), "label_filter": args.label_filter}
    for split in ("val", "test"):
        paths = sample_paths(args.data, split)
        paths = paths[: args.samples] if args.samples else paths
        if paths:
            result[split] = validate(model, paths, model.config, config, torch.device("cpu"))
    if "val" not in result and "test" not in result:
        print(f"gacgn-train evaluate: --data {args.data}: no val or test samples", file=sys.stderr)
        return 2
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gacgn-train", description="train GACGN models")
    sub = parser.add_subparsers(dest="model", required=True)
    base = TrainConfig()
    g = sub.add_parser("grasp", help="the grasp network")
    g.add_argument("--data", required=True, type=pathlib.Path)
    g.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/grasp"))
    g.add_argument("--minutes", type=float, default=base.minutes)
    g.add_argument("--max-steps", type=int, default=base.max_steps)
    g.add_argument("--batch-size", type=int, default=base.batch_size)
    g.add_argument("--lr", type=float, default=base.learning_rate)
    g.add_argument("--label-filter", default="", help="'panda': train on labels the Panda hand can execute only")
    g.add_argument("--no-quality-target", action="store_true",
                   help="the confidence's target is 1 on every positive, not its label's quality (how the bundled models were trained)")
    g.add_argument("--seed", type=int, default=base.seed)
    g.add_argument("--validate-every", type=int, default=base.validate_every)
    g.add_argument("--bundle", default="", help="copy the weights to gacgn/weights/NAME.pt with a model card")
    g.add_argument(
        "--network-like",
        type=pathlib.Path,
        default=None,
        help="train the architecture saved in these weights (e.g. gacgn/weights/gacgn_grasp.pt) instead of the default",
    )
    g.add_argument(
        "--no-width-bins",
        action="store_true",
        help="regress one width per grasp instead of classifying it over NetworkConfig.width_edges",
    )
    g.add_argument(
        "--init-from",
        type=pathlib.Path,
        default=None,
        help="start a new run from these weights or checkpoint (tensors whose name and shape match; the rest start fresh)",
    )
    g.add_argument("--nproc", type=int, default=1, help="training processes on this machine (data-parallel, gloo on CPUs)")
    g.add_argument("--local-batchnorm", action="store_true",
                   help="on several processes, BatchNorm statistics of each process's share (plain DDP: faster where the "
                   "processes share cores, but not the one-process result)")
    g.add_argument("--quiet", action="store_true")
    o = sub.add_parser("occupancy", help="the occupancy network (learned collision checker)")
    o.add_argument("--data", required=True, type=pathlib.Path)
    o.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/occupancy"))
    o.add_argument("--minutes", type=float, default=OccupancyTrainConfig().minutes)
    o.add_argument("--max-steps", type=int, default=OccupancyTrainConfig().max_steps)
    o.add_argument("--batch-size", type=int, default=OccupancyTrainConfig().batch_size)
    o.add_argument("--seed", type=int, default=0)
    o.add_argument("--bundle", default="", help="copy the weights to gacgn/weights/NAME.pt with a model card")
    defaults = OccupancyConfig()
    for name, help_text in (
        ("resolution", "plane resolution (cells per side)"),
        ("channels", "plane feature channels"),
        ("hidden", "point encoder / decoder width"),
        ("encoder_blocks", "point encoder blocks"),
        ("decoder_blocks", "decoder blocks (cost per query point)"),
        ("unet_depth", "U-Net levels"),
    ):
        o.add_argument(f"--{name.replace('_', '-')}", type=int, default=None, help=f"{help_text} (default {getattr(defaults, name)})")
    o.add_argument("--nproc", type=int, default=1, help="training processes on this machine (data-parallel, gloo on CPUs)")
    o.add_argument("--quiet", action="store_true")
    e = sub.add_parser("evaluate", help="the grasp metrics of a weights file on a dataset's held-out samples")
    e.add_argument("--weights", required=True, type=pathlib.Path)
    e.add_argument("--data", required=True, type=pathlib.Path)
    e.add_argument("--label-filter", default="", help="'panda': score against the Panda-executable labels")
    e.add_argument("--samples", type=int, default=0, help="per split (0: all)")
    e.add_argument("--out", type=pathlib.Path, default=None, help="also write the metrics here (JSON)")
    args = parser.parse_args(argv)
    if args.model in ("grasp", "occupancy"):
        _check_processes(parser, args)
    if args.model == "occupancy":
        return _occupancy(args, argv)
    if args.model == "evaluate":
        return _evaluate(args)
    config = dataclasses.replace(
        base,
        minutes=args.minutes,
        max_steps=args.max_steps,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        label_filter=args.label_filter,
        quality_target=not args.no_quality_target,
        seed=args.seed,
        validate_every=args.validate_every,
        init_from=str(args.init_from) if args.init_from else "",
        global_batchnorm=not args.local_batchnorm,
    )
    network = NetworkConfig() if args.network_like is None else _network_of(args.network_like)
    if args.no_width_bins:
        network = dataclasses.replace(network, width_edges=())
    summary = run_training("grasp", args.nproc, args.data, args.out, network, config, not args.quiet)
    if summary is None:
        return 0
    print(json.dumps({k: summary[k] for k in ("steps", "minutes", "val", "test")}, indent=2))
    if args.bundle:
        target, command = _bundle(args, argv)
        notes = (
            "Gripper-aware GACGN grasp network trained on all labels (any width up to 0.25 m, any finger depth)."
            if not args.label_filter
            else f"GACGN network trained the same way on labels restricted to the `{args.label_filter}` gripper's extents "
            "(our stand-in for Contact-GraspNet trained on ACRONYM, the paper's CGN baseline). The metrics below are "
            "against the restricted labels (only grasps that gripper can make are positives), so they do not compare "
            "with the gripper-aware model's card."
        )
        card = write_model_card(args.bundle, target, args.data, summary, command, notes)
        print(f"bundled {target} and {card}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
