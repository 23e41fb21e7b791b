"""The reach stage: which of 500 candidate grasps the Panda can execute, by each solver, side by side.

Usage: python bench/bench_reach.py [--candidates 500] [--repeats 15] [--backend geometric] [--out FILE]

The candidates are the first --candidates of the backend's ranked grasps that pass the Panda hand's width
and depth filters on the bench scene (bench/bench_service.py's: the 12 x 5 x 5 cm box of
gacgn.data.synthetic.table_scene(seed=0), moved by dx -0.15 m, dy -0.15 m and 30 deg), posed at the
default insertion; the arm stands 45 cm behind the world origin as in the benchmark. Each solver checks
the whole chain (pre-grasp, grasp, lift, goal pre-place, goal, both symmetries; gacgn.planning.reach):

  closed form      the Panda preset (gacgn.planning.panda_ik), what the server runs for robot "panda"
  URDF, DLS        pybullet_data's panda.urdf through gacgn.planning.arm's batched damped least squares,
                   what the server runs for an inline URDF (given the preset's limits, so that only the
                   solvers differ)
  pytorch-kin.     pytorch-kinematics' batched PseudoInverseIK on the grasp poses alone (both symmetries,
                   one pose of the five, 30 iterations, one start), on the torch the server holds
  pinocchio        the benchmark's per-pose solver (gacgn_sim_eval.kinematics with gacgn_sim_eval.reach's
                   chain, 1 cm straight-line steps, the simulated URDF's wider hard limits) on the first
                   --pinocchio candidates

Times are p50 over --repeats calls (pinocchio: one call); shares are of the candidates each solver saw.
Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np
import pybullet_data

from gacgn.core.files import write_json_atomic
from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.planning.arm import ArmModel
from gacgn.planning.backends import default_registry
from gacgn.planning.panda_ik import T_FLANGE_HAND, panda_arm
from gacgn.planning.planner import PlanOptions, Scene, filter_candidates, pose_grasps, rank
from gacgn.planning.reach import FLIP, Robot, check_reach

ROBOT_XYZ = (-0.45, 0.0, 0.0)


def bench_candidates(backend: str, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Base poses (count, 4, 4) of the backend's first ranked, Panda-filtered candidates, and T_target (4, 4)."""
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from bench_service import planar_move

    sc = synthetic.table_scene(seed=0, resolution=(200, 150))
    scene = Scene.create(sc.points_world, sc.mask(0), sc.T_world_camera[:3, 3])
    gripper = PRESETS["panda"]
    cands = default_registry().backend(backend).generate(scene, gripper, np.random.default_rng(0))
    cands, _ = filter_candidates(cands, scene, gripper, PlanOptions())
    T_target = planar_move(sc.meshes[0].centroid, -0.15, -0.15, 30.0)
    posed = pose_grasps(rank(cands), gripper, T_target, PlanOptions())
    if len(posed.T_world_base) < count:
        raise SystemExit(f"{backend} has {len(posed.T_world_base)} candidates after the filters, fewer than {count}")
    return posed.T_world_base[:count], T_target


def timed(fn, repeats: int) -> tuple[float, object]:
    fn()
    samples, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        samples.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(samples)), out


