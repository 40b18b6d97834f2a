"""The viewer shows all six cameras: a recording holds each camera's image (its JPEG file as stored),
projected LiDAR and prediction / error overlays, and the default layout puts them in a 2x3 grid.

Oracles: the JPEG files on disk (found through the sample_data table, read here with json); a
prediction folder holding one hand-placed block of car voxels 8-12 m behind the ego, which only
CAM_BACK can see (nuScenes' rig: CAM_BACK looks along -x, the others at least 55 degrees away from
it); the camera order the issue states (rerun's nuScenes example); and on the real keyframe the
nuScenes devkit's per-camera point counts (conftest.DEVKIT_COUNTS, from its SOURCE.md)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from conftest import DEVKIT_COUNTS
from occmodel.classes import CLASS_NAMES, FREE
from occmodel.data.nuscenes import NuScenes
from rrdutil import Layout, Recording
from conftest import run_cli


CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
GRID = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]  # the order
CAR = CLASS_NAMES.index("car")
# x in [-12, -8) m, y in [-1.2, 1.2) m, z in [0.2, 2.2) m on the 0.4 m grid starting at (-40, -40, -1)
BLOCK = (slice(70, 80), slice(97, 103), slice(3, 8))


def entity(channel: str) -> str:
    return f"world/ego/{channel.lower()}"


def jpeg_files(root, sample_token: str) -> dict[str, bytes]:
    """channel -> the bytes of that camera's keyframe JPEG, found through the tables without the reader."""
    version = next(p for p in root.iterdir() if p.name.startswith("v1.0-"))
    rows = json.loads((version / "sample_data.json").read_text())
    out = {}
    for r in rows:
        if r["sample_token"] == sample_token and r["is_key_frame"] and r["filename"].startswith("samples/CAM_"):
            out[r["filename"].split("/")[1]] = (root / r["filename"]).read_bytes()
    return out


def blob_bytes(v) -> bytes:
    """An EncodedImage:blob cell as read back (a list holding one list of byte values) -> bytes."""
    return bytes(v[0] if isinstance(v, list) and v and isinstance(v[0], (bytes, list)) else v)


def decode(blob) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(blob_bytes(blob), np.uint8), cv2.IMREAD_COLOR).astype(np.int16)


@pytest.fixture(scope="module")
def block_recording(small_dataset, tmp_path_factory):
    """`occviz scene --pred` with the block behind the ego in every keyframe of the first scene."""
    ds = NuScenes(small_dataset)
    name = ds.scenes[0].name
    preds = tmp_path_factory.mktemp("block")
    for tok in ds.sample_tokens(name):
        sem = np.full((200, 200, 16), FREE, np.uint8)
        sem[BLOCK] = CAR
        np.savez_compressed(preds / f"{tok}.npz", semantics=sem)
    out = tmp_path_factory.mktemp("rec") / "block.rrd"
    r = run_cli("occviz", "scene", name, "--dataroot", small_dataset, "--pred", preds, "--save", out)
    assert r.returncode == 0, r.stderr
    return ds, name, out, Recording(out)


def test_six_image_entities_hold_the_jpeg_files_as_stored(block_recording, small_dataset):
    ds, name, _, rec = block_recording
    tokens = ds.sample_tokens(name)
    for ch in CHANNELS:
        rows = rec.rows(f"{entity(ch)}/image", "EncodedImage:blob")
        assert [t for t, _ in rows] == list(range(len(tokens))), ch
        for (t, blob), tok in zip(rows, tokens):
            assert blob_bytes(blob) == jpeg_files(small_dataset, tok)[ch], f"{ch} frame {t}: not the stored JPEG"
        assert rec.rows(entity(ch), "Pinhole:image_from_camera"), f"{ch} has no pinhole"


def test_each_camera_has_its_projected_lidar_inside_its_image(block_recording):
    ds, name, _, rec = block_recording
    n = len(ds.sample_tokens(name))
    for ch in CHANNELS:
        rows = rec.rows(f"{entity(ch)}/lidar", "Points2D:positions")
        assert [t for t, _ in rows] == list(range(n)), ch
        for _, uv in rows:
            uv = np.asarray(uv)
            assert len(uv) > 100 and (uv[:, 0] > 1).all() and (uv[:, 0] < 1599).all() and (uv[:, 1] > 1).all() and (uv[:, 1] < 899).all(), ch


