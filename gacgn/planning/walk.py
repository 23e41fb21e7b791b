"""Which ranked grasp candidates the collision walk checks next, and which it keeps: the rank-order resolution.

The walk (gacgn.planning.planner.select_free) keeps, in rank order, each candidate that is free (reachable and
collision-free: a check, gacgn.planning.planner.first_free_insertion) and not a duplicate of one kept before it (TCPs
closer than nms_distance, approaches within nms_angle), until `room` are kept. Checking every candidate one by one
gives that answer at the most calls; checking large batches gives it at the most checks, most of them wasted on free
grasps that come too late (past `room`) or next to a free one ranked just before them (its duplicates). Free grasps
are the dearest checks: the occupancy decoder reads every query point of a free pose, while most collisions are
found among its first fingertip points (gacgn.planning.occupancy.tip_first).

`scan` decides what the checks so far allow and picks the next wave of candidates to check: it walks the ranking
from the first undecided candidate, keeps a checked free candidate once nothing undecided before it can change its
fate (no undecided candidate before it is its neighbour, and even if every undecided one before it were kept there
would still be room), drops those after `room` is filled, those next to a kept one and those checked not free, and
makes a candidate wait while an undecided neighbour ranked before it is unresolved (when that one is kept, the
waiting one is its duplicate and needs no check). It stops picking once the picked and the checked free undecided candidates are
expected to fill the room `margin` times over, each pick counting `p_free` (the share of checks found free so far)
and a waiting one nothing, so that a wave is sized to what is still missing. The answer is the one-by-one walk's whatever the waves; only the rejection counts
differ (a candidate never checked counts as a duplicate or as truncated).

Why written here: this is greedy non-maximum suppression in which only a costly, lazily evaluated test lets a
candidate suppress; the libraries' NMS (torchvision, OpenCV) suppress by score alone over boxes, and answer all at
once. Compiled by numba: a wave's scan visits up to a few thousand candidates, each against the undecided ones
before it, which in Python would cost more than the checks it saves.
"""

from __future__ import annotations

import numpy as np

from gacgn.core.jit import compiled

UNDECIDED, KEPT, DUPLICATE, NOT_FREE, TRUNCATED = 0, 1, 2, 3, 4
"""Candidate states of the walk (scan's `state` array)."""


@compiled
def _near(t: np.ndarray, a: np.ndarray, i: int, j: int, distance: float, cos_angle: float) -> bool:
    dx, dy, dz = t[i, 0] - t[j, 0], t[i, 1] - t[j, 1], t[i, 2] - t[j, 2]
    if np.sqrt(dx * dx + dy * dy + dz * dz) >= distance:
        return False
    return a[i, 0] * a[j, 0] + a[i, 1] * a[j, 1] + a[i, 2] * a[j, 2] > cos_angle


@compiled
def _scan(t, a, state, checked, free, kept, n_kept, first, room, distance, cos_angle, p_free, budget, min_check, max_check,
          wait, wait_on_picks, to_check):  # pragma: no cover - compiled; the Python entry point is scan
    K = len(state)
    undecided = np.empty(K, dtype=np.int64)  # every undecided candidate met so far, rank order
    blockers = np.empty(K, dtype=np.int64)  # those of them likely kept: checked free, or picked (with wait_on_picks)
    n_und = n_blk = n_check = 0
    expected = 0.0
    new_first = K
    for i in range(first, K):
        if state[i] != UNDECIDED:
            continue
        if checked[i] and not free[i]:  # first: its check counts it (start_collision, ...)
            state[i] = NOT_FREE
            continue
        if n_kept >= room:
            state[i] = TRUNCATED
            continue
        duplicate = False
        for k in range(n_kept):
            if _near(t, a, i, kept[k], distance, cos_angle):
                duplicate = True
                break
        if duplicate:
            state[i] = DUPLICATE
            continue
        if checked[i]:  # free: kept once no undecided candidate before it can make it a duplicate or take its room
            settled = n_kept + n_und < room
            for u in range(n_und):
                if not settled:
                    break
                settled = not _near(t, a, i, undecided[u], distance, cos_angle)
            if settled:
                state[i] = KEPT
                kept[n_kept] = i
                n_kept += 1
                expected += 1.0
                continue
            expected += 1.0
            blockers[n_blk] = i
            n_blk += 1
        else:
            waits = False
            for u in range(n_blk if wait else 0):
                if _near(t, a, i, blockers[u], distance, cos_angle):
                    waits = True
                    break
            if not waits:
                if n_check >= max_check or (expected >= budget and n_check >= min_check):
                    if new_first == K:
                        new_first = i
                    break
                to_check[i] = True
                n_check += 1
                expected += p_free
                if wait_on_picks:
                    blockers[n_blk] = i
                    n_blk += 1
        if new_first == K:
            new_first = i
        undecided[n_und] = i
        n_und += 1
    if n_check < min_check:  # fill a short wave with waiting candidates: checks answer the same whenever they run
        for u in range(n_und):
            i = undecided[u]
            if n_check >= min_check:
                break
            if not checked[i] and not to_check[i]:
                to_check[i] = True
                n_check += 1
    return n_kept, new_first, n_check


def scan(t: np.ndarray, a: np.ndarray, state: np.ndarray, checked: np.ndarray, free: np.ndarray, kept: np.ndarray, n_kept: int,
         first: int, room: int, distance: float, angle: float, p_free: float, margin: float, min_check: int,
         max_check: int, wait_share: float = 0.25, wait: bool = True) -> tuple[int, int, np.ndarray]:
    """One step of the walk over K ranked candidates: TCP positions t (K, 3) m and approaches a (K, 3) unit, world
    frame; state (K,) int8 (UNDECIDED ...), checked and free (K,) bool the checks so far; kept (room,) int64 the
    indices kept so far (its first n_kept entries, rank order); first the first undecided index. state and kept are
    updated in place.

    Picks up to max_check undecided unchecked candidates to check next (at least min_check while any is left), in rank
    order, until the room still missing times `margin` is expected to be filled, each pick counting p_free. A
    candidate waits (is not picked) while a checked free neighbour before it is undecided, and, where p_free is at
    least wait_share, while a neighbour before it is picked in this wave; where fewer are free, a picked neighbour is
    likely to collide and waiting would mostly cost another wave. wait False: no candidate waits (with a margin of
    inf, each wave is then the next max_check undecided candidates, as batches).

    Returns (n_kept, first, to_check): the new count of kept candidates, the first index still undecided (K when none
    is), and to_check (K,) bool. No pick with n_kept < room and first < K cannot happen: the first undecided
    candidate is always kept, dropped or picked."""
    to_check = np.zeros(len(state), dtype=bool)
    budget = np.inf if np.isinf(margin) else margin * (room - n_kept)  # inf: batches, whatever is missing
    n_kept, first, _ = _scan(np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(a, dtype=np.float64), state, checked,
                             free, kept, n_kept, first, room, float(distance), float(np.cos(angle)), float(p_free), float(budget),
                             int(min_check), int(max_check), bool(wait), p_free >= wait_share, to_check)
    return n_kept, first, to_check
