"""RayIoU (occmodel.eval.rayiou): the vectorised cast against a scalar transcription of SparseOcc's
dvr kernel, the protocol's directions and origins, and the scoring on hand-counted cases."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from occmodel.classes import CLASS_NAMES, FREE
from occmodel.eval import ray_kernel
from occmodel.eval import rayiou as R


def frame_rayiou(gt_label, gt_depth, pred_label, pred_depth) -> dict:
    """One frame's RayIoU: its rays alone through the accumulator."""
    acc = R.RayIoU()
    acc.add(gt_label, gt_depth, pred_label, pred_depth)
    return acc.result()

X, Y, Z = 200, 200, 16
# both casts: the compiled per-ray loop (the CPU default) and the torch one (CUDA, and without numba)
ENGINES = [pytest.param("compiled", marks=pytest.mark.skipif(not ray_kernel.AVAILABLE, reason="numba not installed")), "torch"]
CAR, BUS, DRIVEABLE, MANMADE, VEGETATION = 4, 3, 11, 15, 16


# --- an independent transcription of the reference kernel (render_forward, "test" phase) ---------
def reference_cast(sem: np.ndarray, origin_m, direction) -> tuple[int, float]:
    """One ray, as SparseOcc computes it: the origin and origin + direction turned into float32 grid
    coordinates, int() of the origin as its voxel, then Amanatides-Woo with accumulated tMax."""
    off = np.array([-40.0, -40.0, -1.0])
    xo, yo, zo = (float(c) for c in ((np.asarray(origin_m, np.float64) - off) / 0.4).astype(np.float32))
    xe, ye, ze = (float(c) for c in ((np.asarray(origin_m, np.float64) + np.asarray(direction, np.float32) - off) / 0.4).astype(np.float32))
    vx, vy, vz = int(xo), int(yo), int(zo)
    rx, ry, rz = xe - xo, ye - yo, ze - zo
    n = math.sqrt(rx * rx + ry * ry + rz * rz)
    dx, dy, dz = rx / n, ry / n, rz / n
    sx, sy, sz = (1 if dx >= 0 else -1), (1 if dy >= 0 else -1), (1 if dz >= 0 else -1)
    big = 1.7976931348623157e308
    tmx = (vx + (0 if sx < 0 else 1) - xo) / dx if dx != 0 else big
    tmy = (vy + (0 if sy < 0 else 1) - yo) / dy if dy != 0 else big
    tmz = (vz + (0 if sz < 0 else 1) - zo) / dz if dz != 0 else big
    tdx = sx / dx if dx != 0 else big
    tdy = sy / dy if dy != 0 else big
    tdz = sz / dz if dz != 0 else big
    path, dist = [], []
    step, was_inside = 0, False
    while True:
        inside = 0 <= vx < X and 0 <= vy < Y and 0 <= vz < Z
        if inside:
            was_inside = True
            path.append((vx, vy, vz))
        elif was_inside:
            break
        if tmx < tmy:
            if tmx < tmz:
                d, vx, tmx = tmx, vx + sx, tmx + tdx
            else:
                d, vz, tmz = tmz, vz + sz, tmz + tdz
        else:
            if tmy < tmz:
                d, vy, tmy = tmy, vy + sy, tmy + tdy
            else:
                d, vz, tmz = tmz, vz + sz, tmz + tdz
        if inside:
            dist.append(d)
        step += 1
        if step > 1000:
            break
    if not path:
        return int(sem[0, 0, 0]), -1.0 * 0.4
    hit = next((i for i, v in enumerate(path) if sem[v] != 17), len(path) - 1)
    return int(sem[path[hit]]), dist[hit] * 0.4


def reference_rays(sem, origins, dirs):
    out = [reference_cast(sem, o, d) for o in origins for d in dirs]
    return np.array([a for a, _ in out]), np.array([b for _, b in out])


# --- grids ---------------------------------------------------------------------------------------
def random_grid(rng, density):
    sem = np.full((X, Y, Z), FREE, np.uint8)
    occ = rng.random((X, Y, Z)) < density
    sem[occ] = rng.integers(0, 17, int(occ.sum()))
    return sem


