"""The content index (occmodel.pipeline.content) against counts made here from the files: np.load of the label
files, np.bincount, voxel centres and a pinhole projection of the tables' calibrations written in
tests/content_util.py; its boxes against annotations written by the test; and its cache."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from content_util import CAMS, NAMES, Tables, Truth
from occmodel.data.nuscenes import NuScenes
from occmodel.pipeline import content


@pytest.fixture(autouse=True)
def own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


@pytest.fixture
def copy(small_dataset, tmp_path) -> Path:
    """The small dataset's tables and labels copied (so a test may change them), the sensor files linked."""
    out = tmp_path / "data"
    out.mkdir()
    for name in ("v1.0-mini", "gts"):
        shutil.copytree(small_dataset / name, out / name)
    for name in ("samples", "sweeps", "annotations.json"):
        if (small_dataset / name).exists():
            (out / name).symlink_to(small_dataset / name)
    return out


def view(name: str) -> int:
    return content.VIEWS.index(name)


def test_voxel_counts_are_the_label_files_counted_by_class_band_camera_and_mask(small_dataset):
    idx = content.open_content(NuScenes(small_dataset), progress=None)
    t = Tables(small_dataset)
    truth = Truth(t)
    assert idx.sample_tokens == tuple(tok for _, _, tok in t.keyframes) and idx.classes == NAMES
    inside, outside = content.MASKS.index("inside"), content.MASKS.index("outside")
    near = content.BANDS.index("0-20m")
    for k in (0, len(t.keyframes) - 1):  # a keyframe of each scene
        scene, i, tok = t.keyframes[k]
        assert idx.scene_names[idx.scene[k]] == scene and idx.frame[k] == i and idx.has_gt[k]
        # every voxel of the grid, inside the mask: a plain bincount
        np.testing.assert_array_equal(idx.voxels[k, view("all"), :, inside].sum(0), truth.per_class(scene, tok))
        for cls in ("car", "driveable_surface", "manmade"):
            c = NAMES.index(cls)
            assert idx.voxels[k, view("all"), near, inside, c] == truth.count(scene, tok, cls, within=20)
            assert idx.voxels[k, view("all"), :, outside, c].sum() == truth.count(scene, tok, cls, outside=True)
            assert idx.voxels[k, view("any camera"), :2, inside, c].sum() == truth.count(scene, tok, cls, within=40, any_camera=True)
            for cam in ("CAM_FRONT", "CAM_BACK_LEFT"):
                assert idx.voxels[k, view(cam), near, inside, c] == truth.count(scene, tok, cls, within=20, camera=cam)
    assert (idx.voxels[:, view("CAM_FRONT")] > 0).any() and (idx.voxels[:, view("CAM_FRONT")] < idx.voxels[:, view("all")]).any()


def test_scene_text_and_timestamps_come_from_the_tables(small_dataset):
    idx = content.open_content(NuScenes(small_dataset), progress=None)
    t = Tables(small_dataset)
    assert [idx.scene_descriptions[s] for s in idx.scene] == [t.description[sc] for sc, _, _ in t.keyframes]
    assert list(idx.timestamp) == [t.sd[tok]["LIDAR_TOP"]["timestamp"] for _, _, tok in t.keyframes]


def test_a_changed_label_file_is_counted_again_alone_and_the_cache_serves_the_rest(copy, monkeypatch):
    ds = NuScenes(copy)
    first = content.open_content(ds, progress=None)
    assert content.cache_path(ds).is_file()
    t = Tables(copy)
    scene, _, tok = t.keyframes[1]
    path = copy / "gts" / scene / tok / "labels.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["semantics"][:, :, :] = np.where(arrays["semantics"] == NAMES.index("car"), NAMES.index("truck"), arrays["semantics"])
    np.savez_compressed(path, **arrays)
    read = []
    real = ds.occ.load
    monkeypatch.setattr(ds.occ, "load", lambda s, k: read.append(k) or real(s, k))
    again = content.open_content(ds, progress=None)
    assert read == [tok]  # the one file that changed, nothing else
    truth = Truth(t)
    np.testing.assert_array_equal(again.voxels[1, view("all"), :, 0].sum(0), truth.per_class(scene, tok))
    assert again.voxels[1, view("all"), :, 0, NAMES.index("car")].sum() == 0
    np.testing.assert_array_equal(np.delete(again.voxels, 1, 0), np.delete(first.voxels, 1, 0))
    read.clear()
    content.open_content(ds, progress=None)
    assert read == []  # unchanged since: the cache alone


