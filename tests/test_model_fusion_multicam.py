"""Six-camera painting and multi-sweep accumulation, on hand-built rigs whose answers are worked out
by hand (pinhole u = cx + f x/z), independent of the fusion code."""

import numpy as np
import pytest

from occmodel import geometry
from occmodel.data.frame import CameraView, Frame, Sweep
from occmodel.model.fusion import fuse, input_channels

RED, GREEN, BLUE = (255, 0, 0), (0, 255, 0), (0, 0, 255)
# camera axes (x right, y down, z forward) as columns in the ego frame (x forward, y left, z up)
LOOK_FORWARD = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
LOOK_BACK = np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0]], float)
LOOK_LEFT = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)


def _camera(R, f, w, h, colour):
    T = np.eye(4)
    T[:3, :3] = R
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], float)
    image = np.zeros((h, w, 3), np.uint8)
    image[:] = colour
    return dict(image=image, intrinsics=K, cam_to_ego=T, ego_to_global=np.eye(4))


def _points(xyz):
    pts = np.zeros((len(xyz), 5), np.float32)
    pts[:, :3] = xyz
    pts[:, 3] = 100.0
    return pts


def _frame(points, rig, sweeps=(), timestamp=1_000_000):
    cameras = {ch: CameraView(ch, **kw) for ch, kw in rig.items()}
    return Frame("tok", "scene", "scene-x", 0, timestamp, np.eye(4), np.eye(4), _points(points), cameras=cameras,
                 sweeps=list(sweeps), meta={"sweeps_requested": len(sweeps)})


def _voxel(xyz):
    ijk, inside = geometry.points_to_voxels(np.array([xyz]))
    assert inside[0]
    return tuple(ijk[0])


def _by_voxel(fused):
    return {tuple(c): (tuple(int(v) for v in rgb), feats) for c, rgb, feats in zip(fused.coords, fused.rgb, fused.feats)}


RIG = {
    "CAM_FRONT": _camera(LOOK_FORWARD, 100.0, 400, 100, RED),  # u = 200 - 100 y/x
    "CAM_BACK": _camera(LOOK_BACK, 100.0, 400, 100, BLUE),
    "CAM_FRONT_LEFT": _camera(LOOK_LEFT, 50.0, 200, 100, GREEN),
}
POINTS = [
    (10.0, 0.0, 0.0),  # dead ahead: CAM_FRONT only
    (-10.0, 0.0, 0.0),  # behind: CAM_BACK only
    (7.0, 6.5, 0.0),  # in CAM_FRONT (u = 200 - 100*6.5/7) and CAM_FRONT_LEFT; 6.5/7 < 7/6.5 off-axis: front wins
    (6.5, 7.0, 0.0),  # in both; now CAM_FRONT_LEFT is nearer its centre (6.5/7 against 7/6.5)
    (0.5, 0.0, 5.0),  # overhead, closer than 1 m to every image plane: no camera sees it
]


def test_each_point_is_painted_by_the_camera_nearest_its_image_centre():
    fused = fuse(_frame(POINTS, RIG), cameras=list(RIG))
    got = _by_voxel(fused)
    assert fused.feats.shape[1] == input_channels(list(RIG)) == 5
    assert got[_voxel(POINTS[0])][0] == RED
    assert got[_voxel(POINTS[1])][0] == BLUE
    assert got[_voxel(POINTS[2])][0] == RED
    assert got[_voxel(POINTS[3])][0] == GREEN
    assert fused.n_points_in_image == 4


def test_a_point_no_camera_sees_keeps_its_intensity_with_no_colour():
    fused = fuse(_frame(POINTS, RIG), cameras=list(RIG))
    rgb, feats = _by_voxel(fused)[_voxel(POINTS[4])]
    assert np.all(feats[:3] == 0.0) and feats[4] == 0.0  # no colour, painted flag off
    assert feats[3] == pytest.approx((100 / 255 - 0.1) / 0.15, rel=1e-5)  # its intensity, normalised
    assert _by_voxel(fused)[_voxel(POINTS[0])][1][4] == 1.0


def test_front_only_is_the_papers_input_points_outside_cam_front_are_dropped():
    fused = fuse(_frame(POINTS, RIG))  # default: cameras = CAM_FRONT
    got = _by_voxel(fused)
    assert fused.feats.shape[1] == 4
    assert set(got) == {_voxel(POINTS[0]), _voxel(POINTS[2]), _voxel(POINTS[3])}
    assert all(rgb == RED for rgb, _ in got.values())


def test_previous_sweeps_are_motion_compensated_through_the_global_frame_with_their_time_lag():
    # 50 ms before the keyframe the ego stood 1 m further back (x = -1 in the global frame, which is the
    # keyframe's ego frame here); a return 9 m ahead of it is 8 m ahead of the keyframe's ego.
    back = np.eye(4)
    back[0, 3] = -1.0
    sweep = Sweep(points=_points([(9.0, 0.0, 0.0)]), lidar_to_ego=np.eye(4), ego_to_global=back, timestamp=950_000)
    frame = _frame([(10.0, 0.0, 0.0)], RIG, sweeps=[sweep])
    one = _by_voxel(fuse(frame, cameras=list(RIG), sweeps=1))
    two = _by_voxel(fuse(frame, cameras=list(RIG), sweeps=2))
    assert set(one) == {_voxel((10, 0, 0))}
    assert set(two) == {_voxel((10, 0, 0)), _voxel((8, 0, 0))}
    assert two[_voxel((8, 0, 0))][1][-1] == pytest.approx(0.05)
    assert two[_voxel((10, 0, 0))][1][-1] == 0.0


# --- the real keyframe (../shared/data/nuscenes-real; fixture real_frame in conftest.py) ----------
from conftest import DEVKIT_COUNTS  # noqa: E402


def test_real_keyframe_fuses_as_many_points_per_camera_as_the_devkit_projects(real_frame):
    for channel, count in DEVKIT_COUNTS.items():
        assert fuse(real_frame, cameras=[channel]).n_points_in_image == count, channel


def test_real_keyframe_six_cameras_paint_each_point_once_and_keep_every_in_grid_point(real_frame):
    six = fuse(real_frame, cameras=list(DEVKIT_COUNTS))
    # overlapping fields of view: each painted point counted once, so between the largest camera and the sum
    assert max(DEVKIT_COUNTS.values()) < six.n_points_in_image < sum(DEVKIT_COUNTS.values())
    ijk, inside = geometry.points_to_voxels(real_frame.points_ego())
    assert len(six) == len(np.unique(ijk[inside], axis=0))  # every in-grid point kept, painted or not
    painted = six.feats[:, 4] > 0
    assert 0.5 < painted.mean() < 1.0  # most voxels coloured; the ones no camera sees keep only intensity
