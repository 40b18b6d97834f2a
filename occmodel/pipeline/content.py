"""A dataset's content index: what every keyframe holds, counted once, so that a question over all of a
dataset's keyframes (34,149 in Occ3D-nuScenes) is a few numpy reductions instead of a pass over its files.

Per keyframe (axis K, in the order of the scenes and their keyframe chains):

- ``voxels`` (K, views, bands, masks, classes) uint32: ground-truth voxels of each class (free left out)
  by where their centre lies:
  - view: ``VIEWS`` = all voxels, those in some camera's view, then each of the six cameras (a voxel seen
    by two cameras counts in both);
  - band: ``BANDS``, the metrics' distance bands (``occmodel.eval.metrics.DISTANCE_BANDS``, radial in the
    ego xy plane) and the grid's corners beyond them;
  - mask: inside or outside ``mask_camera``.
- ``boxes`` (K, views, bands, categories) uint16: 3D boxes by nuScenes category, placed by their centre
  the same way (boxes have no mask);
- the scene (name, description), the keyframe's index in it, its LiDAR timestamp, whether it has ground
  truth.

A camera's view is the set of points whose projection through the keyframe's calibration (``cam_to_ego``,
K, image size; depth > 0.1 m and the one-pixel margin, as ``occmodel.eval.metrics.front_visible``) falls
inside its image. It is worked out once per distinct calibration (a log's rig), in the ego frame: the ego's
motion between the LiDAR sweep and the camera's exposure (tens of milliseconds) is left out, where
``--region front`` follows the full chain through the global frame.

Cache: ``<the table index's cache folder>/<hash of tables, ground-truth folder, label set>.content`` in the
checked-file format. Its header records the tables' stats; other tables rebuild the whole index. Each
keyframe's label file stats (size, mtime) are stored too: a label file that changed, appeared or went is
counted again alone.
"""

from __future__ import annotations

import hashlib
import os
import stat
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from occmodel import geometry
from occmodel.data.frame import CAMERAS
from occmodel.eval.metrics import DISTANCE_BANDS, distance_band_masks
from occmodel.pipeline.frames import dataset_items
from occmodel.runtime import checked_file
from occmodel.runtime.errors import DataError

FORMAT = 3  # bump whenever what the index holds or means changes: older cache files are then rebuilt
MAGIC = b"OCCVCNT\x01"
VIEWS: tuple[str, ...] = ("all", "any camera", *CAMERAS)
VIEW_ALL, VIEW_ANY = 0, 1
BANDS: tuple[str, ...] = (*DISTANCE_BANDS, f"{max(hi for _, hi in DISTANCE_BANDS.values()):g}m+")
BAND_EDGES: tuple[float, ...] = tuple(hi for _, hi in DISTANCE_BANDS.values())  # what --within takes
MASKS: tuple[str, ...] = ("inside", "outside")  # mask_camera
MIN_DEPTH = 0.1  # metres in front of a camera, as front_visible
PROGRESS_EVERY_S = 2.0
ARRAYS = ("scene", "frame", "timestamp", "has_gt", "label_stats", "voxels", "boxes")

# view axis from the six-bit camera code of a point (bit c: camera c sees it): all, any, each camera
_CODES = np.arange(1 << len(CAMERAS))
VIEW_OF_CODE = np.stack([np.ones(len(_CODES), bool), _CODES != 0,
                         *[(_CODES >> c) & 1 == 1 for c in range(len(CAMERAS))]]).astype(np.int64)


@dataclass
class ContentIndex:
    """The counts of the module docstring. ``classes``: the label set's class names along the class axis
    (free left out); ``categories``: the box category names along the box axis."""

    labels: str  # the label set's key (occmodel.data.labelsets)
    classes: tuple[str, ...]
    categories: tuple[str, ...]
    scene_names: tuple[str, ...]
    scene_descriptions: tuple[str, ...]
    scene_tokens: tuple[str, ...]
    sample_tokens: tuple[str, ...]
    scene: np.ndarray  # (K,) int32 position in scene_names
    frame: np.ndarray  # (K,) int32 keyframe index in its scene
    timestamp: np.ndarray  # (K,) int64 µs, the LiDAR keyframe's
    has_gt: np.ndarray  # (K,) bool
    label_stats: np.ndarray  # (K, 2) int64 label file size, mtime_ns (-1, -1: none)
    voxels: np.ndarray  # (K, len(VIEWS), len(BANDS), len(MASKS), len(classes)) uint16, uint32 where a count needs it
    boxes: np.ndarray  # (K, len(VIEWS), len(BANDS), len(categories)) uint16
    seconds: float = 0.0  # what building (or refreshing) it took in this process

    def __len__(self) -> int:
        return len(self.sample_tokens)

    def meta(self) -> dict:
        return {"labels": self.labels, "classes": list(self.classes), "categories": list(self.categories),
                "scene_names": list(self.scene_names), "scene_descriptions": list(self.scene_descriptions),
                "scene_tokens": list(self.scene_tokens),
                "sample_tokens": list(self.sample_tokens)}


