"""The user cache (``$XDG_CACHE_HOME/occviz``, ``~/.cache/occviz`` without it): what is in it, for which
data, and keeping it bounded.

Each cache file is a checked file (``occmodel.runtime.checked_file``) whose header names its ``source``:
the table folder an index was built from, the labels file rays were cast from. A cache is published
whole (a temporary file renamed into place), so two processes building the same entry both finish and
the one copy left is whole; neither ever reads a half-written one. Kept within bounds:

- an entry whose source is gone (a temporary dataset deleted) is stale, and removed;
- the temporaries of writers that were killed are removed;
- the files together stay under ``OCCVIZ_CACHE_MAX_GB`` (default ``DEFAULT_MAX_GB``), the least
  recently used going first (a hit refreshes an entry's time).

This runs once per process, when it first writes a cache entry (``prune_once``), and on ``occviz cache
--clear``. Folders beside the cache kinds (the embedded dataset) are listed but never pruned: a dataset
goes only on ``--clear --all``. A cache that cannot be written is not an error: it is said once
(``warn_unwritable``) and the run goes on uncached.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from occmodel.runtime import checked_file
from occmodel.runtime.atomic import PARTIAL, pid_alive

KINDS = ("index", "rays")  # the folders of derived caches: rebuilt on demand, safe to remove
DEFAULT_MAX_GB = 8.0  # a whole trainval val split's rays (~3.4 GB) and a trainval index (~0.1 GB), twice over
_TEMP = re.compile(rf"^\.(.+?)\.(\d+)\..*{re.escape(PARTIAL)}$")


def cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "occviz"


def max_bytes() -> int:
    """The bound on the derived caches' total size, from ``OCCVIZ_CACHE_MAX_GB``."""
    text = os.environ.get("OCCVIZ_CACHE_MAX_GB")
    try:
        gb = float(text) if text else DEFAULT_MAX_GB
    except ValueError:
        gb = DEFAULT_MAX_GB
    return int(max(gb, 0.0) * 1e9)


@dataclass
class Entry:
    kind: str  # "index", "rays", "dataset" or "temporary"
    path: Path
    source: str  # what it was made from ("" when unknown)
    dataset: str  # the data it belongs to, for listing
    size: int
    mtime: float
    stale: bool  # its source is gone, or a killed writer's leftover


def _size(p: Path) -> int:
    if p.is_dir():
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return p.stat().st_size


def _entry(kind: str, p: Path) -> Entry | None:
    try:
        st = p.stat()
    except OSError:
        return None
    m = _TEMP.match(p.name)
    if m:
        return Entry("temporary", p, "", "", st.st_size, st.st_mtime, not pid_alive(int(m.group(2))))
    header = checked_file.read_header(p) or {}
    # files written before headers named their source: the labels file ("path") or table folder ("table_dir")
    source = str(header.get("source") or header.get("path") or header.get("table_dir") or "")
    dataset = str(header.get("dataset") or "")
    return Entry(kind, p, source, dataset, st.st_size, st.st_mtime, bool(source) and not os.path.exists(source))


def entries(root: Path | None = None, current_datasets: tuple[Path, ...] = (), measure: bool = True) -> list[Entry]:
    """Everything in the cache, oldest first. A dataset folder not in ``current_datasets`` (another
    generator version's) is stale; folders are measured only with ``measure`` (a dataset is
    thousands of files)."""
    root = root or cache_root()
    out: list[Entry] = []
    if not root.is_dir():
        return out
    current = {str(Path(p).resolve()) for p in current_datasets}
    for p in sorted(root.iterdir()):
        if p.name in KINDS and p.is_dir():
            out += [e for f in sorted(p.iterdir()) if f.is_file() and (e := _entry(p.name, f)) is not None]
        elif p.is_dir():
            temp = _TEMP.match(p.name) or re.match(r"^\.(.+)\.(?:partial|preview)-(\d+)-", p.name)
            stale = (not pid_alive(int(temp.group(2)))) if temp else bool(current) and str(p.resolve()) not in current
            out.append(Entry("temporary" if temp else "dataset", p, "", p.name, _size(p) if measure else 0,
                             p.stat().st_mtime, stale))
    return sorted(out, key=lambda e: e.mtime)


