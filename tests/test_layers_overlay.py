"""Voxels drawn over the camera image: in the right place, and the nearest surface wins."""

import numpy as np

from occmodel import geometry
from occviz.layers.frame import project_voxels

K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
# Camera at the height and lateral position of voxel column (j=99, k=2), looking along ego +x.
CAM_TO_EGO = geometry.make_transform([0.0, -0.2, 0.0], [0.5, -0.5, 0.5, -0.5])
EGO_TO_CAM = geometry.invert(CAM_TO_EGO)
RED, BLUE = np.array([255, 0, 0], np.uint8), np.array([0, 0, 255], np.uint8)


def centre(img):
    return img[int(K[1, 2]), int(K[0, 2])]


def test_a_voxel_on_the_optical_axis_is_drawn_at_the_principal_point():
    image = np.full((900, 1600, 3), 100, np.uint8)
    out = project_voxels(image, np.array([[125, 99, 2]]), RED[None], EGO_TO_CAM, K)  # 10.2 m ahead
    assert out[int(K[1, 2]), int(K[0, 2]), 0] > 150 and out[int(K[1, 2]), int(K[0, 2]), 2] < 100
    # its footprint is about the voxel's projected size (0.4 m at 10.2 m ~ 50 px), not the whole image
    changed = np.argwhere((out != image).any(axis=2))
    extent = changed.max(axis=0) - changed.min(axis=0)
    assert 30 <= extent[0] <= 80 and 30 <= extent[1] <= 80
    assert (out[0, 0] == image[0, 0]).all()


def test_the_nearest_voxel_wins_whatever_the_order():
    image = np.zeros((900, 1600, 3), np.uint8)
    far, near = [125, 99, 2], [110, 99, 2]  # 10.2 m and 4.2 m ahead on the same ray
    for ijk, cols in (([far, near], [RED, BLUE]), ([near, far], [BLUE, RED])):
        out = project_voxels(image, np.array(ijk), np.array(cols), EGO_TO_CAM, K)
        c = centre(out)
        assert c[2] > 100 and c[0] == 0, c


def test_voxels_behind_the_camera_are_not_drawn():
    image = np.zeros((900, 1600, 3), np.uint8)
    out = project_voxels(image, np.array([[80, 99, 2]]), RED[None], EGO_TO_CAM, K)  # 7.8 m behind
    assert (out == image).all()
