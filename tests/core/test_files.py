"""Atomic writes (gacgn.core.files): a reader sees the old file or the new one, never a part, and no leftovers."""

import pytest

from gacgn.core.files import atomic_path, copy_atomic, write_text_atomic


def test_atomic_path_replaces_on_success_and_keeps_the_old_file_on_error(tmp_path):
    path = tmp_path / "a.json"
    write_text_atomic(path, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert path.read_text() == "old"
    with atomic_path(path) as tmp:
        assert tmp.parent == path.parent and tmp.name.startswith(".a.json.")
        tmp.write_text("new")
    assert path.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"], "no temporary file is left behind"


def test_suffix_and_copy(tmp_path):
    import numpy as np

    with atomic_path(tmp_path / "x.npz", ".npz") as tmp:
        np.savez(tmp, a=np.arange(3))  # numpy keeps a name that ends in .npz
    assert np.load(tmp_path / "x.npz")["a"].tolist() == [0, 1, 2]
    copy_atomic(tmp_path / "x.npz", tmp_path / "y.npz")
    assert (tmp_path / "y.npz").read_bytes() == (tmp_path / "x.npz").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npz", "y.npz"]


def test_jsonl_survives_a_torn_write_and_temporaries_are_swept(tmp_path):
    import json
    import warnings

    from gacgn.core.files import (
        append_jsonl,
        end_torn_line,
        is_temporary,
        read_jsonl,
        remove_stale_temporaries,
        temporary_sibling,
    )

    path = tmp_path / "records.jsonl"
    append_jsonl(path, [{"a": 1}])
    with path.open("a") as f:
        f.write('{"a": 2, "b"')  # killed mid-write
    end_torn_line(path)
    append_jsonl(path, [{"a": 3}])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert read_jsonl(path) == [{"a": 1}, {"a": 3}]
    assert len(caught) == 1 and "torn line" in str(caught[0].message)
    assert json.loads(path.read_text().splitlines()[-1]) == {"a": 3}
    assert read_jsonl(tmp_path / "none.jsonl") == []
    (tmp_path / "samples").mkdir()
    keep = tmp_path / "samples" / "s00000_v00.npz"
    keep.write_bytes(b"x")
    stale = temporary_sibling(keep, ".npz")
    stale.write_bytes(b"half")
    assert is_temporary(stale) and not is_temporary(keep)
    assert remove_stale_temporaries(tmp_path) == [stale] and keep.exists() and not stale.exists()
