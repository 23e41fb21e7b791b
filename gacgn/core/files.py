"""Atomic file writes that concurrent workers cannot collide in: write a uniquely named sibling, then os.replace.

The one way the project writes a file that readers or resumed jobs rely on: atomic_path (a block that writes
the sibling), write_text_atomic, copy_atomic."""

from __future__ import annotations

import contextlib
import os
import pathlib
import shutil
import uuid
from collections.abc import Iterator


def temporary_sibling(path: pathlib.Path, suffix: str = "") -> pathlib.Path:
    """A hidden, process- and call-unique name next to `path` (same filesystem, so os.replace is atomic);
    `suffix` keeps an extension a writer insists on (np.savez appends .npz otherwise)."""
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp{suffix}")


@contextlib.contextmanager
def atomic_path(path: pathlib.Path, suffix: str = "") -> Iterator[pathlib.Path]:
    """A temporary sibling of `path` to write; on leaving the block without an error it replaces `path`
    atomically, on an error it is removed and `path` is left as it was. `suffix` as in temporary_sibling."""
    tmp = temporary_sibling(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: pathlib.Path, text: str) -> None:
    """Write `text` to `path` atomically (atomic_path)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def copy_atomic(source: pathlib.Path, destination: pathlib.Path) -> None:
    """Copy `source` to `destination` atomically (atomic_path): a reader never sees a half-copied file."""
    with atomic_path(destination) as tmp:
        shutil.copyfile(source, tmp)


def is_temporary(path: pathlib.Path) -> bool:
    """Whether `path` is a temporary_sibling (a write that never finished when its process died)."""
    name = pathlib.Path(path).name
    return name.startswith(".") and ".tmp" in name


def remove_stale_temporaries(root: pathlib.Path) -> list[pathlib.Path]:
    """Delete the temporary siblings left under `root` by writers that were killed; returns them. Call it only
    when no other writer works in `root` (a job's start)."""
    stale = [p for p in pathlib.Path(root).rglob(".*") if p.is_file() and is_temporary(p)]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def read_jsonl(path: pathlib.Path) -> list[dict]:
    """The records of a JSON-lines file ([] when it does not exist). A line that is not JSON (a write torn by a
    kill, ended by end_torn_line so that later records start on their own line) is skipped with a warning."""
    import json
    import warnings

    path = pathlib.Path(path)
    if not path.exists():
        return []
    out = []
    for k, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            warnings.warn(f"{path}:{k}: skipped a torn line ({len(line)} characters)", stacklevel=2)
    return out


def end_torn_line(path: pathlib.Path) -> None:
    """End a torn last line (an interrupted write) so that appended records start on a line of their own."""
    path = pathlib.Path(path)
    if not path.exists() or path.stat().st_size == 0:
        return
    with path.open("rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) != b"\n":
            f.write(b"\n")


def append_jsonl(path: pathlib.Path, records: list[dict]) -> None:
    """Append records to a JSON-lines file, flushed and fsynced (a kill loses at most the line being written)."""
    import json

    with pathlib.Path(path).open("a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in records))
        f.flush()
        os.fsync(f.fileno())


def write_json_atomic(path: pathlib.Path, obj: object) -> None:
    """Write `obj` as indented JSON to `path` atomically, making its folder first (a benchmark's result file)."""
    import json

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(obj, indent=2))
