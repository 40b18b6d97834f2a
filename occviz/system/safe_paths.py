"""File names made from data (a scene's ``name`` in scene.json, a session's name), never trusted
as paths.

A name with a path separator, ``..``, a drive or NUL would put the file somewhere else than the
folder the user chose (``../../home/x/.bashrc``): it is refused, naming where it came from. Other
characters that are awkward in a file name (spaces, ``:*?"<>|``, control characters) become ``_``.
The result is checked once more against the folder after resolving it, so a symlinked folder
cannot redirect it either.
"""

from __future__ import annotations

import re
from pathlib import Path

from occmodel.runtime.errors import DataError

_AWKWARD = re.compile(r"[^A-Za-z0-9._+=,@~-]")  # everything else becomes "_"
MAX_LEN = 200  # file systems allow 255 bytes; leave room for the suffix and the temporary name


def safe_stem(name: str, source: str = "the data") -> str:
    """``name`` as a file name stem inside one folder, or DataError if it would name another folder."""
    text = str(name)
    if not text.strip():
        raise DataError(f"{source}: an empty name cannot name a file; give the scene or session a name")
    if "/" in text or "\\" in text or "\x00" in text or text.strip() in (".", "..") or re.match(r"^[A-Za-z]:", text):
        raise DataError(f"{source}: name {text!r} is not a plain file name (it would leave the output folder); "
                        "rename it without '/', '\\' or '..'")
    stem = _AWKWARD.sub("_", text.strip())
    stem = stem.lstrip(".") or "_"  # no hidden files, and nothing that reads as '..'
    return stem[:MAX_LEN]


def output_file(folder: str | Path, name: str, suffix: str = ".rrd", source: str = "the data") -> Path:
    """``folder / (safe_stem(name) + suffix)``, checked to lie directly inside ``folder``."""
    folder = Path(folder)
    path = folder / f"{safe_stem(name, source)}{suffix}"
    if path.resolve().parent != folder.resolve():
        raise DataError(f"{source}: name {name!r} would be written outside {folder}; rename it")
    return path