def test_only_cam_back_draws_the_block_behind_the_ego(block_recording):
    ds, name, _, rec = block_recording
    n = len(ds.sample_tokens(name))
    for ch in CHANNELS:
        images = dict(rec.rows(f"{entity(ch)}/image", "EncodedImage:blob"))
        overlays = rec.rows(f"{entity(ch)}/overlay/pred", "EncodedImage:blob")
        assert [t for t, _ in overlays] == list(range(n)), ch
        assert [t for t, _ in rec.rows(f"{entity(ch)}/overlay/errors", "EncodedImage:blob")] == list(range(n)), ch
        for t, blob in overlays:
            drawn = (np.abs(decode(blob) - decode(images[t])).max(axis=2) > 40)
            if ch == "CAM_BACK":  # a 4 m x 2.4 m x 2 m block 8-12 m behind: a large patch around the image centre
                ys, xs = np.nonzero(drawn)
                assert drawn.sum() > 5000, drawn.sum()
                assert 500 < xs.mean() < 1100 and 250 < ys.mean() < 650, (xs.mean(), ys.mean())
            else:  # the same image, re-encoded: nothing drawn
                assert drawn.mean() < 0.002, (ch, drawn.mean())


def test_default_layout_is_a_2x3_grid_of_the_six_cameras(block_recording):
    _, _, path, _ = block_recording
    layout = Layout(path)
    for grid, layers in (("Cameras + LiDAR", ["image", "lidar", "boxes"]), ("Prediction on images", ["overlay/pred"]),
                         ("Errors on images", ["overlay/errors"])):
        columns, views = layout.grid(grid)
        assert columns == 3, grid
        assert [origin for _, origin, _ in views] == [entity(ch) for ch in GRID], grid
        for _, origin, contents in views:
            assert sorted(contents) == sorted(f"{origin}/{layer}" for layer in layers), (grid, contents)


def test_real_keyframe_shows_six_cameras_with_the_devkits_point_counts(real_nuscenes_root, tmp_path):
    out = tmp_path / "real.rrd"
    r = run_cli("occviz", "scene", "--dataroot", real_nuscenes_root, "--no-model", "--save", out)
    assert r.returncode == 0, r.stderr
    rec = Recording(out)
    ds = NuScenes(real_nuscenes_root)
    files = jpeg_files(real_nuscenes_root, ds.sample_tokens(ds.scenes[0].name)[0])
    for ch in CHANNELS:
        (_, uv), = rec.rows(f"{entity(ch)}/lidar", "Points2D:positions")
        assert len(uv) == DEVKIT_COUNTS[ch], ch
        (_, blob), = rec.rows(f"{entity(ch)}/image", "EncodedImage:blob")
        assert blob_bytes(blob) == files[ch], ch


@pytest.mark.parametrize("damage", ["not a jpeg", "resized"])
def test_a_damaged_side_camera_image_is_one_line_and_no_recording(small_dataset, tmp_path, damage):
    # The stored JPEG is logged as is, but only after the reader has decoded and checked it: a broken
    # CAM_BACK_LEFT image (only the viewer reads it without a model) must not reach the recording.
    root = tmp_path / "data"
    shutil.copytree(small_dataset, root, ignore=shutil.ignore_patterns("sweeps"))
    ds = NuScenes(root)
    name = ds.scenes[0].name
    rel = ds.frame(ds.sample_tokens(name)[1], index=1).cameras["CAM_BACK_LEFT"].path
    target = root / rel
    if damage == "not a jpeg":
        target.write_bytes(b"<html>404 Not Found</html>")  # what a failed download leaves
    else:
        img = cv2.imread(str(target))
        cv2.imwrite(str(target), cv2.resize(img, (800, 450)))
    out = tmp_path / "x.rrd"
    r = run_cli("occviz", "scene", name, "--dataroot", root, "--no-model", "--save", out)
    assert r.returncode == 2, r.stderr
    assert rel in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists() and not list(tmp_path.glob(".x.rrd*"))
