"""Inverse kinematics of the benchmark's Panda, solvers side by side: share of poses solved and time per pose.

Solvers (each honours the joint limits and gets the same seed and restart budget):
  pinocchio   gacgn_sim_eval.kinematics.ArmKinematics: damped least squares on pinocchio's model (the benchmark's)
  trac_ik     TRAC-IK (pytracik) on the same URDF text, 5 ms per start (ArmKinematics with IKConfig(solver="trac_ik"))
  ikpy        ikpy's Chain (scipy least squares with bounds) on the same URDF text
  pybullet    p.calculateInverseKinematics with limit lists covering every movable joint (9 of them)

Each pose is solved twice with the same seed: "repeats" is the share of poses whose two answers agree
(both None, or within 1e-9 rad), which a benchmark that must rerun identically needs.

Pose sets (world frame of the benchmark, gripper base frame as the tip):
  benchmark   pre-grasp poses (8 cm back along the approach) and goal pre-place poses (T_target @ grasp,
              12 cm up) of Panda label grasps of test-split objects placed on the table at random, as the
              benchmark's oracle draws them; not all are reachable by any posture
  reachable   tips of random joint configurations within the limits, above the table: all reachable,
              so the share solved is the solver's own completeness
  recorded    with --records TRIALS_JSONL: the pre-grasp and goal pre-place poses of the ground-truth
              feasible grasps a benchmark run recorded (every gripper; the arm and mount are the same),
              the first --poses of them in record order: the poses the benchmark's IK is asked

A solution counts when it lies within the limits and its forward kinematics (pinocchio, checked
against PyBullet's for the same joints) is within 2 mm and 1 deg of the pose.

Usage: python bench/bench_ik.py [--poses 1000] [--reachable 300] [--records docs/reports/sim_eval/trials.jsonl]
                                [--solvers pinocchio,trac_ik,ikpy,pybullet] [--out runs/bench/ik.json]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile
import time
import warnings

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn.data.labels import LabelConfig, generate_labels
from gacgn.data.objects import build_with_mass, library

RESTARTS = 8
"""Random restarts after the seed's, for every solver."""


def benchmark_poses(count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 4, 4): half pre-grasp, half goal pre-place poses of Panda label grasps on placed test objects."""
    from gacgn_sim_eval.methods import label_candidates

    gripper = PRESETS["panda"]
    specs = [s for s in library() if s.split == "test"]
    back = np.eye(4)
    back[2, 3] = -0.08
    pre, goal = [], []
    while len(pre) < count // 2 or len(goal) < count - count // 2:
        model = build_with_mass(specs[int(rng.integers(len(specs)))])
        labels = generate_labels(model.mesh, LabelConfig(num_pairs=1000), seed=int(rng.integers(1 << 30)))
        T_obj = np.eye(4)
        yaw = rng.uniform(-np.pi, np.pi)
        T_obj[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T_obj[:3, 3] = (*rng.uniform(-0.15, 0.15, 2), -model.mesh.bounds[0, 2])
        T_base = label_candidates(labels, T_obj, gripper)[0]
        if not len(T_base):
            continue
        pick = T_base[rng.choice(len(T_base), min(10, len(T_base)), replace=False)]
        pre += list(pick @ back)
        yaw = rng.uniform(-np.pi, np.pi)
        T_target = np.eye(4)
        T_target[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T_target[:2, 3] = rng.uniform(-0.2, 0.2, 2) - T_target[:2, :2] @ T_obj[:2, 3]
        lifted = T_target @ pick
        lifted[:, 2, 3] += 0.12
        goal += list(lifted)
    return np.array(pre[: count // 2] + goal[: count - count // 2])


def recorded_poses(path: pathlib.Path, count: int, pre_grasp: float = 0.08, lift: float = 0.12) -> np.ndarray:
    """(count, 4, 4): alternately the pre-grasp (pre_grasp m back along the approach) and the goal pre-place pose
    (T_target @ grasp, lift m up) of each ground-truth feasible grasp in a benchmark's trials.jsonl, in record order."""
    back = np.eye(4)
    back[2, 3] = -pre_grasp
    out = []
    for line in pathlib.Path(path).read_text().splitlines():
        r = json.loads(line)
        if r.get("status") != "ok":
            continue
        T_target = np.asarray(r["T_target"], dtype=float).reshape(4, 4)
        for g in r["grasps"]:
            if g["start_feasible"] and g["goal_feasible"] and len(g.get("T_world_base", ())) == 16:
                T = np.asarray(g["T_world_base"], dtype=float).reshape(4, 4)
                goal = T_target @ T
                goal[2, 3] += lift
                out += [T @ back, goal]
        if len(out) >= count:
            break
    return np.array(out[:count])


def reachable_poses(kin, count: int, rng: np.random.Generator) -> np.ndarray:
    out = []
    while len(out) < count:
        T = kin.fk(rng.uniform(kin.lower, kin.upper))
        if T[2, 3] > 0.02:
            out.append(T)
    return np.array(out)


