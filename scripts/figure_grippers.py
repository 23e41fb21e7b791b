"""The README's picture: one scene answered for three grippers in one call, and the gripper that fits best.

A scene of held-out objects (the library's test split) is settled in PyBullet and ray-cast from one
camera; the cereal box is the target, to be moved 15 cm. The planner runs in-process with the default
registry (the bundled GACGN model and collision checker) as the server answers a request with several
grippers (gacgn.planning.planner.plan_many: one network pass, one scene encoding), for the Panda hand, the
double-size hand and the Robotiq 2F-140; gacgn.planning.choice names the best gripper. Each panel shows the
single-view cloud near the target (target orange, other objects blue, table grey) and the top grasps as
gripper wireframes at their opening, drawn from the requested GripperSpec.

Usage: python scripts/figure_grippers.py [--out docs/figures/grasps_three_grippers.png] [--seed 3]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile

import matplotlib
import numpy as np

from gacgn.core.grippers import PRESETS, GripperSpec
from gacgn.data.objects import build_with_mass, library
from gacgn.data.scenes import CameraConfig, SceneConfig, Simulator, render
from gacgn.data.synthetic import look_at
from gacgn.planning.backends import default_registry
from gacgn.planning.choice import best_gripper, summarize
from gacgn.planning.planner import PlanOptions, PlanTarget, Scene, plan_many

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

OBJECTS = ("proc_cereal_box_015", "proc_can_024", "proc_bowl_005", "proc_mug_014", "proc_bottle_017")
"""Test-split objects of the scene; the first is the target."""
HALF_VIEW = 0.16
"""Half side of the cube shown around the target, m."""
EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box, index bits = (x, y, z) high."""
    return np.array([[(hi if (i >> k) & 1 else lo)[k] for k in range(3)] for i in range(8)])


def draw_gripper(ax, gripper: GripperSpec, T_world_base: np.ndarray, opening: float, colour) -> None:
    for lo, hi in gripper.boxes(opening):
        c = box_corners(lo, hi) @ T_world_base[:3, :3].T + T_world_base[:3, 3]
        for a, b in EDGES:
            ax.plot(*zip(c[a], c[b], strict=True), color=colour, linewidth=1.2)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("docs/figures/grasps_three_grippers.png"))
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--grasps", type=int, default=4)
    args = parser.parse_args(argv)

    specs = {s.object_id: s for s in library()}
    models = [build_with_mass(specs[o]) for o in OBJECTS]
    with tempfile.TemporaryDirectory() as cache:
        sim = Simulator(pathlib.Path(cache), SceneConfig(min_objects=len(models), max_objects=len(models)))
        settled = sim.settle(models, np.random.default_rng(args.seed))
        sim.close()
    camera = CameraConfig()
    T_wc = look_at(np.array([0.55, -0.45, 0.55]), np.array([0.0, 0.0, 0.05]))
    view = render(settled.posed_meshes(), T_wc, camera)
    points = view.points_camera.astype(np.float64) @ T_wc[:3, :3].T + T_wc[:3, 3]
    keep = np.random.default_rng(0).choice(len(points), min(20_000, len(points)), replace=False)
    points, labels = points[keep].astype(np.float32), view.labels[keep]
    scene = Scene.create(points, labels == 1, T_wc[:3, 3])

    registry = default_registry()
    backend, checker = registry.default_backend, registry.default_checker
    T_target = np.eye(4)
    T_target[:3, 3] = (0.0, 0.15, 0.0)
    names = ("panda", "panda_large", "robotiq_2f_140")
    grippers = [PRESETS[n] for n in names]
    many = plan_many(scene.points_world, scene.camera_position_world, [PlanTarget(scene.target_mask, T_target)], grippers,
                     registry.backends[backend], registry.checkers[checker], PlanOptions(max_grasps=args.grasps))
    summaries = [summarize(r) for r in many.plans[0]]
    best = best_gripper(summaries)
    fig = plt.figure(figsize=(15, 5.4))
    summary = {"backend": backend, "collision_checker": checker, "objects": list(OBJECTS), "best_gripper": names[best] if best >= 0 else "",
               "grippers": {}}
    for k, (name, gripper, result) in enumerate(zip(names, grippers, many.plans[0], strict=True)):
        g = result.grasps
        summary["grippers"][name] = {"grasps": len(g), "best_score": round(summaries[k].best_score, 3),
                                     "widths_m": [round(float(w), 3) for w in g.widths]}
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        centre = points[scene.target_mask].mean(axis=0)
        near = np.flatnonzero(np.abs(points - centre).max(axis=1) < HALF_VIEW)
        table, target = labels[near] == 0, scene.target_mask[near]
        ax.scatter(*points[near][table].T, s=0.2, c="0.75", depthshade=False)
        ax.scatter(*points[near][~table & ~target].T, s=0.5, c="tab:blue", depthshade=False)
        ax.scatter(*points[near][target].T, s=0.8, c="tab:orange", depthshade=False)
        colours = plt.cm.viridis(np.linspace(0.0, 0.85, max(1, len(g))))
        for i in range(len(g)):
            draw_gripper(ax, gripper, g.T_world_base[i], float(g.openings[i]), colours[i])
        widths = ", ".join(f"{100 * w:.1f}" for w in g.widths)
        mark = " (best gripper)" if k == best else ""
        ax.set_title(f"{name}{mark}: max width {100 * gripper.max_width:.1f} cm\n"
                     f"best score {summaries[k].best_score:.2f}, grasp widths (cm): {widths}", fontsize=9)
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            setter(c - HALF_VIEW, c + HALF_VIEW)
        ax.view_init(elev=32, azim=-55)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
    fig.suptitle(f"One request, three grippers ({backend} + {checker} checker, one network pass): "
                 f"best gripper {summary['best_gripper'] or 'none'}", fontsize=11)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.93))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    args.out.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
