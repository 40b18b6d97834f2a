"""Training augmentation moves input and ground truth together and drops the documented share."""

from __future__ import annotations

import numpy as np

from occmodel.classes import FREE
from occmodel.model.train import Sample, TrainConfig, augment, collate_host, shift_volume, to_device


def _sample():
    labels = np.full((200, 200, 16), FREE, np.uint8)
    region = np.zeros((200, 200, 16), bool)
    coords = np.array([[100, 100, 3], [0, 5, 1], [199, 199, 0]])
    for c in coords:
        labels[tuple(c)] = 4
    region[50:150, 50:150] = True
    region[0, 5, 1] = region[199, 199, 0] = True
    return Sample("t", coords, np.zeros((3, 4), np.float32), labels, region)


def test_shift_volume_crops_and_fills():
    v = np.arange(4 * 3 * 1).reshape(4, 3, 1)
    s = shift_volume(v, 1, -1, -7)
    assert s[0, :, 0].tolist() == [-7, -7, -7] and s[:, 2, 0].tolist() == [-7] * 4
    assert s[1, 0, 0] == v[0, 1, 0] and s[3, 1, 0] == v[2, 2, 0]


def test_augment_translates_input_and_gt_together():
    cfg = TrainConfig(data=".", out="x", drop_fraction=0.0, feature_noise=0.05)
    s = _sample()
    for seed in range(5):
        a = augment(s, np.random.default_rng(seed), cfg)
        # every input voxel that stayed inside the grid still sits on its car voxel
        assert len(a.coords) >= 1
        assert (a.labels[a.coords[:, 0], a.coords[:, 1], a.coords[:, 2]] == 4).all()
        assert (a.labels != FREE).sum() == len(a.coords)  # GT cropped exactly where the input was
        assert a.region.sum() <= s.region.sum()
        assert abs(a.feats.std() - 0.05) < 0.05  # noise of the documented size


def test_augment_drops_a_tenth_of_the_region():
    cfg = TrainConfig(data=".", out="x", max_shift=0)
    s = _sample()
    a = augment(s, np.random.default_rng(0), cfg)
    kept = a.region.sum() / s.region.sum()
    assert 0.88 < kept < 0.92


def test_collate_batches_targets_inside_the_region():
    cfg = TrainConfig(data=".", out="x", max_shift=0, drop_fraction=0.0)
    s = augment(_sample(), np.random.default_rng(0), cfg)
    x, t = to_device(collate_host([s, s]), "cpu")
    assert x.batch_size == 2 and len(x) == 6
    assert t.occupied.shape == (6, 4)  # the 3 car voxels lie inside the region, in both samples
    assert t.labels.shape == (2, 200, 200, 16) and t.region_dense.dtype.is_floating_point is False
    assert sorted(set(t.occupied[:, 0].tolist())) == [0, 1]


def test_frames_without_gt_are_not_training_samples():
    from occmodel.data.frame import Frame
    from occmodel.model.train import prepare

    f = Frame(sample_token="t", scene_token="s", scene_name="x", index=0, timestamp=0,
              image=np.zeros((900, 1600, 3), np.uint8), intrinsics=np.eye(3), cam_to_ego=np.eye(4),
              lidar_to_ego=np.eye(4), ego_to_global_cam=np.eye(4), ego_to_global_lidar=np.eye(4),
              points=np.zeros((0, 5), np.float32), gt=None)
    assert prepare(f) is None
