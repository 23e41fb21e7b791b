"""The geometric backend (gacgn.planning.geometric): widths of boxes and cylinders."""

import numpy as np

from gacgn.core.grippers import PRESETS
from gacgn.data import synthetic
from tests.planning.helpers import plan


def _across_long_side(sc, result) -> np.ndarray:
    box_x = sc.meshes[0].principal_inertia_vectors[0]  # smallest inertia axis = the 12 cm side
    return np.abs(result.grasps.T_world_tcp[:, :3, 0] @ box_x) > 0.95


def _true_chord(mesh, T_world_tcp: np.ndarray) -> np.ndarray:
    """Length of the object along each grasp's closing line through its TCP (from the true mesh)."""
    b = T_world_tcp[:, :3, 0]
    origins = T_world_tcp[:, :3, 3] - 0.3 * b
    locations, index_ray, _ = mesh.ray.intersects_location(origins, b, multiple_hits=True)
    chord = np.zeros(len(b))
    for i in range(len(b)):
        t = (locations[index_ray == i] - origins[i]) @ b[i]
        chord[i] = t.max() - t.min() if len(t) else 0.0
    return chord


def test_12cm_box_fits_large_grippers_but_not_across_for_panda(table_scene):
    _, panda = plan(table_scene, 0, "panda", max_grasps=50)
    assert len(panda.grasps) > 0
    # No Panda grasp spans more of the box than the Panda opens (a closing line along the 12 cm side).
    assert _true_chord(table_scene.meshes[0], panda.grasps.T_world_tcp).max() <= PRESETS["panda"].max_width
    assert panda.rejected["width"] > 0
    for gripper in ("panda_large", "robotiq_2f_140"):
        _, result = plan(table_scene, 0, gripper, max_grasps=50)
        across = _across_long_side(table_scene, result)
        assert across.any(), gripper
        np.testing.assert_allclose(np.median(result.grasps.widths[across]), 0.12, atol=0.005)
        assert _true_chord(table_scene.meshes[0], result.grasps.T_world_tcp[across]).max() > 0.11


def test_cylinder_width_is_its_diameter():
    sc = synthetic.render([synthetic.cylinder(0.03, 0.1, (0.0, 0.0))], np.array([0.35, -0.25, 0.35]), resolution=(200, 150))
    _, result = plan(sc, 0, "panda")
    assert len(result.grasps) > 0
    g = result.grasps
    assert g.width_verified.any()
    np.testing.assert_allclose(g.widths[g.width_verified], 0.06, atol=0.006)
    assert np.all(g.widths <= 0.066), "a width measured on the visible side never overestimates"
    np.testing.assert_array_equal(g.openings[~g.width_verified], PRESETS["panda"].max_width)
