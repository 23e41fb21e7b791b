"""Which gripper fits: a summary of each gripper's plan for one target, and the best gripper among them.

The network's prediction does not depend on the gripper, so one request can plan a target for every gripper a
robot carries (gacgn.planning.planner.plan_many); this module turns those plans into the answer a tool changer
needs. A plan is feasible when it found at least one grasp and every requested check ran on it (start and goal
collision, and reach with a robot: plan_grasps returns only grasps that passed them). The best gripper is the one
whose plan is feasible with the highest best score; then, among plans whose checks were off, the highest best
score; ties go to more grasps found, then to the earlier gripper in the request. Scores compare across grippers:
a backend scores a candidate for the gripper it is filtered for (the learned backend multiplies in the
probability that the grasp's width fits that gripper's range).
"""

from __future__ import annotations

from dataclasses import dataclass

from gacgn.planning.planner import PlanResult


@dataclass(frozen=True)
class PlanSummary:
    """One gripper's plan for one target. best_*: of the top-ranked grasp (0 when none): its score in [0, 1] and its
    start and goal collision scores (0 where not checked)."""

    grasps_found: int
    best_score: float
    best_start_score: float
    best_goal_score: float
    start_checked: bool
    goal_checked: bool

    @property
    def feasible(self) -> bool:
        """At least one grasp, checked free at the start and at the goal."""
        return self.grasps_found > 0 and self.start_checked and self.goal_checked


def summarize(result: PlanResult) -> PlanSummary:
    """The PlanSummary of a plan (its grasps are best first)."""
    g = result.grasps
    if not len(g):
        return PlanSummary(0, 0.0, 0.0, 0.0, result.start_checked, result.goal_checked)
    return PlanSummary(len(g), float(g.scores[0]), float(g.start_score[0]), float(g.goal_score[0]), result.start_checked,
                       result.goal_checked)


def best_gripper(summaries: list[PlanSummary]) -> int:
    """Index of the best gripper's summary (see the module docstring), or -1 when no plan found a grasp."""
    candidates = [i for i, s in enumerate(summaries) if s.grasps_found > 0]
    if not candidates:
        return -1
    return max(candidates, key=lambda i: (summaries[i].feasible, summaries[i].best_score, summaries[i].grasps_found, -i))
