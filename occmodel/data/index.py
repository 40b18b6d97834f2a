"""A compact index of the nuScenes rows this tool uses, built once and cached.

What it holds: the scenes and their keyframe chains (``sample.next``, checked for loops and
dangling tokens), each keyframe's sample_data row per channel (six cameras and LIDAR_TOP), every
LIDAR_TOP row (the sweeps' ``prev`` chains), the ego pose of each kept row, all calibrations, and
each keyframe's 3D boxes with their velocities (``occmodel.data.boxes``).
Camera sweeps, radars and the other 2M sample_data rows of trainval are dropped while indexing.

Cache: ``$XDG_CACHE_HOME/occviz/index/<hash of the table folder>.idx`` (``~/.cache`` without
XDG_CACHE_HOME). Its header records each table file's size and mtime; a cache whose tables differ
is rebuilt. The body carries a SHA-256 digest, so a truncated or garbled file is rebuilt too, never
read. Writes go to a temporary file renamed into place (two processes indexing the same tables both
finish, one whole copy stays); one that cannot be written is said once and the run goes on. Entries
of table folders that are gone are pruned (``occmodel.runtime.caches``). Small tables (v1.0-mini, the
synthetic data) are indexed in memory each time: that takes milliseconds and leaves no files behind.
"""

from __future__ import annotations

import gc
import hashlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occmodel.runtime import caches, checked_file
from occmodel.runtime.errors import DataError
from occmodel.data import boxes
from occmodel.data.frame import CAMERAS
from occmodel.data.rows import iter_rows, raw_poses, raw_strings

LIDAR = "LIDAR_TOP"
CHANNELS: tuple[str, ...] = CAMERAS + (LIDAR,)
LIDAR_COL = len(CAMERAS)
TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", *boxes.TABLES)
FORMAT = 2  # bump whenever what the index holds or means changes: older cache files are then rebuilt
MAGIC = b"OCCVIDX\x01"
AUTO_CACHE_BYTES = 16 << 20  # below this, indexing takes well under a second: no cache file
NO_ROW, DANGLING = -1, -2  # sd_prev values besides a row number


def cache_dir() -> Path:
    return caches.cache_root() / "index"


class Strings:
    """Many strings in two arrays (UTF-8 bytes + offsets): a few bytes of overhead each, not ~60."""

    def __init__(self, blob: np.ndarray, offsets: np.ndarray):
        self.blob, self.offsets = blob, offsets

    @classmethod
    def of(cls, items: list[str]) -> "Strings":
        enc = [s.encode() for s in items]
        offsets = np.zeros(len(enc) + 1, np.int64)
        np.cumsum([len(b) for b in enc], out=offsets[1:])
        return cls(np.frombuffer(b"".join(enc), np.uint8), offsets)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i: int) -> str:
        return self.blob[self.offsets[i] : self.offsets[i + 1]].tobytes().decode()


