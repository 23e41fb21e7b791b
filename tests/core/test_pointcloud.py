"""Point-cloud helpers (gacgn.core.pointcloud): the depth buffer's free space."""

import numpy as np

from gacgn.core.pointcloud import DepthBuffer, viewing_frame
from gacgn.data import synthetic


def test_depth_buffer_frees_only_what_the_camera_saw_through():
    sc = synthetic.table_scene(seed=0, resolution=(120, 90))
    pts, cam = sc.points_world, sc.T_world_camera[:3, 3]
    buf = DepthBuffer(pts, cam, viewing_frame(pts, cam))
    rng = np.random.default_rng(0)
    surface = pts[rng.choice(len(pts), 2000)]
    ray = (surface - cam) / np.linalg.norm(surface - cam, axis=1, keepdims=True)
    assert buf.is_free(surface - 0.1 * ray).mean() > 0.8  # in front of what it saw
    assert not buf.is_free(surface + 0.05 * ray).any()  # behind a surface: occluded
    assert not buf.is_free(surface).any()  # on it
    assert not buf.is_free(cam - 5.0 * ray[:10]).any()  # behind the camera
    assert not buf.is_free(pts.mean(axis=0) + np.array([[5.0, 0.0, 0.0]])).any()  # outside the view
    cropped = DepthBuffer(pts[pts[:, 0] < 0.0], cam, viewing_frame(pts, cam))
    assert not cropped.is_free((surface - 0.1 * ray)[surface[:, 0] > 0.05]).any()  # rays that returned nothing are unknown
