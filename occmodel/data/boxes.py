"""nuScenes' 3D boxes: the annotation tables indexed by sample, and one keyframe's boxes in its ego frame.

Tables (the devkit's schema): ``sample_annotation`` (a box in the global frame per object and
keyframe, linked to its neighbours in time by ``prev`` / ``next``), ``instance`` (the object: its
category), ``category`` and ``attribute`` (names), ``visibility`` (the tokens '1'..'4'). A version
folder without ``sample_annotation.json``, or with an empty one, has no boxes; that is not an error.

Each box's velocity is the devkit's ``NuScenes.box_velocity``, computed once while indexing: the
central difference of the previous and next annotations' translations over their samples'
timestamps (one-sided at either end of an instance's track), NaN for an annotation with neither
neighbour or whose neighbours are more than ``MAX_TIME_DIFF`` s apart (twice that for a central
difference). :func:`frame_boxes` moves boxes and velocities into the keyframe's ego frame at its LiDAR
timestamp, as the devkit's ``get_sample_data`` does (translate by minus the ego pose, rotate by its
inverse).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occmodel.data.frame import Box
from occmodel.data.rows import iter_rows
from occmodel.geometry import quat_to_matrix

TABLES = ("sample_annotation", "instance", "category", "attribute", "visibility")
ARRAYS = ("ann_offsets", "ann_category", "ann_attr_offsets", "ann_attrs", "ann_box", "ann_velocity", "ann_pts")
STRINGS = ("ann_token", "ann_instance", "ann_visibility")
MAX_TIME_DIFF = 1.5  # seconds, the devkit's default


def _rows(table_dir: Path, shown: str, table: str) -> list:
    path = table_dir / f"{table}.json"
    if not path.is_file():
        return []
    return [r for chunk in iter_rows(path, f"{shown}/{table}.json", table) for r in chunk]


def build(table_dir: Path, shown: str, sample_pos: dict[str, int], sample_time: list[int | None]) -> tuple[dict, dict]:
    """The annotation part of the table index: (arrays, meta); the string columns (``STRINGS``) as
    lists of str. Annotations are grouped by sample
    (``ann_offsets``: sample i's are rows ann_offsets[i]:ann_offsets[i+1]). A reference that does not
    resolve (an unknown instance, category, attribute, visibility, sample or neighbour) is kept as a
    problem of its sample's, said when that keyframe is read."""
    anns = _rows(table_dir, shown, "sample_annotation")
    n_samples = len(sample_time)
    problems: dict[str, str] = {}
    if not anns:
        return empty(n_samples), {"categories": [], "attributes": [], "box_problems": problems}
    where = f"{shown}/sample_annotation.json"
    instances = {r.token: r.category_token for r in _rows(table_dir, shown, "instance")}
    categories = _rows(table_dir, shown, "category")
    cat_pos = {r.token: i for i, r in enumerate(categories)}
    attributes = _rows(table_dir, shown, "attribute")
    attr_pos = {r.token: i for i, r in enumerate(attributes)}
    visibilities = {r.token for r in _rows(table_dir, shown, "visibility")}
    ann_pos = {a.token: i for i, a in enumerate(anns)}

    def problem(a, text: str) -> None:
        s = sample_pos.get(a.sample_token)
        if s is not None:
            problems.setdefault(str(s), f"{where}: row {a.token} {text}")

    owner = np.full(len(anns), -1, np.int64)
    category = np.full(len(anns), -1, np.int32)
    attr_lists: list[list[int]] = []
    box = np.empty((len(anns), 10), np.float64)
    velocity = np.full((len(anns), 3), np.nan)
    pts = np.empty((len(anns), 2), np.int32)
    for i, a in enumerate(anns):
        s = sample_pos.get(a.sample_token)
        owner[i] = -1 if s is None else s
        box[i] = (*a.translation, *a.size, *a.rotation)
        pts[i] = (a.num_lidar_pts, a.num_radar_pts)
        cat = instances.get(a.instance_token)
        if cat is None:
            problem(a, f"has instance_token {a.instance_token}, which is not in instance.json")
        elif cat not in cat_pos:
            problem(a, f"'s instance {a.instance_token} has category_token {cat}, which is not in category.json")
        else:
            category[i] = cat_pos[cat]
        bad = [t for t in a.attribute_tokens if t not in attr_pos]
        if bad:
            problem(a, f"has attribute token {bad[0]}, which is not in attribute.json")
        attr_lists.append([attr_pos[t] for t in a.attribute_tokens if t in attr_pos])
        if visibilities and a.visibility_token not in visibilities:
            problem(a, f"has visibility_token {a.visibility_token!r}, which is not in visibility.json")
        velocity[i] = _velocity(a, anns, ann_pos, sample_pos, sample_time, problem)
    kept = np.flatnonzero(owner >= 0)  # an annotation of an unknown sample belongs to no keyframe
    order = kept[np.argsort(owner[kept], kind="stable")]
    counts = np.bincount(owner[order], minlength=n_samples)
    offsets = np.zeros(n_samples + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    attr_offsets = np.zeros(len(order) + 1, np.int64)
    np.cumsum([len(attr_lists[i]) for i in order], out=attr_offsets[1:])
    arrays = {
        "ann_offsets": offsets,
        "ann_category": category[order],
        "ann_attr_offsets": attr_offsets,
        "ann_attrs": np.array([k for i in order for k in attr_lists[i]], np.int32),
        "ann_box": box[order],
        "ann_velocity": velocity[order],
        "ann_pts": pts[order],
        "ann_token": [anns[i].token for i in order],
        "ann_instance": [anns[i].instance_token for i in order],
        "ann_visibility": [anns[i].visibility_token for i in order],
    }
    meta = {"categories": [c.name for c in categories], "attributes": [a.name for a in attributes], "box_problems": problems}
    return arrays, meta


def _velocity(a, anns, ann_pos, sample_pos, sample_time, problem) -> np.ndarray:
    """The devkit's ``box_velocity`` (global frame, m/s) of annotation ``a``."""
    nan = np.full(3, np.nan)
    ends = []
    for link in (a.prev, a.next):
        if not link:
            ends.append(a)
            continue
        j = ann_pos.get(link)
        if j is None:
            problem(a, f"has prev/next {link}, which is not a sample_annotation token")
            return nan
        ends.append(anns[j])
    if not a.prev and not a.next:
        return nan
    times = []
    for e in ends:
        s = sample_pos.get(e.sample_token)
        t = None if s is None else sample_time[s]
        if t is None:
            problem(a, f"needs the timestamp of sample {e.sample_token} for its velocity, and sample.json has none")
            return nan
        times.append(t * 1e-6)
    dt = times[1] - times[0]
    limit = MAX_TIME_DIFF * (2 if a.prev and a.next else 1)
    if dt > limit or dt <= 0:  # too far apart for an estimate (the devkit's rule); <= 0: no estimate either
        return nan
    return (np.asarray(ends[1].translation, np.float64) - np.asarray(ends[0].translation, np.float64)) / dt


def empty(n_samples: int) -> dict:
    return {
        "ann_offsets": np.zeros(n_samples + 1, np.int64), "ann_category": np.zeros(0, np.int32),
        "ann_attr_offsets": np.zeros(1, np.int64), "ann_attrs": np.zeros(0, np.int32),
        "ann_box": np.zeros((0, 10)), "ann_velocity": np.zeros((0, 3)), "ann_pts": np.zeros((0, 2), np.int32),
        "ann_token": [], "ann_instance": [], "ann_visibility": [],
    }


def frame_boxes(index, sample: int, ego_to_global: np.ndarray) -> list[Box]:
    """The boxes of sample position ``sample`` in the ego frame whose pose is ``ego_to_global`` (4x4)."""
    lo, hi = int(index.ann_offsets[sample]), int(index.ann_offsets[sample + 1])
    if lo == hi:
        return []
    R, t = ego_to_global[:3, :3], ego_to_global[:3, 3]
    cats, attrs = index.meta["categories"], index.meta["attributes"]
    out = []
    for i in range(lo, hi):
        b = index.ann_box[i]
        center = R.T @ (b[:3] - t)
        rot = R.T @ quat_to_matrix(b[6:10])
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))  # where the box's length axis (its x) points, about ego z
        v = index.ann_velocity[i]
        vel = (R.T @ v)[:2] if np.isfinite(v).all() else np.full(2, np.nan)
        a0, a1 = int(index.ann_attr_offsets[i]), int(index.ann_attr_offsets[i + 1])
        out.append(Box(
            token=index.ann_token[i], instance_token=index.ann_instance[i], category=cats[int(index.ann_category[i])],
            center=center, size=b[3:6].copy(), yaw=yaw, velocity=vel,
            attributes=tuple(attrs[int(k)] for k in index.ann_attrs[a0:a1]), visibility=index.ann_visibility[i],
            num_lidar_pts=int(index.ann_pts[i, 0]), num_radar_pts=int(index.ann_pts[i, 1]),
        ))
    return out

