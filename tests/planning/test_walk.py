"""The collision walk's waves (gacgn.planning.walk, planner.select_free) give the grasps of checking one by one."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gacgn.planning.planner as planner
from gacgn.core.grippers import PRESETS
from gacgn.planning.planner import (
    MAX_WAVE,
    GraspCandidates,
    Insertion,
    PlanOptions,
    PosedGrasps,
    SceneModels,
    select_free,
)
from gacgn.planning.robots import make_robot
from gacgn.planning.walk import DUPLICATE, KEPT, NOT_FREE, TRUNCATED, UNDECIDED, scan


def _one_by_one(tcp: np.ndarray, approaches: np.ndarray, free: np.ndarray, options: PlanOptions) -> list[int]:
    """The reference: each candidate in rank order kept when free and not near a kept one, until max_grasps."""
    kept: list[int] = []
    for i in range(len(tcp)):
        if len(kept) >= options.max_grasps:
            break
        near = [np.linalg.norm(tcp[i] - tcp[k]) < options.nms_distance and approaches[i] @ approaches[k] > np.cos(options.nms_angle)
                for k in kept]
        if free[i] and not any(near):
            kept.append(i)
    return kept


def _walk(tcp: np.ndarray, approaches: np.ndarray, free: np.ndarray, options: PlanOptions, monkeypatch, robot=None) -> tuple:
    """select_free over candidates at TCP positions tcp (K, 3) whose check answers free (K,), with the checks recorded
    (with a robot, the walk's batches: its reach check is part of the faked check)."""
    K = len(tcp)
    T = np.tile(np.eye(4), (K, 1, 1))
    T[:, :3, 3] = tcp
    cands = GraspCandidates(contact_indices=np.arange(K), contacts=tcp, baselines=np.tile([1.0, 0.0, 0.0], (K, 1)),
                            approaches=approaches, widths=np.full(K, 0.03), depths=np.full(K, 0.02),
                            scores=np.linspace(1.0, 0.5, K), width_verified=np.ones(K, bool))
    row = {tuple(t): i for i, t in enumerate(tcp)}
    waves: list[list[int]] = []

    def fake_first_free_insertion(T_world_tcp, T_world_base, T_world_base_goal, depths, openings, *args, **kwargs):
        idx = [row[tuple(t)] for t in T_world_tcp[:, :3, 3]]
        waves.append(idx)
        M = len(idx)
        ok = free[idx]
        J = robot.arm.dof if robot is not None else 0
        return Insertion(ok, T_world_base, T_world_base_goal, np.zeros(M, np.float32), np.zeros(M, np.float32), int((~ok).sum()), 0,
                         np.zeros(M, bool), np.full((M, J), np.nan), np.full((M, J), np.nan))

    monkeypatch.setattr(planner, "first_free_insertion", fake_first_free_insertion)
    posed = PosedGrasps(T, T, T, np.full(K, 0.04))
    sel = select_free(cands, posed, np.eye(4), PRESETS["panda"], SceneModels(None, None), options, robot)
    return sel, waves


@st.composite
def crowded(draw):
    """Candidates crowded in a few clusters (many within nms_distance of each other), a few approach directions, a free
    subset of any density."""
    K = draw(st.integers(1, 400))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.03, 0.03, (draw(st.integers(1, 8)), 3))
    tcp = centres[rng.integers(len(centres), size=K)] + rng.normal(0.0, draw(st.sampled_from([0.002, 0.006, 0.02])), (K, 3))
    dirs = np.array([[0.0, 0.0, -1.0], [0.0, 0.3, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, -0.2]])
    approaches = dirs[rng.integers(draw(st.integers(1, 4)), size=K)]
    approaches /= np.linalg.norm(approaches, axis=1, keepdims=True)
    free = rng.random(K) < draw(st.sampled_from([0.0, 0.02, 0.1, 0.5, 0.9, 1.0]))
    options = PlanOptions(max_grasps=draw(st.integers(1, 30)), collision_batch=draw(st.sampled_from([1, 8, 64])))
    return tcp, approaches, free, options, draw(st.booleans())


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(crowded())
def test_the_waves_keep_the_one_by_one_walks_grasps(monkeypatch, case):
    tcp, approaches, free, options, with_robot = case
    sel, waves = _walk(tcp, approaches, free, options, monkeypatch, make_robot("panda") if with_robot else None)
    assert sel.kept.tolist() == _one_by_one(tcp, approaches, free, options)
    checked = [i for wave in waves for i in wave]
    assert len(checked) == len(set(checked))  # no candidate is checked twice
    assert sum(sel.rejected.values()) + len(sel.kept) == len(tcp)
    assert all(len(w) <= MAX_WAVE for w in waves)