def torch_kinematics(T_world_base: np.ndarray, base: np.ndarray, repeats: int) -> dict:
    import pytorch_kinematics as pk
    import torch

    torch.set_num_threads(2)
    urdf = (pathlib.Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf").read_bytes()
    chain = pk.build_serial_chain_from_urdf(urdf, "panda_link8", "panda_link0").to(dtype=torch.float64)
    limits = torch.tensor(chain.get_joint_limits(), dtype=torch.float64)
    flange = np.linalg.inv(base) @ np.concatenate([T_world_base, T_world_base @ FLIP]) @ np.linalg.inv(T_FLANGE_HAND)
    goal = pk.Transform3d(matrix=torch.tensor(flange))
    home = torch.tensor(panda_arm().home, dtype=torch.float64)[None]
    ik = pk.PseudoInverseIK(chain, max_iterations=30, num_retries=1, joint_limits=limits.T, retry_configs=home,
                            early_stopping_any_converged=False, early_stopping_no_improvement=None, lr=0.5,
                            pos_tolerance=1e-3, rot_tolerance=float(np.deg2rad(1.0)))
    ms, sol = timed(lambda: ik.solve(goal), repeats)
    solved = sol.converged.any(dim=1).numpy()
    M = len(T_world_base)
    q = torch.rand(2 * M * 5, 7, dtype=torch.float64) * (limits[1] - limits[0]) + limits[0]
    fk_ms, _ = timed(lambda: chain.forward_kinematics(q), repeats)
    jac_ms, _ = timed(lambda: chain.jacobian(q), repeats)
    return {"ms_p50": ms, "poses": 2 * M, "grasp_pose_solved_share": float((solved[:M] | solved[M:]).mean()),
            "one_iteration_ms_for_chain_poses": fk_ms + jac_ms, "chain_poses": 2 * M * 5}


def pinocchio_chain(T_world_base: np.ndarray, T_target: np.ndarray, count: int) -> dict:
    from gacgn_sim_eval.reach import ReachConfig, plan_chain
    from gacgn_sim_eval.robot import arm_kinematics

    kin = arm_kinematics(PRESETS["panda"])
    config = ReachConfig(pre_grasp=0.10, lift=0.10)
    t0 = time.perf_counter()
    reached = [plan_chain(kin, T, T_target, np.random.default_rng(i), config)[0] is not None for i, T in enumerate(T_world_base[:count])]
    ms = 1e3 * (time.perf_counter() - t0)
    return {"ms": ms, "ms_per_candidate": ms / count, "candidates": count, "reachable_share": float(np.mean(reached)),
            "reachable": np.asarray(reached)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--backend", default="geometric")
    parser.add_argument("--pinocchio", type=int, default=50, help="candidates the per-pose pinocchio chain checks")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench/reach.json"))
    args = parser.parse_args(argv)

    T_world_base, T_target = bench_candidates(args.backend, args.candidates)
    base = np.eye(4)
    base[:3, 3] = ROBOT_XYZ
    preset = Robot.create(panda_arm(), base, T_FLANGE_HAND)
    urdf_text = (pathlib.Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf").read_text()
    urdf_arm = ArmModel.from_urdf(urdf_text, "panda_link0", "panda_link8", home=panda_arm().home)
    urdf_arm = dataclasses.replace(urdf_arm, lower=panda_arm().lower, upper=panda_arm().upper)  # the same limits: solvers compared
    urdf = Robot.create(urdf_arm, base, T_FLANGE_HAND)

    rows = {}
    ms, closed = timed(lambda: check_reach(T_world_base, T_target, preset), args.repeats)
    rows["closed form"] = {"ms_p50": ms, "candidates": args.candidates, "reachable_share": float(closed.reachable.mean()),
                           "start_reachable_share": float(closed.start_ok.mean()), "flipped_share": float(closed.flipped.mean())}
    ms, dls = timed(lambda: check_reach(T_world_base, T_target, urdf), max(1, args.repeats // 5))
    rows["URDF, DLS"] = {"ms_p50": ms, "candidates": args.candidates, "reachable_share": float(dls.reachable.mean()),
                         "agrees_with_closed_form": float((dls.reachable == closed.reachable).mean())}
    rows["pytorch-kin."] = torch_kinematics(T_world_base, base, max(1, args.repeats // 5))
    pin = pinocchio_chain(T_world_base, T_target, args.pinocchio)
    pin["agrees_with_closed_form"] = float((pin.pop("reachable") == closed.reachable[: args.pinocchio]).mean())
    rows["pinocchio"] = pin

    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    result = {"benchmark": "reach stage", "candidates": args.candidates, "backend": args.backend, "commit": commit,
              "robot_xyz": ROBOT_XYZ, "chain": "pre-grasp 0.10 m, lift 0.10 m, both symmetries", "solvers": rows,
              "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()}}
    print(f"Reach stage, {args.candidates} {args.backend} candidates on the bench scene (x 2 symmetries x 5 chain poses)")
    print(f"{'solver':16s}{'ms':>10s}{'candidates':>12s}{'reachable':>11s}  notes")
    c = rows["closed form"]
    print(f"{'closed form':16s}{c['ms_p50']:10.1f}{c['candidates']:12d}{100 * c['reachable_share']:10.1f}%  "
          f"p50 of {args.repeats}; start reachable {100 * c['start_reachable_share']:.1f}%, flipped {100 * c['flipped_share']:.1f}%")
    d = rows["URDF, DLS"]
    print(f"{'URDF, DLS':16s}{d['ms_p50']:10.1f}{d['candidates']:12d}{100 * d['reachable_share']:10.1f}%  "
          f"agrees with the closed form on {100 * d['agrees_with_closed_form']:.1f}%")
    t = rows["pytorch-kin."]
    print(f"{'pytorch-kin.':16s}{t['ms_p50']:10.1f}{args.candidates:12d}{100 * t['grasp_pose_solved_share']:10.1f}%  "
          f"grasp poses only; one FK + Jacobian of the {t['chain_poses']} chain poses: {t['one_iteration_ms_for_chain_poses']:.1f} ms")
    print(f"{'pinocchio':16s}{pin['ms']:10.1f}{pin['candidates']:12d}{100 * pin['reachable_share']:10.1f}%  "
          f"{pin['ms_per_candidate']:.1f} ms per candidate; agrees with the closed form on {100 * pin['agrees_with_closed_form']:.1f}%")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