def street_grid():
    """A ground plane, a wall, two cars and a tree: what a keyframe looks like, roughly."""
    sem = np.full((X, Y, Z), FREE, np.uint8)
    sem[:, :, 2] = DRIVEABLE
    sem[:, :, :2] = 12  # other_flat under the road
    sem[:, 160:170, 3:12] = MANMADE  # a wall along x, 24-28 m to the left
    sem[120:131, 90:95, 3:7] = CAR
    sem[60:72, 110:115, 3:8] = 10
    sem[140:146, 40:46, 3:14] = VEGETATION
    return sem


def pick_dirs(rng, n):
    d = R.ray_directions()
    return d[rng.choice(len(d), n, replace=False)]


def assert_same(sem, origins, dirs, engine="auto"):
    lab, dep = R.cast(sem, origins, dirs, engine=engine)
    rl, rd = reference_rays(sem, origins, dirs)
    lab, dep = lab.numpy(), dep.numpy()
    bad = np.flatnonzero(lab != rl)
    assert len(bad) == 0, f"{len(bad)} of {len(rl)} rays differ in label, first {bad[:5]}: {lab[bad[:5]]} vs {rl[bad[:5]]}"
    np.testing.assert_allclose(dep, rd, atol=1e-4, rtol=0)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("density", [0.01, 0.03, 0.1])
def test_cast_matches_the_reference_loop_on_random_grids(density, engine):
    rng = np.random.default_rng(int(density * 1000))
    sem = random_grid(rng, density)
    origins = np.stack([rng.uniform(-38.9, 38.9, 2), rng.uniform(-38.9, 38.9, 2), rng.uniform(-0.9, 5.3, 2)], 1)
    assert_same(sem, origins, pick_dirs(rng, 250), engine)


@pytest.mark.parametrize("engine", ENGINES)
def test_cast_matches_the_reference_loop_on_a_street(engine):
    rng = np.random.default_rng(5)
    origins = np.array([[0.9858, 0.0, 1.8402], [-12.3, 3.7, 1.9], [25.1, -30.2, 2.2]])
    assert_same(street_grid(), origins, pick_dirs(rng, 200), engine)


@pytest.mark.parametrize("engine", ENGINES)
def test_cast_matches_the_reference_from_origins_outside_the_grid(engine):
    """Above the grid, and below it (within the 0.4 m that int() truncation folds onto layer 0)."""
    rng = np.random.default_rng(9)
    sem = street_grid()
    sem[:, :, :3] = FREE
    sem[:, :, 0] = DRIVEABLE
    origins = np.array([[3.0, -2.0, 6.3], [1.0, 2.0, -1.2], [0.5, 0.5, -3.0]])
    assert_same(sem, origins, pick_dirs(rng, 150), engine)


@pytest.mark.parametrize("engine", ENGINES)
def test_cast_matches_the_reference_on_exact_ties(engine):
    """Origins on voxel centres and corners, azimuths a multiple of 45 degrees: the ray crosses x and
    y boundaries at the same distance, and the kernel's tie rule decides which voxel comes first."""
    rng = np.random.default_rng(2)
    sem = random_grid(rng, 0.08)
    origins = np.array([[1.0, -3.0, 2.0], [0.0, 0.0, 2.2], [-10.2, 6.2, 1.0]])  # centre, corner, centre
    d = R.ray_directions().reshape(39, 360, 3)
    dirs = d[::3, ::45].reshape(-1, 3)
    assert_same(sem, origins, dirs, engine)
    for jump in (1, 3):  # the torch cast's jumps
        lab, dep = R.cast(sem, origins, dirs, jump=jump, engine="torch")
        rl, rd = reference_rays(sem, origins, dirs)
        assert (lab.numpy() == rl).all()


@pytest.mark.parametrize("engine", ENGINES)
def test_cast_no_hit_ray_takes_free_and_the_distance_out(engine):
    sem = np.full((X, Y, Z), FREE, np.uint8)
    d = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], np.float32)
    lab, dep = R.cast(sem, np.array([[0.2, 0.2, 1.0]]), d, engine=engine)
    assert lab.tolist() == [FREE, FREE]
    np.testing.assert_allclose(dep.numpy(), [39.8, 40.2], atol=1e-4)