# --- where points lie ---------------------------------------------------------------------------
def camera_codes(xyz_ego: np.ndarray, cameras: dict) -> np.ndarray:
    """(N,) uint8: bit c set where ego-frame point n projects into camera ``CAMERAS[c]``'s image.
    ``cameras``: {channel: (cam_to_ego, K, (H, W))}, as ``NuScenes.calibration`` gives them."""
    code = np.zeros(len(xyz_ego), np.uint8)
    for c, ch in enumerate(CAMERAS):
        if ch not in cameras:
            continue
        cam_to_ego, K, hw = cameras[ch]
        proj = geometry.project_to_image(geometry.transform_points(geometry.invert(cam_to_ego), xyz_ego), K, hw, MIN_DEPTH)
        code[proj.index] |= np.uint8(1 << c)
    return code


def band_of(xyz_ego: np.ndarray) -> np.ndarray:
    """(N,) int64 position in ``BANDS`` of each point's radial distance in the ego xy plane."""
    r = np.hypot(xyz_ego[:, 0], xyz_ego[:, 1])
    out = np.full(len(r), len(DISTANCE_BANDS), np.int64)
    for i, (lo, hi) in enumerate(DISTANCE_BANDS.values()):
        out[(r >= lo) & (r < hi)] = i
    return out


def grid_camera_codes(cameras: dict) -> np.ndarray:
    """(200*200*16,) uint8 :func:`camera_codes` of every voxel centre of the grid. The projection is affine in
    the centre, and the centres a product of three axes, so each camera's pixel coordinates are sums of three
    broadcast axes: no 640k-point product per camera."""
    axes = [geometry.GRID_MIN[a] + (np.arange(n) + 0.5) * geometry.VOXEL_SIZE for a, n in enumerate(geometry.GRID_SHAPE)]
    code = np.zeros(geometry.GRID_SHAPE, np.uint8)
    for c, ch in enumerate(CAMERAS):
        if ch not in cameras:
            continue
        cam_to_ego, K, (h, w) = cameras[ch]
        ego_to_cam = geometry.invert(cam_to_ego)
        M = np.asarray(K, np.float64) @ ego_to_cam[:3, :3]  # ego point -> (u*d, v*d, d) before the offset
        m = np.asarray(K, np.float64) @ ego_to_cam[:3, 3]
        # (u*d, v*d, d) of every centre, the offset folded into the (x, y) plane before z is broadcast in
        U, V, D = (((M[r, 0] * axes[0] + m[r])[:, None] + M[r, 1] * axes[1][None, :])[:, :, None] + M[r, 2] * axes[2] for r in range(3))
        # K's last row is (0, 0, 1): D is the depth itself. 1 < u < w - 1 is d < U < (w - 1) d where d > 0: no division
        seen = (D > MIN_DEPTH) & (U > D) & (U < (w - 1) * D) & (V > D) & (V < (h - 1) * D)
        code[seen] |= np.uint8(1 << c)
    return code.reshape(-1)


class _Rigs:
    """Per distinct calibration, each voxel's (camera code, band) folded into one bincount key; a few kept."""

    def __init__(self, keep: int = 8):
        self.keep, self.cache, self.lock = keep, {}, threading.Lock()
        band = np.full(geometry.GRID_SHAPE, len(DISTANCE_BANDS), np.int32)
        for i, m in enumerate(distance_band_masks().values()):
            band[m] = i
        self.band = band.reshape(-1)

    def key(self, cameras: dict) -> np.ndarray:
        sig = b"".join(np.asarray(cameras[ch][0]).tobytes() + np.asarray(cameras[ch][1]).tobytes()
                       + np.asarray(cameras[ch][2]).tobytes() + ch.encode() for ch in sorted(cameras))
        with self.lock:  # the two counting threads meet a new rig together at a scene's first keyframe
            got = self.cache.get(sig)
            if got is None:
                code = grid_camera_codes(cameras).astype(np.int32)
                got = (code * len(BANDS) + self.band) * len(MASKS)
                if len(self.cache) >= self.keep:
                    self.cache.pop(next(iter(self.cache)))
                self.cache[sig] = got
            return got


