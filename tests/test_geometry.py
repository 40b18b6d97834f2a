"""Transforms and projection follow the devkit's conventions."""

import numpy as np

from occmodel import geometry as g


def test_quaternion_round_trip_and_convention():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        R = g.quat_to_matrix(q)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        assert np.allclose(g.matrix_to_quat(R), q)
    # (w,x,y,z): a +90 degree yaw takes ego x (forward) to y (left)
    assert np.allclose(g.quat_to_matrix(g.yaw_quat(np.pi / 2)) @ [1, 0, 0], [0, 1, 0])


def test_nuscenes_camera_rotation_looks_forward():
    # CAM_FRONT's calibrated rotation in nuScenes: camera z (optical axis) = ego x, camera x = ego -y.
    R = g.quat_to_matrix([0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755])
    assert np.allclose(R @ [0, 0, 1], [1, 0, 0], atol=0.02)
    assert np.allclose(R @ [1, 0, 0], [0, -1, 0], atol=0.02)


def test_chain_goes_through_the_global_frame():
    lidar_to_ego = g.make_transform([0.9, 0, 1.8], g.yaw_quat(-np.pi / 2))
    cam_to_ego = g.make_transform([1.7, 0, 1.5], [0.5, -0.5, 0.5, -0.5])
    ego_l = g.make_transform([100, 200, 0], g.yaw_quat(0.3))
    ego_c = g.make_transform([100.2, 200.1, 0], g.yaw_quat(0.31))
    T = g.lidar_to_camera(lidar_to_ego, ego_l, ego_c, cam_to_ego)
    p = np.array([[3.0, 10.0, -1.0]])
    manual = g.invert(cam_to_ego) @ g.invert(ego_c) @ ego_l @ lidar_to_ego @ np.r_[p[0], 1]
    assert np.allclose(g.transform_points(T, p)[0], manual[:3])
    assert np.allclose(g.invert(T) @ T, np.eye(4))


def test_projection_keeps_what_the_devkit_keeps():
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    pts = np.array([[0, 0, 10.0], [0, 0, 0.5], [0, 0, -5], [100, 0, 10], [1.0, 0.5, 20]])
    pr = g.project_to_image(pts, K, (900, 1600))
    assert list(pr.index) == [0, 4]
    assert np.allclose(pr.uv[0], [816.3, 491.5])
    assert np.allclose(pr.uv[1], [816.3 + 1266.4 * 1 / 20, 491.5 + 1266.4 * 0.5 / 20])


def test_voxel_centres_follow_occ3d():
    assert np.allclose(g.voxel_centers([[0, 0, 0]]), [[-39.8, -39.8, -0.8]])
    assert np.allclose(g.voxel_centers([[199, 199, 15]]), [[39.8, 39.8, 5.2]])
    ijk, inside = g.points_to_voxels(np.array([[-39.8, -39.8, -0.8], [40.1, 0, 0], [0.0, 0.0, 5.39]]))
    assert ijk[0].tolist() == [0, 0, 0] and inside.tolist() == [True, False, True] and ijk[2].tolist() == [100, 100, 15]
