"""The embedded set's 3D boxes and OpenOcc v2 flow, read back from the files and tables alone.

Every figure here is re-derived from the nuScenes devkit's definitions (box_velocity's central
difference, points_in_box, the sensor -> ego -> global chain), never taken from the generator.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from occmodel import geometry as G

TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "category", "attribute",
          "visibility", "instance", "sample_annotation")
# nuScenes category -> the OpenOcc v2 class its voxels carry (OpenOcc v2: 0 car ... 9 barrier).
OPENOCC_OF = {"vehicle.car": 0, "vehicle.truck": 1, "vehicle.trailer": 2, "vehicle.bus.rigid": 3,
              "vehicle.construction": 4, "vehicle.bicycle": 5, "vehicle.motorcycle": 6, "human.pedestrian.adult": 7,
              "movable_object.trafficcone": 8, "movable_object.barrier": 9}
GROUND_OPENOCC = (10, 11, 12, 13)  # driveable_surface, other_flat, sidewalk, terrain
FREE_OPENOCC = 16
HALF_DIAG = 0.2 * np.sqrt(2)  # a voxel touching a box has its centre within this of the box in x/y


@pytest.fixture(scope="module")
def db(small_dataset):
    root = Path(small_dataset)
    tabs = {n: json.loads((root / "v1.0-mini" / f"{n}.json").read_text()) for n in TABLES}
    return root, tabs, {n: {r["token"]: r for r in t} for n, t in tabs.items()}


def _box_velocity(index, ann_token: str, max_time_diff: float = 1.5) -> np.ndarray:
    """nuScenes devkit NuScenes.box_velocity, restated from its definition."""
    cur = index["sample_annotation"][ann_token]
    has_prev, has_next = cur["prev"] != "", cur["next"] != ""
    if not (has_prev or has_next):
        return np.full(3, np.nan)
    first = index["sample_annotation"][cur["prev"]] if has_prev else cur
    last = index["sample_annotation"][cur["next"]] if has_next else cur
    dt = 1e-6 * (index["sample"][last["sample_token"]]["timestamp"] - index["sample"][first["sample_token"]]["timestamp"])
    if has_prev and has_next:
        max_time_diff *= 2
    if dt > max_time_diff:
        return np.full(3, np.nan)
    return (np.array(last["translation"]) - np.array(first["translation"])) / dt


def _keyframes(root, tabs, index):
    """Per keyframe: (sample, LIDAR_TOP sample_data, ego -> global 4x4, its annotations, openocc labels)."""
    lidar = {}
    for r in tabs["sample_data"]:
        cs = index["calibrated_sensor"][r["calibrated_sensor_token"]]
        if r["is_key_frame"] and index["sensor"][cs["sensor_token"]]["channel"] == "LIDAR_TOP":
            lidar[r["sample_token"]] = r
    anns = {}
    for a in tabs["sample_annotation"]:
        anns.setdefault(a["sample_token"], []).append(a)
    scene_name = {s["token"]: s["name"] for s in tabs["scene"]}
    for s in tabs["sample"]:
        sd = lidar[s["token"]]
        pose = index["ego_pose"][sd["ego_pose_token"]]
        ego = G.make_transform(pose["translation"], pose["rotation"])
        with np.load(root / "openocc_v2" / scene_name[s["scene_token"]] / s["token"] / "labels.npz",
                     allow_pickle=False) as z:
            labels = {k: z[k] for k in z.files}
        yield s, sd, ego, anns.get(s["token"], []), labels


def _in_box(points_global: np.ndarray, ann: dict, grow_xy: float = 0.0, grow_z: float = 0.0) -> np.ndarray:
    """The devkit's points_in_box (faces included), the box grown by the margins given."""
    R = G.quat_to_matrix(ann["rotation"])
    local = (points_global - np.array(ann["translation"])) @ R  # box frame: x along its length
    w, l, h = ann["size"]
    return ((np.abs(local[:, 0]) <= l / 2 + grow_xy) & (np.abs(local[:, 1]) <= w / 2 + grow_xy)
            & (np.abs(local[:, 2]) <= h / 2 + grow_z))


