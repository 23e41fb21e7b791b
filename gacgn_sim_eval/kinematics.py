"""Forward and inverse kinematics of the simulated arm's gripper base frame, on pinocchio.

Pinocchio (`pin`) holds the arm's kinematic model, built from the same URDF text the simulator loads
(gacgn_sim_eval.robot.robot_urdf, the finger joints locked), and gives frame placements, the frame
Jacobian and the SE(3) log. The solver on top is damped least squares on the 6-D pose error in the
tip's frame, with each step clamped into the joint limits and a small pull towards the home posture;
a solve starts from the seed (or home) and restarts from random configurations drawn from the
caller's generator, so the same call always gives the same answer and a benchmark run repeats.
TRAC-IK (`pytracik`, IKConfig.solver = "trac_ik") solves more poses in less time but its answers
depend on timing (a search within a timeout, with random restarts of its own); `python
bench/bench_ik.py` measures both, with ikpy and PyBullet's IK, side by side (figures in the README).

Frames: T_world_tip is the gripper base frame (gacgn.core.grippers) in the world frame of the simulation
(z up, table top z = 0); the arm's base stands at `base_position`. Joint angles in radians, (7,).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pinocchio as pin


@dataclass(frozen=True)
class IKConfig:
    """Tunables of the inverse kinematics."""

    position_tolerance: float = 0.002
    """Metres between the reached and the asked tip position."""
    angle_tolerance_deg: float = 1.0
    """Degrees between the reached and the asked tip orientation."""
    iterations: int = 80
    """Damped least-squares steps per start."""
    restarts: int = 8
    """Random starts after the seed's, for a pose the seed does not reach."""
    damping: float = 1e-3
    """Levenberg-Marquardt damping of J J^T (m^2)."""
    home_gain: float = 0.02
    """Weight of the null-space pull towards home per step (0: none)."""
    max_step: float = 0.4
    """Largest joint change per step, rad."""
    solver: str = "dls"
    """ik()'s solver: "dls" (the damped least squares of straight_line) or "trac_ik" (TRAC-IK: more poses solved,
    faster, but its answers depend on timing, so a benchmark run would not repeat; see bench/bench_ik.py)."""
    trac_ik_timeout: float = 0.005
    """Seconds TRAC-IK may search from one start."""


