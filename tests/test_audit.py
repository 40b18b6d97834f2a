"""The label audit finds faults planted into copies of the small synthetic dataset: each test writes known
voxels into a copy (labels cleared where the LiDAR hit, labels in the air, car voxels far from every box,
static voxels on a moving box's path, labels outside both masks, mask_camera flipped) and requires the audit
to flag at least 95 % of them with no more than 5 % false alarms, both counted against the set the test wrote.

Where the synthetic world itself gives a check thousands of flags (it labels every surface it builds,
seen or not: docs/audit.md), the test first makes the copy clean for that check by its own computation,
written here, and plants the fault into that."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from occmodel.data.nuscenes import NuScenes
from occmodel.pipeline.audit import audit_items
from occmodel.pipeline.frames import scene_items

GRID_MIN = np.array([-40.0, -40.0, -1.0])
SHAPE = (200, 200, 16)
FREE, CAR, MANMADE = 17, 4, 15
MOVABLE = [2, 3, 4, 5, 6, 7, 9, 10]  # bicycle, bus, car, construction_vehicle, motorcycle, pedestrian, trailer, truck


# --- the copy and its files ------------------------------------------------------------------------
def copy_of(src: Path, dst: Path) -> Path:
    """Tables, labels and split copied (they are changed), camera and LiDAR files linked."""
    dst.mkdir()
    for name in ("v1.0-mini", "gts"):
        shutil.copytree(src / name, dst / name)
    shutil.copy(src / "annotations.json", dst / "annotations.json")
    for name in ("samples", "sweeps"):
        (dst / name).symlink_to(src / name)
    return dst


def labels_file(root: Path, scene: str, token: str) -> Path:
    return root / "gts" / scene / token / "labels.npz"


def read(root: Path, scene: str, token: str) -> dict:
    with np.load(labels_file(root, scene, token)) as z:
        return {k: z[k].copy() for k in ("semantics", "mask_lidar", "mask_camera")}


def write(root: Path, scene: str, token: str, arrays: dict) -> None:
    np.savez_compressed(labels_file(root, scene, token), **arrays)


def keyframe_returns(frame) -> np.ndarray:
    """(200,200,16) returns per voxel of the keyframe's own sweep, voxelised here."""
    xyz = frame.points_ego()
    ijk = np.floor((xyz - GRID_MIN) / 0.4).astype(int)
    ok = np.all((ijk >= 0) & (ijk < SHAPE), axis=1)
    counts = np.zeros(SHAPE, int)
    np.add.at(counts, tuple(ijk[ok].T), 1)
    return counts


def grow(vol: np.ndarray, r: int) -> np.ndarray:
    """``vol`` grown by ``r`` voxels in x, y and z (a cube), by brute force over the offsets."""
    out = np.zeros_like(vol, bool)
    idx = np.argwhere(vol)
    for d in np.ndindex(2 * r + 1, 2 * r + 1, 2 * r + 1):
        p = idx + np.array(d) - r
        ok = np.all((p >= 0) & (p < SHAPE), axis=1)
        out[tuple(p[ok].T)] = True
    return out


def centres(shape=SHAPE) -> np.ndarray:
    ii, jj, kk = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    return GRID_MIN + (np.stack([ii, jj, kk], -1) + 0.5) * 0.4


def flagged(root: Path, scene: str, check: str) -> dict[str, set | None]:
    """sample token -> the voxels the audit flags for ``check`` (None: not available)."""
    ds = NuScenes(root)
    out = {}
    for a in audit_items(ds, scene_items(ds, scene), (check,)):
        r = a.results[check]
        out[a.sample_token] = None if r is None else set(map(tuple, r.voxels.tolist()))
    return out


def planted_are_found(copy: Path, scene: str, token: str, arr: dict, planted: np.ndarray, check: str) -> None:
    """Write the keyframe's labels with ``planted`` (a grid mask, or (N, 3) voxel indices) in them; the audit's
    ``check`` must find them."""
    write(copy, scene, token, arr)
    ijk = np.argwhere(planted) if planted.dtype == bool else planted
    assert_found(set(map(tuple, ijk.tolist())), flagged(copy, scene, check)[token])


def assert_found(planted: set, got: set) -> None:
    assert len(planted) >= 100, "the test must plant enough voxels to measure 95 % and 5 %"
    found = len(planted & got) / len(planted)
    false_alarms = len(got - planted) / len(planted)
    assert found >= 0.95, f"found {found:.1%} of {len(planted)} planted voxels"
    assert false_alarms <= 0.05, f"{len(got - planted)} flagged voxels were not planted ({false_alarms:.1%} of {len(planted)})"


