"""The nuScenes table reader on generated data in the real layout."""

import json
import shutil

import numpy as np
import pytest

from occmodel.data.errors import DataError
from occmodel.data.nuscenes import NuScenes


@pytest.fixture()
def copy_of(small_dataset, tmp_path):
    def make():
        dst = tmp_path / "copy"
        shutil.copytree(small_dataset, dst)
        return dst

    return make


def test_frames_have_the_documented_shapes(small_dataset):
    ds = NuScenes(small_dataset)
    assert ds.version == "v1.0-mini" and len(ds.scenes) == 2
    scene = ds.scenes[0]
    tokens = ds.sample_tokens(scene.name)
    assert len(tokens) == scene.nbr_samples == 3
    f = ds.frame(tokens[1])
    assert f.index == 1 and f.scene_name == scene.name and f.sample_token == tokens[1]
    assert f.image.shape == (900, 1600, 3) and f.image.dtype == np.uint8
    assert f.points.dtype == np.float32 and f.points.shape[1] == 5 and len(f.points) > 10000
    assert f.intrinsics.shape == (3, 3) and 1000 < f.intrinsics[0, 0] < 1500
    for T in (f.cam_to_ego, f.lidar_to_ego, f.ego_to_global_cam, f.ego_to_global_lidar):
        assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    assert f.gt is not None and f.gt.semantics.shape == (200, 200, 16) and f.gt.mask_camera.dtype == bool
    # The camera fires a few ms after the LiDAR: two different ego poses, as in nuScenes.
    assert f.meta["camera_timestamp"] != f.timestamp
    assert not np.allclose(f.ego_to_global_cam, f.ego_to_global_lidar)


def test_raw_sample_table_has_no_data_field(small_dataset):
    rows = json.loads((small_dataset / "v1.0-mini" / "sample.json").read_text())
    assert rows and all("data" not in r for r in rows)


def test_resolve_scene_token_name_and_sample_token(small_dataset):
    ds = NuScenes(small_dataset)
    s = ds.scenes[1]
    tokens = ds.sample_tokens(s.token)
    assert ds.resolve(s.token) == (s, 0)
    assert ds.resolve(s.name) == (s, 0)
    assert ds.resolve(tokens[2]) == (s, 2)
    assert ds.resolve(None) == (ds.scenes[0], 0)
    frames = list(ds.iter_frames(s.name, start=1))
    assert [f.sample_token for f in frames] == tokens[1:]


def test_unknown_token_names_dataroot_version_and_close_names(small_dataset):
    ds = NuScenes(small_dataset)
    name = ds.scenes[0].name
    with pytest.raises(DataError) as e:
        ds.resolve(name[:-1] + "9")
    msg = str(e.value)
    assert str(small_dataset) in msg and "v1.0-mini" in msg and name in msg


def test_trainval_layout_with_several_scenes(copy_of):
    root = copy_of()
    (root / "v1.0-mini").rename(root / "v1.0-trainval")
    ds = NuScenes(root)
    assert ds.version == "v1.0-trainval" and len(ds.scenes) == 2
    assert sorted(ds.split_scenes("train") + ds.split_scenes("val")) == sorted(s.name for s in ds.scenes)
    assert ds.frame(ds.sample_tokens(ds.scenes[1].name)[0]).gt is not None


def test_several_versions_need_a_choice(copy_of):
    root = copy_of()
    shutil.copytree(root / "v1.0-mini", root / "v1.0-trainval")
    with pytest.raises(DataError, match="several versions"):
        NuScenes(root)
    assert NuScenes(root, version="v1.0-trainval").version == "v1.0-trainval"


def test_missing_dataroot_and_table(tmp_path, copy_of):
    with pytest.raises(DataError, match="dataroot not found"):
        NuScenes(tmp_path / "nope")
    with pytest.raises(DataError, match="no nuScenes tables"):
        NuScenes(tmp_path)
    root = copy_of()
    (root / "v1.0-mini" / "ego_pose.json").unlink()
    ds = NuScenes(root)
    with pytest.raises(DataError, match=r"v1.0-mini/ego_pose.json: table missing"):
        ds.frame(ds.sample_tokens(ds.scenes[0].name)[0])


def _first(ds):
    return ds.frame(ds.sample_tokens(ds.scenes[0].name)[0])


def test_missing_image_and_lidar_name_the_file(copy_of):
    root = copy_of()
    ds = NuScenes(root)
    f = _first(ds)
    (root / f.image_path).unlink()
    with pytest.raises(DataError) as e:
        _first(NuScenes(root))
    assert f.image_path in str(e.value) and "not found" in str(e.value)
    (root / f.lidar_path).unlink()
    with pytest.raises(DataError, match="LiDAR file not found"):
        _first(NuScenes(root))


def test_truncated_pcd_and_non_finite_points(copy_of):
    root = copy_of()
    f = _first(NuScenes(root))
    path = root / f.lidar_path
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
    pts[:7, 0] = np.nan
    pts[7, 2] = np.inf
    pts.tofile(path)
    g = _first(NuScenes(root))
    assert g.dropped_points == 8 and len(g.points) == len(pts) - 8 and np.isfinite(g.points).all()
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(DataError, match="not a multiple of 20"):
        _first(NuScenes(root))


def test_splits_come_from_annotations(small_dataset):
    ds = NuScenes(small_dataset)
    ann = json.loads((small_dataset / "annotations.json").read_text())
    assert ds.split_scenes("train") == [n for n in ann["train_split"] if n in {s.name for s in ds.scenes}]
    with pytest.raises(DataError, match="unknown split"):
        ds.split_scenes("test")
