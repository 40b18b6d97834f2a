"""The generator's geometric kernels against brute force: ray/primitive hits, voxel/primitive
overlap, voxel traversal, and the ray windows the sensors use to skip work."""

from __future__ import annotations

import numpy as np

from occmodel.geometry import GRID_MIN, GRID_SHAPE, VOXEL_SIZE, make_transform, yaw_quat
from occmodel.data.synth import camera, labels, lidar
from occmodel.data.synth.ground import GroundMap
from occmodel.data.synth.primitives import BOX, CYL, ELL, Prims, PartList, concat, place
from occmodel.data.synth.raycast import cast_windows, intersect
from occmodel.data.synth import materials as M


def _inside(kind, c, h, yaw, p):
    q = p - c
    cs, sn = np.cos(yaw), np.sin(yaw)
    x, y, z = cs * q[..., 0] + sn * q[..., 1], -sn * q[..., 0] + cs * q[..., 1], q[..., 2]
    if kind == BOX:
        return (np.abs(x) <= h[0]) & (np.abs(y) <= h[1]) & (np.abs(z) <= h[2])
    if kind == CYL:
        return (x * x + y * y <= h[0] ** 2) & (np.abs(z) <= h[2])
    return (x / h[0]) ** 2 + (y / h[1]) ** 2 + (z / h[2]) ** 2 <= 1


def _prims(rng, n=3):
    parts = PartList()
    for kind in (BOX, CYL, ELL):
        for _ in range(n):
            c = rng.uniform(-3, 3, 3)
            h = rng.uniform(0.2, 1.5, 3)
            if kind == BOX:
                parts.box(c[0], c[1], c[2] - h[2], *(2 * h), 4, np.ones(3, np.float32), yaw=rng.uniform(-3, 3))
            elif kind == CYL:
                parts.cyl(c[0], c[1], c[2] - h[2], h[0], 2 * h[2], 4, np.ones(3, np.float32))
            else:
                parts.ell(c[0], c[1], c[2], h[0], h[2], 4, np.ones(3, np.float32))
    return parts.build(1, M.REFLECTIVITY)


def test_first_hit_matches_dense_marching():
    rng = np.random.default_rng(0)
    prims = _prims(rng, 2)
    o = np.array([0.3, -7.0, 0.5])
    ts = np.arange(0, 14, 0.004)
    for i in range(len(prims)):
        # Rays at points around the primitive: some hit, some graze, some miss.
        aim = prims.center[i] + rng.uniform(-1.6, 1.6, (150, 3)) * prims.half[i].max()
        d = (aim - o) / np.linalg.norm(aim - o, axis=1, keepdims=True)
        t = intersect(prims, i, o, d)
        pts = o + ts[None, :, None] * d[:, None, :]
        ins = _inside(prims.kind[i], prims.center[i], prims.half[i], prims.yaw[i], pts)
        first = np.where(ins.any(1), ts[np.argmax(ins, axis=1)], np.inf)
        both = np.isfinite(first) & np.isfinite(t)
        assert np.mean(np.isfinite(first) != np.isfinite(t)) < 0.01  # grazing rays the marching steps over
        assert np.all(np.abs(first[both] - t[both]) < 0.009)
        assert 15 < np.isfinite(t).sum() < 145


def test_voxel_overlap_is_exact_against_supersampling():
    prims = _prims(np.random.default_rng(1), 1)
    xc = GRID_MIN[0] + VOXEL_SIZE * (np.arange(90, 110) + 0.5)
    yc = GRID_MIN[1] + VOXEL_SIZE * (np.arange(90, 110) + 0.5)
    zc = GRID_MIN[2] + VOXEL_SIZE * (np.arange(16) + 0.5)
    sub = (np.arange(6) / 5.0 - 0.5) * VOXEL_SIZE  # points on a 6^3 lattice spanning each voxel
    offs = np.stack(np.meshgrid(sub, sub, sub, indexing="ij"), -1).reshape(-1, 3)
    for i in range(len(prims)):
        m = labels._overlap(prims.kind[i], prims.half[i], prims.center[i], prims.yaw[i], xc, yc, zc)
        centres = np.stack(np.meshgrid(xc, yc, zc, indexing="ij"), -1)
        pts = centres[..., None, :] + offs
        dense = _inside(prims.kind[i], prims.center[i], prims.half[i], prims.yaw[i], pts).any(-1)
        assert not (dense & ~m).any()  # no voxel holding part of the primitive is missed
        # The lattice only misses slivers thinner than its spacing.
        assert (m & ~dense).sum() <= 0.2 * max(1, m.sum())


