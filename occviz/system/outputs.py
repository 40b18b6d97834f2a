"""Output files of the viewer: written through ``occmodel.runtime.atomic`` (a temporary name beside the
target, renamed when complete), so an interrupted or failed run never leaves a half-written file."""

from __future__ import annotations

import contextlib
from pathlib import Path

from occmodel.runtime.atomic import atomic_path, check_writable, ensure_dir  # noqa: F401 (re-exported for the viewer)


@contextlib.contextmanager
def atomic_output(path: str | Path, shown: str | None = None):
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds."""
    check_writable(path, shown)
    with atomic_path(path, shown) as tmp:
        yield tmp
