"""The oracle's labels (gacgn_sim_eval.methods): pad-checked, and shake-tested as the training data's are."""

import numpy as np
import trimesh

from gacgn.core.grippers import PRESETS
from gacgn.data import objects
from gacgn.data.physics import PhysicsConfig
from gacgn.planning.planner import Scene


def _box():
    specs = {s.object_id: s for s in objects.library()}
    return objects.build_with_mass(specs["proc_box_035"])


def test_shake_tested_labels_drop_failures_carry_hold_probability_and_are_cached(tmp_path):
    """object_labels with `physics`: the pad labels it starts from are the cached pad-only ones, the pairs that fell
    in the shake test are gone, every other pair has a hold probability in [0, 1] with the executed holds at 1, and
    a second call reads the same file (labels of other physics settings get their own)."""
    from gacgn_sim_eval import methods

    model = _box()
    physics = PhysicsConfig(samples=12)
    pads = methods.object_labels(model, tmp_path, num_pairs=400)
    tested = methods.object_labels(model, tmp_path, num_pairs=400, physics=physics)
    assert pads.physics is None and tested.physics is not None
    assert 0 < len(tested) <= len(pads)
    assert ((tested.physics > 0) & (tested.physics <= 1)).all()
    assert (tested.physics == 1.0).any(), "some executed label of a box should hold"
    # The kept pairs are pad pairs, unchanged.
    pad_rows = {tuple(np.round(np.r_[a, b], 6)) for a, b in zip(pads.p1, pads.p2, strict=True)}
    assert all(tuple(np.round(np.r_[a, b], 6)) in pad_rows for a, b in zip(tested.p1, tested.p2, strict=True))
    files = sorted(tmp_path.glob(f"{model.spec.object_id}_*.npz"))
    assert len(files) == 2
    again = methods.object_labels(model, tmp_path, num_pairs=400, physics=physics)
    np.testing.assert_array_equal(again.physics, tested.physics.astype(np.float16).astype(np.float32))
    methods.object_labels(model, tmp_path, num_pairs=400, physics=PhysicsConfig(samples=6))
    assert len(sorted(tmp_path.glob(f"{model.spec.object_id}_*.npz"))) == 3


def test_scored_label_generator_walks_hold_probability_first(tmp_path):
    """LabelGenerator(scored=True) gives each candidate its pair's hold probability, so the planner's rank puts the
    executed holds first; unscored candidates all score 1 (the pad-only oracle's random walk)."""
    from gacgn.planning.planner import rank
    from gacgn_sim_eval import methods

    model = _box()
    tested = methods.object_labels(model, tmp_path, num_pairs=400, physics=PhysicsConfig(samples=12))
    T_obj = np.eye(4)
    T_obj[2, 3] = 0.2
    points = trimesh.sample.sample_surface(model.mesh, 2000, seed=0)[0] + T_obj[:3, 3]
    scene = Scene.create(points, np.ones(len(points), bool), np.array([0.0, 0.0, 1.0]))
    rng = np.random.default_rng(0)
    scored = methods.LabelGenerator(tested, T_obj, scored=True).generate(scene, PRESETS["panda_large"], rng)
    plain = methods.LabelGenerator(tested, T_obj).generate(scene, PRESETS["panda_large"], np.random.default_rng(0))
    assert len(scored) == len(plain) > 0
    assert (plain.scores == 1).all()
    assert set(np.unique(scored.scores)) <= set(np.unique(tested.physics.astype(np.float64)))
    ranked = rank(scored)
    assert (np.diff(ranked.scores) <= 0).all() and ranked.scores[0] == 1.0