def remove(e: Entry) -> int:
    """Remove one entry; its size, or 0 when it was gone already."""
    try:
        if e.path.is_dir():
            shutil.rmtree(e.path)
        else:
            e.path.unlink()
    except FileNotFoundError:
        return 0
    return e.size


def prune(root: Path | None = None, limit: int | None = None) -> dict:
    """Remove stale entries and killed writers' temporaries, then the least recently used derived
    entries until they total at most ``limit`` bytes. Returns {"removed": n, "bytes": b, "kept_bytes": k}."""
    limit = max_bytes() if limit is None else limit
    removed = freed = 0
    kept: list[Entry] = []
    for e in entries(root, measure=False):
        if e.kind == "dataset":
            continue
        if e.stale:
            freed += remove(e)
            removed += 1
        elif e.kind in KINDS:
            kept.append(e)
    total = sum(e.size for e in kept)
    for e in kept:  # oldest first
        if total <= limit:
            break
        freed += remove(e)
        total -= e.size
        removed += 1
    return {"removed": removed, "bytes": freed, "kept_bytes": total}


_PRUNED = False


def prune_once() -> None:
    """``prune`` the first time this process writes a cache entry; never an error (a cache is optional)."""
    global _PRUNED
    if _PRUNED:
        return
    _PRUNED = True
    try:
        prune()
    except OSError:
        pass


def touch(path: Path) -> None:
    """Mark a cache entry as just used (pruning removes the least recently used first)."""
    try:
        os.utime(path)
    except OSError:
        pass


_WARNED: set[str] = set()


def warn_unwritable(kind: str, path: Path, e: BaseException) -> None:
    """Say once per kind that a cache could not be written; the run goes on without it."""
    if kind in _WARNED:
        return
    _WARNED.add(kind)
    why = str(e).splitlines()[0] if str(e) else type(e).__name__
    print(f"warning: the {kind} cache in {path.parent} cannot be written ({why}); going on without it "
          "(each run computes it again)", file=sys.stderr, flush=True)


def age(seconds: float) -> str:
    for unit, n in (("d", 86400), ("h", 3600), ("min", 60)):
        if seconds >= n:
            return f"{seconds / n:.0f} {unit}"
    return f"{seconds:.0f} s"


def listing(root: Path | None = None, current_datasets: tuple[Path, ...] = ()):
    """A ``Listing`` (table and JSON): one row per kind and dataset: what, for which data, how many
    files, size, age of the newest, and whether the data is gone."""
    from occmodel.runtime.console import Column, Listing

    root = root or cache_root()
    rows = _rows(root, current_datasets)
    total = sum(r["bytes"] for r in rows)
    return Listing(f"cache {root}", [
        Column("kind"), Column("dataset"), Column("files", right=True), Column("bytes", "size", size_text, right=True),
        Column("age", "newest"), Column("stale", fmt=lambda v: "gone: pruned next" if v else "")],
        rows, caption=f"{size_text(total)} in all; derived caches bounded by OCCVIZ_CACHE_MAX_GB "
                      f"({max_bytes() / 1e9:g} GB)")


def size_text(n: int) -> str:
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n} B"


def _rows(root: Path, current_datasets: tuple[Path, ...]) -> list[dict]:
    groups: dict[tuple[str, str, bool], list[Entry]] = {}
    for e in entries(root, current_datasets):
        groups.setdefault((e.kind, e.dataset, e.stale), []).append(e)
    now = time.time()
    return [{"kind": kind, "dataset": dataset or "-", "files": len(es), "bytes": sum(e.size for e in es),
             "age": age(now - max(e.mtime for e in es)), "stale": stale}
            for (kind, dataset, stale), es in sorted(groups.items())]


def clear(root: Path | None = None, scope: str = "derived", current_datasets: tuple[Path, ...] = ()) -> dict:
    """Remove ``scope``: "stale" (entries whose data is gone, killed writers' temporaries, other
    generator versions' datasets), "derived" (every index and ray entry, and the stale ones) or "all"
    (the embedded dataset too). Returns {"removed": n, "bytes": b}."""
    removed = freed = 0
    for e in entries(root, current_datasets):
        if (e.stale or (scope == "derived" and e.kind in KINDS) or scope == "all") and (
                e.kind != "temporary" or e.stale):
            freed += remove(e)
            removed += 1
    return {"removed": removed, "bytes": freed}
