"""The nuScenes table reader on generated data in the real layout."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from occmodel.runtime.errors import DataError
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


# --- six cameras on the real keyframe -------------------------------------------------------
from conftest import DEVKIT_COUNTS, REAL_NUSCENES as REAL  # noqa: E402  (the real keyframe; fixture real_frame)


def test_real_keyframe_projects_into_each_camera_as_the_devkit_does(real_frame):
    assert list(real_frame.cameras) == list(DEVKIT_COUNTS)  # nuScenes' camera order
    got = {ch: len(real_frame.project_lidar(channel=ch).index) for ch in real_frame.cameras}
    assert got == DEVKIT_COUNTS


def test_real_cameras_have_their_own_timestamps_poses_and_lenses(real_frame):
    cams = real_frame.cameras
    assert len({c.timestamp for c in cams.values()}) == 6
    assert all(c.image.shape == (900, 1600, 3) and c.image.dtype == np.uint8 for c in cams.values())
    assert all(c.path.startswith(f"samples/{ch}/") for ch, c in cams.items())
    # CAM_BACK has the wide lens (SOURCE.md: 809 px against ~1,260 px)
    assert 780 < cams["CAM_BACK"].intrinsics[0, 0] < 840 and cams["CAM_FRONT"].intrinsics[0, 0] > 1200
    # the CAM_FRONT views keep their old meaning
    assert real_frame.image is cams["CAM_FRONT"].image and real_frame.ego_to_global_cam is cams["CAM_FRONT"].ego_to_global
    assert not np.allclose(cams["CAM_BACK_LEFT"].ego_to_global, cams["CAM_FRONT_LEFT"].ego_to_global)


def test_cameras_can_be_limited_and_images_skipped(small_dataset):
    ds = NuScenes(small_dataset)
    f = ds.frame(ds.sample_tokens(ds.scenes[0].name)[0], with_image=False, cameras=[])
    assert list(f.cameras) == ["CAM_FRONT"] and f.image.shape == (900, 1600, 3) and not f.image.any()
    with pytest.raises(DataError, match="unknown camera"):
        ds.frame(f.sample_token, cameras=["CAM_TOP"])


# --- sweeps on a hand-built dataset ---------------------------------------------------------
def _write_sweep_dataset(root: Path) -> dict:
    """One keyframe whose LiDAR has two earlier sweeps; the ego drives and turns between them.
    Every scan sees the same static world points, so compensated sweeps must land on each other."""
    from occmodel import geometry as G

    tok = lambda s: (s * 32)[:32]  # noqa: E731
    lidar_to_ego = G.make_transform([0.94, 0.0, 1.84], G.yaw_quat(-np.pi / 2))
    cam_q = [0.5, -0.5, 0.5, -0.5]
    world = np.array([[30.0, 5.0, 1.0], [12.0, -8.0, 0.5], [-15.0, 3.0, 2.0]])
    ts = {"k": 1_000_000_000, "s1": 999_950_000, "s2": 999_900_000}
    ego = {"k": G.make_transform([100.0, 50.0, 0.0], G.yaw_quat(0.30)),
           "s1": G.make_transform([99.4, 49.8, 0.0], G.yaw_quat(0.28)),
           "s2": G.make_transform([98.8, 49.6, 0.0], G.yaw_quat(0.26))}
    files = {"k": "samples/LIDAR_TOP/k.pcd.bin", "s1": "sweeps/LIDAR_TOP/s1.pcd.bin", "s2": "sweeps/LIDAR_TOP/s2.pcd.bin"}
    for k, T in ego.items():
        pts = G.transform_points(G.invert(lidar_to_ego) @ G.invert(T), world)
        out = np.concatenate([pts, np.full((3, 1), 7.0), np.arange(3)[:, None]], 1).astype(np.float32)
        (root / files[k]).parent.mkdir(parents=True, exist_ok=True)
        out.tofile(root / files[k])
    (root / "samples/CAM_FRONT").mkdir(parents=True)
    import cv2
    cv2.imwrite(str(root / "samples/CAM_FRONT/c.jpg"), np.zeros((9, 16, 3), np.uint8))

    def pose_row(name, T):
        return {"token": tok(name), "timestamp": 0, "translation": T[:3, 3].tolist(),
                "rotation": G.matrix_to_quat(T[:3, :3]).tolist()}

    def sd(name, key, calib, file, prev, w=0, h=0, t=0):
        return {"token": tok(name), "sample_token": tok("S"), "ego_pose_token": tok(name), "calibrated_sensor_token": tok(calib),
                "timestamp": t, "fileformat": "pcd", "is_key_frame": key, "height": h, "width": w, "filename": file,
                "prev": prev, "next": ""}

    tables = {
        "sensor": [{"token": tok("L"), "channel": "LIDAR_TOP", "modality": "lidar"},
                   {"token": tok("C"), "channel": "CAM_FRONT", "modality": "camera"}],
        "calibrated_sensor": [
            {"token": tok("l"), "sensor_token": tok("L"), "translation": lidar_to_ego[:3, 3].tolist(),
             "rotation": G.matrix_to_quat(lidar_to_ego[:3, :3]).tolist(), "camera_intrinsic": []},
            {"token": tok("c"), "sensor_token": tok("C"), "translation": [1.7, 0, 1.5], "rotation": cam_q,
             "camera_intrinsic": [[12.0, 0, 8], [0, 12.0, 4.5], [0, 0, 1]]}],
        "scene": [{"token": tok("Z"), "log_token": "", "nbr_samples": 1, "first_sample_token": tok("S"),
                   "last_sample_token": tok("S"), "name": "scene-0001", "description": "sweeps"}],
        "sample": [{"token": tok("S"), "timestamp": ts["k"], "prev": "", "next": "", "scene_token": tok("Z")}],
        "sample_data": [sd("k", True, "l", files["k"], tok("1"), t=ts["k"]),
                        sd("1", False, "l", files["s1"], tok("2"), t=ts["s1"]),
                        sd("2", False, "l", files["s2"], "", t=ts["s2"]),
                        sd("c", True, "c", "samples/CAM_FRONT/c.jpg", "", 16, 9, ts["k"] + 10_000)],
        "ego_pose": [pose_row("k", ego["k"]), pose_row("1", ego["s1"]), pose_row("2", ego["s2"]), pose_row("c", ego["k"])],
    }
    (root / "v1.0-mini").mkdir(parents=True)
    for name, rows in tables.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))
    return {"world_in_key_ego": G.transform_points(G.invert(ego["k"]), world), "ts": ts, "token": tok("S")}


def test_sweeps_are_read_newest_first_and_compensated_into_the_keyframe_ego(tmp_path):
    truth = _write_sweep_dataset(tmp_path)
    ds = NuScenes(tmp_path)
    f = ds.frame(truth["token"], sweeps=5)
    assert [s.path for s in f.sweeps] == ["sweeps/LIDAR_TOP/s1.pcd.bin", "sweeps/LIDAR_TOP/s2.pcd.bin"]
    assert [s.timestamp for s in f.sweeps] == [truth["ts"]["s1"], truth["ts"]["s2"]]
    assert ds.frame(truth["token"]).sweeps == []  # not read unless asked
    ms = f.multisweep(3)
    assert len(ms.xyz) == 9
    for k in range(3):  # each scan's static points land on the world points seen from the keyframe ego
        np.testing.assert_allclose(ms.xyz[ms.sweep == k], truth["world_in_key_ego"], atol=1e-4)
    np.testing.assert_allclose(np.unique(ms.time_lag), [0.0, 0.05, 0.1])
    np.testing.assert_allclose(ms.time_lag[ms.sweep == 2], 0.1)
    assert (ms.intensity == 7.0).all()
    # without compensation the earlier sweeps would be off by the ego motion (~0.6 m, 1.1 degrees)
    raw = f.sweeps[1].points[:, :3] @ f.lidar_to_ego[:3, :3].T + f.lidar_to_ego[:3, 3]
    assert np.abs(raw - truth["world_in_key_ego"]).max() > 0.5
    # a frame read without sweeps fetches them when a consumer asks (a multi-sweep model in the viewer)
    lazy = ds.frame(truth["token"]).multisweep(3)
    np.testing.assert_array_equal(lazy.xyz, ms.xyz)
    np.testing.assert_array_equal(lazy.time_lag, ms.time_lag)
    # a hand-built frame has no reader behind it: asking for more sweeps than it carries is an error
    bare = ds.frame(truth["token"], sweeps=2)
    bare.sweep_reader = None
    with pytest.raises(ValueError, match="sweeps=4"):
        bare.multisweep(5)


def test_other_cameras_decode_on_first_use_and_refuse_a_wrong_size_there(tmp_path):
    import cv2

    if not (REAL / "v1.0-mini").is_dir():
        pytest.skip("the real nuScenes keyframe is not here (expected ../shared/data/nuscenes-real beside the repository)")
    root = tmp_path / "real"
    shutil.copytree(REAL, root)
    for p in root.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    ds = NuScenes(root)
    f = ds.frame(ds.sample_tokens("scene-0061")[0])
    back = f.cameras["CAM_BACK"]
    np.testing.assert_array_equal(back.image, cv2.imread(str(root / back.path))[:, :, ::-1])
    path = root / f.cameras["CAM_BACK_LEFT"].path
    cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (800, 450)))
    g = ds.frame(f.sample_token)  # the frame reads: CAM_BACK_LEFT is not decoded yet
    assert len(g.project_lidar(channel="CAM_BACK_LEFT").index) == DEVKIT_COUNTS["CAM_BACK_LEFT"]
    with pytest.raises(DataError) as e:
        g.cameras["CAM_BACK_LEFT"].image
    assert "800x450" in str(e.value) and "1600x900" in str(e.value)