@pytest.fixture
def copy(small_dataset, tmp_path) -> Path:
    return copy_of(small_dataset, tmp_path / "data")


def first_scene(root: Path):
    ds = NuScenes(root)
    scene = ds.scenes[0].name
    return ds, scene, ds.sample_tokens(scene)


# --- annotation tables written by hand ---------------------------------------------------------------
def tok(name: str) -> str:
    return (name.encode().hex() + "0" * 32)[:32]


def write_boxes(root: Path, boxes: list[tuple[str, str, str, np.ndarray, float]]) -> None:
    """sample_annotation rows for ``boxes`` (name, sample token, instance, global centre, global yaw), a car
    each (1.9 x 4.5 x 1.5 m), each instance's annotations chained in the order given."""
    by_instance: dict[str, list[str]] = {}
    for name, _, inst, _, _ in boxes:
        by_instance.setdefault(inst, []).append(name)
    rows = []
    for name, sample, inst, xyz, yaw in boxes:
        chain = by_instance[inst]
        k = chain.index(name)
        rows.append({"token": tok(name), "sample_token": sample, "instance_token": tok(inst), "visibility_token": "4",
                     "attribute_tokens": [], "translation": [float(v) for v in xyz], "size": [1.9, 4.5, 1.5],
                     "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
                     "prev": tok(chain[k - 1]) if k > 0 else "", "next": tok(chain[k + 1]) if k + 1 < len(chain) else "",
                     "num_lidar_pts": 10, "num_radar_pts": 0})
    v = root / "v1.0-mini"
    (v / "sample_annotation.json").write_text(json.dumps(rows))
    (v / "category.json").write_text(json.dumps([{"token": tok("car"), "name": "vehicle.car", "description": ""}]))
    (v / "instance.json").write_text(json.dumps([{"token": tok(i), "category_token": tok("car"), "nbr_annotations": len(c),
                                                  "first_annotation_token": tok(c[0]), "last_annotation_token": tok(c[-1])}
                                                 for i, c in by_instance.items()]))
    (v / "attribute.json").write_text("[]")
    (v / "visibility.json").write_text(json.dumps([{"token": "4", "level": "v80-100", "description": ""}]))


def ego_point(frame, x: float, y: float, z: float) -> np.ndarray:
    return (frame.ego_to_global_lidar @ np.array([x, y, z, 1.0]))[:3]


def ego_yaw(frame) -> float:
    T = frame.ego_to_global_lidar
    return math.atan2(T[1, 0], T[0, 0])


# --- the planted faults ------------------------------------------------------------------------------
def near_a_box(frame, reach: float) -> np.ndarray:
    """(200,200,16) bool: voxel centres within ``reach`` metres of a box's footprint (any height)."""
    c = centres()
    out = np.zeros(SHAPE, bool)
    for b in frame.boxes:
        d = c[..., :2] - b.center[:2]
        u = np.cos(b.yaw) * d[..., 0] + np.sin(b.yaw) * d[..., 1]
        v = -np.sin(b.yaw) * d[..., 0] + np.cos(b.yaw) * d[..., 1]
        out |= (np.abs(u) <= b.size[1] / 2 + reach) & (np.abs(v) <= b.size[0] / 2 + reach)
    return out


def test_missing_labels_where_the_lidar_hit_are_found(copy):
    ds, scene, tokens = first_scene(copy)
    token = tokens[1]
    frame = ds.frame(token, with_image=False)
    assert frame.boxes, "the synthetic tables annotate their traffic"
    hits = keyframe_returns(frame)
    arr = read(copy, scene, token)
    away = np.hypot(centres()[..., 0], centres()[..., 1]) > 5.0  # clear of the ego vehicle's own body
    # occupied, at least two returns of the keyframe itself, and away from the boxes (whose moving objects'
    # returns are not the static world)
    planted = (arr["semantics"] != FREE) & (hits >= 2) & away & ~near_a_box(frame, 1.0)
    arr["semantics"][planted] = FREE
    planted_are_found(copy, scene, token, arr, planted, "missing")


