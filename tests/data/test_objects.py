import numpy as np
import pytest

from gacgn.data import objects


@pytest.fixture(scope="module")
def specs():
    return objects.library()


def test_library_sources_and_split(specs):
    ids = [s.object_id for s in specs]
    assert len(ids) == len(set(ids))
    sources = {s.source for s in specs}
    assert sources == {"proc", "named", "random"}
    assert sum(s.source == "random" for s in specs) == 1000
    splits = {s.split for s in specs}
    assert splits == {"train", "val", "test"}
    # The split is a pure function of the id: stable across runs and library versions.
    assert all(objects.split_of(s.object_id) == s.split for s in specs)


@pytest.mark.parametrize("category", sorted(objects.PROC_COUNTS | objects.HOUSEHOLD_COUNTS))
def test_procedural_objects_are_watertight_and_sized(specs, category):
    spec = next(s for s in specs if s.category == category)
    model = objects.build_with_mass(spec)
    assert model.mesh.is_watertight and model.mesh.volume > 0
    assert 0.005 < model.extents.max() < 0.35
    assert 0.03 <= model.spec.mass <= 1.0
    np.testing.assert_allclose(model.mesh.bounds.mean(axis=0), 0.0, atol=1e-6)


def test_named_and_random_objects_build(specs):
    for object_id in ("named_mug", "named_duck", "random_000"):
        model = objects.build_with_mass(next(s for s in specs if s.object_id == object_id))
        assert model.mesh.is_watertight and len(model.pieces) >= 1


def test_broken_mesh_is_rejected_with_its_name(specs):
    spec = next(s for s in specs if s.object_id == "random_168")
    with pytest.raises(objects.BrokenMesh, match="random_168.*NaN"):
        objects.build(spec)


def test_collision_obj_round_trips(specs, tmp_path):
    model = objects.build_with_mass(next(s for s in specs if s.category == "mug"))
    path = tmp_path / "mug.obj"
    objects.write_collision_obj(model, path)
    pieces = objects.read_obj_pieces(path)
    assert len(pieces) == len(model.pieces)
