"""Cheaper six-camera painting paints (almost) what a full-size bilinear sample does: the half-size JPEG
decode sampled at the matching sub-pixel position, against the full-size decode sampled by the plain
bilinear formula, on the six real nuScenes images; and a camera no point falls into is never decoded."""

from __future__ import annotations

import numpy as np
import pytest

from occmodel.data.frame import CameraView, Frame
from occmodel.model.fusion import PAINT_REDUCTION, bilinear_sample, fuse, reduced_position

LOOK_FORWARD = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera x right, y down, z forward in ego axes
LOOK_BACK = np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0]], float)


def bilinear_by_hand(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The textbook bilinear interpolation, pixel centres at integer positions (the reference)."""
    out = np.zeros((len(uv), 3))
    img = image.astype(np.float64)
    for n, (u, v) in enumerate(uv):
        u0, v0 = int(np.floor(u)), int(np.floor(v))
        a, b = u - u0, v - v0
        out[n] = ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1]
                  + (1 - a) * b * img[v0 + 1, u0] + a * b * img[v0 + 1, u0 + 1])
    return out


def test_half_size_colours_stay_within_a_one_pixel_shift_of_the_full_size_sample(real_frame):
    # Tolerance: the colour change of moving the projection by one full-size pixel (nuScenes'
    # calibration is not better than that), and a small absolute bound on the mean.
    rng = np.random.default_rng(0)
    for channel, view in real_frame.cameras.items():
        proj = real_frame.project_lidar(channel=channel)
        uv = proj.uv[rng.permutation(len(proj.uv))[:400]]  # 400 of the points the devkit projects there
        uv = uv[(uv[:, 0] < view.image_hw[1] - 2) & (uv[:, 1] < view.image_hw[0] - 2)]
        full = bilinear_by_hand(view.image, uv)
        small = view.reduced(PAINT_REDUCTION)
        assert small.shape == (450, 800, 3)  # 1600x900 decoded at half size
        got = bilinear_sample(small, reduced_position(uv, view.image_hw, small.shape[:2]))
        shifted = bilinear_by_hand(view.image, uv + [1.0, 0.0])
        err, shift = np.abs(got - full), np.abs(shifted - full)
        assert err.mean() <= 2.0 and err.mean() < shift.mean(), (channel, err.mean(), shift.mean())
        assert np.percentile(err, 95) <= 6.0 and np.percentile(err, 95) < np.percentile(shift, 95), channel
        assert np.abs(got.mean(0) - full.mean(0)).max() <= 0.5, channel  # no colour cast


def test_reduced_position_maps_pixel_centres_onto_the_smaller_grid():
    # full-size pixels 0 and 1 are covered by half-size pixel 0, whose centre lies between them (0.5)
    uv = np.array([[0.5, 0.5], [1599.5, 899.5], [-0.5, -0.5]])
    np.testing.assert_allclose(reduced_position(uv, (900, 1600), (450, 800)), [[0.0, 0.0], [799.5, 449.5], [-0.5, -0.5]])


def test_six_camera_fusion_is_the_same_run_after_run(real_frame):
    a = fuse(real_frame, cameras=list(real_frame.cameras), sweeps=1)
    b = fuse(real_frame, cameras=list(real_frame.cameras), sweeps=1)
    np.testing.assert_array_equal(a.coords, b.coords)
    np.testing.assert_array_equal(a.feats, b.feats)


def _view(channel, R, image):
    T = np.eye(4)
    T[:3, :3] = R
    K = np.array([[100.0, 0, 200], [0, 100.0, 50], [0, 0, 1]])
    return CameraView(channel, image, K, T, np.eye(4), image_hw=(100, 400))


def test_a_camera_no_point_falls_into_is_never_decoded():
    def never():
        raise AssertionError("CAM_BACK was decoded although no point falls into it")

    red = np.zeros((100, 400, 3), np.uint8)
    red[..., 0] = 255
    cams = {"CAM_FRONT": _view("CAM_FRONT", LOOK_FORWARD, red), "CAM_BACK": _view("CAM_BACK", LOOK_BACK, never)}
    pts = np.zeros((2, 5), np.float32)
    pts[:, :3] = [(10.0, 0.0, 0.0), (12.0, 1.0, 0.0)]  # both ahead
    frame = Frame("tok", "s", "scene-x", 0, 0, np.eye(4), np.eye(4), pts, cameras=cams)
    fused = fuse(frame, cameras=["CAM_FRONT", "CAM_BACK"])
    assert len(fused) == 2 and all(tuple(c) == (255, 0, 0) for c in fused.rgb.tolist())
    with pytest.raises(AssertionError, match="decoded"):
        cams["CAM_BACK"].image  # the loader was there, and would have run


def test_voxel_groups_are_numpys_unique_of_the_linear_index():
    from occmodel.model.fusion import voxel_groups

    rng = np.random.default_rng(0)
    ijk = np.stack([rng.integers(0, 200, 5000), rng.integers(0, 200, 5000), rng.integers(0, 16, 5000)], 1)
    ijk = np.concatenate([ijk, ijk[:1000]])  # voxels with several points
    coords, inv, counts = voxel_groups(ijk)
    uniq, want_inv, want_counts = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    np.testing.assert_array_equal(coords, uniq)
    np.testing.assert_array_equal(inv, want_inv.ravel())
    np.testing.assert_array_equal(counts, want_counts)
