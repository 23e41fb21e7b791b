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
