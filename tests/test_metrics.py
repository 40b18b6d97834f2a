"""Metrics on hand-built volumes whose IoU is known, and against a brute-force per-voxel count."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occmodel import geometry
from occmodel.classes import FREE
from occmodel.data.frame import Frame, OccupancyGT
from occmodel.eval.metrics import MetricsError, OccMetrics, evaluation_mask, frame_metrics, front_visible

SHAPE = geometry.GRID_SHAPE


def _free():
    return np.full(SHAPE, FREE, dtype=np.uint8)


def test_hand_built_iou():
    gt, pred = _free(), _free()
    gt[0:10, 0:10, 0] = 4  # 100 car voxels
    pred[5:15, 0:10, 0] = 4  # 100 predicted, 50 overlap -> IoU 50 / 150
    gt[50:60, 50:52, 2] = 11  # 20 driveable voxels, predicted as vegetation
    pred[50:60, 50:52, 2] = 16
    m = frame_metrics(pred, gt, np.ones(SHAPE, bool))
    assert m["class_iou"][4] == pytest.approx(50 / 150)
    assert m["class_iou"][11] == 0.0 and m["class_iou"][16] == 0.0
    # classes absent from both are NaN, and do not enter the mean
    assert math.isnan(m["class_iou"][0]) and math.isnan(m["class_iou"][7])
    assert m["miou"] == pytest.approx((50 / 150 + 0 + 0) / 3)
    # completion: gt occupied 120, pred occupied 120, both occupied 70 -> IoU 70/170
    assert m["iou"] == pytest.approx(70 / 170)
    assert m["precision"] == pytest.approx(70 / 120)
    assert m["recall"] == pytest.approx(70 / 120)
    assert m["f1"] == pytest.approx(70 / 120)
    assert m["confusion"].shape == (18, 18) and m["confusion"].dtype == np.int64
    assert m["confusion"][4, 4] == 50 and m["confusion"][4, FREE] == 50 and m["confusion"][FREE, 4] == 50
    assert m["confusion"].sum() == np.prod(SHAPE)


def test_mask_excludes_voxels():
    gt, pred = _free(), _free()
    gt[0:10, 0:10, 0] = 4
    pred[5:15, 0:10, 0] = 4
    mask = np.zeros(SHAPE, bool)
    mask[0:10, 0:10, 0] = True  # only the gt block: predictions outside it are not scored
    m = frame_metrics(pred, gt, mask)
    assert m["class_iou"][4] == pytest.approx(0.5)
    assert m["precision"] == pytest.approx(1.0)
    assert m["confusion"].sum() == 100


def test_accumulator_sums_confusion_not_means():
    a_gt, a_pred = _free(), _free()
    a_gt[0:10, 0:10, 0] = 4
    a_pred[0:10, 0:10, 0] = 4  # perfect, 100 voxels
    b_gt, b_pred = _free(), _free()
    b_gt[0, 0, 0] = 4  # 1 voxel missed entirely
    acc = OccMetrics()
    mask = np.ones(SHAPE, bool)
    acc.update(a_pred, a_gt, mask)
    acc.update(b_pred, b_gt, mask)
    m = acc.compute()
    assert m["class_iou"][4] == pytest.approx(100 / 101)  # not (1 + 0) / 2
    assert acc.frames == 2


def _brute_force(pred, gt, mask):
    conf = np.zeros((18, 18), np.int64)
    for idx in np.ndindex(gt.shape):
        if mask[idx]:
            conf[gt[idx], pred[idx]] += 1
    ious = []
    for c in range(17):
        tp = conf[c, c]
        fp = conf[:, c].sum() - tp
        fn = conf[c, :].sum() - tp
        ious.append(tp / (tp + fp + fn) if tp + fp + fn else float("nan"))
    occ_tp = occ_p = occ_g = 0
    for idx in np.ndindex(gt.shape):
        if mask[idx]:
            po, go = pred[idx] != FREE, gt[idx] != FREE
            occ_tp += po and go
            occ_p += po
            occ_g += go
    return conf, ious, occ_tp / (occ_p + occ_g - occ_tp)


@pytest.mark.parametrize("seed", [0, 1])
def test_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    shape = (12, 10, 4)  # small: the reference is a Python loop
    gt = rng.choice([0, 4, 11, 15, FREE, FREE], size=shape).astype(np.uint8)
    pred = np.where(rng.random(shape) < 0.6, gt, rng.integers(0, 18, size=shape)).astype(np.uint8)
    mask = rng.random(shape) < 0.7
    conf, ious, ciou = _brute_force(pred, gt, mask)
    m = frame_metrics(pred, gt, mask)
    np.testing.assert_array_equal(m["confusion"], conf)
    np.testing.assert_allclose(m["class_iou"], ious, equal_nan=True)
    assert m["miou"] == pytest.approx(np.nanmean(ious))
    assert m["iou"] == pytest.approx(ciou)


def test_bad_input_messages():
    with pytest.raises(MetricsError, match="shape"):
        frame_metrics(np.zeros((2, 2, 2), np.uint8), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(MetricsError, match="outside 0..17"):
        frame_metrics(np.full((2, 2, 2), 30, np.uint8), np.zeros((2, 2, 2), np.uint8))


def _frame(with_gt=True):
    # nuScenes-like CAM_FRONT: camera z = ego x, camera x = ego -y, camera y = ego -z
    cam = geometry.make_transform([1.7, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5])
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    gt = None
    if with_gt:
        gt = OccupancyGT(_free(), np.ones(SHAPE, np.uint8), np.ones(SHAPE, np.uint8))
    return Frame(
        sample_token="t", scene_token="s", scene_name="scene-x", index=0, timestamp=0,
        image=np.zeros((900, 1600, 3), np.uint8), intrinsics=K, cam_to_ego=cam, lidar_to_ego=np.eye(4),
        ego_to_global_cam=np.eye(4), ego_to_global_lidar=np.eye(4), points=np.zeros((0, 5), np.float32), gt=gt,
    )


def _voxel_of(x, y, z):
    ijk, _ = geometry.points_to_voxels(np.array([[x, y, z]]))
    return tuple(ijk[0])


def test_front_region_is_a_frustum():
    f = _frame()
    vis = front_visible(f)
    assert vis[_voxel_of(20.0, 0.0, 1.5)]  # straight ahead
    assert not vis[_voxel_of(-20.0, 0.0, 1.5)]  # behind
    assert not vis[_voxel_of(5.0, 30.0, 1.5)]  # far to the left, outside the ~65 deg field of view
    m_all, m_front = evaluation_mask(f, "all"), evaluation_mask(f, "front")
    assert m_all.all() and (m_front == vis).all()
    assert 0.05 < vis.mean() < 0.4


def test_front_region_follows_ego_motion_between_timestamps():
    # camera captured after the ego moved 10 m forward: a voxel 5 m ahead at LiDAR time is now behind the camera
    f = _frame()
    f.ego_to_global_cam = geometry.make_transform([10.0, 0, 0], [1, 0, 0, 0])
    vis = front_visible(f)
    assert not vis[_voxel_of(5.0, 0.0, 1.5)]
    assert vis[_voxel_of(30.0, 0.0, 1.5)]


def test_evaluation_mask_requires_gt():
    with pytest.raises(MetricsError, match="no occupancy ground truth"):
        evaluation_mask(_frame(with_gt=False))
    with pytest.raises(MetricsError, match="unknown region"):
        evaluation_mask(_frame(), region="back")


def test_front_region_within_the_camera_mask_equals_the_full_projection(small_dataset):
    """evaluation_mask projects only the mask_camera voxels; that must equal projecting the whole grid."""
    from occmodel.data.nuscenes import NuScenes
    from occmodel.eval.metrics import evaluation_mask, front_visible

    ds = NuScenes(small_dataset)
    f = ds.frame(ds.sample_tokens(ds.scenes[0].name)[0])
    full = front_visible(f)
    assert full.any() and (~full).any()
    np.testing.assert_array_equal(evaluation_mask(f, "front"), full & f.gt.mask_camera)
    np.testing.assert_array_equal(evaluation_mask(f, "all"), f.gt.mask_camera)
