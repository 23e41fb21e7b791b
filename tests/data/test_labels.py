"""Antipodal labels on analytic shapes: a box's widths and finger depths, a sphere's pairs through its centre."""

import numpy as np
import pytest
import trimesh

from gacgn.core.transforms import approach_directions
from gacgn.data.labels import LabelConfig, finger_depths, generate_labels

EXTENTS = np.array([0.06, 0.04, 0.1])


@pytest.fixture(scope="module")
def box_labels():
    mesh = trimesh.creation.box(extents=EXTENTS)
    config = LabelConfig(num_pairs=600, friction_coefficient=0.005)
    return config, generate_labels(mesh, config, seed=1)


def farthest_box_hit(points: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Farthest distance t > 0 along `direction` from `points` at which the line still meets the
    centred box (slab method), 0 where it does not: what a ray cast back from far away first hits."""
    half = EXTENTS / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - points) / direction
        t2 = (half - points) / direction
    lo = np.where(direction == 0, np.where(np.abs(points) <= half, -np.inf, np.inf), np.minimum(t1, t2)).max(axis=-1)
    hi = np.where(direction == 0, np.where(np.abs(points) <= half, np.inf, -np.inf), np.maximum(t1, t2)).min(axis=-1)
    return np.where((hi >= lo) & (hi > 0), hi, 0.0)


def test_box_widths_are_face_distances(box_labels):
    _, labels = box_labels
    assert len(labels) == 600
    b = labels.p2 - labels.p1
    w = np.linalg.norm(b, axis=1)
    axis = np.abs(b).argmax(axis=1)
    np.testing.assert_allclose(w, EXTENTS[axis], rtol=1e-3)
    # Both contacts lie on the two opposite faces of that axis.
    rows = np.arange(len(w))
    np.testing.assert_allclose(np.abs(labels.p1[rows, axis]), EXTENTS[axis] / 2, atol=1e-6)
    assert set(axis) == {0, 1, 2}, "pairs across every face pair"


def test_box_finger_depths_match_the_analytic_box(box_labels):
    config, labels = box_labels
    d = labels.depths
    assert np.isfinite(d).all(), "a box's contacts are reachable from every approach around the baseline"
    diff = (labels.p2 - labels.p1).astype(np.float64)
    w = np.linalg.norm(diff, axis=1)
    b = diff / w[:, None]
    a = approach_directions(b, config.num_approach_bins)
    y = np.cross(a, b[:, None, :])
    hw = config.finger_width / 2
    expected = np.zeros_like(d)
    for fx in (0.1, 0.5, 0.9):
        for fy in (-hw, 0.0, hw):
            s = labels.p1[:, None, :] + fx * w[:, None, None] * b[:, None, :] + fy * y
            expected = np.maximum(expected, farthest_box_hit(s, -a))
    np.testing.assert_allclose(d, expected, atol=5e-4)
    # E.g. closing along x and approaching straight down (a = -z): d is the height above the contact.
    down = np.einsum("pkj,j->pk", a, [0.0, 0.0, -1.0]) > 0.999
    rows, bins = np.nonzero(down)
    np.testing.assert_allclose(d[rows, bins], EXTENTS[2] / 2 - labels.p1[rows, 2], atol=5e-4)


def test_sphere_pairs_pass_through_the_centre():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.04)
    labels = generate_labels(mesh, LabelConfig(num_pairs=500, friction_coefficient=0.01), seed=2)
    p1, p2 = labels.p1.astype(np.float64), labels.p2.astype(np.float64)
    b = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    distance_to_centre = np.linalg.norm(np.cross(-p1, b), axis=1)
    assert distance_to_centre.max() < 0.001
    np.testing.assert_allclose(np.linalg.norm(p2 - p1, axis=1), 0.08, atol=0.001)


def test_friction_cone_is_respected():
    mesh = trimesh.creation.box(extents=EXTENTS)
    labels = generate_labels(mesh, LabelConfig(num_pairs=400, friction_coefficient=0.3), seed=3)
    b = (labels.p2 - labels.p1) / np.linalg.norm(labels.p2 - labels.p1, axis=1, keepdims=True)
    axis = np.abs(b).argmax(axis=1)
    cos = np.abs(b[np.arange(len(b)), axis])
    assert cos.min() >= 1 / np.sqrt(1 + 0.3**2) - 1e-6


def test_reversed_pairs_reuse_the_same_approach_vectors(box_labels):
    config, labels = box_labels
    contacts, baselines, widths, depths = labels.directed()
    P, K = len(labels), config.num_approach_bins
    a_fwd = approach_directions(baselines[:P], K)
    a_rev = approach_directions(baselines[P:], K)
    reverse = (K // 2 - np.arange(K)) % K
    np.testing.assert_allclose(a_rev, a_fwd[:, reverse], atol=1e-9)
    np.testing.assert_array_equal(depths[P:], depths[:P, reverse])
    np.testing.assert_allclose(contacts[P:], labels.p2)


def test_finger_blocked_inside_a_u_shape():
    """Pinching the inner wall of a U from below: the inner finger would have to pass through the base."""
    base = trimesh.creation.box(extents=(0.1, 0.04, 0.01))
    base.apply_translation((0, 0, 0.005))
    left = trimesh.creation.box(extents=(0.01, 0.04, 0.06))
    left.apply_translation((-0.045, 0, 0.03))
    right = left.copy()
    right.apply_translation((0.09, 0, 0))
    mesh = trimesh.boolean.union([base, left, right], engine="manifold")
    # p1 on the inner face of the left wall, p2 on its outer face: b points -x, the gap is at +x.
    p1 = np.array([[-0.04, 0.0, 0.04]])
    p2 = np.array([[-0.05, 0.0, 0.04]])
    config = LabelConfig()
    d = finger_depths(mesh, p1, p2, config)[0]
    a = approach_directions(np.array([[-1.0, 0.0, 0.0]]), config.num_approach_bins)[0]
    from_above = a @ [0, 0, -1] > 0.99
    from_below = a @ [0, 0, 1] > 0.99
    assert np.isfinite(d[from_above]).all()
    np.testing.assert_allclose(d[from_above], 0.02, atol=1e-3)  # the wall rises 2 cm above the contact
    assert np.isnan(d[from_below]).all()
