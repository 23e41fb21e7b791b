"""The label shake test (gacgn.data.physics) on a small box: labels across its faces hold, a hand placed inside the
object is blocked, the summary counts per object, category and quality bin; the outcomes become hold probabilities
and the failed pairs are dropped."""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from gacgn.data.labels import GraspLabels, LabelConfig, generate_labels
from gacgn.data.objects import ObjectModel, ObjectSpec
from gacgn.data.physics import (
    QUALITY_BINS,
    LabelPhysics,
    PhysicsConfig,
    ShakeTest,
    check_labels,
    hold_probability,
    summarise,
    with_physics,
)


def box_model() -> ObjectModel:
    mesh = trimesh.creation.box(extents=(0.05, 0.04, 0.08))
    spec = ObjectSpec("test_box", "box", "proc", {}, 0.15, "test")
    return ObjectModel(spec, (mesh,), mesh)


def test_face_grasps_of_a_box_hold_and_a_hand_inside_it_is_blocked(tmp_path):
    model = box_model()
    labels = generate_labels(model.mesh, LabelConfig(num_pairs=300), seed=0)
    result = check_labels(model, labels, tmp_path, PhysicsConfig(samples=12), seed=0)
    executed = ~result.blocked
    assert executed.sum() >= 6 and result.hold_share() >= 0.7
    bench = ShakeTest(model, PhysicsConfig(), tmp_path)
    try:
        inside = np.eye(4)  # the palm at the box's centre
        assert bench.execute(inside, 0.06) == (True, False)
    finally:
        bench.close()
    summary = summarise({"test_box": result}, {"test_box": "box"})
    assert summary["objects"]["test_box"]["executed"] == int(executed.sum())
    assert summary["categories"]["box"]["held"] == int(result.held[executed].sum())
    assert len(summary["quality_bins"]) == len(QUALITY_BINS) - 1
    assert sum(b["executed"] for b in summary["quality_bins"]) == int(executed.sum())


def test_without_friction_nothing_holds(tmp_path):
    """With no friction the closing fingers squeeze the box out: nothing holds."""
    model = box_model()
    labels = generate_labels(model.mesh, LabelConfig(num_pairs=300), seed=0)
    slippery = dataclasses.replace(PhysicsConfig(samples=6), object_friction=0.0)
    result = check_labels(model, labels, tmp_path, slippery, seed=0)
    assert (~result.blocked).any() and not result.held.any()


def test_sampled_labels_are_executable_by_the_test_hand(tmp_path):
    """Every executed sample's approach bin has a finger depth the test hand reaches in full (a deeper one would put
    its palm into the object and count as blocked without telling anything about the label)."""
    mesh = trimesh.creation.box(extents=(0.03, 0.05, 0.16))  # a tall box: its long-side grasps are deeper than 8 cm
    model = ObjectModel(ObjectSpec("tall_box", "box", "proc", {}, 0.2, "test"), (mesh,), mesh)
    labels = generate_labels(model.mesh, LabelConfig(num_pairs=300), seed=1)
    config = PhysicsConfig(samples=10)
    result = check_labels(model, labels, tmp_path, config, seed=0)
    depths = labels.directed()[3][result.label_index, result.approach_bin]
    assert len(result.label_index) == 10 and (depths <= config.finger_depth).all()


def labels_of(quality: list[float]) -> GraspLabels:
    P = len(quality)
    p1 = np.zeros((P, 3), np.float32)
    p2 = np.tile(np.float32([0.03, 0.0, 0.0]), (P, 1))
    return GraspLabels(p1, p2, np.full((P, 12), 0.01, np.float32), np.asarray(quality, np.float32))


def test_hold_probability_of_executed_and_unexecuted_pairs():
    """Executed pairs get their outcome (held in either direction counts as held), the rest the object's share in
    their quality bin pulled towards the object's share, and that towards the prior; blocked samples count for
    nothing."""
    labels = labels_of([0.1, 0.1, 0.1, 0.1, 0.9, 0.9, 0.9, 0.5])
    P = len(labels)
    # directed rows: pair 0 held, pair 1 failed, pair 2 failed forwards and held backwards (row P + 2), pair 4 held,
    # pair 5 blocked (not executed); pairs 3, 6 and 7 not sampled
    index = np.array([0, 1, 2, P + 2, 4, 5])
    held = np.array([True, False, False, True, True, False])
    blocked = np.array([False, False, False, False, False, True])
    quality = labels.directed_quality()[index]
    result = LabelPhysics(index, np.zeros(6, np.int64), np.full(6, 0.03), quality, blocked, held)
    config = PhysicsConfig(prior_hold=0.5, smoothing=2.0)
    prob = hold_probability(labels, result, config)
    share = (3 + 2 * 0.5) / (5 + 2)  # 3 of 5 executed held
    low_bin = (2 + 2 * share) / (4 + 2)  # quality 0.0-0.2: rows 0, 1, 2, P + 2 executed, 2 held
    high_bin = (1 + 2 * share) / (1 + 2)  # quality 0.8-1.0: row 4 executed and held, the blocked row 5 left out
    mid_bin = share  # quality 0.4-0.6: nothing executed
    np.testing.assert_allclose(prob, [1.0, 0.0, 1.0, low_bin, 1.0, high_bin, high_bin, mid_bin], rtol=1e-6)
    kept = with_physics(labels, result, config)
    assert len(kept) == P - 1  # pair 1 dropped
    np.testing.assert_allclose(kept.physics, np.delete(prob, 1), rtol=1e-6)
    np.testing.assert_allclose(kept.quality, np.delete(labels.quality, 1))
    np.testing.assert_allclose(kept.directed_quality(), np.concatenate([kept.physics, kept.physics]))


def test_labels_with_physics_round_trip(tmp_path):
    labels = labels_of([0.2, 0.7])
    checked = GraspLabels(labels.p1, labels.p2, labels.depths, labels.quality, np.float32([0.25, 1.0]))
    checked.save(tmp_path / "a.npz")
    loaded = GraspLabels.load(tmp_path / "a.npz")
    np.testing.assert_allclose(loaded.physics, [0.25, 1.0])
    np.testing.assert_allclose(loaded.score(), [0.25, 1.0])
    labels.save(tmp_path / "b.npz")
    unchecked = GraspLabels.load(tmp_path / "b.npz")
    assert unchecked.physics is None
    np.testing.assert_allclose(unchecked.score(), unchecked.quality)
