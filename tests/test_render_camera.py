"""Virtual camera presets, explicit eye / look-at, and bad camera options."""

import numpy as np
import pytest

from occmodel import geometry
from occmodel.runtime.errors import DataError
from occviz.sinks.render.camera import PRESETS, bev_camera, camera_spec, parse_vec3, scaled_intrinsics

SIZE = (640, 360)


def project(cam, xyz):
    uv, depth = cam.project(np.atleast_2d(xyz))
    return uv, depth


def centre(size):
    return np.array([(size[0] - 1) / 2, (size[1] - 1) / 2])


def test_chase_looks_ahead_from_behind_and_above():
    cam = camera_spec("chase").camera(SIZE)
    assert cam.eye[0] < 0 and cam.eye[2] > 2  # behind and above the ego
    (u, v), = project(cam, [1e4, 0.0, 0.0])[0]  # ego forward, far away: its vanishing point
    assert abs(u - centre(SIZE)[0]) < 1 and v < SIZE[1] / 2
    (u0, v0), = project(cam, [0.0, 0.0, 0.0])[0]
    assert 0 <= u0 < SIZE[0] and SIZE[1] / 2 < v0 < SIZE[1]  # the ego itself in the lower half
    # ego +y (left) projects to the left of the image
    assert project(cam, [10.0, 5.0, 0.0])[0][0, 0] < project(cam, [10.0, -5.0, 0.0])[0][0, 0]


def test_default_is_chase():
    assert np.allclose(camera_spec().camera(SIZE).ego_from_camera, camera_spec("chase").camera(SIZE).ego_from_camera)


def test_top_looks_down_and_fits_the_grid():
    cam = camera_spec("top").camera(SIZE)
    assert np.allclose(cam.ego_from_camera[:3, 2], [0, 0, -1])  # optical axis straight down
    corners = np.array([[x, y, 0.0] for x in (-40, 40) for y in (-40, 40)])
    uv, depth = project(cam, corners)
    assert (depth > 0).all() and (uv >= 0).all() and (uv[:, 0] < SIZE[0]).all() and (uv[:, 1] < SIZE[1]).all()
    (_, v_ahead), = project(cam, [10.0, 0, 0])[0]
    (_, v_ego), = project(cam, [0.0, 0, 0])[0]
    assert v_ahead < v_ego  # forward is up, as in the BEV


def test_orbit_turns_with_the_frame_index():
    spec = camera_spec("orbit")
    eyes = [spec.camera(SIZE, i, 20).eye for i in range(20)]
    assert not np.allclose(eyes[0], eyes[5])
    assert np.allclose(spec.camera(SIZE, 20, 20).eye, eyes[0])  # one full turn over the video
    r = [np.linalg.norm(e[:2]) for e in eyes]
    assert np.allclose(r, r[0]) and np.allclose([e[2] for e in eyes], eyes[0][2])
    for i in (0, 7, 13):  # always looking at the ego
        assert np.allclose(project(spec.camera(SIZE, i, 20), [0.0, 0.0, 0.0])[0][0], centre(SIZE), atol=1e-6)


def test_explicit_eye_look_at_projects_to_the_centre():
    spec = camera_spec(None, eye="5,5,5", look_at="1, 2, 0", fov="45")
    cam = spec.camera(SIZE)
    assert np.allclose(cam.eye, [5, 5, 5])
    assert np.allclose(project(cam, [1.0, 2.0, 0.0])[0][0], centre(SIZE), atol=1e-6)
    assert np.isclose(cam.K[0, 0], (SIZE[0] / 2) / np.tan(np.radians(45) / 2))
    R = cam.ego_from_camera[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
    assert R[2, 1] < 0  # image down points down in the world


@pytest.mark.parametrize("text", ["1,2", "a,b,c", "1,2,3,4", "nan,1,2", "", "1;2;3"])
def test_malformed_eye_is_one_line_data_error(text):
    with pytest.raises(DataError) as e:
        camera_spec(eye=text)
    assert "--eye" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(DataError):
        parse_vec3(text)


def test_unknown_preset_names_the_valid_ones():
    with pytest.raises(DataError) as e:
        camera_spec("drone")
    assert all(p in str(e.value) for p in PRESETS) and "drone" in str(e.value)


@pytest.mark.parametrize("fov", ["0", "200", "wide"])
def test_bad_fov(fov):
    with pytest.raises(DataError, match="--fov"):
        camera_spec(fov=fov)


def test_eye_equal_to_look_at_is_refused():
    with pytest.raises(DataError):
        camera_spec(eye="1,2,3", look_at="1,2,3")


def test_bev_camera_matches_bev_image_orientation():
    from occviz.layers.frame import bev_image

    labels = np.full(geometry.GRID_SHAPE, 17, np.uint8)
    labels[150, 30, 2] = 4  # ahead (+x) and to the right (-y)
    side = 400
    import cv2

    img = cv2.resize(bev_image(labels, scale=2), (side, side), interpolation=cv2.INTER_NEAREST)
    rows, cols = np.nonzero((img != 30).any(-1))
    cam = bev_camera(side)
    (u, v), = cam.project(geometry.voxel_centers(np.array([[150, 30, 2]])))[0]
    assert cols.min() - 0.5 <= u <= cols.max() + 0.5 and rows.min() - 0.5 <= v <= rows.max() + 0.5
    assert np.allclose(cam.project([[40.0, 40.0, 0.0]])[0], [[-0.5, -0.5]])  # front-left corner: top-left


def test_scaled_intrinsics_keep_pixel_centres():
    K = np.array([[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]])
    K2 = scaled_intrinsics(K, 0.25, 0.25)
    # the full image's edge (-0.5) stays the scaled image's edge
    x = np.array([(-0.5 - 816.0) / 1266.0, (-0.5 - 491.0) / 1266.0, 1.0])
    assert np.allclose((K2 @ x)[:2], [-0.5, -0.5])