def test_the_waves_skip_the_checks_of_late_and_duplicate_free_grasps(monkeypatch):
    """Every candidate free, in pairs 4 mm apart: a first wave of about 16 checks the first of each pair only (its picks
    are expected free, so their neighbours wait) and the walk stops at max_grasps; batches of 16 doubling would have
    checked 48 candidates for these 10 grasps."""
    K = 200
    tcp = np.zeros((K, 3))
    tcp[:, 0] = np.repeat(np.arange(K // 2) * 0.05, 2)
    tcp[1::2, 1] = 0.004
    approaches = np.tile([0.0, 0.0, -1.0], (K, 1))
    options = PlanOptions(max_grasps=10, collision_batch=16)
    sel, waves = _walk(tcp, approaches, np.ones(K, bool), options, monkeypatch)
    assert sel.kept.tolist() == list(range(0, 20, 2))
    assert sum(len(w) for w in waves) <= 16  # a first wave of at least MIN_WAVE leaders, no duplicate among them


def test_a_walk_over_many_colliding_candidates_takes_few_large_waves(monkeypatch):
    K = 30_000
    rng = np.random.default_rng(0)
    tcp = rng.uniform(-0.02, 0.02, (K, 3))  # crowded: most candidates have near neighbours
    approaches = np.tile([0.0, 0.0, -1.0], (K, 1))
    sel, waves = _walk(tcp, approaches, np.zeros(K, bool), PlanOptions(), monkeypatch)
    assert len(sel.kept) == 0 and sel.rejected["start_collision"] == K
    assert len(waves) <= 16 and max(len(w) for w in waves) <= MAX_WAVE  # doubling from collision_batch up to MAX_WAVE


def test_scan_keeps_a_free_candidate_only_once_nothing_before_it_can_change_that():
    tcp = np.array([[0.0, 0, 0], [0.004, 0, 0], [0.1, 0, 0]])
    a = np.tile([0.0, 0.0, -1.0], (3, 1))
    state = np.zeros(3, np.int8)
    checked = np.array([False, True, True])
    free = np.array([False, True, True])
    kept = np.zeros(3, np.int64)
    n_kept, first, pick = scan(tcp, a, state, checked, free, kept, 0, 0, 2, 0.01, np.deg2rad(30), 0.5, 1.5, 1, 10)
    # 0 unchecked: picked; 1 free but near 0, which may be kept: waits; 2 free and far from both, but with room 2,
    # 0 and 1 undecided before it could take the room
    assert pick.tolist() == [True, False, False] and state.tolist() == [UNDECIDED] * 3 and n_kept == 0 and first == 0
    n_kept, first, pick = scan(tcp, a, state, checked, free, kept, 0, 0, 3, 0.01, np.deg2rad(30), 0.5, 1.5, 1, 10)
    assert pick.tolist() == [True, False, False] and state.tolist() == [UNDECIDED, UNDECIDED, KEPT] and n_kept == 1  # room 3
    checked[0], free[0] = True, True
    n_kept, first, pick = scan(tcp, a, state, checked, free, kept, n_kept, first, 3, 0.01, np.deg2rad(30), 0.5, 1.5, 1, 10)
    assert state.tolist() == [KEPT, DUPLICATE, KEPT] and not pick.any() and first == 3 and sorted(kept[:n_kept]) == [0, 2]
    state[:], checked[:] = UNDECIDED, True
    free[:] = [False, True, True]
    n_kept, first, pick = scan(tcp, a, state, checked, free, np.zeros(1, np.int64), 0, 0, 1, 0.01, np.deg2rad(30), 0.5, 1.5, 1, 10)
    assert state.tolist() == [NOT_FREE, KEPT, TRUNCATED] and n_kept == 1