def test_labels_in_the_air_with_no_return_near_them_are_unsupported(copy):
    ds, scene, tokens = first_scene(copy)
    # Clean copy: the generator labels every surface it builds, also far ground between the LiDAR's rings; keep
    # the labels that a return of their own keyframe lies within one voxel of (all the audit's evidence holds).
    for t in tokens:
        arr = read(copy, scene, t)
        seen = grow(keyframe_returns(ds.frame(t, with_image=False)) > 0, 1)
        arr["semantics"][~seen] = FREE
        write(copy, scene, t, arr)
    token = tokens[2]
    arr = read(copy, scene, token)
    hits = keyframe_returns(ds.frame(token, with_image=False)) > 0
    k = np.arange(16)[None, None, :]
    air = (arr["mask_lidar"] > 0) & ~grow(arr["semantics"] != FREE, 2) & ~grow(hits, 2) & (k >= 9)  # z >= 2.6 m
    planted = np.zeros(SHAPE, bool)
    planted[tuple(np.argwhere(air)[:400].T)] = True
    arr["semantics"][planted] = MANMADE
    planted_are_found(copy, scene, token, arr, planted, "unsupported")


def test_labels_outside_both_masks_are_found(copy):
    ds, scene, tokens = first_scene(copy)
    token = tokens[0]
    arr = read(copy, scene, token)
    lidar, cam = arr["mask_lidar"] > 0, arr["mask_camera"] > 0
    arr["semantics"][~lidar & ~cam] = FREE  # clean copy: the synthetic world labels unseen back faces
    free_unseen = np.argwhere((arr["semantics"] == FREE) & ~lidar & ~cam)
    pick = free_unseen[np.random.default_rng(0).choice(len(free_unseen), 500, replace=False)]
    arr["semantics"][tuple(pick.T)] = MANMADE
    planted_are_found(copy, scene, token, arr, pick, "unobserved")


def test_mask_camera_flipped_against_the_visibility_rule_is_found(copy):
    ds, scene, tokens = first_scene(copy)
    token = tokens[1]
    arr = read(copy, scene, token)
    rng = np.random.default_rng(1)
    on, off = np.argwhere(arr["mask_camera"] > 0), np.argwhere(arr["mask_camera"] == 0)
    flips = np.concatenate([on[rng.choice(len(on), 200, replace=False)], off[rng.choice(len(off), 200, replace=False)]])
    arr["mask_camera"][tuple(flips.T)] ^= 1
    planted_are_found(copy, scene, token, arr, flips, "mask_camera")


def test_car_voxels_far_from_every_box_are_outside_box(copy):
    ds, scene, tokens = first_scene(copy)
    token = tokens[1]
    frame = ds.frame(token, with_image=False)
    for t in tokens:  # clean copy: the synthetic traffic carries no annotations, so no movable labels
        arr = read(copy, scene, t)
        arr["semantics"][np.isin(arr["semantics"], MOVABLE)] = FREE
        write(copy, scene, t, arr)
    # one parked car, annotated, 12 m ahead of the ego on its own axis
    write_boxes(copy, [("P", token, "parked", ego_point(frame, 12.0, 0.0, 0.75), ego_yaw(frame))])
    arr = read(copy, scene, token)
    c = centres()
    in_box = (np.abs(c[..., 0] - 12.0) < 2.0) & (np.abs(c[..., 1]) < 0.8) & (c[..., 2] > 0.1) & (c[..., 2] < 1.4)
    far = (c[..., 0] > 20.0) & (c[..., 0] < 24.0) & (np.abs(c[..., 1] + 6.0) < 1.0) & (c[..., 2] > 0.1) & (c[..., 2] < 1.4)
    assert in_box.sum() > 50 and far.sum() > 100
    arr["semantics"][in_box] = CAR  # inside its box: not a fault
    arr["semantics"][far] = CAR  # 8 m from it and from every other box: the fault
    write(copy, scene, token, arr)
    got = flagged(copy, scene, "outside_box")
    assert_found(set(map(tuple, np.argwhere(far).tolist())), got[token])


