"""The CPU voxel rasterizer against independent oracles: projected block corners, occlusion,
culling and per-face shading."""

import cv2
import numpy as np
import pytest

from occmodel import geometry
from occmodel.classes import PALETTE, class_id
from occviz.sinks.render.camera import camera_spec
from occviz.sinks.render.raster import BACKGROUND, render_voxels, visible_faces

SIZE = (320, 240)


def block(lo, hi):
    """All cells lo <= ijk < hi."""
    g = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij")
    return np.stack(g, -1).reshape(-1, 3)


def corners_ego(lo, hi):
    lo = geometry.GRID_MIN + np.asarray(lo) * geometry.VOXEL_SIZE
    hi = geometry.GRID_MIN + np.asarray(hi) * geometry.VOXEL_SIZE
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def project_with_sidecar(panel: dict, xyz: np.ndarray) -> np.ndarray:
    """The oracle's own pinhole projection, from the sidecar's K and ego_from_camera only."""
    K, T = np.array(panel["K"]), np.array(panel["ego_from_camera"])
    cam = (np.linalg.inv(T) @ np.c_[xyz, np.ones(len(xyz))].T)[:3].T
    assert (cam[:, 2] > 0).all()
    uv = (K @ cam.T).T
    return uv[:, :2] / uv[:, 2:3]