class ArmKinematics:
    """The arm from its URDF text: fk(q) -> T_world_tip, ik(T_world_tip) -> q or None."""

    def __init__(self, urdf_text: str, tip: str, locked_joints: list[str], base_position: np.ndarray, home: np.ndarray,
                 config: IKConfig = IKConfig()) -> None:
        full = pin.buildModelFromXML(urdf_text)
        lock = [full.getJointId(n) for n in locked_joints]
        self.model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        self.data = self.model.createData()
        self.tip = self.model.getFrameId(tip)
        if self.tip >= len(self.model.frames):
            raise ValueError(f"tip frame {tip!r} not in the URDF")
        self.lower = np.array(self.model.lowerPositionLimit, dtype=np.float64)
        self.upper = np.array(self.model.upperPositionLimit, dtype=np.float64)
        self.T_world_root = pin.SE3(np.eye(3), np.asarray(base_position, dtype=np.float64))
        self.home = np.clip(np.asarray(home, dtype=np.float64), self.lower, self.upper)
        self.config = config
        self._trac_ik = None
        if config.solver == "trac_ik":
            import pytracik

            self._trac_ik = pytracik.TRAC_IK(self._root_link(urdf_text), tip, urdf_text, config.trac_ik_timeout, 1e-5, pytracik.SolveType.Speed)
            pytracik.set_joint_limits(self._trac_ik, self.lower.tolist(), self.upper.tolist())

    @staticmethod
    def _root_link(urdf_text: str) -> str:
        """The URDF's root link: the one no joint has as its child."""
        import xml.etree.ElementTree as ET

        robot = ET.fromstring(urdf_text)
        children = {j.find("child").get("link") for j in robot.iter("joint")}
        roots = [link.get("name") for link in robot.iter("link") if link.get("name") not in children]
        if len(roots) != 1:
            raise ValueError(f"the URDF must have one root link, found {roots}")
        return roots[0]

    @property
    def dof(self) -> int:
        return self.model.nq

    def within_limits(self, q: np.ndarray, tol: float = 1e-6) -> bool:
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def _close(self, distance: float, angle: float) -> bool:
        """Whether a tip `distance` m and `angle` rad from its target counts as there (IKConfig tolerances)."""
        return bool(distance < self.config.position_tolerance and angle < np.deg2rad(self.config.angle_tolerance_deg))

    def reaches(self, q: np.ndarray, T_world_tip: np.ndarray) -> bool:
        """Whether joint angles q (dof,) lie within the limits and put the tip at T_world_tip (4, 4) within the
        tolerances: the test every solver's answer passes (ik, and the comparisons of bench/bench_ik.py)."""
        q = np.asarray(q, dtype=np.float64)
        if not self.within_limits(q):
            return False
        off = self._tip(q).actInv(pin.SE3(np.asarray(T_world_tip, dtype=np.float64)))
        return self._close(float(np.linalg.norm(off.translation)), float(np.linalg.norm(pin.log3(off.rotation))))

    def _tip(self, q: np.ndarray) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.T_world_root * self.data.oMf[self.tip]

    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_world_tip (4, 4) at joint angles q (dof,) rad."""
        return np.asarray(self._tip(np.asarray(q, dtype=np.float64)).homogeneous)

    def _descend(self, target: pin.SE3, q: np.ndarray) -> np.ndarray | None:
        cfg = self.config
        eye6 = np.eye(6)
        for _ in range(cfg.iterations):
            tip_target = self._tip(q).actInv(target)  # the target in the tip's frame
            err = pin.log6(tip_target).vector  # (linear, angular), tip frame
            if self._close(np.linalg.norm(tip_target.translation), np.linalg.norm(err[3:])):
                return q
            J = pin.computeFrameJacobian(self.model, self.data, q, self.tip, pin.ReferenceFrame.LOCAL)
            J = pin.Jlog6(tip_target.inverse()) @ J
            JJt = J @ J.T + cfg.damping * eye6
            dq = J.T @ np.linalg.solve(JJt, err)
            if cfg.home_gain:
                null = np.eye(self.dof) - J.T @ np.linalg.solve(JJt, J)
                dq += cfg.home_gain * null @ (self.home - q)
            scale = np.abs(dq).max() / cfg.max_step
            if scale > 1.0:
                dq /= scale
            q = np.clip(q + dq, self.lower, self.upper)
        return None

    def starts(self, seed: np.ndarray | None, rng: np.random.Generator) -> Iterator[np.ndarray]:
        """The seed (home when None), then `restarts` random configurations within the limits."""
        yield self.home.copy() if seed is None else np.clip(np.asarray(seed, dtype=np.float64), self.lower, self.upper)
        for _ in range(self.config.restarts):
            yield rng.uniform(self.lower, self.upper)

    def ik(self, T_world_tip: np.ndarray, seed: np.ndarray | None = None, rng: np.random.Generator | None = None,
           restarts: int | None = None) -> np.ndarray | None:
        """Joint angles (dof,) within the limits that put the tip at T_world_tip (4, 4), or None.

        Starts from `seed` (home when None); where that fails, from up to `restarts` (default
        config.restarts) random configurations drawn from `rng` (a fixed one when None)."""
        target = pin.SE3(np.asarray(T_world_tip, dtype=np.float64))
        rng = rng if rng is not None else np.random.default_rng(0)
        budget = self.config.restarts if restarts is None else restarts
        for k, q0 in enumerate(self.starts(seed, rng)):
            if k > budget:
                break
            q = self._trac(target, q0) if self._trac_ik is not None else self._descend(target, q0)
            if q is not None:
                return q
        return None

    def _trac(self, target: pin.SE3, q0: np.ndarray) -> np.ndarray | None:
        """TRAC-IK from q0, its answer accepted within the tolerances and the limits."""
        import pytracik

        local = self.T_world_root.actInv(target)  # the target in the URDF's root frame
        quat = pin.Quaternion(local.rotation)
        out = pytracik.ik(self._trac_ik, q0, *local.translation, quat.x, quat.y, quat.z, quat.w)
        if out[0] < 0:
            return None
        q = np.clip(np.asarray(out[1:], dtype=np.float64), self.lower, self.upper)
        return q if self.reaches(q, target.homogeneous) else None

    def straight_line(self, q_from: np.ndarray, T_to: np.ndarray, step: float = 0.01, max_joint_step: float = 0.25,
                      rng: np.random.Generator | None = None) -> list[np.ndarray] | None:
        """Joint waypoints moving the tip in a straight line from fk(q_from) to T_to (4, 4), the orientation
        interpolated on SO(3); every waypoint within `max_joint_step` rad of the one before. A waypoint the
        previous one does not reach as a seed is retried from a few random starts near it. None if stuck."""
        rng = rng if rng is not None else np.random.default_rng(0)
        start = self._tip(np.asarray(q_from, dtype=np.float64))
        end = pin.SE3(np.asarray(T_to, dtype=np.float64))
        distance = float(np.linalg.norm(end.translation - start.translation))
        count = max(2, int(np.ceil(distance / step)) + 1)
        delta = pin.log6(start.actInv(end))
        q = np.asarray(q_from, dtype=np.float64)
        path = [q]
        for t in np.linspace(0.0, 1.0, count)[1:]:
            target = start * pin.exp6(delta * t)
            q_next = self._descend(target, q)
            tries = 0
            while (q_next is None or np.abs(q_next - q).max() > max_joint_step) and tries < 4:
                tries += 1
                near = np.clip(q + rng.normal(0.0, 0.05 * tries, self.dof), self.lower, self.upper)
                q_next = self._descend(target, near)
            if q_next is None or np.abs(q_next - q).max() > max_joint_step:
                return None
            q = q_next
            path.append(q)
        return path