def test_static_voxels_along_a_moving_box_path_are_a_trail(copy):
    ds, scene, tokens = first_scene(copy)
    last = ds.frame(tokens[2], with_image=False)
    # a car driving along the last keyframe's x axis at 12 m/s: at x = 8, 14, 20 m on keyframes 0, 1, 2
    write_boxes(copy, [(f"M{k}", t, "mover", ego_point(last, x, 0.0, 0.75), ego_yaw(last))
                       for k, (t, x) in enumerate(zip(tokens, (8.0, 14.0, 20.0)))])
    arr = read(copy, scene, tokens[2])
    c = centres()
    # inside every placement's footprint and height (not the ground under it), short of where the box is now
    path = (c[..., 0] > 6.0) & (c[..., 0] < 17.0) & (np.abs(c[..., 1]) < 0.8) & (c[..., 2] > 0.3) & (c[..., 2] < 1.4)
    assert (arr["semantics"][path] == FREE).all(), "the path must be free before the trail is planted"
    arr["semantics"][path] = MANMADE
    write(copy, scene, tokens[2], arr)
    got = flagged(copy, scene, "trail")
    assert_found(set(map(tuple, np.argwhere(path).tolist())), got[tokens[2]])


# --- without annotations, and the command ------------------------------------------------------------
def no_annotations(root: Path) -> Path:
    (root / "v1.0-mini" / "sample_annotation.json").write_text("[]")
    return root


def test_box_checks_are_not_available_without_annotations(copy):
    ds = NuScenes(no_annotations(copy))
    scene = ds.scenes[0].name
    audits = list(audit_items(ds, scene_items(ds, scene), ("outside_box", "trail", "unobserved")))
    assert len(audits) == len(ds.sample_tokens(scene))
    for a in audits:
        assert a.results["outside_box"] is None and a.results["trail"] is None
        assert a.results["unobserved"] is not None


def test_audit_command_ranks_the_faulty_keyframe_first_and_writes_its_voxels(copy, tmp_path):
    from occviz.cli import app

    ds, scene, tokens = first_scene(no_annotations(copy))
    token = tokens[1]
    arr = read(copy, scene, token)
    free_unseen = np.argwhere((arr["semantics"] == FREE) & (arr["mask_lidar"] == 0) & (arr["mask_camera"] == 0))
    pick = free_unseen[np.random.default_rng(2).choice(len(free_unseen), 30000, replace=False)]
    arr["semantics"][tuple(pick.T)] = MANMADE
    write(copy, scene, token, arr)
    out = tmp_path / "audit.json"
    r = CliRunner().invoke(app, ["audit", "--dataroot", str(copy), "--scene", scene, "--check", "unobserved",
                                 "--check", "outside_box", "--json", str(out), "--top", "2", "--by", "unobserved"])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["checks"] == ["outside_box", "unobserved"]
    assert doc["keyframes"][0]["sample_token"] == token  # worst first
    counts = [k["counts"]["unobserved"] for k in doc["keyframes"]]
    assert counts == sorted(counts, reverse=True) and doc["ranked_by"] == "unobserved"
    assert len(doc["keyframes"]) == len(tokens)
    first = doc["keyframes"][0]
    assert set(map(tuple, pick.tolist())) <= set(map(tuple, first["voxels"]["unobserved"]))
    assert first["counts"]["unobserved"] == len(first["voxels"]["unobserved"])
    assert first["counts"]["outside_box"] is None and "no annotations" in first["not_available"]["outside_box"]
    assert token in r.output and "not available (no annotations)" in r.output


@pytest.mark.parametrize("args, says", [(["--check", "nonsense"], "--check nonsense: unknown check"),
                                        (["--split", "val", "--scene", "scene-0001"], "give one of them"),
                                        (["--check", "missing", "--by", "trail"], "--by trail: rank by one of the checks run")])
def test_bad_audit_options_are_one_line(small_dataset, args, says):
    from occviz.cli import app

    r = CliRunner().invoke(app, ["audit", "--dataroot", str(small_dataset), *args])
    assert r.exit_code == 2
    assert says in r.output and "Traceback" not in r.output


def test_a_split_outside_the_choices_is_refused_by_the_parser(small_dataset):
    from conftest import refused_choice
    from occviz.cli import app

    refused_choice(CliRunner().invoke(app, ["audit", "--dataroot", str(small_dataset), "--split", "test"]),
                   "--split", "test", "train", "val")


def test_openocc_ground_truth_is_refused_in_one_line(small_dataset, tmp_path):
    from occviz.cli import app
    from openocc_util import openocc_copy

    root = openocc_copy(small_dataset, tmp_path / "openocc")
    r = CliRunner().invoke(app, ["audit", "--dataroot", str(root), "--scene", "scene-0001"])
    assert r.exit_code == 2
    assert "OpenOcc v2 ground truth; the label audit checks Occ3D's labels" in r.output and "Traceback" not in r.output