def count_voxels(semantics: np.ndarray, mask_camera: np.ndarray, rig_key: np.ndarray, n_labels: int, free: int) -> np.ndarray:
    """(len(VIEWS), len(BANDS), len(MASKS), free) uint32 counts of one keyframe: one bincount over the
    (camera code, band, mask, class) key of its occupied voxels, then the codes summed into the view axis."""
    sem = semantics.reshape(-1)
    occ = np.flatnonzero(sem != free)  # free is not counted, and most of the grid is free
    outside = ~np.asarray(mask_camera, bool).reshape(-1)[occ]
    key = (rig_key[occ] + outside) * n_labels + sem[occ]
    n = (1 << len(CAMERAS)) * len(BANDS) * len(MASKS) * n_labels
    by_code = np.bincount(key, minlength=n).reshape(1 << len(CAMERAS), -1)
    views = (VIEW_OF_CODE @ by_code).reshape(len(VIEWS), len(BANDS), len(MASKS), n_labels)
    return views[..., :free].astype(np.uint32)


def label_stats(ds, items) -> np.ndarray:
    """(K, 2) int64 size and mtime_ns of each keyframe's label file (-1, -1: none): one stat per keyframe of the
    file where the layout puts it, the reader asked only where it is elsewhere (Occ3D's three-file folders)."""
    base = str(ds.occ.gts)
    out = np.full((len(items), 2), -1, np.int64)
    for k, (scene, it) in enumerate(items):
        try:
            st = os.stat(os.path.join(base, scene, it.sample_token, "labels.npz"))
            if stat.S_ISREG(st.st_mode):
                out[k] = st.st_size, st.st_mtime_ns
                continue
        except OSError:
            pass
        out[k] = _label_stat(ds.occ.path(scene, it.sample_token))
    return out


def _label_stat(path: Path | None) -> tuple[int, int]:
    if path is None:
        return -1, -1
    files = [path] if path.is_file() else sorted(path.glob("*.npz"))
    try:
        st = [os.stat(f) for f in files]
    except OSError:
        return -1, -1
    return sum(s.st_size for s in st), max((s.st_mtime_ns for s in st), default=-1)


# --- building -----------------------------------------------------------------------------------
class _Progress:
    def __init__(self, say: Callable[[str], None] | None, total: int):
        self.say, self.total, self.t0, self.last = say, total, time.perf_counter(), time.perf_counter()

    def step(self, done: int, force: bool = False) -> None:
        now = time.perf_counter()
        if self.say is not None and (force or now - self.last >= PROGRESS_EVERY_S):
            self.last = now
            self.say(f"indexing {done:,}/{self.total:,} keyframes ({now - self.t0:.0f} s)")


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def build(ds, progress: Callable[[str], None] | None = _stderr, previous: ContentIndex | None = None) -> ContentIndex:
    """Count every keyframe of ``ds`` (a NuScenes). ``previous``: an index of the same tables whose rows are
    kept where the keyframe's label file has the same stats; the others are counted again."""
    t0 = time.perf_counter()
    labels = ds.occ.labels
    free, n_labels = labels.free, len(labels.names)
    items = dataset_items(ds)
    scene_names = tuple(rec.name for rec in ds.scenes)
    scene_pos = {n: i for i, n in enumerate(scene_names)}
    K = len(items)
    tokens = tuple(it.sample_token for _, it in items)
    old_row = {}
    if previous is not None:
        old_row = {t: k for k, t in enumerate(previous.sample_tokens)}
    voxels = np.zeros((K, len(VIEWS), len(BANDS), len(MASKS), free), np.uint32)
    scene = np.array([scene_pos[s] for s, _ in items], np.int32).reshape(K)
    frame = np.array([it.index for _, it in items], np.int32).reshape(K)
    timestamp = np.zeros(K, np.int64)
    has_gt = np.zeros(K, bool)
    categories: dict[str, int] = {c: i for i, c in enumerate(previous.categories)} if previous is not None else {}
    rigs = _Rigs()
    bar = _Progress(progress, K)
    stats = label_stats(ds, items)

    def one(k: int):
        """What keyframe k holds: (timestamp, voxel counts or None (kept from ``previous``, or no labels), its row in
        ``previous``, its boxes' (categories, camera codes, bands) or None)."""
        scene_name, it = items[k]
        stamp, cameras = ds.calibration(it.sample_token)
        mine = tuple(int(v) for v in stats[k])
        j = old_row.get(it.sample_token)
        counts = None
        if mine[0] >= 0 and (j is None or tuple(previous.label_stats[j]) != mine):
            gt = ds.occ.load(scene_name, it.sample_token)
            counts = count_voxels(gt.semantics, gt.mask_camera, rigs.key(cameras), n_labels, free)
        try:
            frame_boxes = ds.boxes(it.sample_token)
        except DataError:  # an annotation that does not resolve: the keyframe counts no boxes (the viewer says why)
            frame_boxes = []
        placed = None
        if frame_boxes:
            centers = np.array([b.center for b in frame_boxes], np.float64).reshape(-1, 3)
            placed = ([b.category for b in frame_boxes], camera_codes(centers, cameras), band_of(centers))
        return stamp, counts, j, placed

    box_k, box_cat, box_code, box_band = [], [], [], []
    counted = 0
    # Two threads: reading and inflating a label file, projecting and counting release the GIL.
    with ThreadPoolExecutor(min(2, os.cpu_count() or 1)) as pool:
        for k, (stamp, counts, j, placed) in enumerate(pool.map(one, range(K))):
            timestamp[k] = stamp
            if counts is not None:
                voxels[k], has_gt[k] = counts, True
                counted += 1
            elif j is not None and stats[k, 0] >= 0:
                voxels[k], has_gt[k] = previous.voxels[j], previous.has_gt[j]
            if placed is not None:
                names, code, band = placed
                box_k.append(np.full(len(names), k))
                box_cat.append(np.array([categories.setdefault(n, len(categories)) for n in names]))
                box_code.append(code)
                box_band.append(band)
            bar.step(k + 1)
    bar.step(K, force=progress is not None and counted > 0 and K > 0 and time.perf_counter() - bar.t0 >= PROGRESS_EVERY_S)
    boxes = np.zeros((K, len(VIEWS), len(BANDS), len(categories)), np.uint16)
    if box_k:
        bk, bc, bcode, bb = (np.concatenate(a).astype(np.int64) for a in (box_k, box_cat, box_code, box_band))
        for v in range(len(VIEWS)):
            sel = VIEW_OF_CODE[v, bcode] == 1
            np.add.at(boxes, (bk[sel], v, bb[sel], bc[sel]), 1)
    if voxels.size and voxels.max() < np.iinfo(np.uint16).max:  # the usual case: half the bytes to read and check
        voxels = voxels.astype(np.uint16)
    return ContentIndex(labels.key, tuple(labels.names[:free]), tuple(categories), scene_names,
                        tuple(rec.description for rec in ds.scenes), tuple(rec.token for rec in ds.scenes), tokens, scene, frame, timestamp, has_gt, stats,
                        voxels, boxes, time.perf_counter() - t0)


