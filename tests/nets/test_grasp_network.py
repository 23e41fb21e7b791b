"""The GACGN grasp network (gacgn.nets.grasp_network): shapes, width bins, surface pooling, subsets, gathered MLPs."""

import numpy as np
import pytest
import torch

from gacgn.nets.grasp_network import (
    GACGN,
    NetworkConfig,
    collate_groupings,
    group_cloud,
    width_fraction,
    width_quantile,
    width_targets,
    widths_for_range,
)
from gacgn.nets.pointnet2 import SharedMLP, gather
from tests.training.conftest import SMALL


def test_network_output_shapes_and_ranges():
    net = GACGN(SMALL).eval()
    xyz = np.random.default_rng(0).uniform(-0.2, 0.2, (4000, 3)).astype(np.float32) + np.float32([0, 0, 0.8])
    grouping = collate_groupings([group_cloud(xyz, SMALL)])
    with torch.no_grad():
        out = net(torch.from_numpy(xyz)[None], grouping)
    assert out["contacts"].shape == (1, 512, 3) and out["approach_logit"].shape == (1, 512, SMALL.num_approach_bins)
    np.testing.assert_allclose(out["baseline"].norm(dim=2).numpy(), 1.0, atol=1e-5)
    assert (out["width"] >= 0).all() and (out["width"] <= SMALL.max_width).all()
    assert out["width_logit"].shape == (1, 512, len(SMALL.width_edges) - 1)


def test_width_bins_targets_quantiles_and_fractions():
    edges = SMALL.width_edges
    centres = 0.5 * (np.asarray(edges[1:]) + np.asarray(edges[:-1]))
    widths = torch.tensor([0.012, 0.05, 0.0555, 0.16])
    target = width_targets(widths, edges)
    torch.testing.assert_close(target.sum(dim=1), torch.ones(4, dtype=target.dtype))
    np.testing.assert_allclose(target.numpy() @ centres, widths.numpy(), atol=1e-6)  # expectation = the width
    assert ((target > 0).sum(dim=1) <= 2).all()
    # Half the mass in 3-4 cm, half in 13-15 cm: the median sits between, the Panda's range keeps the narrow half.
    prob = np.zeros((2, len(edges) - 1))
    prob[0, 3] = prob[0, 12] = 0.5
    prob[1, 12] = 1.0
    np.testing.assert_allclose(width_quantile(prob, edges, 0.5), [0.04, 0.14])
    np.testing.assert_allclose(width_fraction(prob, edges, 0.0, 0.075), [0.5, 0.0])
    np.testing.assert_allclose(width_fraction(prob, edges, 0.035, 0.14), [0.5, 0.5])  # half of each bin
    within = width_quantile(prob, edges, 0.5, 0.0, 0.075)
    assert within[0] == pytest.approx(0.035) and np.isnan(within[1])
    # A regressed width fits where it lies in the range.
    w, fit = widths_for_range(np.array([0.05, 0.09]), None, (), 0.0, 0.075)
    np.testing.assert_allclose(w, [0.05, 0.09])
    np.testing.assert_allclose(fit, [1.0, 0.0])


def test_networks_without_width_bins_regress_one_width():
    old = NetworkConfig.from_dict({k: v for k, v in SMALL.as_dict().items() if k != "width_edges"})
    assert old.width_edges == ()
    net = GACGN(old).eval()
    xyz = np.random.default_rng(0).uniform(-0.2, 0.2, (4000, 3)).astype(np.float32) + np.float32([0, 0, 0.8])
    with torch.no_grad():
        out = net(torch.from_numpy(xyz)[None], collate_groupings([group_cloud(xyz, old)]))
    assert "width_logit" not in out and out["width"].shape == (1, 512)


def test_surface_pooling_sees_the_points_along_the_axis_and_old_configs_load():
    net = GACGN(SMALL).eval()
    assert SMALL.surface_radius > 0 and net.surface is not None
    # A flat patch along x: a grasp axis along +x from its edge finds points; one along +z (off the patch) does not.
    x, y = np.meshgrid(np.linspace(0, 0.1, 51), np.linspace(-0.01, 0.01, 11))
    xyz = torch.from_numpy(np.c_[x.ravel(), y.ravel(), np.full(x.size, 0.8)].astype(np.float32))[None]
    contacts = torch.tensor([[[0.0, 0.0, 0.8], [0.0, 0.0, 0.8]]])
    axis = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    _, missing = net.surface_index(xyz, contacts, axis)
    positions = np.asarray(SMALL.cylinder_positions)
    along_x = ~missing[0, 0].reshape(len(positions), -1).numpy().all(axis=1)
    assert along_x[positions <= 0.1].all() and not along_x[positions > 0.1 + SMALL.surface_radius].any()
    assert missing[0, 1].reshape(len(positions), -1)[positions > SMALL.surface_radius].all()
    assert net.surface_features(xyz, contacts, axis).shape == (1, 2, SMALL.surface_channels)
    old = {k: v for k, v in SMALL.as_dict().items() if k != "surface_radius"}
    assert NetworkConfig.from_dict(old).surface_radius == 0.0 and GACGN(NetworkConfig.from_dict(old)).surface is None


def test_grasp_heads_on_a_subset_match_the_full_forward():
    """The backend runs stage two for the target's contacts only: same numbers as for all contacts."""
    net = GACGN(SMALL).eval()
    xyz = np.random.default_rng(1).uniform(-0.2, 0.2, (4000, 3)).astype(np.float32) + np.float32([0, 0, 0.8])
    grouping = collate_groupings([group_cloud(xyz, SMALL)])
    x = torch.from_numpy(xyz)[None]
    with torch.no_grad():
        full = net(x, grouping)
        contacts, feat = net.encode(x, grouping)
        select = torch.tensor([[3, 17, 200, 511]])
        sub = net.grasp_heads(x, contacts, feat, full["baseline"][:, select[0]], select)
    for key in ("width", "width_logit", "approach_logit", "depth"):
        torch.testing.assert_close(sub[key], full[key][:, select[0]], atol=1e-5, rtol=1e-5)


def test_gathered_mlp_matches_the_mlp_of_the_gathered_features():
    """SharedMLP.forward_gathered (first layer's feature part before the gather) gives the MLP of the
    concatenation, in training (BatchNorm statistics of the same rows, same gradients) and in fused eval mode."""
    torch.manual_seed(0)
    mlp = SharedMLP([3 + 8, 16, 4])
    geometry = torch.randn(2, 5, 6, 3)
    features = torch.randn(2, 7, 8, requires_grad=True)
    index = torch.randint(0, 7, (2, 5, 6))
    concat = torch.cat([geometry, gather(features, index)], dim=3)
    for mode in ("train", "eval", "fused"):
        mlp.train(mode == "train")
        if mode == "fused":
            mlp.fuse_batchnorm()
        expected, got = mlp(concat), mlp.forward_gathered(geometry, features, index)
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
        if mode == "train":
            g_expected = torch.autograd.grad(expected.square().sum(), features)[0]
            g_got = torch.autograd.grad(got.square().sum(), features)[0]
            torch.testing.assert_close(g_got, g_expected, atol=1e-5, rtol=1e-5)
