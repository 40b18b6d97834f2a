"""Output files are written under a temporary name beside the target and renamed when complete,
so an interrupted or failed run never leaves a half-written file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from occmodel.data.errors import DataError


def check_writable(path: Path, shown: str | None = None) -> None:
    shown = shown or str(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise DataError(f"{shown}: is a folder; give a file name such as {shown.rstrip('/')}/scene.rrd")
    if not parent.is_dir():
        raise DataError(f"{shown}: folder {parent} does not exist; create it or choose another path")
    if not os.access(parent, os.W_OK):
        raise DataError(f"{shown}: folder {parent} is not writable; choose another path")


@contextlib.contextmanager
def atomic_output(path: str | Path):
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds."""
    path = Path(path)
    check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent if str(path.parent) else ".")
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp creates the file 0600; give the result the permissions a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
