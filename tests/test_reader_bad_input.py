"""Broken datasets the readers must refuse with one line naming what is wrong."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from occmodel.runtime.errors import DataError
from occmodel.data.nuscenes import NuScenes
from occmodel.data.occ3d import load_labels
from conftest import run_cli



@pytest.fixture()
def root(small_dataset, tmp_path) -> Path:
    dst = tmp_path / "data"
    shutil.copytree(small_dataset, dst)
    return dst


@pytest.fixture()
def tables_only(small_dataset, tmp_path) -> Path:
    """Only the tables: enough for every check made while indexing, and quick to copy."""
    dst = tmp_path / "tables"
    shutil.copytree(small_dataset / "v1.0-mini", dst / "v1.0-mini")
    return dst


def load(root: Path, table: str) -> list[dict]:
    return json.loads((root / "v1.0-mini" / f"{table}.json").read_text())


def dump(root: Path, table: str, rows: list[dict]) -> None:
    (root / "v1.0-mini" / f"{table}.json").write_text(json.dumps(rows, indent=0))


def first_frame(root: Path):
    ds = NuScenes(root)
    return ds.frame(ds.sample_tokens(ds.scenes[0].name)[0])


def lidar_row(root: Path, sample_token: str) -> dict:
    sd = load(root, "sample_data")
    return next(r for r in sd if r["sample_token"] == sample_token and r["filename"].startswith("samples/LIDAR_TOP/"))


def set_filename(root: Path, token: str, filename: str) -> None:
    sd = load(root, "sample_data")
    for r in sd:
        if r["token"] == token:
            r["filename"] = filename
    dump(root, "sample_data", sd)


# --- reads outside the dataroot --------------------------------------------------------------
def test_absolute_filename_is_refused_naming_the_row(root, tmp_path):
    f = first_frame(root)
    outside = tmp_path / "outside.pcd.bin"  # a valid scan the old reader would have read
    shutil.copy(root / f.lidar_path, outside)
    row = lidar_row(root, f.sample_token)
    set_filename(root, row["token"], str(outside))
    with pytest.raises(DataError) as e:
        first_frame(root)
    msg = str(e.value)
    assert row["token"] in msg and "absolute" in msg and "sample_data.json" in msg


def test_dotdot_filename_is_refused_naming_the_row(root):
    f = first_frame(root)
    row = lidar_row(root, f.sample_token)
    shutil.copy(root / f.lidar_path, root.parent / "escaped.pcd.bin")
    set_filename(root, row["token"], "samples/../../escaped.pcd.bin")
    with pytest.raises(DataError) as e:
        first_frame(root)
    assert row["token"] in str(e.value) and "'..'" in str(e.value)


# --- keyframe chains -------------------------------------------------------------------------
def test_a_next_chain_that_loops_is_detected(tables_only):
    samples = load(tables_only, "sample")
    scene = load(tables_only, "scene")[0]
    first = next(s for s in samples if s["token"] == scene["first_sample_token"])
    last = next(s for s in samples if s["scene_token"] == scene["token"] and not s["next"])
    last["next"] = first["token"]
    dump(tables_only, "sample", samples)
    ds = NuScenes(tables_only)
    with pytest.raises(DataError) as e:
        ds.sample_tokens(scene["name"])
    assert "loops" in str(e.value) and scene["name"] in str(e.value) and "sample.json" in str(e.value)
    # the other scene still reads
    assert len(ds.sample_tokens(ds.scenes[1].name)) == 3


def test_a_dangling_next_token_is_one_line(tables_only):
    samples = load(tables_only, "sample")
    scene = load(tables_only, "scene")[0]
    first = next(s for s in samples if s["token"] == scene["first_sample_token"])
    first["next"] = "f" * 32
    dump(tables_only, "sample", samples)
    with pytest.raises(DataError) as e:
        NuScenes(tables_only).sample_tokens(scene["name"])
    assert "f" * 32 in str(e.value) and "not a sample token" in str(e.value) and first["token"] in str(e.value)


# --- tables ----------------------------------------------------------------------------------
def test_a_table_that_is_not_utf8_is_named(tables_only):
    path = tables_only / "v1.0-mini" / "scene.json"
    path.write_bytes(path.read_bytes().replace(b"scene-", b"sc\xe9ne-", 1))
    with pytest.raises(DataError) as e:
        NuScenes(tables_only).scenes
    assert "scene.json" in str(e.value) and "UTF-8" in str(e.value)


# Every field the reader reads, per table (the devkit schema's names).
FIELDS_READ = {
    "scene": ["token", "name", "nbr_samples", "first_sample_token"],
    "sample": ["token", "scene_token", "next"],
    "sample_data": ["token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp",
                    "is_key_frame", "filename", "prev", "width", "height"],
    "calibrated_sensor": ["token", "sensor_token", "translation", "rotation", "camera_intrinsic"],
    "ego_pose": ["token", "translation", "rotation"],
    "sensor": ["token", "channel"],
}


@pytest.mark.parametrize("table, key", [(t, k) for t, keys in FIELDS_READ.items() for k in keys])
def test_a_row_missing_a_field_names_table_key_and_token(tables_only, table, key):
    rows = load(tables_only, table)
    victim = rows[-1]
    token = victim["token"]
    del victim[key]
    dump(tables_only, table, rows)
    with pytest.raises(DataError) as e:
        NuScenes(tables_only).scenes
    msg = str(e.value)
    assert f"{table}.json" in msg and f"'{key}'" in msg
    if key != "token":
        assert token in msg


# --- sensor files ----------------------------------------------------------------------------
def test_camera_image_of_another_size_than_sample_data_says_is_refused(root):
    f = first_frame(root)
    img = cv2.imread(str(root / f.image_path))
    cv2.imwrite(str(root / f.image_path), cv2.resize(img, (800, 450)))
    with pytest.raises(DataError) as e:
        first_frame(root)
    msg = str(e.value)
    assert "800x450" in msg and "1600x900" in msg and f.image_path in msg


def test_an_empty_scan_is_refused(root):
    f = first_frame(root)
    (root / f.lidar_path).write_bytes(b"")
    with pytest.raises(DataError) as e:
        first_frame(root)
    assert "empty" in str(e.value) and f.lidar_path in str(e.value)


# --- Occ3D labels ----------------------------------------------------------------------------
def _labels(tmp_path: Path, **override) -> Path:
    arrays = {"semantics": np.full((200, 200, 16), 17, np.uint8),
              "mask_lidar": np.ones((200, 200, 16), np.uint8), "mask_camera": np.zeros((200, 200, 16), np.uint8)}
    arrays.update(override)
    path = tmp_path / "labels.npz"
    np.savez_compressed(path, **arrays)
    return path


def test_an_empty_labels_file_is_named(tmp_path):
    path = tmp_path / "labels.npz"
    path.write_bytes(b"")
    with pytest.raises(DataError) as e:
        load_labels(path, shown="gts/s/t/labels.npz")
    assert "gts/s/t/labels.npz" in str(e.value) and "empty" in str(e.value)


def test_an_empty_labels_file_is_one_line_and_exit_2_from_the_cli(tmp_path):
    path = tmp_path / "labels.npz"
    path.write_bytes(b"")
    p = run_cli("occviz", "bench", "voxels", path, timeout=120)
    assert p.returncode == 2, p.stderr
    assert str(path) in p.stderr and "Traceback" not in p.stderr and "Aborted" not in p.stderr


def test_a_class_id_out_of_range_is_named(tmp_path):
    sem = np.full((200, 200, 16), 17, np.uint8)
    sem[3, 4, 5] = 200
    with pytest.raises(DataError) as e:
        load_labels(_labels(tmp_path, semantics=sem))
    assert "200" in str(e.value) and "0..17" in str(e.value)


def test_mask_values_other_than_0_and_1_are_refused(tmp_path):
    mask = np.ones((200, 200, 16), np.uint8)
    mask[0, 0, 0] = 2
    with pytest.raises(DataError) as e:
        load_labels(_labels(tmp_path, mask_camera=mask))
    assert "mask_camera" in str(e.value) and "2" in str(e.value)
    assert load_labels(_labels(tmp_path)).mask_lidar.all()  # 0/1 masks still read


@pytest.mark.parametrize("table, key, value", [("ego_pose", "translation", [1.0, 2.0]), ("ego_pose", "rotation", "north"),
                                               ("calibrated_sensor", "rotation", [1.0, 0.0, 0.0]),
                                               ("sample_data", "filename", 7), ("sample_data", "timestamp", "noon")])
def test_a_field_of_the_wrong_shape_names_table_key_and_token(tables_only, table, key, value):
    rows = load(tables_only, table)
    victim = next(r for r in rows if "LIDAR" in r.get("filename", "LIDAR_TOP"))  # a row the reader keeps
    victim[key] = value
    dump(tables_only, table, rows)
    with pytest.raises(DataError) as e:
        NuScenes(tables_only).scenes
    msg = str(e.value)
    assert f"{table}.json" in msg and f"'{key}'" in msg and victim["token"] in msg