def test_voxel_traversal_matches_dense_sampling():
    rng = np.random.default_rng(2)
    o = np.array([0.94, 0.0, 1.84])
    d = rng.normal(size=(120, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_end = rng.uniform(1, 30, 120)
    seen = labels.traverse(o, d, t_end, None)
    ref = np.zeros(GRID_SHAPE, bool)
    for di, te in zip(d, t_end):
        ts = np.arange(0, te, 0.0005)
        ijk = np.floor((o + ts[:, None] * di - GRID_MIN) / VOXEL_SIZE).astype(int)
        ok = np.all((ijk >= 0) & (ijk < np.array(GRID_SHAPE)), axis=1)
        ref[tuple(ijk[ok].T)] = True
    assert (seen & ~ref).sum() <= 0.002 * ref.sum()  # only corner touches between samples
    assert (ref & ~seen).sum() == 0


def test_camera_traversal_stops_at_the_first_occupied_voxel():
    occ = np.zeros(GRID_SHAPE, bool)
    occ[120, :, :] = True  # a wall 8 m ahead
    o = np.array([1.7, 0.0, 1.5])
    seen = labels.traverse(o, np.array([[1.0, 0.0, 0.0]]), None, occ)
    assert seen[120, 100, 6] and not seen[121:, 100, 6].any() and seen[104:120, 100, 6].all()


def _world_prims(rng, n=12) -> Prims:
    out = []
    for j in range(n):
        parts = PartList()
        parts.box(0, 0, 0.2, 4.5, 1.9, 1.4, 4, np.ones(3, np.float32))
        parts.cyl(3, 2, 0, 0.1, 6, 15, np.ones(3, np.float32))
        parts.ell(-3, 3, 4, 2, 2.5, 16, np.ones(3, np.float32))
        ang = rng.uniform(-np.pi, np.pi)
        out.append(place(parts.build(j + 1, M.REFLECTIVITY), 12 * np.cos(ang), 12 * np.sin(ang), rng.uniform(-3, 3)))
    return concat(out)


def _all_windows(prims, shape):
    for i in range(len(prims)):
        yield i, (slice(0, shape[0]), slice(0, shape[1])), 0.0


def test_lidar_windows_lose_no_hit():
    rng = np.random.default_rng(3)
    prims = _world_prims(rng)
    T = make_transform([0.5, -0.3, 1.84], yaw_quat(0.4))
    R, o = T[:3, :3], T[:3, 3]
    dirs = lidar._DIRS @ R.T
    t1 = np.full(dirs.shape[:2], np.inf)
    i1 = np.full(dirs.shape[:2], -1)
    cast_windows(prims, o, dirs, lidar._windows(prims, o, R), t1, i1)
    t2, i2 = np.full_like(t1, np.inf), np.full_like(i1, -1)
    cast_windows(prims, o, dirs, _all_windows(prims, dirs.shape), t2, i2)
    assert np.isfinite(t2).sum() > 1000
    assert np.array_equal(i1, i2) and np.array_equal(t1, t2)


def test_camera_windows_lose_no_hit():
    rng = np.random.default_rng(4)
    prims = _world_prims(rng, 4)
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1.0]])
    cam = make_transform([1.7, 0.0, 1.5], yaw_quat(0.3)) @ make_transform([0, 0, 0], [0.5, -0.5, 0.5, -0.5])
    R, o = cam[:3, :3], cam[:3, 3]
    dirs = camera._world_rays(K, R)
    t1 = np.full(dirs.shape[:2], np.inf, np.float32)
    i1 = np.full(dirs.shape[:2], -1, np.int32)
    cast_windows(prims, o, dirs, camera._windows(prims, o, R, K), t1, i1)
    t2, i2 = np.full_like(t1, np.inf), np.full_like(i1, -1)
    cast_windows(prims, o, dirs, _all_windows(prims, dirs.shape), t2, i2)
    assert (i2 >= 0).sum() > 10000
    assert np.array_equal(i1, i2)


