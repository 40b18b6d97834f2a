"""Occ3D's visibility rules (occmodel.data.visibility) on small hand-built volumes.

Every expected voxel below is reasoned out by hand from the geometry of the case: a camera sits at
the centre of voxel (100, 100, 6), i.e. at (0.2, 0.2, 1.6) m in the ego frame, and the ground is
layer k = 2 (z in [-0.2, 0.2) m).
"""

from __future__ import annotations

import numpy as np

from occmodel.data.visibility import camera_mask, lidar_mask
from occmodel.geometry import GRID_SHAPE

EYE = np.array([0.2, 0.2, 1.6])  # centre of voxel (100, 100, 6)
K_WIDE = np.array([[400.0, 0, 800.0], [0, 400.0, 450.0], [0, 0, 1.0]])  # ~127 degrees across
HW = (900, 1600)
# Camera axes in the ego frame (x right, y down, z forward): looking along +x, and along -x.
R_FRONT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_BACK = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _cam(R: np.ndarray, eye=EYE):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, eye
    return T, K_WIDE, HW


def _ground() -> np.ndarray:
    occ = np.zeros(GRID_SHAPE, bool)
    occ[:, :, 2] = True
    return occ


def test_a_wall_hides_what_stands_behind_it():
    occ = np.zeros(GRID_SHAPE, bool)
    occ[120, 80:121, :] = True  # a wall 8 m ahead, one voxel thick, 16 m wide, full height
    occ[140:143, 99:102, 5:8] = True  # a box 16 m ahead, straight behind the wall
    m = camera_mask(occ, [_cam(R_FRONT)])
    assert m[120, 100, 6] == 1  # the wall's face
    assert m[110, 100, 6] == 1 and m[105, 100, 6] == 1  # free space in front of it
    assert m[121, 100, 6] == 0 and m[130, 100, 6] == 0  # behind it
    assert m[140:143, 99:102, 5:8].sum() == 0  # the box behind the wall is never reached
    assert m[90, 100, 6] == 0  # behind the camera


def test_open_sky_above_an_empty_street_is_unobserved():
    m = camera_mask(_ground(), [_cam(R_FRONT)])
    # Every target is on the ground, below the camera, so every ray goes down from layer 6.
    assert m[:, :, 7:].sum() == 0
    assert m[:, :, :2].sum() == 0  # under the ground
    assert m[110, 100, 2] == 1 and m[104, 100, 4] == 1  # the road ahead and the air over it
    assert m[80, 100, 2] == 0  # behind the camera: outside its image


def test_a_thin_pole_far_away_is_visible_and_hides_the_voxel_behind_it():
    occ = _ground()
    occ[185, 100, 3:13] = True  # a 0.4 m pole 34 m ahead, from the ground up to z = 4.2 m
    m = camera_mask(occ, [_cam(R_FRONT)])
    # Rays to the pole's voxels stay above z = 0.4 m, clear of the ground layer: all reached.
    assert m[185, 100, 3:13].tolist() == [1] * 10
    assert m[186, 100, 6] == 0  # directly behind the pole at the camera's height


def test_the_mask_is_the_union_over_cameras():
    occ = np.zeros(GRID_SHAPE, bool)
    occ[120, 90:111, 4:9] = True  # ahead
    occ[80, 90:111, 4:9] = True  # behind
    front = camera_mask(occ, [_cam(R_FRONT)])
    both = camera_mask(occ, [_cam(R_FRONT), _cam(R_BACK)])
    assert front[120, 100, 6] == 1 and front[80, 100, 6] == 0
    assert both[120, 100, 6] == 1 and both[80, 100, 6] == 1 and both[90, 100, 6] == 1
    assert np.all(both >= front)


def test_lidar_marks_the_ray_up_to_and_including_its_return():
    # One return at the centre of voxel (110, 100, 6), 4 m straight ahead; one beyond the grid.
    pts = np.array([[4.2, 0.2, 1.6], [60.0, 0.2, 1.6]])
    m = lidar_mask(EYE, pts[:1])
    expected = np.zeros(GRID_SHAPE, np.uint8)
    expected[100:111, 100, 6] = 1
    assert np.array_equal(m, expected)
    # A return beyond the grid: Occ3D crops the cloud to the grid first, so it marks nothing;
    # uncropped, it marks its ray up to the grid's edge.
    assert np.array_equal(lidar_mask(EYE, pts), expected)
    expected[100:200, 100, 6] = 1
    assert np.array_equal(lidar_mask(EYE, pts, crop=False), expected)
