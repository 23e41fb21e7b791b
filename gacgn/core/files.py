"""Atomic file writes that concurrent workers cannot collide in: write a uniquely named sibling, then os.replace."""

from __future__ import annotations

import os
import pathlib
import uuid


def temporary_sibling(path: pathlib.Path, suffix: str = "") -> pathlib.Path:
    """A hidden, process- and call-unique name next to `path` (same filesystem, so os.replace is atomic);
    `suffix` keeps an extension a writer insists on (np.savez appends .npz otherwise)."""
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp{suffix}")
