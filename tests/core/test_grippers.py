import dataclasses

import numpy as np
import pytest

from gacgn.core.errors import InvalidInput
from gacgn.core.grippers import PRESETS, preset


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


def wrist_camera(gripper=PRESETS["panda"]):
    """A 4 x 6 x 3 cm box mesh beside the palm (base frame), where no gripper box reaches."""
    import trimesh

    box = trimesh.creation.box(extents=(0.04, 0.06, 0.03))
    box.apply_translation((0.0, 0.5 * gripper.palm_depth + 0.03, 0.03))
    return box


def test_body_mesh_adds_geometry_beside_the_boxes():
    from gacgn.core.gripper_mesh import BodyMesh
    from gacgn.planning.occupancy import gripper_query_points

    g = PRESETS["panda"]
    cam = wrist_camera(g)
    body = BodyMesh.create(cam.vertices, cam.faces[:, ::-1])  # reversed winding is repaired
    assert body.mesh.volume == pytest.approx(0.04 * 0.06 * 0.03)
    spec = dataclasses.replace(g, body_mesh=body).validate()
    assert spec.as_dict() == g.as_dict(), "as_dict keeps the box sizes only"
    inside = body.contains(np.array([[0.0, 0.0615, 0.03], [0.0, 0.0, 0.03], [0.0, 0.0615, 0.05]]))
    assert inside.tolist() == [True, False, False]
    q_boxes, q_all = gripper_query_points(g, 0.08, 0.015), gripper_query_points(spec, 0.08, 0.015)
    extra = q_all[len(q_boxes):]
    assert len(extra) >= 8 and np.all((extra >= cam.bounds[0] - 1e-9) & (extra <= cam.bounds[1] + 1e-9))
    centre, radius = spec.bounding_radius(0.08)
    assert np.linalg.norm(cam.vertices - centre, axis=1).max() <= radius + 1e-12


def test_invalid_body_meshes_name_the_field():
    import trimesh

    from gacgn.core.gripper_mesh import BodyMesh

    cam = wrist_camera()
    cases = [
        (cam.vertices[:, :2], cam.faces, "body_mesh.vertices", "BAD_SHAPE"),
        (np.where(np.arange(len(cam.vertices))[:, None] == 0, np.nan, cam.vertices), cam.faces, "body_mesh.vertices", "NON_FINITE"),
        (cam.vertices * 1000.0, cam.faces, "body_mesh.vertices", "SIZE_TOO_LARGE"),
        (cam.vertices, cam.faces + len(cam.vertices), "body_mesh.triangles", "INDEX_OUT_OF_RANGE"),
        (cam.vertices, cam.faces[:-2], "body_mesh", "NOT_WATERTIGHT"),
    ]
    sphere = trimesh.creation.icosphere(subdivisions=6)
    cases.append((sphere.vertices * 0.05, sphere.faces, "body_mesh.triangles", "TOO_MANY_TRIANGLES"))
    for vertices, faces, field, reason in cases:
        with pytest.raises(InvalidInput) as e:
            BodyMesh.create(vertices, faces)
        assert (e.value.field, e.value.reason) == (field, reason)


def test_gripper_fields_agree_across_proto_codec_and_presets():
    """The proto's GripperSpec, the codec's GRIPPER_FIELDS and the GripperSpec dataclass name the same fields,
    in the proto's order, and every preset round-trips through the proto message."""
    from gacgn_client import codec
    from gacgn_client.pb import grasp_planner_pb2 as pb

    from gacgn.core.grippers import GripperSpec
    from gacgn_server.convert import decode_gripper, encode_gripper

    proto = [f.name for f in pb.GripperSpec.DESCRIPTOR.fields]
    dataclass_fields = [f.name for f in dataclasses.fields(GripperSpec)]
    assert set(proto) == set(dataclass_fields), (proto, dataclass_fields)
    geometric = [n for n in proto if n not in ("name", "body_mesh")]
    assert list(codec.GRIPPER_FIELDS) == geometric
    for name, spec in PRESETS.items():
        message = encode_gripper(spec)
        back = decode_gripper(pb.Gripper(spec=message))
        assert {f: getattr(back, f) for f in geometric} == pytest.approx({f: getattr(spec, f) for f in geometric}), name
