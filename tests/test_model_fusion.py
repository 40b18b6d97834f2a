"""Fusion: LiDAR points painted with the right pixels, voxelised and averaged on the Occ3D grid."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from occmodel import geometry
from occmodel.data.frame import Frame
from occmodel.model.fusion import (
    RGB_MEAN,
    RGB_STD,
    TinyImageEncoder,
    bilinear_sample,
    fuse,
    group_mean,
    sample_feature_maps,
    voxel_groups,
)

def voxel_mean(ijk: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fusion's voxel averaging: its point groups, then the mean of each group's values."""
    coords, inv, counts = voxel_groups(ijk)
    return coords, group_mean(inv, counts, values)


K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
CAM = geometry.make_transform([1.7, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5])  # camera z = ego x


def make_frame(points_ego: np.ndarray, image: np.ndarray, intensity: float = 100.0) -> Frame:
    lidar = geometry.make_transform([0.94, 0.0, 1.84], geometry.yaw_quat(-np.pi / 2))
    pts = geometry.transform_points(geometry.invert(lidar), points_ego)
    points = np.concatenate([pts, np.full((len(pts), 1), intensity), np.zeros((len(pts), 1))], 1).astype(np.float32)
    return Frame(
        sample_token="t", scene_token="s", scene_name="scene-x", index=0, timestamp=0, image=image, intrinsics=K,
        cam_to_ego=CAM, lidar_to_ego=lidar, ego_to_global_cam=np.eye(4), ego_to_global_lidar=np.eye(4), points=points,
    )


def test_bilinear_sample_matches_hand_interpolation():
    img = np.zeros((4, 5, 1), np.float32)
    img[1, 2, 0], img[1, 3, 0], img[2, 2, 0], img[2, 3, 0] = 10, 20, 30, 40
    got = bilinear_sample(img, np.array([[2.25, 1.5], [3.0, 2.0], [2.0, 1.0]]))
    # (u=2.25, v=1.5): rows interpolate 10..20 -> 12.5 and 30..40 -> 32.5, then halfway -> 22.5
    np.testing.assert_allclose(got[:, 0], [22.5, 40.0, 10.0])


def test_voxel_mean_averages_points_sharing_a_voxel():
    ijk = np.array([[1, 2, 3], [1, 2, 3], [0, 0, 0]])
    coords, means = voxel_mean(ijk, np.array([[1.0, 10.0], [3.0, 30.0], [5.0, 50.0]]))
    order = np.lexsort(coords.T[::-1])
    np.testing.assert_array_equal(coords[order], [[0, 0, 0], [1, 2, 3]])
    np.testing.assert_allclose(means[order], [[5, 50], [2, 20]])


def test_fuse_paints_points_with_the_pixels_they_project_to():
    # left half of the image red, right half blue; camera x (right in the image) = ego -y
    img = np.zeros((900, 1600, 3), np.uint8)
    img[:, :800] = (255, 0, 0)
    img[:, 800:] = (0, 0, 255)
    pts = np.array([
        [20.1, 5.1, 0.5],  # ahead, to the left -> red
        [20.1, -5.1, 0.5],  # ahead, to the right -> blue
        [-20.0, 0.0, 0.5],  # behind the camera -> dropped
        [60.0, 0.0, 0.5],  # in the image but outside the 40 m grid -> counted, not voxelised
    ])
    f = fuse(make_frame(pts, img, intensity=255.0))
    assert f.n_points_in_image == 3
    assert len(f) == 2 and f.coords.dtype == np.int64 and f.feats.dtype == np.float32 and f.feats.shape[1] == 4
    by_y = {int(c[1]): (rgb, ft) for c, rgb, ft in zip(f.coords, f.rgb, f.feats)}
    left = geometry.points_to_voxels(pts[:1])[0][0]
    right = geometry.points_to_voxels(pts[1:2])[0][0]
    np.testing.assert_array_equal(by_y[int(left[1])][0], [255, 0, 0])
    np.testing.assert_array_equal(by_y[int(right[1])][0], [0, 0, 255])
    # normalised features: RGB standardised with the fixed constants
    np.testing.assert_allclose(by_y[int(left[1])][1][:3], (np.array([1.0, 0, 0]) - RGB_MEAN) / RGB_STD, rtol=1e-5)
    assert {tuple(c) for c in f.coords} == {tuple(left), tuple(right)}


def test_fuse_empty_scan_gives_empty_input():
    f = fuse(make_frame(np.zeros((0, 3)), np.zeros((900, 1600, 3), np.uint8)))
    assert len(f) == 0 and f.feats.shape == (0, 4) and f.n_points_in_image == 0


def test_image_features_are_sampled_at_scaled_coordinates():
    # a map that equals its own column index: sampling at image column u must give u * (map width / image width)
    h, w = 90, 160
    fm = torch.arange(w // 4, dtype=torch.float32).repeat(h // 4, 1)[None]
    uv = np.array([[100.5, 10.0], [80.0, 30.0], [3.2, 50.0]])
    got = sample_feature_maps([fm], uv, (h, w))[:, 0]
    np.testing.assert_allclose(got, (uv[:, 0] + 0.5) / 4 - 0.5, atol=1e-4)


def test_fuse_with_tiny_image_encoder_appends_channels():
    enc = TinyImageEncoder()
    img = np.random.default_rng(0).integers(0, 255, (900, 1600, 3), dtype=np.uint8)
    f = fuse(make_frame(np.array([[20.0, 0.0, 0.5]]), img), enc)
    assert f.feats.shape == (1, 4 + sum(enc.out_channels))
    assert np.isfinite(f.feats).all()


def test_tiny_image_encoder_rejects_missing_weights(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        TinyImageEncoder(weights=tmp_path / "nope.safetensors")
