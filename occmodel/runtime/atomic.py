"""The one way this project writes an output file.

A file is written under a hidden temporary name beside its target and renamed into place only when
complete, so a failed or interrupted run (an exception, Ctrl-C, or SIGTERM once
``occmodel.runtime.terminate`` is installed) never leaves a half-written file and never changes an existing
target. Every output gets the permissions a plain ``open()`` would give it (0666 minus the umask);
``mkstemp`` alone would make it 0600.

``check_writable`` / ``ensure_dir`` are the preflight checks: they try what the write will do (create
a file in the folder) instead of asking ``os.access``, which says yes to root on a read-only mount
and no to nothing it should.

A full disk (ENOSPC, a quota's EDQUOT, a file-size limit's EFBIG) while a file is written is one
DataError naming the output (``disk_full``): the temporary file goes, the target stays as it was.
A temporary's name carries its writer's pid, so that ``remove_stale`` can tidy the ones a killed
process (SIGKILL runs no cleanup) left, and only those.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import tempfile
from pathlib import Path
from typing import Callable, Iterator

from occmodel.runtime.errors import DataError

PARTIAL = ".partial"  # suffix of the temporary files; "<.name.PID.XXXX.partial>" beside the target
FULL = (errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC))  # the errors of "no room for this file"


def umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _why(e: OSError) -> str:
    return e.strerror or type(e).__name__


def is_disk_full(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in FULL


def disk_full(shown: str, e: OSError) -> DataError:
    """The one message of a write that found no room."""
    if e.errno == errno.EFBIG:
        what, do = "the file-size limit (ulimit -f) is reached", "raise the limit"
    else:
        what, do = "the disk is full", "free some space"
    return DataError(f"{shown}: cannot be written, {what} ({_why(e)}); {do} or choose another path "
                     "(nothing partial is left there)")


def pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's, alive
        return True
    return True


def remove_stale(path: str | Path) -> int:
    """Remove the temporaries of ``path`` whose writer is gone (a killed run's); returns how many."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    pat = re.compile(rf"^\.{re.escape(path.name)}\.(\d+)\..*{re.escape(PARTIAL)}$")
    n = 0
    try:
        entries = list(folder.iterdir())
    except OSError:
        return 0
    for p in entries:
        m = pat.match(p.name)
        if m and not pid_alive(int(m.group(1))):
            with contextlib.suppress(OSError):
                p.unlink()
                n += 1
    return n


def _probe(folder: Path, shown: str) -> None:
    """Create and remove a file in ``folder``: the only honest answer to "can I write here"."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".occ-write-check.", dir=folder)
    except OSError as e:
        raise DataError(f"{shown}: folder {folder} is not writable ({_why(e)}); choose another path") from None
    os.close(fd)
    os.unlink(tmp)


def _first_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable(path: str | Path, shown: str | None = None, create_parent: bool = False, example: str = "scene.rrd") -> None:
    """Raise DataError (one line naming ``shown``) unless a file can be written at ``path``.
    With ``create_parent`` a missing parent folder is fine as long as it can be created;
    ``example`` is the file name suggested when ``path`` is a folder."""
    path = Path(path)
    shown = shown or str(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise DataError(f"{shown}: is a folder; give a file name such as {str(path).rstrip('/')}/{example}")
    if not parent.is_dir():
        base = _first_existing(parent)
        if base.exists() and not base.is_dir():
            raise DataError(f"{shown}: {base} is a file, not a folder; choose another path")
        if not create_parent:
            raise DataError(f"{shown}: folder {parent} does not exist; create it or choose another path")
        _probe(base, shown)
        return
    _probe(parent, shown)


def ensure_dir(folder: str | Path, shown: str | None = None) -> Path:
    """Create ``folder`` (and its parents) if needed and check a file can be written in it; a file in
    the way, a read-only parent or a read-only folder raise DataError naming ``shown``."""
    folder = Path(folder)
    shown = shown or str(folder)
    if folder.exists() and not folder.is_dir():
        raise DataError(f"{shown}: is a file; an output folder is needed here (choose another path)")
    base = _first_existing(folder)
    if base.exists() and not base.is_dir():
        raise DataError(f"{shown}: {base} is a file, not a folder; choose another path")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(f"{shown}: cannot create the folder ({_why(e)}); choose another path") from None
    _probe(folder, shown)
    return folder


@contextlib.contextmanager
def atomic_path(path: str | Path, shown: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it becomes ``path`` only if the block succeeds, and is
    removed whatever else happens (exception, KeyboardInterrupt, SystemExit)."""
    path = Path(path)
    shown = shown or str(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=PARTIAL, dir=folder)
    except OSError as e:
        if is_disk_full(e):
            raise disk_full(shown, e) from None
        raise DataError(f"{shown}: cannot write in {folder} ({_why(e)}); choose another path") from None
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        full = None if isinstance(e, DataError) else full_disk_cause(e)  # a DataError names its output already
        if full is not None:
            raise disk_full(shown, full) from None
        raise


def full_disk_cause(e: BaseException) -> OSError | None:
    """The ENOSPC/EFBIG/EDQUOT behind ``e`` (itself, or what a library wrapped: its cause or context),
    or None."""
    seen = 0
    while e is not None and seen < 8:
        if is_disk_full(e):
            return e  # type: ignore[return-value]
        text = str(e)
        for code in FULL:  # a library's own error type carrying the OS message (safetensors, rerun)
            if os.strerror(code) in text:
                return OSError(code, os.strerror(code))
        e, seen = e.__cause__ or (None if e.__suppress_context__ else e.__context__), seen + 1
    return None


def write_with(path: str | Path, write: Callable[[Path], object], shown: str | None = None) -> Path:
    """Atomically write ``path`` by calling ``write(tmp_path)`` (for libraries that take a file name)."""
    with atomic_path(path, shown) as tmp:
        write(tmp)
    return Path(path)


def write_bytes(path: str | Path, data: bytes, shown: str | None = None) -> Path:
    return write_with(path, lambda tmp: tmp.write_bytes(data), shown)


def write_text(path: str | Path, text: str, shown: str | None = None) -> Path:
    return write_with(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), shown)
