"""`occviz scene --save` writes a recording whose contents match the data it was made from."""


import numpy as np
import pytest

from occmodel.classes import FREE
from occmodel.data.nuscenes import NuScenes
from rrdutil import Recording
from conftest import run_cli

BASE_PATHS = {
    "world/ego",
    "world/ego/cam_front",
    "world/ego/cam_front/image",
    "world/ego/cam_front/lidar",
    "world/ego/lidar",
    "world/ego/occ/gt",
    "world/ego/occ/mask_camera",
    "world/ego/occ/mask_lidar",
}


@pytest.fixture(scope="module")
def data_recording(small_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "scene.rrd"
    ds = NuScenes(small_dataset)
    name = ds.scenes[0].name
    r = run_cli("occviz", "scene", name, "--dataroot", small_dataset, "--no-model", "--save", out)
    assert r.returncode == 0, r.stderr
    return ds, name, Recording(out)


def test_every_documented_path_is_logged(data_recording):
    _, _, rec = data_recording
    missing = BASE_PATHS - rec.paths
    assert not missing, missing


def test_one_row_per_keyframe(data_recording):
    ds, name, rec = data_recording
    n = len(ds.sample_tokens(name))
    for path, comp in [
        ("world/ego/cam_front/image", "EncodedImage:blob"),
        ("world/ego/lidar", "Points3D:positions"),
        ("world/ego/occ/gt", "VoxelGridMap:voxel_indices"),
        ("world/ego", "Transform3D:translation"),
    ]:
        assert rec.frames(path, comp) == list(range(n)), path


def test_gt_voxels_equal_the_labels_files(data_recording):
    ds, name, rec = data_recording
    rows = rec.rows("world/ego/occ/gt", "VoxelGridMap:voxel_indices")
    for (t, indices), token in zip(rows, ds.sample_tokens(name)):
        gt = ds.occ.load(name, token)
        assert len(indices) == int((gt.semantics != FREE).sum())
        ijk = np.array(indices)
        assert (gt.semantics[ijk[:, 0], ijk[:, 1], ijk[:, 2]] != FREE).all()


def test_projected_lidar_lies_inside_the_image(data_recording):
    _, _, rec = data_recording
    for _, uv in rec.rows("world/ego/cam_front/lidar", "Points2D:positions"):
        uv = np.array(uv)
        assert len(uv) > 100 and (uv[:, 0] > 1).all() and (uv[:, 0] < 1599).all() and (uv[:, 1] < 899).all()


def test_bad_inputs_give_one_line_and_no_file(small_dataset, tmp_path):
    out = tmp_path / "x.rrd"
    cases = [
        (["scene", "scene-9999", "--dataroot", small_dataset, "--no-model", "--save", out], "not a scene token"),
        (["scene", "--dataroot", tmp_path / "missing", "--no-model", "--save", out], "dataroot not found"),
        (["scene", "--dataroot", small_dataset, "--no-model", "--save", tmp_path / "no" / "dir" / "x.rrd"], "does not exist"),
    ]
    for args, message in cases:
        r = run_cli("occviz", *args)
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists() and not list(tmp_path.glob(".x.rrd.*"))


def test_list_prints_scenes(small_dataset):
    r = run_cli("occviz", "list", "--dataroot", small_dataset)
    assert r.returncode == 0, r.stderr
    ds = NuScenes(small_dataset)
    for s in ds.scenes:
        assert s.name in r.stdout
