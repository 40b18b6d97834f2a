"""Ground-truth rays of RayIoU, cast once per keyframe and kept in the user cache.

File: ``$XDG_CACHE_HOME/occviz/rays/<hash of the labels file's path>.rays`` (``~/.cache`` without
XDG_CACHE_HOME), one per keyframe, in the layout of :mod:`occmodel.data.index`'s cache: a magic
line, a JSON header, then the arrays (labels uint8, depths float32: 5 bytes a ray, ~0.56 MB for a
keyframe's 8 x 14,040 rays). The header records the format, the labels file's path, its size and
mtime (each of the three files of the older three-file layout), the ray origins the tables give
now, and a SHA-256 digest of the body. A cache whose labels file or origins differ is recomputed,
and so is a truncated or garbled one: never trusted. Writes go through :mod:`occmodel.runtime.atomic`, so an
interrupted write leaves no file (a killed run's keyframes already cached stay, the next run casts
only the others) and two processes casting the same keyframe both finish with one whole file; a cache
folder that cannot be written is said once and only costs the next run the cast. Files of labels
that are gone are pruned, and the cache is bounded (``occmodel.runtime.caches``).

Depths are stored as float32: the cast's own depths are float32 (float16 would round a 60 m depth
to 3 cm, enough to move a ray across the 1 m threshold).
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from occmodel.runtime import caches, checked_file
from occmodel.runtime.errors import DataError
from occmodel.data.keyframes import split_tokens
from occmodel.data.occ3d import KEYS
from occmodel.eval import rayiou

FORMAT = 1  # bump whenever what a ray file holds or how it is cast changes
MAGIC = b"OCCRAYS\x01"


def cache_dir() -> Path:
    return caches.cache_root() / "rays"


def cache_path(labels_path: Path) -> Path:
    key = hashlib.sha256(str(Path(labels_path).resolve()).encode()).hexdigest()[:24]
    return cache_dir() / f"{key}.rays"


def label_stats(labels_path: Path) -> list:
    """[[name, size, mtime_ns], ...] of the file(s) the ground truth is read from."""
    p = Path(labels_path)
    files = [p / f"{k}.npz" for k in KEYS] if p.is_dir() else [p]
    out = []
    for f in files:
        try:
            st = os.stat(f)
            out.append([f.name, st.st_size, st.st_mtime_ns])
        except OSError:
            out.append([f.name, None, None])
    return out


def _header_key(labels_path: Path, origins: np.ndarray) -> dict:
    return {"format": FORMAT, "path": str(Path(labels_path).resolve()), "labels": label_stats(labels_path),
            "origins": np.asarray(origins, np.float64).tolist(), "directions": len(rayiou.ray_directions())}


def save(path: Path, key: dict, labels: np.ndarray, depths: np.ndarray, dataset: str = "") -> None:
    body = np.ascontiguousarray(labels, np.uint8).tobytes() + np.ascontiguousarray(depths, np.float32).tobytes()
    checked_file.write(path, MAGIC, {**key, "rays": int(len(labels)), "source": key["path"], "dataset": dataset}, body)


def load(path: Path, key: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """The cached (labels, depths), or None when absent, for other inputs, or damaged in any way."""
    got = checked_file.read(path, MAGIC, key)
    if got is None:
        return None
    header, body = got
    try:
        rays = int(header["rays"])
    except (KeyError, TypeError, ValueError):
        return None
    if len(body) != 5 * rays:
        return None
    return np.frombuffer(body[:rays], np.uint8), np.frombuffer(body[rays:], np.float32)


def _labels_path(dataset, sample_token: str) -> Path:
    scene, _ = dataset.resolve(sample_token)
    p = dataset.occ.path(scene.name, sample_token)
    if p is None:
        labels = dataset.occ.labels
        raise DataError(f"{dataset.occ.shown_root}: no {labels.short} ground truth for sample {sample_token} of {scene.name} "
                        f"(expected {labels.folder}/{scene.name}/{sample_token}/labels.npz)")
    return p


def gt_rays(dataset, sample_token: str, cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth rays of a keyframe of a :class:`occmodel.data.nuscenes.NuScenes`:
    (labels (R,) uint8, depths (R,) float32 metres), R = origins x 14,040, origin-major as
    :func:`occmodel.eval.rayiou.cast` returns them. From the cache when it matches, else cast (and
    cached when ``cache``)."""
    return _gt_rays(dataset, sample_token, cache)[:2]


def _gt_rays(dataset, sample_token: str, cache: bool) -> tuple[np.ndarray, np.ndarray, bool]:
    labels_path = _labels_path(dataset, sample_token)
    origins = rayiou.dataset_origins(dataset, sample_token)
    key = _header_key(labels_path, origins)
    path = cache_path(labels_path)
    if cache:
        hit = load(path, key)
        if hit is not None:
            caches.touch(path)
            return hit[0], hit[1], True
    scene, _ = dataset.resolve(sample_token)
    gt = dataset.occ.load(scene.name, sample_token)
    lab, dep = rayiou.cast(gt.semantics, origins, rayiou.ray_directions(), free=dataset.occ.labels.free)
    lab, dep = lab.cpu().numpy(), dep.cpu().numpy()
    if cache and label_stats(labels_path) == key["labels"]:  # the labels changed meanwhile: do not cache
        caches.prune_once()
        try:
            save(path, key, lab, dep, str(Path(dataset.occ.root).resolve()))
        except (OSError, DataError) as e:  # DataError: occmodel.runtime.atomic could not write (full disk, read-only)
            caches.warn_unwritable("ground-truth ray", path, e)
    return lab, dep, False


def warm(dataset, split: str | None = None, tokens: Iterable[str] | None = None, progress: bool = True) -> dict:
    """Cast and cache the ground-truth rays of every keyframe of ``split`` (or of ``tokens``) not
    cached yet. Progress goes to stderr. Returns {"frames": n, "cast": n, "cached": n, "seconds": s}."""
    todo = list(tokens) if tokens is not None else split_tokens(dataset, split, with_gt=True)
    t0, cast_n = time.perf_counter(), 0
    last = t0
    for i, tok in enumerate(todo, 1):
        cast_n += not _gt_rays(dataset, tok, True)[2]
        now = time.perf_counter()
        if progress and (now - last > 2.0 or i == len(todo)):
            last = now
            rate = i / max(now - t0, 1e-9)
            print(f"ground-truth rays: {i}/{len(todo)} keyframes ({cast_n} cast, {i - cast_n} cached; "
                  f"{rate:.1f}/s, {(len(todo) - i) / rate:.0f} s left)", file=sys.stderr, flush=True)
    return {"frames": len(todo), "cast": cast_n, "cached": len(todo) - cast_n, "seconds": time.perf_counter() - t0}
