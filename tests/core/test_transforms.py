import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gacgn.core.errors import InvalidInput
from gacgn.core.transforms import (
    check_rigid,
    check_rigid_batch,
    frames_from_axes,
    invert,
    orthonormal_basis,
    transform_points,
)


def random_pose(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


def test_invert_round_trip(rng):
    T = random_pose(rng)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(invert(T), transform_points(T, p)), p, atol=1e-12)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda T: T.__setitem__((3, 0), 0.5), "bottom row"),
        (lambda T: T.__setitem__((slice(0, 3), 0), T[:3, 0] * 2.0), "orthonormal"),
        (lambda T: T.__setitem__((slice(0, 3), 2), -T[:3, 2]), "determinant"),
    ],
)
def test_check_rigid_rejects(rng, mutate, message):
    T = random_pose(rng)
    mutate(T)
    with pytest.raises(InvalidInput, match=message) as e:
        check_rigid(T, "target_transform")
    assert e.value.field == "target_transform" and e.value.reason == "NOT_RIGID"


def test_check_rigid_batch_names_index(rng):
    T = np.stack([random_pose(rng) for _ in range(3)])
    T[2, 3, 3] = 2.0
    with pytest.raises(InvalidInput) as e:
        check_rigid_batch(T, "poses")
    assert e.value.field == "poses[2]"


def test_frames_are_right_handed(rng):
    v = rng.normal(size=(10, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    u, w = orthonormal_basis(v)
    T = frames_from_axes(np.zeros((10, 3)), u, v)
    check_rigid_batch(T, "frames")
    np.testing.assert_allclose(T[:, :3, 1], np.cross(v, u), atol=1e-12)