@pytest.mark.parametrize("engine", ENGINES)
def test_depth_is_where_the_ray_leaves_the_hit_voxel(engine):
    """Just before the depth the ray is in a voxel of its label, just after it in another voxel (the
    ray as the kernel sees it: from its float32 grid coordinates)."""
    sem = street_grid()
    rng = np.random.default_rng(3)
    dirs = pick_dirs(rng, 2000)
    origin = np.array([0.9858, 0.0, 1.8402])
    lab, dep = R.cast(sem, origin[None], dirs, engine=engine)
    lab, dep = lab.numpy(), dep.numpy().astype(np.float64)
    hit = np.flatnonzero(lab != FREE)
    assert len(hit) > 500
    off = np.array([-40.0, -40.0, -1.0])
    o = ((origin - off) / 0.4).astype(np.float32).astype(np.float64)
    e = ((origin + dirs[hit].astype(np.float64) - off) / 0.4).astype(np.float32).astype(np.float64)
    d = (e - o) / np.linalg.norm(e - o, axis=1, keepdims=True)
    t = dep[hit, None] / 0.4
    before = np.floor(o + d * (t - 1e-4)).astype(int)
    after = np.floor(o + d * (t + 1e-4)).astype(int)
    assert (sem[before[:, 0], before[:, 1], before[:, 2]] == lab[hit]).all()
    assert (after != before).any(1).all()
    pts = R.hit_points(origin[None], dirs, dep, hit)
    np.testing.assert_allclose(pts, origin + dirs[hit] * dep[hit, None], atol=1e-4)


@pytest.mark.parametrize("engine", ENGINES)
def test_cast_on_torch_tensors_and_the_per_ray_baseline_agree(engine):
    rng = np.random.default_rng(11)
    sem = random_grid(rng, 0.05)
    origins = np.array([[1.0, -3.0, 2.0]])
    dirs = pick_dirs(rng, 120)
    lab, dep = R.cast(torch.from_numpy(sem), torch.from_numpy(origins), torch.from_numpy(dirs), engine=engine)
    bl, bd = R.cast_per_ray(sem, origins, dirs)
    assert (lab.numpy() == bl).all()
    np.testing.assert_allclose(dep.numpy(), bd, atol=1e-4)


# --- directions ----------------------------------------------------------------------------------
def test_directions():
    p = R.pitch_angles()
    assert len(p) == 39
    assert p[0] == pytest.approx(-(math.pi / 2 - math.atan(1)))  # -45 degrees
    assert p[9] == pytest.approx(-(math.pi / 2 - math.atan(10)))
    assert p[-2] < 0.21 <= p[-1]
    assert np.allclose(np.diff(p[9:]), p[9] - p[8])
    d = R.ray_directions()
    assert d.shape == (14040, 3) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(d[0], [math.cos(p[0]), 0.0, math.sin(p[0])], atol=1e-7)
    np.testing.assert_allclose(d[90], [0.0, math.cos(p[0]), math.sin(p[0])], atol=1e-7)  # azimuth 90 degrees
    np.testing.assert_allclose(d[360 * 38 + 180, 2], math.sin(p[38]), atol=1e-7)


# --- origins -------------------------------------------------------------------------------------
def pose(x, y, yaw, z=0.0):
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:3, 3] = [x, y, z]
    return T


LIDAR = np.array([1.0, 0.0, 1.8])  # LiDAR position in the ego frame


def lidar_global(T):
    return T[:3, :3] @ LIDAR + T[:3, 3]


def test_origins_hand_built_line_with_yaw():
    """Keyframes 3 m apart along global x, the car turned by 90 degrees at the reference keyframe."""
    poses = [pose(100 + 3 * i, 50, 0.1 * i) for i in range(12)]
    ref = pose(100, 50, math.pi / 2)  # at keyframe 0's position, facing +y
    got = R.keyframe_origins([lidar_global(T) for T in poses], ref)
    # by hand: keyframe i's LiDAR is at (100 + 3i + cos(0.1i), 50 + sin(0.1i), 1.8); seen from a car at
    # (100, 50) facing +y, forward (ego x) = global y - 50 and left (ego y) = -(global x - 100)
    expect = np.array([[math.sin(0.1 * i), -(3 * i + math.cos(0.1 * i)), 1.8] for i in range(12)])
    keep = [0, 2, 3, 5, 6, 8, 9, 11]  # numpy.round(linspace(0, 11, 8))
    np.testing.assert_allclose(got, expect[keep], atol=1e-9)


