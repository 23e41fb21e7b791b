import dataclasses

import numpy as np
import pytest

from gacgn.errors import InvalidInput
from gacgn.grippers import PRESETS, preset


def test_presets_are_valid_and_match_their_data_sheets():
    for spec in PRESETS.values():
        spec.validate()
    assert PRESETS["panda"].max_width == pytest.approx(0.08)
    assert PRESETS["panda"].finger_depth == pytest.approx(0.046)
    assert PRESETS["panda_large"].max_width == pytest.approx(2 * PRESETS["panda"].max_width)
    assert PRESETS["panda_large"].finger_depth == pytest.approx(2 * PRESETS["panda"].finger_depth)
    assert PRESETS["robotiq_2f_140"].max_width == pytest.approx(0.14)


def test_boxes_layout():
    g = PRESETS["panda"]
    palm, left, right = g.boxes(0.05)
    assert palm[1, 2] == pytest.approx(g.palm_height)
    assert left[1, 0] == pytest.approx(-0.025) and right[0, 0] == pytest.approx(0.025)
    assert left[1, 2] == pytest.approx(g.palm_height + g.finger_depth)
    centre, radius = g.bounding_radius(0.05)
    corners = np.array([[x, y, z] for box in g.boxes(0.05) for x in box[:, 0] for y in box[:, 1] for z in box[:, 2]])
    assert np.linalg.norm(corners - centre, axis=1).max() <= radius + 1e-12


def test_contact_offset():
    g = PRESETS["panda"]
    assert g.contact_offset(0.0) == pytest.approx(0.75 * g.finger_depth)
    assert g.contact_offset(0.04) == pytest.approx(0.04)
    assert g.contact_offset(0.1) == pytest.approx(g.finger_depth)


def test_invalid_specs_name_the_field():
    g = PRESETS["panda"]
    with pytest.raises(InvalidInput) as e:
        dataclasses.replace(g, min_width=0.1).validate("gripper.spec")
    assert e.value.field == "gripper.spec.min_width" and e.value.reason == "MIN_WIDTH_ABOVE_MAX"
    with pytest.raises(InvalidInput) as e:
        dataclasses.replace(g, finger_depth=0.0).validate("gripper.spec")
    assert e.value.field == "gripper.spec.finger_depth" and e.value.reason == "NON_POSITIVE_SIZE"
    with pytest.raises(InvalidInput) as e:
        preset("shadow_hand")
    assert e.value.reason == "UNKNOWN_PRESET"
