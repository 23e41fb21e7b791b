"""The bundled models (gacgn.nets.weights): file limits, model cards, checksums, loading."""

import re

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from gacgn.nets.weights import WEIGHTS_DIR, sha256_of
from gacgn.planning.backends import default_registry
from gacgn.planning.planner import Scene

WEIGHTS = WEIGHTS_DIR / "gacgn_grasp.pt"


def test_bundled_weights_are_small_and_carded():
    assert WEIGHTS.exists(), "gacgn/weights/gacgn_grasp.pt is bundled"
    assert WEIGHTS.stat().st_size < 20 * 2**20
    card = WEIGHTS.with_suffix(".md").read_text()
    assert sha256_of(WEIGHTS) in card
    assert re.search(r"command: `gacgn-train grasp ", card)


PANDA_WEIGHTS = WEIGHTS_DIR / "gacgn_grasp_panda.pt"


def test_panda_only_model_is_bundled_carded_and_shares_the_main_architecture():
    """The paper's CGN stand-in: gacgn_grasp's architecture, trained on Panda-feasible labels only, in two runs as the
    main model's first two (the main model's fine-tune on the physics-checked labels is not repeated for it yet: both
    cards say how each was trained)."""
    import torch

    assert PANDA_WEIGHTS.exists() and PANDA_WEIGHTS.stat().st_size < 20 * 2**20
    card = PANDA_WEIGHTS.with_suffix(".md").read_text()
    assert sha256_of(PANDA_WEIGHTS) in card and "--label-filter panda" in card
    from gacgn.nets.grasp_network import NetworkConfig

    main, panda = (NetworkConfig.from_dict(torch.load(w, weights_only=True)["config"]) for w in (WEIGHTS, PANDA_WEIGHTS))
    assert main == panda, "the same architecture"
    for w in (WEIGHTS, PANDA_WEIGHTS):
        text = w.with_suffix(".md").read_text()
        assert re.search(r"^- training: \d+ steps", text, re.M) and "- started from: " in text, w.name


def test_fused_batchnorm_gives_the_trained_networks_outputs():
    """The backend serves the network with its BatchNorms folded into the Linears: the same outputs."""
    import torch

    from gacgn.nets.weights import load_network

    plain = load_network(WEIGHTS_DIR / "gacgn_grasp.pt")
    fused = load_network(WEIGHTS_DIR / "gacgn_grasp.pt", fuse=True)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in fused.modules())
    for a, b in ((plain.stage_one[0], fused.stage_one[0]), (plain.stage_two[0], fused.stage_two[0])):
        inp = torch.randn(3, 7, a.layers[0].in_features)
        with torch.no_grad():
            torch.testing.assert_close(a(inp), b(inp), rtol=1e-4, atol=1e-5)
    sc = synthetic.table_scene(seed=0, resolution=(120, 90))
    from gacgn.nets.grasp_network import collate_groupings, group_cloud

    n = plain.config.num_points
    xyz = np.resize(sc.points_world - sc.T_world_camera[:3, 3], (n, 3)).astype(np.float32)
    grouping = collate_groupings([group_cloud(xyz, plain.config)])
    x = torch.from_numpy(xyz)[None]
    with torch.no_grad():
        a = plain(x, grouping)
        # Stage two's cylinders follow the baseline: pool both around the same axes (a rounding
        # difference in a baseline can move a point across a cylinder's edge).
        teacher = (a["baseline"], torch.ones(a["baseline"].shape[:2], dtype=torch.bool))
        a = plain(x, grouping, teacher=teacher)
        b = fused(x, grouping, teacher=teacher)
    for key in ("confidence_logit", "baseline", "approach_logit", "depth"):
        torch.testing.assert_close(a[key], b[key], atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(torch.softmax(a["width_logit"], -1), torch.softmax(b["width_logit"], -1), atol=1e-4, rtol=1e-3)
    # Served end to end: the same contacts (widths are medians and approaches the best bins, which a
    # rounding difference may flip where two modes or bins tie, so those are compared above).
    scene = Scene.create(sc.points_world, sc.mask(0), sc.T_world_camera[:3, 3])
    generator = default_registry().backend("gacgn")
    served = generator.generate(scene, PRESETS["panda"], np.random.default_rng(0))
    generator._model = plain
    reference = generator.generate(scene, PRESETS["panda"], np.random.default_rng(0))
    np.testing.assert_array_equal(np.unique(served.contact_indices), np.unique(reference.contact_indices))


OCCUPANCY = WEIGHTS_DIR / "gacgn_occupancy.pt"


def test_bundled_occupancy_model_is_small_carded_and_calibrated():
    import torch

    assert OCCUPANCY.exists() and OCCUPANCY.stat().st_size < 20 * 2**20
    card = OCCUPANCY.with_suffix(".md").read_text()
    assert sha256_of(OCCUPANCY) in card and "command: `gacgn-train occupancy " in card
    blob = torch.load(OCCUPANCY, weights_only=True)
    assert 0.0 < blob["threshold"] < 1.0 and 0.0 < blob["collision_threshold"] < 1.0
    assert default_registry().checkers["occupancy"].threshold == blob["collision_threshold"]