def test_origins_filter_is_strict_at_39_m():
    ref = pose(0, 0, 0)
    pos = np.array([[0, 0, 2], [38.99, 0, 2], [39.0, 0, 2], [-39.5, 0, 2], [0, 38.9, 2], [0, -39.0, 2], [10, -20, 2]], float)
    got = R.keyframe_origins(pos, ref)
    np.testing.assert_allclose(got, pos[[0, 1, 4, 6]])


def test_origins_keeps_all_up_to_eight_in_order():
    pos = np.array([[i, -i, 1.8] for i in range(8)], float)
    np.testing.assert_allclose(R.keyframe_origins(pos, pose(0, 0, 0)), pos)
    pos = np.array([[i, 0, 1.8] for i in range(-30, 31)], float)  # 61 kept, thinned to 8
    got = R.keyframe_origins(pos, pose(0, 0, 0))
    np.testing.assert_allclose(got[:, 0], [-30, -21, -13, -4, 4, 13, 21, 30])


def test_dataset_origins_match_the_frames_poses(small_dataset):
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(small_dataset)
    scene = ds.scenes[0]
    tokens = ds.sample_tokens(scene.token)
    frames = [ds.frame(t, with_image=False) for t in tokens]
    pos = [f.ego_to_global_lidar[:3, :3] @ f.lidar_to_ego[:3, 3] + f.ego_to_global_lidar[:3, 3] for f in frames]
    for f in frames:
        local = [np.linalg.solve(f.ego_to_global_lidar, np.append(p, 1.0))[:3] for p in pos]
        np.testing.assert_allclose(R.dataset_origins(ds, f.sample_token), local, atol=1e-6)


# --- scoring -------------------------------------------------------------------------------------
def test_hand_counted_case_and_sums_over_frames():
    gl = np.array([CAR, CAR, DRIVEABLE, FREE, VEGETATION, CAR], np.uint8)
    gd = np.array([10, 10, 5, 50, 3, 20], np.float32)
    pl = np.array([CAR, CAR, DRIVEABLE, CAR, FREE, BUS], np.uint8)
    pd = np.array([10.5, 13, 7.5, 12, 80, 20], np.float32)
    r = frame_rayiou(gl, gd, pl, pd)
    # car: GT 3, PRED 2, TP 1 / 1 / 2; bus: GT 0 PRED 1; driveable: TP only at 4 m; vegetation: GT 1 only.
    # Ray 3 (free ground truth) is dropped, so its car prediction counts nowhere.
    car = [Fraction(1, 4), Fraction(1, 4), Fraction(2, 3)]
    at = [(car[0] + 0 + 0 + 0) / 4, (car[1]) / 4, (car[2] + 0 + 1 + 0) / 4]
    assert r["at"] == pytest.approx({"1": float(at[0]), "2": float(at[1]), "4": float(at[2])})
    assert r["mean"] == pytest.approx(float(sum(at) / 3))
    assert r["class"]["car"] == pytest.approx({"1": 0.25, "2": 0.25, "4": 2 / 3})
    assert r["class"]["bus"] == {"1": 0.0, "2": 0.0, "4": 0.0}
    assert r["class"]["driveable_surface"] == {"1": 0.0, "2": 0.0, "4": 1.0}
    assert r["class"]["vegetation"] == {"1": 0.0, "2": 0.0, "4": 0.0}
    assert r["class"]["truck"] is None and "free" not in r["class"]
    assert list(r["class"]) == list(CLASS_NAMES[:17])
    assert r["frames"] == 1 and r["rays"] == 5

    acc = R.RayIoU()
    acc.add(gl, gd, pl, pd)
    acc.add(np.array([VEGETATION], np.uint8), np.array([5.0]), np.array([VEGETATION], np.uint8), np.array([5.5]))
    res = acc.result()
    assert res["class"]["vegetation"] == {"1": 0.5, "2": 0.5, "4": 0.5}  # 1 / (2 + 1 - 1): counts summed
    assert res["frames"] == 2 and res["rays"] == 6


def test_threshold_is_strict():
    r = frame_rayiou(np.array([CAR]), np.array([10.0]), np.array([CAR]), np.array([12.0]))
    assert r["at"] == {"1": 0.0, "2": 0.0, "4": 1.0}


def test_no_scored_ray_gives_none():
    r = frame_rayiou(np.array([FREE]), np.array([10.0]), np.array([CAR]), np.array([10.0]))
    assert r["mean"] is None and r["at"] == {"1": None, "2": None, "4": None} and r["rays"] == 0