def hull_mask(uv: np.ndarray, size) -> np.ndarray:
    m = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillConvexPoly(m, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    return m.astype(bool)


def drawn(img):
    return (img != np.array(BACKGROUND, np.uint8)).any(-1)


def grow(m, px):
    return cv2.dilate(m.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def shrink(m, px):
    return cv2.erode(m.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def is_multiple_of(pixels: np.ndarray, color: np.ndarray) -> np.ndarray:
    """Per pixel: the colour is f * ``color`` for some 0 < f <= 1, within rounding."""
    pixels = pixels.astype(np.float64).reshape(-1, 3)
    color = color.astype(np.float64)
    f = pixels.sum(1) / color.sum()
    return (f > 0) & (f <= 1.0 + 1e-6) & (np.abs(pixels - f[:, None] * color) <= 1.5).all(1)


CAM = camera_spec(eye=(-12.0, 5.0, 7.0), look_at=(2.0, -1.0, 1.0), fov=60).camera(SIZE)
LO, HI = (100, 95, 3), (106, 99, 7)


def test_block_covers_its_projected_hull_in_its_colour():
    truck = PALETTE[class_id("truck")]
    ijk = block(LO, HI)
    img = render_voxels(ijk, np.broadcast_to(truck, ijk.shape), CAM)
    oracle = hull_mask(project_with_sidecar(CAM.sidecar(), corners_ego(LO, HI)), SIZE)
    mask = drawn(img)
    assert oracle.sum() > 1000  # a sizeable block on screen
    assert not (shrink(oracle, 2) & ~mask).any(), "pixels inside the projected block left undrawn"
    assert not (mask & ~grow(oracle, 2)).any(), "pixels drawn outside the projected block"
    assert is_multiple_of(img[mask], truck).all()


def test_shading_top_brighter_than_sides_and_faces_differ():
    car = PALETTE[class_id("car")]
    ijk = block(LO, HI)
    img = render_voxels(ijk, np.broadcast_to(car, ijk.shape), CAM)
    c = corners_ego(LO, HI)
    top = c[c[:, 2] == c[:, 2].max()].mean(0)
    back = c[c[:, 0] == c[:, 0].min()].mean(0)  # the -x face, turned towards the eye (eye x < block x)
    side = c[c[:, 1] == c[:, 1].max()].mean(0)  # the +y face (eye y > block y)
    (ut, vt), (ub, vb), (us, vs) = np.round(project_with_sidecar(CAM.sidecar(), np.stack([top, back, side]))).astype(int)
    pt, pb, ps = img[vt, ut].astype(int), img[vb, ub].astype(int), img[vs, us].astype(int)
    assert pt.sum() > pb.sum() and pt.sum() > ps.sum()
    assert pb.sum() != ps.sum()
    assert np.abs(pt - car).max() <= 1  # the top face is the palette colour itself
    assert len(np.unique(img[drawn(img)], axis=0)) == 3  # three faces seen, three shades


@pytest.mark.parametrize("near_first", [True, False])
def test_nearer_block_hides_farther_one(near_first):
    near_c, far_c = PALETTE[class_id("pedestrian")], PALETTE[class_id("vegetation")]
    near_lo, near_hi = (95, 102, 10), (97, 105, 12)  # between the eye and the far block
    far_lo, far_hi = (110, 94, 2), (116, 100, 9)
    a, b = block(near_lo, near_hi), block(far_lo, far_hi)
    parts = [(a, near_c), (b, far_c)] if near_first else [(b, far_c), (a, near_c)]
    ijk = np.concatenate([p[0] for p in parts])
    col = np.concatenate([np.broadcast_to(p[1], p[0].shape) for p in parts])
    img = render_voxels(ijk, col, CAM)
    side = CAM.sidecar()
    m_near = hull_mask(project_with_sidecar(side, corners_ego(near_lo, near_hi)), SIZE)
    m_far = hull_mask(project_with_sidecar(side, corners_ego(far_lo, far_hi)), SIZE)
    overlap = shrink(m_near, 2) & shrink(m_far, 2)
    assert overlap.sum() > 200
    assert is_multiple_of(img[overlap], near_c).all()
    only_far = shrink(m_far & ~grow(m_near, 2), 2)
    assert only_far.sum() > 200 and is_multiple_of(img[only_far], far_c).all()


def test_interior_and_back_faces_culled():
    eye = geometry.GRID_MIN + np.array([20.0, 20.0, 20.0]) * geometry.VOXEL_SIZE  # past the block on +x, +y, +z
    cube = block((5, 5, 5), (8, 8, 8))
    vox, dirs = visible_faces(cube, eye)
    assert len(vox) == 27  # three outer 3x3 sides, nothing inside, nothing turned away
    assert sorted(np.unique(dirs)) == [0, 2, 4]  # +x, +y, +z
    centre = np.flatnonzero((cube == 6).all(1))[0]
    assert centre not in vox
    one, d1 = visible_faces(np.array([[5, 5, 5]]), eye)
    assert len(one) == 3


def test_empty_and_behind_draw_nothing():
    img = render_voxels(np.zeros((0, 3), int), np.zeros((0, 3), np.uint8), CAM)
    assert img.shape == (SIZE[1], SIZE[0], 3) and not drawn(img).any()
    behind = block((30, 110, 2), (34, 114, 6))  # x ~ -28 m: behind the eye at x = -12
    assert not drawn(render_voxels(behind, np.full(behind.shape, 200, np.uint8), CAM)).any()


def test_ground_slab_has_no_holes_by_ray_casting():
    """Every pixel whose ray meets the top of a 200x200 slab inside its extent shows the top face's
    colour: no cracks between faces, nothing lost to the view cull, even for faces far below a pixel."""
    road = PALETTE[class_id("driveable_surface")]
    slab = block((0, 0, 2), (200, 200, 3))  # z from -0.2 to 0.2 m
    cam = camera_spec("chase").camera((320, 180))
    img = render_voxels(slab, np.broadcast_to(road, slab.shape), cam)
    u, v = np.meshgrid(np.arange(320), np.arange(180))
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(cam.K).T @ cam.ego_from_camera[:3, :3].T
    eye = cam.eye
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (0.2 - eye[2]) / rays[:, 2]
    hit = eye + s[:, None] * rays
    on = (s > 0) & (np.abs(hit[:, 0]) < 39.0) & (np.abs(hit[:, 1]) < 39.0)
    assert on.sum() > 10000
    assert (img.reshape(-1, 3)[on] == road).all()