class PinocchioSolver:
    def __init__(self, kin) -> None:
        self.kin = kin

    def solve(self, T: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        return self.kin.ik(T, rng=rng, restarts=RESTARTS)


class TracIkSolver(PinocchioSolver):
    """TRAC-IK through ArmKinematics.ik (same starts and restarts as pinocchio's)."""

    def __init__(self, gripper) -> None:
        import dataclasses

        from gacgn_sim_eval.kinematics import ArmKinematics, IKConfig
        from gacgn_sim_eval.robot import HOME, ROBOT_BASE, robot_urdf

        kin = ArmKinematics(robot_urdf(gripper), "gripper_base", ["finger_left_joint", "finger_right_joint"], ROBOT_BASE, HOME,
                            dataclasses.replace(IKConfig(), solver="trac_ik"))
        super().__init__(kin)


class IkpySolver:
    """ikpy's chain from panda_link0 to gripper_base (the finger joint after it inactive)."""

    def __init__(self, urdf_text: str, kin) -> None:
        from ikpy.chain import Chain

        with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as f:
            f.write(urdf_text)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.chain = Chain.from_urdf_file(f.name, base_elements=["panda_link0"])
        pathlib.Path(f.name).unlink()
        self.active = [i for i, link in enumerate(self.chain.links) if link.joint_type == "revolute"]
        self.chain.active_links_mask = np.array([i in self.active for i in range(len(self.chain.links))])
        self.kin = kin

    def solve(self, T: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        T_root = T.copy()
        T_root[:3, 3] -= self.kin.T_world_root.translation
        for k, q0 in enumerate(self.kin.starts(None, rng)):
            if k > RESTARTS:
                break
            full = np.zeros(len(self.chain.links))
            full[self.active] = q0
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = self.chain.inverse_kinematics(T_root[:3, 3], T_root[:3, :3], orientation_mode="all", initial_position=full)
            q = np.asarray(sol)[self.active]
            if self.kin.reaches(q, T):
                return q
        return None


class PybulletSolver:
    """PyBullet's IK on the benchmark's robot body, limit lists over all 9 movable joints (fingers fixed)."""

    def __init__(self, gripper) -> None:
        import pybullet as p

        from gacgn_sim_eval.robot import Robot

        self.p = p
        self.client = p.connect(p.DIRECT)
        self.robot = Robot(self.client, gripper)

    def solve(self, T: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        return self.robot.pybullet_ik(T, rng, restarts=RESTARTS)


def main(argv: list[str] | None = None) -> int:
    from gacgn_sim_eval.robot import arm_kinematics, robot_urdf

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=1000)
    parser.add_argument("--records", type=pathlib.Path, default=None, help="a benchmark's trials.jsonl: add its recorded poses")
    parser.add_argument("--reachable", type=int, default=300)
    parser.add_argument("--solvers", default="pinocchio,trac_ik,ikpy,pybullet")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/ik.json"))
    args = parser.parse_args(argv)
    gripper = PRESETS["panda"]
    kin = arm_kinematics(gripper)
    rng = np.random.default_rng(args.seed)
    sets = {"benchmark": benchmark_poses(args.poses, rng), "reachable": reachable_poses(kin, args.reachable, rng)}
    if args.records is not None:
        sets["recorded"] = recorded_poses(args.records, args.poses)
    makers = {"pinocchio": lambda: PinocchioSolver(kin), "trac_ik": lambda: TracIkSolver(gripper), "ikpy": lambda: IkpySolver(robot_urdf(gripper), kin),
              "pybullet": lambda: PybulletSolver(gripper)}
    from gacgn_sim_eval.metrics import wilson
    from gacgn_sim_eval.runner import git_state

    commit, dirty = git_state()
    results: dict = {"command": "python bench/bench_ik.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                     "commit": commit, "dirty": dirty, "restarts": RESTARTS, "seed": args.seed, "poses": {k: len(v) for k, v in sets.items()}, "solvers": {}}
    results["records"] = str(args.records) if args.records is not None else ""
    print(f"{'solver':<10} {'set':<10} {'solved [Wilson 95 %]':>22} {'ms/pose':>8} {'repeats':>8}")
    for name in args.solvers.split(","):
        solver = makers[name]()
        results["solvers"][name] = {}
        for set_name, poses in sets.items():
            solved, t0, answers = 0, time.perf_counter(), []
            for i, T in enumerate(poses):
                q = solver.solve(T, np.random.default_rng([args.seed, i]))
                answers.append(q)
                solved += q is not None and kin.reaches(q, T)  # within the limits and IKConfig's 2 mm / 1 deg
            elapsed = time.perf_counter() - t0
            again = [solver.solve(T, np.random.default_rng([args.seed, i])) for i, T in enumerate(poses)]
            repeats = sum((a is None and b is None) or (a is not None and b is not None and np.allclose(a, b, atol=1e-9, rtol=0))
                          for a, b in zip(answers, again, strict=True))
            _, lo, hi = wilson(solved, len(poses))
            row = {"solved": solved, "share": solved / len(poses), "wilson95": [lo, hi], "ms_per_pose": 1e3 * elapsed / len(poses),
                   "repeats": repeats / len(poses)}
            results["solvers"][name][set_name] = row
            print(f"{name:<10} {set_name:<10} {100 * row['share']:>7.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] {row['ms_per_pose']:>8.1f}"
                  f" {100 * row['repeats']:>7.1f}%", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
