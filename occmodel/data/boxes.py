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


class _Columns:
    """sample_annotation read a chunk at a time into columns: a chunk's row objects are dropped once
    read, so trainval's 1.2M rows never sit in memory as objects (about 1 KB each) all at once."""

    def __init__(self):
        self.token, self.instance, self.visibility, self.prev, self.next = [], [], [], [], []
        self.owner, self.box, self.pts, self.category, self.attrs, self.n_attrs = [], [], [], [], [], []

    def add(self, rows, sample_pos, instances, cat_pos, attr_pos, visibilities, problem) -> None:
        owner = [sample_pos.get(a.sample_token, -1) for a in rows]
        self.owner += owner
        self.token += [a.token for a in rows]
        self.instance += [a.instance_token for a in rows]
        self.visibility += [a.visibility_token for a in rows]
        self.prev += [a.prev for a in rows]
        self.next += [a.next for a in rows]
        self.box.append(np.array([(*a.translation, *a.size, *a.rotation) for a in rows], np.float64).reshape(-1, 10))
        self.pts.append(np.array([(a.num_lidar_pts, a.num_radar_pts) for a in rows], np.int32).reshape(-1, 2))
        cat_token = [instances.get(a.instance_token) for a in rows]
        category = [cat_pos.get(c, -1) if c is not None else -1 for c in cat_token]
        self.category += category
        for k in (k for k, c in enumerate(category) if c < 0):
            a = rows[k]
            if cat_token[k] is None:
                problem(owner[k], a.token, f"has instance_token {a.instance_token}, which is not in instance.json")
            else:
                problem(owner[k], a.token, f"'s instance {a.instance_token} has category_token {cat_token[k]}, which is not in category.json")
        for k, a in enumerate(rows):
            ids = [attr_pos.get(t, -1) for t in a.attribute_tokens]
            if -1 in ids:
                problem(owner[k], a.token, f"has attribute token {a.attribute_tokens[ids.index(-1)]}, which is not in attribute.json")
            self.attrs += ids
            self.n_attrs.append(len(ids))
            if visibilities and a.visibility_token not in visibilities:
                problem(owner[k], a.token, f"has visibility_token {a.visibility_token!r}, which is not in visibility.json")


def build(table_dir: Path, shown: str, sample_pos: dict[str, int], sample_time: list[int | None]) -> tuple[dict, dict]:
    """The annotation part of the table index: (arrays, meta); the string columns (``STRINGS``) as
    lists of str. Annotations are grouped by sample (``ann_offsets``: sample i's are rows
    ann_offsets[i]:ann_offsets[i+1]). A reference that does not resolve (an unknown instance, category,
    attribute, visibility, sample or neighbour) is kept as a problem of its sample's, said when that
    keyframe is read."""
    n_samples = len(sample_time)
    problems: dict[str, str] = {}
    path = table_dir / "sample_annotation.json"
    where = f"{shown}/sample_annotation.json"
    if not path.is_file():
        return empty(n_samples), {"categories": [], "attributes": [], "box_problems": problems}
    instances = {r.token: r.category_token for r in _rows(table_dir, shown, "instance")}
    categories = _rows(table_dir, shown, "category")
    cat_pos = {r.token: i for i, r in enumerate(categories)}
    attributes = _rows(table_dir, shown, "attribute")
    attr_pos = {r.token: i for i, r in enumerate(attributes)}
    visibilities = {r.token for r in _rows(table_dir, shown, "visibility")}

    def problem(sample: int, token: str, text: str) -> None:
        if sample >= 0:
            problems.setdefault(str(sample), f"{where}: row {token} {text}")

    cols = _Columns()
    for chunk in iter_rows(path, where, "sample_annotation"):
        cols.add(chunk, sample_pos, instances, cat_pos, attr_pos, visibilities, problem)
        del chunk
    if not cols.token:
        return empty(n_samples), {"categories": [], "attributes": [], "box_problems": problems}
    owner = np.array(cols.owner, np.int64)
    box = np.concatenate(cols.box)
    velocity = _velocities(cols, owner, box[:, :3], sample_time, problem)
    kept = np.flatnonzero(owner >= 0)  # an annotation of an unknown sample belongs to no keyframe
    order = kept[np.argsort(owner[kept], kind="stable")]
    counts = np.bincount(owner[order], minlength=n_samples)
    offsets = np.zeros(n_samples + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    n_attrs = np.array(cols.n_attrs, np.int64)
    attr_start = np.concatenate([[0], np.cumsum(n_attrs)])
    attr_offsets = np.concatenate([[0], np.cumsum(n_attrs[order])]).astype(np.int64)
    attrs = np.array(cols.attrs, np.int32)
    # each kept row's attributes, in the new order: its run of attrs, moved from where it started
    lens = n_attrs[order]
    picked = np.repeat(attr_start[order] - attr_offsets[:-1], lens) + np.arange(int(lens.sum()))
    arrays = {
        "ann_offsets": offsets,
        "ann_category": np.array(cols.category, np.int32)[order],
        "ann_attr_offsets": attr_offsets,
        "ann_attrs": attrs[picked],
        "ann_box": box[order],
        "ann_velocity": velocity[order],
        "ann_pts": np.concatenate(cols.pts)[order],
        "ann_token": [cols.token[i] for i in order],
        "ann_instance": [cols.instance[i] for i in order],
        "ann_visibility": [cols.visibility[i] for i in order],
    }
    meta = {"categories": [c.name for c in categories], "attributes": [a.name for a in attributes], "box_problems": problems}
    return arrays, meta


def _velocities(cols: _Columns, owner: np.ndarray, translation: np.ndarray, sample_time, problem) -> np.ndarray:
    """The devkit's ``box_velocity`` (global frame, m/s) of every annotation: (A,3), NaN where none."""
    n = len(cols.token)
    ann_pos = {t: i for i, t in enumerate(cols.token)}
    here = np.arange(n)
    ends = []
    for field, links in (("prev", cols.prev), ("next", cols.next)):
        pos = np.array([ann_pos.get(t, -1) if t else i for i, t in enumerate(links)], np.int64)
        for i in np.flatnonzero(pos < 0):
            problem(int(owner[i]), cols.token[i], f"has {field} {links[i]}, which is not a sample_annotation token")
        ends.append(pos)
    first, last = ends
    has_prev, has_next = first != here, last != here
    bad = (first < 0) | (last < 0)
    first, last = np.where(bad, here, first), np.where(bad, here, last)
    times = np.array([np.nan if t is None else t * 1e-6 for t in sample_time] + [np.nan], np.float64)  # [-1]: no sample
    t0, t1 = times[owner[first]], times[owner[last]]
    linked = (has_prev | has_next) & ~bad
    for i in np.flatnonzero(linked & ~(np.isfinite(t0) & np.isfinite(t1))):
        j = first[i] if not np.isfinite(t0[i]) else last[i]
        problem(int(owner[i]), cols.token[i], f"needs the timestamp of its neighbour {cols.token[j]}'s sample for its velocity; "
                                              "sample.json has none for it")
    dt = t1 - t0
    limit = MAX_TIME_DIFF * np.where(has_prev & has_next, 2.0, 1.0)
    # the devkit's rule: no estimate when the two annotations are too far apart; none either for dt <= 0
    ok = linked & np.isfinite(dt) & (dt > 0) & (dt <= limit)
    out = np.full((n, 3), np.nan)
    out[ok] = (translation[last[ok]] - translation[first[ok]]) / dt[ok, None]
    return out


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

