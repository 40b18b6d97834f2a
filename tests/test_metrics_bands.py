"""Distance bands: the near/far split of the tables, checked on hand-built volumes."""

import numpy as np

from occmodel.classes import FREE
from occmodel.geometry import GRID_SHAPE
from occmodel.eval.metrics import BandedMetrics, distance_band_masks, native_region


def _radius_of(i: int, j: int) -> float:
    # voxel centre by hand: -40 + 0.4 (i + 0.5)
    return float(np.hypot(-40 + 0.4 * (i + 0.5), -40 + 0.4 * (j + 0.5)))


def test_band_membership_follows_the_xy_distance_of_the_voxel_centre():
    bands = distance_band_masks()
    for i, j in [(100, 100), (149, 100), (150, 100), (199, 100), (199, 199), (0, 0), (100, 124), (100, 125)]:
        r = _radius_of(i, j)
        assert bands["0-20m"][i, j, 3] == (r < 20), (i, j, r)
        assert bands["20-40m"][i, j, 3] == (20 <= r < 40), (i, j, r)
    assert not (bands["0-20m"] & bands["20-40m"]).any()


def test_near_perfect_far_missed_gives_iou_one_near_and_zero_far():
    gt = np.full(GRID_SHAPE, FREE, np.uint8)
    gt[100, 100:105, 2] = 0  # 5 voxels of class 0 at about 0.2..2 m
    gt[100, 160:170, 2] = 4  # 10 voxels of class 4 at about 24..28 m
    pred = np.full(GRID_SHAPE, FREE, np.uint8)
    pred[100, 100:105, 2] = 0  # the near ones right, the far ones missed
    acc = BandedMetrics()
    acc.update(pred, gt)
    res = acc.compute()
    assert res["bands"]["0-20m"]["iou"] == 1.0 and res["bands"]["0-20m"]["miou"] == 1.0
    assert res["bands"]["20-40m"]["iou"] == 0.0 and res["bands"]["20-40m"]["recall"] == 0.0
    assert res["iou"] == 5 / 15  # the whole mask: 5 hit of 15
    assert abs(res["miou"] - 0.5) < 1e-12  # class 0 at 1.0, class 4 at 0.0


def test_a_model_is_scored_in_the_region_its_cameras_cover():
    assert native_region(["CAM_FRONT"]) == "front"
    assert native_region(["CAM_FRONT", "CAM_BACK"]) == "all"


def test_band_confusions_add_up_to_the_whole_mask_confusion():
    from occmodel.eval.metrics import banded_confusion, confusion_matrix

    rng = np.random.default_rng(0)
    gt = rng.integers(0, 18, GRID_SHAPE).astype(np.uint8)
    pred = rng.integers(0, 18, GRID_SHAPE).astype(np.uint8)
    mask = rng.random(GRID_SHAPE) < 0.3
    per_band = banded_confusion(pred, gt, mask)
    assert per_band.shape == (3, 18, 18)
    assert np.array_equal(per_band.sum(0), confusion_matrix(pred, gt, mask))
    near = distance_band_masks()["0-20m"]
    assert np.array_equal(per_band[0], confusion_matrix(pred, gt, mask & near))


def test_eval_json_carries_the_distance_bands(small_eval):
    output, res = small_eval
    assert "By distance" in output
    assert res["region"] == "all"  # the default: Occ3D's whole grid, and its tables carry the bands
    # a front-only checkpoint scored on the whole grid is told where its own setting is; a 360-degree one is not
    assert ("--region front scores it" in output) == (res["model_region"] == "front")
    assert set(res["bands"]) == {"0-20m", "20-40m"}  # what the tables promise, in the JSON too
    assert set(res["bands"]["0-20m"]) == {"iou", "precision", "recall", "f1", "miou", "class_iou"}