ORIGINS = np.array([[0.9858, 0.0, 1.8402], [-6.0, 1.5, 1.85]])


def test_ground_truth_as_its_prediction_scores_one():
    sem = street_grid()
    d = R.ray_directions()
    gl, gd = R.cast(sem, ORIGINS, d)
    r = frame_rayiou(gl, gd, gl, gd)
    assert r["mean"] == 1.0 and set(r["at"].values()) == {1.0}
    present = {CLASS_NAMES[c] for c in np.unique(gl.numpy()) if c != FREE}
    assert {k for k, v in r["class"].items() if v is not None} == present
    assert r["rays"] == int((gl.numpy() != FREE).sum())


def test_voxels_no_ground_truth_ray_reaches_are_not_penalised():
    """Voxels under the road and behind the wall: every ray that reaches them in the prediction has
    stopped earlier in the ground truth. Voxels in the open beyond x = 30 m at the top only meet rays
    whose ground truth sees nothing (dropped)."""
    sem = street_grid()
    sem[:, :, :2] = FREE  # nothing under the road in the ground truth
    pred = sem.copy()
    pred[:, :, :2] = 1  # barrier under the road
    pred[:, 170:, 3:] = MANMADE  # the wall made thick behind its face
    d = R.ray_directions()
    gl, gd = R.cast(sem, ORIGINS, d)
    pl, pd = R.cast(pred, ORIGINS, d)
    assert (pred != sem).sum() > 100_000
    r = frame_rayiou(gl, gd, pl, pd)
    assert r["mean"] == 1.0 and r["class"]["barrier"] is None


def test_a_surface_shifted_by_1_2_m_fails_at_1_m_not_at_4_m():
    sem = np.full((X, Y, Z), FREE, np.uint8)
    sem[150:, :, :] = MANMADE  # a wall filling everything from x = 20 m on
    pred = np.full((X, Y, Z), FREE, np.uint8)
    pred[153:, :, :] = MANMADE  # 3 voxels (1.2 m) further
    d = R.ray_directions()
    origin = np.array([[0.5, 0.3, 1.8]])
    gl, gd = R.cast(sem, origin, d)
    pl, pd = R.cast(pred, origin, d)
    r = frame_rayiou(gl, gd, pl, pd)
    m = r["class"]["manmade"]
    # the surface moves >= 1.2 m along every ray; the depth (where the ray leaves the hit voxel) can
    # come back up to a voxel's crossing, so a few rays stay within 1 m
    assert m["1"] < 0.05 < m["2"] < m["4"] and m["4"] > 0.6
    assert r["at"]["1"] == m["1"] and r["mean"] == pytest.approx((m["1"] + m["2"] + m["4"]) / 3)


# --- the rays layer ------------------------------------------------------------------------------
def test_ray_outcomes_hand_built():
    gl = np.array([CAR, CAR, CAR, CAR, CAR, FREE, CAR, CAR], np.uint8)
    gd = np.array([10, 10, 10, 10, 10, 40, -0.4, 10], np.float32)
    pl = np.array([FREE, CAR, BUS, CAR, BUS, CAR, CAR, CAR], np.uint8)
    pd = np.array([60, 11.9, 8.1, 8.0, 12.0, 3, -0.4, 7.9], np.float32)
    out = R.ray_outcomes(gl, gd, pl, pd)
    assert list(out) == ["missed", "tp", "wrong_class", "early", "late"]
    assert {k: v.tolist() for k, v in out.items()} == {
        "missed": [0], "tp": [1], "wrong_class": [2], "early": [3, 7], "late": [4]}


def test_ray_outcomes_disjoint_and_cover_every_hit():
    sem = street_grid()
    pred = np.roll(sem, 2, axis=0)
    pred[100:110, 100:110, 3:5] = 7
    pred[:, :, 10:] = FREE
    d = R.ray_directions()
    gl, gd = R.cast(sem, ORIGINS, d)
    pl, pd = R.cast(pred, ORIGINS, d)
    out = R.ray_outcomes(gl, gd, pl, pd)
    allidx = np.concatenate(list(out.values()))
    assert len(allidx) == len(np.unique(allidx))
    assert set(allidx.tolist()) == set(np.flatnonzero(gl.numpy() != FREE).tolist())
    assert all(len(v) > 0 for v in out.values())
    pts = R.hit_points(ORIGINS, d, gd, out["tp"])
    assert pts.shape == (len(out["tp"]), 3) and pts.dtype == np.float32