# --- the cache ------------------------------------------------------------------------------------
def cache_path(ds) -> Path:
    from occmodel.data.index import cache_dir

    what = "\n".join([str((ds.dataroot / ds.version).resolve()), str(ds.occ.root.resolve()), ds.occ.labels.key])
    return cache_dir() / f"{hashlib.sha256(what.encode()).hexdigest()[:24]}.content"


def _key(ds) -> dict:
    from occmodel.data.index import table_stats

    return {"format": FORMAT, "tables": table_stats(ds.dataroot / ds.version), "labels": ds.occ.labels.key,
            "occ_root": str(ds.occ.root.resolve())}


def save(path: Path, index: ContentIndex, key: dict) -> None:
    checked_file.write_arrays(path, MAGIC, {**key, "meta": index.meta()}, {k: getattr(index, k) for k in ARRAYS})


def load(path: Path, key: dict) -> ContentIndex | None:
    """The cached index, or None when it is absent, of other tables or damaged in any way."""
    got = checked_file.read_arrays(path, MAGIC, key)
    if got is None:
        return None
    header, parts = got
    try:
        m = header["meta"]
        return ContentIndex(m["labels"], tuple(m["classes"]), tuple(m["categories"]), tuple(m["scene_names"]),
                            tuple(m["scene_descriptions"]), tuple(m["scene_tokens"]), tuple(m["sample_tokens"]), **{k: parts[k] for k in ARRAYS})
    except (KeyError, TypeError):
        return None


def _unchanged(ds, index: ContentIndex) -> bool:
    """Same keyframes, and every label file as it was when counted."""
    items = dataset_items(ds)
    if tuple(it.sample_token for _, it in items) != index.sample_tokens:
        return False
    return bool(np.array_equal(label_stats(ds, items), index.label_stats))


def open_content(ds, progress: Callable[[str], None] | None = _stderr, cache: bool = True) -> ContentIndex:
    """The content index of ``ds``: the cached one when the tables and every label file are as they were,
    else built (or refreshed: only the keyframes whose label files changed are counted again) and cached."""
    key = _key(ds)
    path = cache_path(ds) if cache else None
    previous = load(path, key) if path is not None else None
    if previous is not None and _unchanged(ds, previous):
        return previous
    if previous is None and progress is not None:
        progress(f"indexing the content of {ds.shown_root} (first use; cached for next time)" if cache
                 else f"indexing the content of {ds.shown_root}")
    index = build(ds, progress, previous)
    if path is not None and _key(ds) == key:  # tables changed meanwhile: do not cache
        try:
            save(path, index, key)
        except (OSError, DataError):  # a read-only cache folder only costs the next open its speed
            pass
    return index