@dataclass
class TableIndex:
    """Everything :class:`occmodel.data.nuscenes.NuScenes` reads from the tables.

    Row references are int32 positions (-1: none). ``meta`` is small JSON-able data: the scenes,
    sample tokens, calibrations' channels, and problems found while linking (reported when used).
    """

    meta: dict
    sample_scene: np.ndarray  # (S,) int32 scene position of each sample, -1 unknown scene_token
    sample_sd: np.ndarray  # (S, 7) int32 keyframe sample_data row per CHANNELS column
    scene_chain: np.ndarray  # (sum of chain lengths,) int32 sample positions, scene after scene
    scene_chain_offsets: np.ndarray  # (scenes + 1,) int64
    sd_token: Strings
    sd_filename: Strings
    sd_timestamp: np.ndarray  # (R,) int64 µs
    sd_calib: np.ndarray  # (R,) int32 calibrated_sensor position
    sd_pose: np.ndarray  # (R, 7) float64 translation + quaternion (w,x,y,z); NaN: pose not found
    sd_prev: np.ndarray  # (R,) int32 previous row of the same sensor, NO_ROW or DANGLING
    sd_key: np.ndarray  # (R,) bool is_key_frame
    sd_wh: np.ndarray  # (R, 2) int32 width, height (0 for LiDAR)
    calib_pose: np.ndarray  # (C, 7) float64
    calib_K: np.ndarray  # (C, 3, 3) float64, NaN where camera_intrinsic is not 3x3
    # the 3D boxes (occmodel.data.boxes), grouped by sample: sample i's are rows ann_offsets[i]:ann_offsets[i+1]
    ann_offsets: np.ndarray  # (S + 1,) int64
    ann_category: np.ndarray  # (A,) int32 position in meta["categories"]
    ann_attr_offsets: np.ndarray  # (A + 1,) int64 into ann_attrs
    ann_attrs: np.ndarray  # int32 positions in meta["attributes"]
    ann_box: np.ndarray  # (A, 10) float64 global translation, size (wlh), rotation (w,x,y,z)
    ann_velocity: np.ndarray  # (A, 3) float64 the devkit's box_velocity (global frame), NaN where none
    ann_pts: np.ndarray  # (A, 2) int32 num_lidar_pts, num_radar_pts
    ann_token: Strings
    ann_instance: Strings
    ann_visibility: Strings

    ARRAYS = ("sample_scene", "sample_sd", "scene_chain", "scene_chain_offsets", "sd_timestamp", "sd_calib",
              "sd_pose", "sd_prev", "sd_key", "sd_wh", "calib_pose", "calib_K", *boxes.ARRAYS)
    STRINGS = ("sd_token", "sd_filename", *boxes.STRINGS)

    def parts(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, k) for k in self.ARRAYS}
        for k in self.STRINGS:
            s = getattr(self, k)
            out[k + ".blob"], out[k + ".offsets"] = s.blob, s.offsets
        return out

    @classmethod
    def from_parts(cls, meta: dict, parts: dict[str, np.ndarray]) -> "TableIndex":
        strings = {k: Strings(parts[k + ".blob"], parts[k + ".offsets"]) for k in cls.STRINGS}
        return cls(meta=meta, **{k: parts[k] for k in cls.ARRAYS}, **strings)


# --- building ---------------------------------------------------------------------------------
def _poses(rows, shown: str, table: str) -> np.ndarray:
    """translation (3) + rotation (4) of each row -> (N,7); a malformed row is named."""
    try:
        out = np.array([[*r.translation, *r.rotation] for r in rows], np.float64).reshape(-1, 7)
        if len(out) == len(rows):
            return out
    except ValueError:
        pass
    bad = next(r for r in rows if len(r.translation) != 3 or len(r.rotation) != 4)
    raise DataError(f"{shown}/{table}.json: row {bad.token} needs a 3-number 'translation' and a 4-number 'rotation' (w, x, y, z)")


class _Progress:
    def __init__(self, enabled: bool, shown: str, cached: bool):
        self.enabled, self.t0 = enabled, time.perf_counter()
        if enabled:
            note = " (first use; cached for next time)" if cached else ""
            print(f"indexing the tables of {shown}{note} ...", file=sys.stderr, flush=True)

    def step(self, what: str) -> None:
        if self.enabled:
            print(f"  {what} ({time.perf_counter() - self.t0:.1f} s)", file=sys.stderr, flush=True)


def build_index(table_dir: Path, shown: str, progress: bool = False, cached: bool = False) -> TableIndex:
    """Read the six tables and link what the reader needs. ``shown``: the table folder as the
    user should see it in messages."""
    # Millions of short-lived objects, none in a cycle: the cyclic collector would only rescan the
    # growing lists again and again.
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        return _build(table_dir, shown, _Progress(progress, shown, cached))
    finally:
        if was_enabled:
            gc.enable()