def test_the_box_tables_follow_the_devkit_schema_and_chain_in_time(db):
    _, tabs, index = db
    assert tabs["sample_annotation"] and tabs["instance"]
    fields = {"token", "sample_token", "instance_token", "visibility_token", "attribute_tokens", "translation",
              "size", "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts"}
    for a in tabs["sample_annotation"]:
        assert set(a) == fields
        assert a["sample_token"] in index["sample"] and a["instance_token"] in index["instance"]
        assert a["visibility_token"] in index["visibility"]
        assert all(t in index["attribute"] for t in a["attribute_tokens"])
        assert min(a["size"]) > 0 and abs(np.linalg.norm(a["rotation"]) - 1) < 1e-9
        assert a["num_radar_pts"] == 0  # no radar on the rig
    names = {r["name"] for r in tabs["category"]}
    assert {"vehicle.car", "human.pedestrian.adult", "movable_object.barrier"} <= names
    for inst in tabs["instance"]:
        assert inst["category_token"] in index["category"]
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            chain.append(index["sample_annotation"][tok])
            tok = chain[-1]["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1]["token"] == inst["last_annotation_token"]
        assert {a["instance_token"] for a in chain} == {inst["token"]}
        times = [index["sample"][a["sample_token"]]["timestamp"] for a in chain]
        assert times == sorted(times) and len(set(times)) == len(times)
        for a, b in zip(chain, chain[1:]):
            assert b["prev"] == a["token"]
    assert sum(len(i) for i in [tabs["sample_annotation"]]) == sum(i["nbr_annotations"] for i in tabs["instance"])


def test_flow_inside_each_box_is_its_box_velocity_in_the_ego_axes_and_zero_outside_every_box(db):
    root, tabs, index = db
    centres = G.grid_centers().reshape(-1, 3).astype(np.float64)
    checked = moving = own_total = inside_total = 0
    for s, _, ego, anns, lab in _keyframes(root, tabs, index):
        sem, flow = lab["semantics"].reshape(-1), lab["flow"].reshape(-1, 2)
        assert lab["semantics"].dtype == np.uint8 and lab["flow"].dtype == np.float32
        assert lab["flow"].shape == (200, 200, 16, 2)
        world = G.transform_points(ego, centres)
        covered = np.zeros(len(centres), bool)
        R_ego = ego[:3, :3]
        for a in anns:
            covered |= _in_box(world, a, HALF_DIAG, 0.2)
            v = _box_velocity(index, a["token"])
            cat = index["category"][index["instance"][a["instance_token"]]["category_token"]]["name"]
            # The box stands on the ground: the ground layer's voxel centres touch its bottom face.
            inside = _in_box(world, a) & (sem != FREE_OPENOCC) & ~np.isin(sem, GROUND_OPENOCC)
            if not np.isfinite(v[0]) or not inside.any():
                continue
            v_ego = (R_ego.T @ v)[:2]  # the global velocity along the keyframe's ego x and y
            err = np.linalg.norm(flow[inside] - v_ego, axis=1)
            assert np.median(err) <= 0.2, (s["token"], cat, v_ego, np.median(err))
            if cat in OPENOCC_OF:
                # The box holds its object (a trailer's box also holds the tractor coupled under its front).
                own = np.isin(sem[inside], OPENOCC_OF[cat])
                assert own.any(), cat
                own_total += int(own.sum())
                inside_total += len(own)
            checked += 1
            moving += int(np.hypot(*v_ego) > 1.0)
        assert not np.any(flow[~covered]), s["token"]  # the static world and unboxed space: 0
    assert checked >= 20 and moving >= 5, (checked, moving)
    assert own_total >= 0.9 * inside_total, (own_total, inside_total)


def test_every_object_voxel_lies_in_a_box_of_its_keyframe(db):
    root, tabs, index = db
    centres = G.grid_centers().reshape(-1, 3).astype(np.float64)
    n_obj = 0
    for s, _, ego, anns, lab in _keyframes(root, tabs, index):
        sem = lab["semantics"].reshape(-1)
        objects = sem <= 9  # car ... barrier: the classes nuScenes boxes
        world = G.transform_points(ego, centres[objects])
        covered = np.zeros(len(world), bool)
        for a in anns:
            covered |= _in_box(world, a, HALF_DIAG, 0.2)
        assert covered.all(), (s["token"], int((~covered).sum()))
        n_obj += int(objects.sum())
    assert n_obj > 1000


def test_num_lidar_pts_counts_the_keyframe_sweep_inside_each_box(db):
    root, tabs, index = db
    exact = total = big = 0
    for s, sd, ego, anns, _ in _keyframes(root, tabs, index):
        pts = np.fromfile(root / sd["filename"], dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
        cs = index["calibrated_sensor"][sd["calibrated_sensor_token"]]
        glob = G.transform_points(ego @ G.make_transform(cs["translation"], cs["rotation"]), pts)
        for a in anns:
            n = int(_in_box(glob, a).sum())
            assert abs(n - a["num_lidar_pts"]) <= 1, (a["token"], n, a["num_lidar_pts"])
            exact += n == a["num_lidar_pts"]
            total += 1
            big += n >= 50
    assert exact >= 0.98 * total and big >= 10, (exact, total, big)
