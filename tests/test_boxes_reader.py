"""Boxes read from nuScenes' annotation tables into Frame.boxes: the real keyframe's tables with
annotations written by hand, checked against the ego pose and the devkit's box_velocity recomputed here
from the JSON (the devkit's definitions, written out in this file)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from occmodel.data.nuscenes import NuScenes
from occmodel.runtime.errors import DataError

SAMPLE = "ca9a282c9e77460f8360f564131a8af5"


def quat_matrix(q):
    """pyquaternion's rotation_matrix for (w, x, y, z), written out."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]])


def tok(name: str) -> str:
    return (name.encode().hex() + "0" * 32)[:32]


@pytest.fixture
def root(real_nuscenes_root, tmp_path) -> Path:
    """A copy of the real keyframe's tables (its sensor files linked), to add annotations to."""
    out = tmp_path / "nuscenes"
    shutil.copytree(real_nuscenes_root / "v1.0-mini", out / "v1.0-mini")
    (out / "samples").symlink_to(real_nuscenes_root / "samples")
    return out


def load(root: Path, table: str) -> list:
    return json.loads((root / "v1.0-mini" / f"{table}.json").read_text())


def dump(root: Path, table: str, rows: list) -> None:
    (root / "v1.0-mini" / f"{table}.json").write_text(json.dumps(rows))


def lidar_pose(root: Path):
    """The ego pose of the keyframe's LIDAR_TOP sample_data, from the JSON."""
    sensors = {s["token"]: s["channel"] for s in load(root, "sensor")}
    calib = {c["token"]: sensors[c["sensor_token"]] for c in load(root, "calibrated_sensor")}
    sd = next(r for r in load(root, "sample_data")
              if r["sample_token"] == SAMPLE and r["is_key_frame"] and calib[r["calibrated_sensor_token"]] == "LIDAR_TOP")
    pose = next(p for p in load(root, "ego_pose") if p["token"] == sd["ego_pose_token"])
    return quat_matrix(pose["rotation"]), np.array(pose["translation"])


def ann(name, sample, instance, xyz, yaw, prev="", next="", attrs=(), vis="4", size=(1.9, 4.5, 1.6)):
    return {"token": tok(name), "sample_token": sample, "instance_token": tok(instance), "visibility_token": vis,
            "attribute_tokens": [tok(a) for a in attrs], "translation": list(xyz), "size": list(size),
            "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], "prev": prev and tok(prev), "next": next and tok(next),
            "num_lidar_pts": 42, "num_radar_pts": 3}


@pytest.fixture
def annotated(root):
    """Samples around the keyframe (times relative to it): S0 -2 s, S2 +0.5 s, S3 +1.6 s. Instances:
    car A (keyframe -> S2: one-sided), pedestrian B (S0 -> keyframe -> S2: central), cone C (alone),
    truck D (keyframe -> S3: 1.6 s apart, beyond the devkit's 1.5 s)."""
    samples = load(root, "sample")
    key = samples[0]
    t = key["timestamp"]
    R, e = lidar_pose(root)
    g = lambda dx, dy: e + R @ np.array([dx, dy, 0.5])  # noqa: E731 - a global point near the ego
    for name, dt in (("S0", -2_000_000), ("S2", 500_000), ("S3", 1_600_000)):
        samples.append({"token": tok(name), "timestamp": t + dt, "prev": "", "next": "", "scene_token": key["scene_token"]})
    dump(root, "sample", samples)
    rows = [
        ann("A1", SAMPLE, "A", g(10, 2), 0.3, next="A2", attrs=("moving",)),
        ann("A2", tok("S2"), "A", g(13, 3), 0.3, prev="A1", attrs=("moving",)),
        ann("B0", tok("S0"), "B", g(5, -6), 1.0, next="B1"),
        ann("B1", SAMPLE, "B", g(6, -5), 1.0, prev="B0", next="B2", attrs=("moving", "standing"), vis="2"),
        ann("B2", tok("S2"), "B", g(7, -3), 1.0, prev="B1"),
        ann("C1", SAMPLE, "C", g(-4, 8), -2.0),
        ann("D1", SAMPLE, "D", g(20, -10), 2.5, next="D2"),
        ann("D2", tok("S3"), "D", g(25, -10), 2.5, prev="D1"),
    ]
    dump(root, "sample_annotation", rows)
    cats = {"car": "vehicle.car", "ped": "human.pedestrian.adult", "cone": "movable_object.trafficcone", "truck": "vehicle.truck"}
    dump(root, "category", [{"token": tok(k), "name": v, "description": ""} for k, v in cats.items()])
    dump(root, "instance", [{"token": tok(i), "category_token": tok(c), "nbr_annotations": 0, "first_annotation_token": "",
                             "last_annotation_token": ""} for i, c in (("A", "car"), ("B", "ped"), ("C", "cone"), ("D", "truck"))])
    dump(root, "attribute", [{"token": tok(a), "name": n, "description": ""}
                             for a, n in (("moving", "vehicle.moving"), ("standing", "pedestrian.standing"))])
    dump(root, "visibility", [{"token": str(v), "level": lv, "description": ""} for v, lv in
                              ((1, "v0-40"), (2, "v40-60"), (3, "v60-80"), (4, "v80-100"))])
    return root, rows, {s["token"]: s["timestamp"] for s in samples}