def _build(table_dir: Path, shown: str, say: _Progress) -> TableIndex:

    def rows(table: str) -> list:
        return [r for chunk in iter_rows(table_dir / f"{table}.json", f"{shown}/{table}.json", table) for r in chunk]

    sensors = {r.token: r.channel for r in rows("sensor")}
    calib = rows("calibrated_sensor")
    calib_pos = {c.token: i for i, c in enumerate(calib)}
    calib_col = {}  # calibrated_sensor token -> CHANNELS column (other sensors dropped)
    for c in calib:
        ch = sensors.get(c.sensor_token)
        if ch in CHANNELS:
            calib_col[c.token] = CHANNELS.index(ch)
    calib_pose = _poses(calib, shown, "calibrated_sensor")
    calib_K = np.full((len(calib), 3, 3), np.nan)
    for i, c in enumerate(calib):
        if len(c.camera_intrinsic) == 3 and all(len(r) == 3 for r in c.camera_intrinsic):
            calib_K[i] = c.camera_intrinsic
    say.step(f"{len(calib)} calibrations")

    scenes = rows("scene")
    scene_pos = {s.token: i for i, s in enumerate(scenes)}
    samples = rows("sample")
    sample_pos = {s.token: i for i, s in enumerate(samples)}
    sample_scene = np.array([scene_pos.get(s.scene_token, -1) for s in samples], np.int32)
    chains, problems = [], []
    for sc in scenes:  # walk every scene's keyframes once, here, so a loop cannot hang a reader
        chain, seen, tok, problem = [], set(), sc.first_sample_token, None
        while tok:
            i = sample_pos.get(tok)
            if i is None:
                problem = ["first", tok] if not chain else ["dangling", samples[chain[-1]].token, tok]
                break
            if i in seen:
                problem = ["loop", samples[chain[-1]].token, tok, len(chain)]
                break
            seen.add(i)
            chain.append(i)
            tok = samples[i].next
        chains.append(chain)
        problems.append(problem)
    offsets = np.zeros(len(scenes) + 1, np.int64)
    np.cumsum([len(c) for c in chains], out=offsets[1:])
    scene_chain = np.array([i for c in chains for i in c], np.int32)
    say.step(f"{len(scenes)} scenes, {len(samples)} samples")

    # every LIDAR_TOP row (the sweeps' chains) and the camera keyframes; the rest is dropped here
    sd_shown = f"{shown}/sample_data.json"
    cols: dict[str, list] = {k: [] for k in ("col", "token", "sample_token", "ego_pose_token", "filename", "prev",
                                             "timestamp", "key", "calib", "wh")}
    n_rows = 0
    for chunk in iter_rows(table_dir / "sample_data.json", sd_shown, "sample_data"):
        n_rows += len(chunk)
        sel, sel_col = [], []
        for r in chunk:
            col = calib_col.get(r.calibrated_sensor_token)
            if col is not None and (col == LIDAR_COL or r.is_key_frame):
                sel.append(r)
                sel_col.append(col)
        for k in ("token", "sample_token", "ego_pose_token", "filename", "prev"):
            cols[k] += raw_strings(sel, k, sd_shown)
        cols["col"] += sel_col
        cols["timestamp"] += [r.timestamp for r in sel]
        cols["key"] += [r.is_key_frame for r in sel]
        cols["calib"] += [calib_pos[r.calibrated_sensor_token] for r in sel]
        cols["wh"] += [(r.width, r.height) for r in sel]
        del sel, chunk
    n_kept = len(cols["col"])
    say.step(f"{n_rows} sample_data rows, {n_kept} kept")
    row_of = {t: i for i, t in enumerate(cols["token"])}
    sample_sd = np.full((len(samples), len(CHANNELS)), NO_ROW, np.int32)
    sd_prev = np.full(n_kept, NO_ROW, np.int32)
    dangling_prev = {}
    for i, (col, key, stok, prev) in enumerate(zip(cols["col"], cols["key"], cols["sample_token"], cols["prev"])):
        if key:
            s = sample_pos.get(stok)
            if s is not None:
                sample_sd[s, col] = i
        if col == LIDAR_COL and prev:
            j = row_of.get(prev)
            if j is None:
                sd_prev[i] = DANGLING
                dangling_prev[str(i)] = prev
            else:
                sd_prev[i] = j
    del row_of
    want: dict[str, list[int]] = {}
    for i, t in enumerate(cols["ego_pose_token"]):
        want.setdefault(t, []).append(i)
    sd_pose = np.full((n_kept, 7), np.nan)
    for chunk in iter_rows(table_dir / "ego_pose.json", f"{shown}/ego_pose.json", "ego_pose"):
        hit = [p for p in chunk if p.token in want]
        if hit:
            vals = raw_poses(hit, f"{shown}/ego_pose.json")
            for p, v in zip(hit, vals):
                sd_pose[want[p.token]] = v
    say.step("ego poses")
    ann, ann_meta = boxes.build(table_dir, shown, sample_pos, [s.timestamp for s in samples])
    for k in boxes.STRINGS:
        ann[k] = Strings.of(ann[k])
    if len(ann["ann_box"]):
        say.step(f"{len(ann['ann_box'])} boxes")
    index = TableIndex(
        meta={
            "scenes": [[s.token, s.name, s.description, s.nbr_samples, s.first_sample_token, s.log_token] for s in scenes],
            "scene_problems": problems,
            "samples": [s.token for s in samples],
            "calib_tokens": [c.token for c in calib],
            "calib_channels": [sensors.get(c.sensor_token, "") for c in calib],
            "dangling_prev": dangling_prev,
            **ann_meta,
        },
        sample_scene=sample_scene,
        sample_sd=sample_sd,
        scene_chain=scene_chain,
        scene_chain_offsets=offsets,
        sd_token=Strings.of(cols["token"]),
        sd_filename=Strings.of(cols["filename"]),
        sd_timestamp=np.array(cols["timestamp"], np.int64),
        sd_calib=np.array(cols["calib"], np.int32),
        sd_pose=sd_pose,
        sd_prev=sd_prev,
        sd_key=np.array(cols["key"], bool),
        sd_wh=np.array(cols["wh"], np.int32).reshape(-1, 2),
        calib_pose=calib_pose,
        calib_K=calib_K,
        **ann,
    )
    return index


