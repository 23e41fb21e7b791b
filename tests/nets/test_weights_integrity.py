"""Pinned checksums of the models: a changed or unpinned weights file, a missing folder or default model refuse to load."""

import shutil

import pytest
import torch

from gacgn.nets.weights import (
    CHECKSUMS,
    WEIGHTS_DIR,
    ModelIntegrityError,
    pin_checksum,
    read_checksums,
    sha256_of,
    verified_weights,
)
from gacgn.planning.backends import MissingModel, default_registry
from gacgn_server.app import main as server_main

STEMS = ("gacgn_grasp", "gacgn_grasp_panda", "gacgn_occupancy")


def test_every_bundled_model_is_pinned_and_matches():
    sums = read_checksums(WEIGHTS_DIR)
    for stem in STEMS:
        path = WEIGHTS_DIR / f"{stem}.pt"
        assert sums[path.name] == sha256_of(path), f"{path.name}: run `gacgn-train ... --bundle {stem}` or pin it"
        assert verified_weights(path) == path
    assert set(sums) == {p.name for p in WEIGHTS_DIR.glob("*.pt")}, "no bundled file unpinned, no pin without its file"


@pytest.fixture()
def weights_copy(tmp_path):
    for stem in STEMS:
        shutil.copy(WEIGHTS_DIR / f"{stem}.pt", tmp_path / f"{stem}.pt")
    shutil.copy(WEIGHTS_DIR / CHECKSUMS, tmp_path / CHECKSUMS)
    return tmp_path


def test_tampered_but_loadable_weights_are_refused(weights_copy):
    path = weights_copy / "gacgn_grasp.pt"
    blob = torch.load(path, weights_only=True)
    name = next(iter(blob["state_dict"]))
    blob["state_dict"][name] = blob["state_dict"][name] + 0.01
    torch.save(blob, path)
    with pytest.raises(ModelIntegrityError, match="gacgn_grasp.pt"):
        default_registry(weights_dir=weights_copy)
    pin_checksum(path)  # the owner of the folder re-pins what they meant to change
    assert "gacgn" in default_registry(weights_dir=weights_copy, runtime="eager").backends


def test_a_folder_without_pins_is_served_as_given(weights_copy):
    (weights_copy / CHECKSUMS).unlink()
    assert "gacgn" in default_registry(weights_dir=weights_copy, runtime="eager").backends


def test_missing_models_refuse_to_start_unless_fallback_is_allowed(weights_copy, tmp_path):
    with pytest.raises(MissingModel, match="does not exist"):
        default_registry(weights_dir=tmp_path / "nowhere", allow_fallback=False)
    (weights_copy / "gacgn_occupancy.pt").unlink()
    with pytest.raises(MissingModel, match="gacgn_occupancy.pt"):
        default_registry(weights_dir=weights_copy, allow_fallback=False)
    fallback = default_registry(weights_dir=weights_copy, allow_fallback=True)
    assert fallback.default_checker == "pointcloud" and fallback.default_backend == "gacgn"
    assert default_registry(checker="pointcloud", weights_dir=weights_copy, allow_fallback=False).default_checker == "pointcloud"


def test_server_refuses_to_start_naming_the_file(tmp_path, caplog):
    assert server_main(["--weights", str(tmp_path / "nowhere"), "--port", "0", "--no-warmup"]) == 2
    assert any("not starting" in r.getMessage() and "nowhere" in r.getMessage() for r in caplog.records)