def devkit_velocity(rows, times, token):
    """The devkit's NuScenes.box_velocity (max_time_diff 1.5 s), written from its definition."""
    by = {r["token"]: r for r in rows}
    cur = by[token]
    if not cur["prev"] and not cur["next"]:
        return np.full(3, np.nan)
    first = by[cur["prev"]] if cur["prev"] else cur
    last = by[cur["next"]] if cur["next"] else cur
    dt = 1e-6 * (times[last["sample_token"]] - times[first["sample_token"]])
    if dt > 1.5 * (2 if cur["prev"] and cur["next"] else 1):
        return np.full(3, np.nan)
    return (np.array(last["translation"]) - np.array(first["translation"])) / dt


def test_boxes_are_the_annotations_in_the_ego_frame(annotated):
    root, rows, times = annotated
    frame = NuScenes(root).frame(SAMPLE)
    R, e = lidar_pose(root)
    by = {b.token: b for b in frame.boxes}
    assert set(by) == {tok(n) for n in ("A1", "B1", "C1", "D1")}  # the keyframe's own, no other sample's
    for r in rows:
        if r["sample_token"] != SAMPLE:
            continue
        b = by[r["token"]]
        np.testing.assert_allclose(b.center, R.T @ (np.array(r["translation"]) - e), atol=1e-9)
        Rb = R.T @ quat_matrix(r["rotation"])
        assert math.isclose(math.cos(b.yaw), Rb[0, 0] / math.hypot(Rb[0, 0], Rb[1, 0]), abs_tol=1e-9)
        assert math.isclose(math.sin(b.yaw), Rb[1, 0] / math.hypot(Rb[0, 0], Rb[1, 0]), abs_tol=1e-9)
        np.testing.assert_array_equal(b.size, r["size"])
        v = devkit_velocity(rows, times, r["token"])
        np.testing.assert_allclose(b.velocity, (R.T @ v)[:2] if np.isfinite(v).all() else [np.nan, np.nan], atol=1e-9)
        assert b.instance_token == r["instance_token"] and (b.num_lidar_pts, b.num_radar_pts) == (42, 3)
    # the hand-set figures: car A moved (3, 1, 0) m in the ego's axes in 0.5 s; pedestrian B (2, 3) m in 2.5 s
    np.testing.assert_allclose(by[tok("A1")].velocity, [6.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(by[tok("B1")].velocity, [0.8, 1.2], atol=1e-9)
    assert np.isnan(by[tok("C1")].velocity).all() and np.isnan(by[tok("D1")].velocity).all()
    np.testing.assert_allclose(by[tok("A1")].center[:2], [10, 2], atol=1e-9)
    assert math.isclose(by[tok("A1")].yaw, 0.3 - math.atan2(R[1, 0], R[0, 0]), abs_tol=1e-2)  # ego roll/pitch are small
    assert by[tok("A1")].category == "vehicle.car" and by[tok("B1")].category == "human.pedestrian.adult"
    assert by[tok("B1")].attributes == ("vehicle.moving", "pedestrian.standing") and by[tok("B1")].visibility == "2"


def test_empty_or_missing_annotation_tables_give_no_boxes(root):
    assert NuScenes(root).frame(SAMPLE).boxes == []  # the real keyframe's tables: empty annotation tables
    for t in ("sample_annotation", "instance", "category", "attribute", "visibility"):
        (root / "v1.0-mini" / f"{t}.json").unlink()
    assert NuScenes(root).frame(SAMPLE).boxes == []


def test_a_malformed_annotation_row_is_one_line_naming_it(annotated):
    root, rows, _ = annotated
    del rows[0]["translation"]
    dump(root, "sample_annotation", rows)
    with pytest.raises(DataError) as e:
        NuScenes(root).frame(SAMPLE)
    msg = str(e.value)
    assert "sample_annotation.json" in msg and tok("A1") in msg and "translation" in msg and "\n" not in msg


@pytest.mark.parametrize("field, value, says", [
    ("instance_token", "f" * 32, "instance.json"),
    ("attribute_tokens", ["e" * 32], "attribute.json"),
    ("visibility_token", "7", "visibility.json"),
    ("next", "d" * 32, "not a sample_annotation token"),
])
def test_a_dangling_reference_is_one_line_when_its_keyframe_is_read(annotated, field, value, says):
    root, rows, _ = annotated
    rows[5][field] = value  # C1, on the keyframe
    dump(root, "sample_annotation", rows)
    ds = NuScenes(root)
    assert ds.scenes  # the rest of the dataset still opens
    with pytest.raises(DataError) as e:
        ds.frame(SAMPLE)
    assert says in str(e.value) and tok("C1") in str(e.value) and "\n" not in str(e.value)