# --- the cache --------------------------------------------------------------------------------
def table_stats(table_dir: Path) -> dict[str, list[int] | None]:
    out = {}
    for t in TABLES:
        try:
            st = os.stat(table_dir / f"{t}.json")
            out[t] = [st.st_size, st.st_mtime_ns]
        except OSError:
            out[t] = None
    return out


def cache_path(table_dir: Path) -> Path:
    key = hashlib.sha256(str(table_dir.resolve()).encode()).hexdigest()[:24]
    return cache_dir() / f"{key}.idx"


def save(path: Path, index: TableIndex, stats: dict, table_dir: Path) -> None:
    """Write the index atomically: a temporary file in the same folder, renamed into place."""
    source = str(table_dir.resolve())
    checked_file.write_arrays(path, MAGIC, {"format": FORMAT, "tables": stats, "table_dir": source, "source": source,
                                            "dataset": str(Path(source).parent), "meta": index.meta}, index.parts())


def load(path: Path, stats: dict, table_dir: Path) -> TableIndex | None:
    """The cached index, or None when it is absent, for other tables, or damaged in any way."""
    got = checked_file.read_arrays(path, MAGIC, {"format": FORMAT, "tables": stats, "table_dir": str(table_dir.resolve())})
    if got is None:
        return None
    header, parts = got
    try:
        return TableIndex.from_parts(header["meta"], parts)
    except (ValueError, KeyError, TypeError):
        return None


def open_index(table_dir: Path, shown: str, cache: bool | None = None) -> TableIndex:
    """The index of ``table_dir``: from the cache when it matches the tables, else built (and
    cached when ``cache`` is True, or None and the tables are large)."""
    stats = table_stats(table_dir)
    size = sum(s[0] for s in stats.values() if s)
    use = cache if cache is not None else size >= AUTO_CACHE_BYTES
    path = cache_path(table_dir) if use else None
    if path is not None:
        index = load(path, stats, table_dir)
        if index is not None:
            caches.touch(path)
            return index
    index = build_index(table_dir, shown, progress=size >= AUTO_CACHE_BYTES, cached=path is not None)
    if path is not None and table_stats(table_dir) == stats:  # tables changed meanwhile: do not cache
        caches.prune_once()
        try:
            save(path, index, stats, table_dir)
        except (OSError, DataError) as e:  # DataError: occmodel.runtime.atomic could not write (full disk, read-only)
            caches.warn_unwritable("table index", path, e)  # it only costs the next open its speed
    return index