def test_a_damaged_cache_is_rebuilt_not_read(copy):
    ds = NuScenes(copy)
    first = content.open_content(ds, progress=None)
    path = content.cache_path(ds)
    raw = bytearray(path.read_bytes())
    raw[-100] ^= 0xFF
    path.write_bytes(bytes(raw))
    again = content.open_content(ds, progress=None)
    np.testing.assert_array_equal(again.voxels, first.voxels)


def _ann(token, sample, instance, xyz, size=(1.9, 4.5, 1.6)):
    return {"token": token, "sample_token": sample, "instance_token": instance, "visibility_token": "4", "attribute_tokens": [],
            "translation": list(map(float, xyz)), "size": list(size), "rotation": [1.0, 0.0, 0.0, 0.0], "prev": "", "next": "",
            "num_lidar_pts": 5, "num_radar_pts": 0}


def write_boxes(root: Path, t: Tables, placed: dict[str, list[tuple[str, tuple[float, float]]]]) -> None:
    """sample_annotation / instance / category tables: per sample token, boxes (category, ego x, y) at z 0.5."""
    cats = sorted({c for boxes in placed.values() for c, _ in boxes})
    cat_tok = {c: f"{i:032x}" for i, c in enumerate(cats, 1)}
    rows, instances = [], []
    for tok, boxes in placed.items():
        R, e = t.ego_pose(tok)
        for n, (c, (x, y)) in enumerate(boxes):
            inst = f"{len(instances) + 100:032x}"
            instances.append({"token": inst, "category_token": cat_tok[c], "nbr_annotations": 1,
                              "first_annotation_token": "", "last_annotation_token": ""})
            rows.append(_ann(f"{len(rows) + 500:032x}", tok, inst, e + R @ np.array([x, y, 0.5])))
    d = root / "v1.0-mini"
    (d / "sample_annotation.json").write_text(json.dumps(rows))
    (d / "instance.json").write_text(json.dumps(instances))
    (d / "category.json").write_text(json.dumps([{"token": cat_tok[c], "name": c, "description": ""} for c in cats]))


PLACED = [("vehicle.car", (10.0, 0.5)), ("vehicle.car", (-25.0, 1.0)), ("human.pedestrian.adult", (3.0, -12.0)),
          ("vehicle.truck", (45.0, 20.0))]


def test_boxes_are_counted_by_category_band_and_camera(copy):
    t = Tables(copy)
    tok = t.keyframes[0][2]
    write_boxes(copy, t, {tok: PLACED})
    idx = content.open_content(NuScenes(copy), progress=None)
    assert set(idx.categories) == {"vehicle.car", "human.pedestrian.adult", "vehicle.truck"}
    xy = np.array([p for _, p in PLACED])
    centres = np.c_[xy, np.full(len(xy), 0.5)]
    seen = t.in_view(tok, centres)
    r = np.hypot(xy[:, 0], xy[:, 1])
    band = np.where(r < 20, 0, np.where(r < 40, 1, 2))
    for c, name in enumerate(idx.categories):
        mine = np.array([cat == name for cat, _ in PLACED])
        for b in range(3):
            assert idx.boxes[0, view("all"), b, c] == (mine & (band == b)).sum()
            assert idx.boxes[0, view("any camera"), b, c] == (mine & (band == b) & seen.any(1)).sum()
            for cam in CAMS:
                assert idx.boxes[0, view(cam), b, c] == (mine & (band == b) & seen[:, CAMS.index(cam)]).sum()
    assert idx.boxes[1:].sum() == 0
    # the car ahead is in CAM_FRONT's view, the one behind in CAM_BACK's: the projection decides, not the test's guess
    assert seen[0, CAMS.index("CAM_FRONT")] and seen[1, CAMS.index("CAM_BACK")]