def test_ground_footprints_refuse_overlap_and_wrong_surface():
    gm = GroundMap(0.0, 0.0, 20.0, 20.0)
    gm.polygon(np.array([[0, 0], [10, 0], [10, 20], [0, 20]], float), 11)  # left half is road
    box = lambda x: np.array([[x - 1, 9], [x + 1, 9], [x + 1, 11], [x - 1, 11]], float)
    assert gm.footprint_free(box(15.0), (14,))  # grass, free
    assert not gm.footprint_free(box(15.5), (14,))  # overlaps the first
    assert not gm.footprint_free(box(5.0), (14,))  # on the road
    assert gm.footprint_free(box(5.0), (11,))
    assert not gm.footprint_free(box(19.5), (14,))  # sticks out of the map


def test_class_colours_are_recognised_in_sun_and_shade():
    # Every colour a class is drawn with, at every daylight level the renderer produces (faces from
    # turned away to sunlit; ground in shadow or in sun), is nearest to its own class.
    from occmodel.data.synth.camera import AMBIENT, DIFFUSE

    face_levels = np.linspace(AMBIENT, AMBIENT + DIFFUSE + 0.05, 8)
    ground_levels = np.array([AMBIENT + 0.05, AMBIENT + 0.08, AMBIENT + DIFFUSE * 0.55, AMBIENT + DIFFUSE * 0.88])
    for c, base in M.BASE_RGB.items():
        levels = ground_levels if c in M.GROUND else face_levels
        cols = np.array([np.minimum(np.array(col, float) * lv, 255) for col in [base] + M.VARIANT_RGB.get(c, [])
                         for lv in levels])
        assert (M.nearest_class(cols) == c).all(), c


def test_labels_are_surfaces_a_building_s_inside_and_the_ground_under_it_stay_free():
    # A 4 m cube on the ground whose faces lie on voxel boundaries: x, y in [8, 12] m (voxels
    # 120..129), z in [0, 4] m (layers 2..12; z = 0 and z = 4 cut layers 2 and 12 in half).
    parts = PartList().box(10.0, 10.0, 0.0, 4.0, 4.0, 4.0, 15, np.ones(3, np.float32))
    gm = GroundMap(-50.0, -50.0, 100.0, 100.0)  # all terrain (class 14)
    sem = labels.semantics(parts.build(1, M.REFLECTIVITY), gm, np.eye(4))
    block = sem[120:130, 120:130, 2:13]
    assert (block == 15).sum() == 10 * 10 * 11 - 8 * 8 * 10  # the walls and the roof layer: 460 voxels
    assert (block[1:-1, 1:-1, :-1] == 17).all()  # inside, and the ground under it: free
    assert sem[120, 125, 5] == 15 and sem[125, 125, 12] == 15 and sem[120, 125, 2] == 15
    assert sem[119, 125, 2] == 14 and sem[119, 125, 5] == 17  # the ground beside it, the air beside it


def test_voxels_called_inside_a_primitive_are_wholly_inside_it():
    rng = np.random.default_rng(5)
    prims = _prims(rng, n=4)
    prims.center[:, 2] = prims.half[:, 2] + rng.uniform(-0.3, 0.3, len(prims))  # some cross the ground
    s = np.linspace(-0.2, 0.2, 5)
    sub = np.stack(np.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)  # corners, edges, faces, centre
    hidden_total = 0
    for i in range(len(prims)):
        xc = GRID_MIN[0] + VOXEL_SIZE * (np.arange(80, 120) + 0.5)
        zc = GRID_MIN[2] + VOXEL_SIZE * (np.arange(16) + 0.5)
        m = labels._contains(prims.kind[i], prims.half[i], prims.center[i], prims.yaw[i], xc, xc, zc)
        for a, b, c in np.argwhere(m):
            p = np.array([xc[a], xc[b], zc[c]]) + sub
            p = p[p[:, 2] >= 0.0]  # below the ground counts as solid
            assert _inside(prims.kind[i], prims.center[i], prims.half[i], prims.yaw[i], p).all()
        hidden_total += int(m.sum())
    assert hidden_total > 50  # the rule does hide voxels