# --- casting a subset, scoring against cached ground truth ------------------------------------------
@pytest.mark.parametrize("engine", ENGINES)
def test_cast_of_selected_rays_equals_the_full_cast_there(engine):
    rng = np.random.default_rng(21)
    sem = street_grid()
    origins = np.array([[0.9858, 0.0, 1.8402], [-12.3, 3.7, 1.9]])
    dirs = pick_dirs(rng, 300)
    lab, dep = R.cast(sem, origins, dirs, engine=engine)
    sel = np.sort(rng.choice(len(lab), 250, replace=False))
    sl, sd = R.cast(sem, origins, dirs, rays=sel, engine=engine)
    assert (sl.numpy() == lab.numpy()[sel]).all() and (sd.numpy() == dep.numpy()[sel]).all()
    mask = np.zeros(len(lab), bool)
    mask[sel] = True
    ml, md = R.cast(sem, origins, dirs, rays=torch.from_numpy(mask), engine=engine)
    assert (ml.numpy() == sl.numpy()).all() and (md.numpy() == sd.numpy()).all()
    el, ed = R.cast(sem, origins, dirs, rays=np.array([], np.int64), engine=engine)
    assert el.shape == ed.shape == (0,)


@pytest.mark.parametrize("slab", [1, 4])
def test_cast_without_or_with_narrow_slabs_matches_the_reference(slab):
    rng = np.random.default_rng(31)
    sem = random_grid(rng, 0.02)
    sem[:, :, :3] = DRIVEABLE
    origins = np.array([[0.9858, 0.0, 1.8402], [10.2, -6.2, 2.0]])
    dirs = pick_dirs(rng, 150)
    lab, dep = R.cast(sem, origins, dirs, slab=slab, engine="torch")
    rl, rd = reference_rays(sem, origins, dirs)
    assert (lab.numpy() == rl).all()
    np.testing.assert_allclose(dep.numpy(), rd, atol=1e-4, rtol=0)


def test_score_prediction_equals_casting_every_ray():
    rng = np.random.default_rng(41)
    gt_sem = street_grid()
    pred_sem = street_grid()
    pred_sem[118:133, 88:96, 3:8] = BUS  # a wrong, larger car
    pred_sem[:, 160:170, 3:12] = FREE  # a missed wall
    origins = np.array([[0.9858, 0.0, 1.8402], [-12.3, 3.7, 1.9]])
    dirs = pick_dirs(rng, 400)
    gl, gd = R.cast(gt_sem, origins, dirs)
    pl, pd = R.cast(pred_sem, origins, dirs)
    want = R.ray_counts(gl, gd, pl, pd)
    got = R.score_prediction(pred_sem, gl.numpy(), gd.numpy(), origins, dirs)
    for a, b in zip(want, got):
        np.testing.assert_array_equal(a, b)
    a, b = R.RayIoU(), R.RayIoU()
    a.add(gl, gd, pl, pd)
    b.add_counts(*got)
    assert a.result() == b.result()
    with pytest.raises(ValueError):
        R.score_prediction(pred_sem, gl.numpy()[:-1], gd.numpy()[:-1], origins, dirs)


def test_empty_radius_is_the_capped_chebyshev_distance():
    rng = np.random.default_rng(51)
    occ = rng.random((12, 11, 6)) < 0.03
    pts = np.argwhere(occ)
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in occ.shape], indexing="ij"), -1)
    for axes, cap in (((0, 1, 2), 4), ((0, 1), 5)):
        other = [a for a in range(3) if a not in axes]
        diff = np.abs(grid[..., None, :] - pts)  # (X, Y, Z, P, 3)
        dist = diff[..., list(axes)].max(-1)
        if other:
            dist = np.where((diff[..., other] == 0).all(-1), dist, cap)
        want = np.minimum(dist.min(-1) if len(pts) else cap, cap)
        got = R.empty_radius(torch.from_numpy(occ), cap, axes=axes).numpy()
        np.testing.assert_array_equal(got, want)
    flat = R.empty_radius(torch.from_numpy(occ), 5, axes=(0, 1))
    assert torch.equal(R.empty_radius(None, 4, axes=(2,), start=flat), R.empty_radius(torch.from_numpy(occ), 4))
