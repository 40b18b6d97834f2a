"""The evaluation region: Occ3D's protocol (mask_camera over the whole grid) by default, the paper's
front setting on request, in the library, `occmodel eval` and the viewer alike. Oracles: a hand-built
frame whose two voxels lie ahead of and behind the ego, and a prediction folder that is the ground
truth ahead of the ego (x > 0) and free behind it, counted by hand with numpy."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from occmodel import geometry
from occmodel.classes import FREE
from occmodel.data.frame import Frame, OccupancyGT
from occmodel.data.nuscenes import NuScenes
from occmodel.eval.metrics import evaluation_mask, frame_metrics
from conftest import refused_choice

SHAPE = geometry.GRID_SHAPE


def _voxel(x, y, z):
    return tuple(int(v) for v in np.floor((np.array([x, y, z]) - np.array([-40.0, -40.0, -1.0])) / 0.4))


def _frame_ahead_and_behind():
    """A car voxel 20 m ahead and one 20 m behind, every voxel camera-visible, CAM_FRONT looking ahead."""
    sem = np.full(SHAPE, FREE, np.uint8)
    sem[_voxel(20.0, 0.0, 1.0)] = sem[_voxel(-20.0, 0.0, 1.0)] = 4
    gt = OccupancyGT(sem, np.ones(SHAPE, np.uint8), np.ones(SHAPE, np.uint8))
    # nuScenes-like CAM_FRONT: camera z = ego x, camera x = ego -y, camera y = ego -z
    cam = geometry.make_transform([1.7, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5])
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    return Frame(sample_token="t", scene_token="s", scene_name="scene-x", index=0, timestamp=0,
                 image=np.zeros((900, 1600, 3), np.uint8), intrinsics=K, cam_to_ego=cam, lidar_to_ego=np.eye(4),
                 ego_to_global_cam=np.eye(4), ego_to_global_lidar=np.eye(4), points=np.zeros((0, 5), np.float32), gt=gt)


def test_the_default_region_is_the_whole_grid_and_front_keeps_the_papers_setting():
    f = _frame_ahead_and_behind()
    pred = np.full(SHAPE, FREE, np.uint8)
    pred[_voxel(20.0, 0.0, 1.0)] = 4  # the car ahead found, the one behind missed
    whole = frame_metrics(pred, f.gt.semantics, evaluation_mask(f))
    front = frame_metrics(pred, f.gt.semantics, evaluation_mask(f, "front"))
    assert np.array_equal(evaluation_mask(f), evaluation_mask(f, "all"))
    assert whole["iou"] == 0.5 and whole["recall"] == 0.5 and whole["class_iou"][4] == 0.5  # 1 of 2 cars
    assert front["iou"] == 1.0 and front["class_iou"][4] == 1.0  # the car behind is outside CAM_FRONT


@pytest.fixture(scope="module")
def ahead_only(small_dataset, tmp_path_factory):
    """A folder predicting the ground truth where the voxel centre is ahead of the ego (x > 0) and free
    behind it, for every keyframe; and the hand count of what that recovers inside mask_camera."""
    ds = NuScenes(small_dataset)
    ahead = geometry.grid_centers()[..., 0] > 0
    folder = tmp_path_factory.mktemp("ahead") / "pred"
    folder.mkdir()
    hit, occupied, per_frame = 0, 0, {}
    for scene in ds.scenes:
        for tok in ds.sample_tokens(scene.token):
            gt = ds.occ.load(scene.name, tok)
            np.savez_compressed(folder / f"{tok}.npz", semantics=np.where(ahead, gt.semantics, FREE).astype(np.uint8))
            occ = (gt.semantics != FREE) & gt.mask_camera.astype(bool)
            per_frame[tok] = (int((occ & ahead).sum()), int(occ.sum()))
            if scene.name in ds.split_scenes("val"):
                hit, occupied = hit + per_frame[tok][0], occupied + per_frame[tok][1]
    assert 0 < hit < occupied  # the folder misses something behind the ego: front and all must differ
    return folder, hit / occupied, per_frame


def _eval(small_dataset, folder, tmp_path, *extra):
    from occmodel.cli import app

    js = tmp_path / f"eval{len(extra)}.json"
    r = CliRunner().invoke(app, ["eval", "--pred", str(folder), "--data", str(small_dataset), "--json", str(js), *extra])
    assert r.exit_code == 0, r.output
    return r.output, json.loads(js.read_text())


def test_eval_scores_the_whole_grid_by_default_and_front_on_request(small_dataset, ahead_only, tmp_path):
    folder, recall, _ = ahead_only
    out, whole = _eval(small_dataset, folder, tmp_path)
    assert whole["region"] == "all" and "region all" in out
    # everything predicted is right, so IoU = recall = the share of occupied camera-visible voxels ahead
    assert whole["precision"] == 1.0 and whole["recall"] == pytest.approx(recall, abs=1e-12)
    assert whole["iou"] == pytest.approx(recall, abs=1e-12)
    assert set(whole["bands"]) == {"0-20m", "20-40m"} and "By distance" in out  # bands on the default table
    _, front = _eval(small_dataset, folder, tmp_path, "--region", "front")
    assert front["region"] == "front" and front["iou"] == 1.0 and front["miou"] == 1.0  # CAM_FRONT sees only x > 0


def test_the_viewer_scores_the_whole_grid_by_default(small_dataset, ahead_only, tmp_path):
    from occviz.cli import app
    from rrdutil import Recording

    folder, _, per_frame = ahead_only
    ds = NuScenes(small_dataset)
    scene = ds.scenes[0]
    tok = ds.sample_tokens(scene.token)[0]
    iou = {}
    for region in (None, "front"):
        out = tmp_path / (region or "default")
        args = ["export", scene.name, "--out", str(out), "--pred", str(folder), "--frames", "1",
                "--dataroot", str(small_dataset)] + (["--region", region] if region else [])
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 0, r.output
        iou[region] = Recording(out / f"{scene.name}.rrd").rows("metrics/iou", "Scalars:scalars")[0][1][0]
    hit, occupied = per_frame[tok]
    assert iou[None] == pytest.approx(hit / occupied, abs=1e-6) and iou[None] < 1.0
    assert iou["front"] == pytest.approx(1.0)


@pytest.mark.parametrize("cli", ["occmodel", "occviz"])
def test_an_unknown_region_is_refused_naming_the_choices(cli, small_dataset, tmp_path):
    if cli == "occmodel":
        from occmodel.cli import app

        args = ["eval", "--data", str(small_dataset), "--region", "back"]
    else:
        from occviz.cli import app

        args = ["export", "--out", str(tmp_path / "o"), "--dataroot", str(small_dataset), "--no-model", "--region", "back"]
    refused_choice(CliRunner().invoke(app, args), "--region", "back", "all", "front")
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_sessions_score_the_whole_grid_unless_they_say_front(tmp_path):
    from occviz.sessions import SessionError, parse_session

    s = parse_session('name = "s"\n[select]\nscenes = "first"\n', "s.toml")
    assert s.region == "all"
    assert s.with_overrides(region="front").region == "front"  # occviz session --region front
    assert parse_session('name = "s"\n[select]\nscenes = "first"\n[model]\nregion = "front"\n', "s.toml").region == "front"
    with pytest.raises(SessionError, match="model.region"):
        s.with_overrides(region="back")
