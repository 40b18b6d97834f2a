"""Occ3D ground truth from the world geometry, in the ego frame at the LiDAR timestamp.

Rules (one each, applied everywhere):
- ground: the ground surface z = 0 lies in layer k = GROUND_K (z in [-0.2, 0.2)); that layer takes
  the ground-map class at each voxel column's centre; voxels below it are free (never observed);
- objects: a voxel takes an object's class when the voxel and the primitive intersect (exact for
  boxes and cylinders, exact for spheroids too since their axis is vertical). Where several
  primitives share a voxel, the higher ``PRIORITY`` wins (small things over big, objects over ground);
- mask_lidar: voxels a LiDAR ray passes through from the sensor up to and including its return;
- mask_camera: voxels a camera ray (every ``CAM_STRIDE``-th pixel) passes through up to and
  including the first occupied voxel, inside the grid.
"""

from __future__ import annotations

import numpy as np

from occmodel.classes import CLASS_INDEX as C
from occmodel.classes import FREE
from occmodel.geometry import GRID_MIN, GRID_SHAPE, VOXEL_SIZE
from occmodel.data.synth.ground import GroundMap
from occmodel.data.synth.primitives import BOX, CYL, Prims

GROUND_K = int(np.floor((0.0 - GRID_MIN[2]) / VOXEL_SIZE))  # 2
CAM_STRIDE = 10  # pixels; 10 px is 0.32 m at the grid's 40 m edge, under a voxel
_H = VOXEL_SIZE / 2 - 1e-4  # a primitive merely touching a voxel's face (wheels at z = 0.2) does not enter it

# Higher wins a shared voxel.
PRIORITY = np.zeros(18, np.int64)
for rank, name in enumerate(
    ["driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation", "construction_vehicle",
     "bus", "trailer", "truck", "car", "others", "pedestrian", "motorcycle", "bicycle", "barrier", "traffic_cone"]
):
    PRIORITY[C[name]] = rank + 1


def _axis_centres(n: int, lo: float) -> np.ndarray:
    return lo + VOXEL_SIZE * (np.arange(n) + 0.5)


_XC = _axis_centres(GRID_SHAPE[0], GRID_MIN[0])
_YC = _axis_centres(GRID_SHAPE[1], GRID_MIN[1])
_ZC = _axis_centres(GRID_SHAPE[2], GRID_MIN[2])


def semantics(prims: Prims, ground: GroundMap, ego_to_world: np.ndarray) -> np.ndarray:
    """(200,200,16) uint8 labels, 17 = free."""
    sem = np.full(GRID_SHAPE, FREE, np.uint8)
    R, t = ego_to_world[:3, :3], ego_to_world[:3, 3]
    gx = t[0] + R[0, 0] * _XC[:, None] + R[0, 1] * _YC[None, :]
    gy = t[1] + R[1, 0] * _XC[:, None] + R[1, 1] * _YC[None, :]
    sem[:, :, GROUND_K] = ground.class_at(gx, gy)
    if len(prims) == 0:
        return sem
    ego_yaw = np.arctan2(R[1, 0], R[0, 0])
    ctr = (prims.center - t) @ R  # ego frame
    yaw = prims.yaw - ego_yaw
    lo, hi = _ego_aabb(prims, ctr, yaw)
    i0 = np.floor((lo[:, 0] - GRID_MIN[0]) / VOXEL_SIZE).astype(int)
    i1 = np.floor((hi[:, 0] - GRID_MIN[0]) / VOXEL_SIZE).astype(int) + 1
    j0 = np.floor((lo[:, 1] - GRID_MIN[1]) / VOXEL_SIZE).astype(int)
    j1 = np.floor((hi[:, 1] - GRID_MIN[1]) / VOXEL_SIZE).astype(int) + 1
    k0 = np.floor((lo[:, 2] - GRID_MIN[2]) / VOXEL_SIZE).astype(int)
    k1 = np.floor((hi[:, 2] - GRID_MIN[2]) / VOXEL_SIZE).astype(int) + 1
    i0, j0, k0 = np.maximum(i0, 0), np.maximum(j0, 0), np.maximum(k0, 0)
    i1, j1, k1 = np.minimum(i1, GRID_SHAPE[0]), np.minimum(j1, GRID_SHAPE[1]), np.minimum(k1, GRID_SHAPE[2])
    inside = (i1 > i0) & (j1 > j0) & (k1 > k0)
    order = np.argsort(PRIORITY[prims.cls], kind="stable")
    prio_grid = PRIORITY[sem]
    for n in order[inside[order]]:
        sl = (slice(i0[n], i1[n]), slice(j0[n], j1[n]), slice(k0[n], k1[n]))
        m = _overlap(prims.kind[n], prims.half[n], ctr[n], yaw[n], _XC[sl[0]], _YC[sl[1]], _ZC[sl[2]])
        if not m.any():
            continue
        p = PRIORITY[prims.cls[n]]
        block = sem[sl]
        pblock = prio_grid[sl]
        w = m & (pblock <= p)
        block[w] = prims.cls[n]
        pblock[w] = p
    return sem


def _ego_aabb(prims: Prims, ctr: np.ndarray, yaw: np.ndarray):
    c, s = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
    box = prims.kind == BOX
    ex = np.where(box, prims.half[:, 0] * c + prims.half[:, 1] * s, prims.half[:, 0])
    ey = np.where(box, prims.half[:, 0] * s + prims.half[:, 1] * c, prims.half[:, 1])
    ext = np.stack([ex, ey, prims.half[:, 2]], axis=1)
    return ctr - ext, ctr + ext


def _overlap(kind, half, ctr, yaw, xc, yc, zc) -> np.ndarray:
    """Boolean (nx,ny,nz): which voxels (centres xc, yc, zc; half size _H) intersect the primitive."""
    dx = (xc - ctr[0])[:, None, None]
    dy = (yc - ctr[1])[None, :, None]
    dz = (zc - ctr[2])[None, None, :]
    zok = np.abs(dz) <= half[2] + _H
    if kind == BOX:
        c, s = np.cos(yaw), np.sin(yaw)
        ac, as_ = abs(c), abs(s)
        # Separating axes in 2D: the grid's x and y, then the box's own u and v.
        ok = np.abs(dx) <= _H + half[0] * ac + half[1] * as_
        ok = ok & (np.abs(dy) <= _H + half[0] * as_ + half[1] * ac)
        ok = ok & (np.abs(c * dx + s * dy) <= half[0] + _H * (ac + as_))
        ok = ok & (np.abs(-s * dx + c * dy) <= half[1] + _H * (ac + as_))
        return ok & zok
    qx = np.maximum(np.abs(dx) - _H, 0.0)
    qy = np.maximum(np.abs(dy) - _H, 0.0)
    if kind == CYL:
        return (qx * qx + qy * qy <= half[0] ** 2) & zok
    qz = np.maximum(np.abs(dz) - _H, 0.0)  # spheroid: nearest voxel point in the scaled space
    return (qx * qx + qy * qy) / half[0] ** 2 + (qz * qz) / half[2] ** 2 <= 1.0


def traverse(origin: np.ndarray, dirs: np.ndarray, t_end: np.ndarray | None, occupied: np.ndarray | None) -> np.ndarray:
    """Voxels visited by rays origin + t*dirs (3D DDA, Amanatides & Woo), each ray stopping after
    the voxel containing t_end (if given), after its first ``occupied`` voxel (if given), or at the
    grid's edge. The origin must lie inside the grid (both sensors do). Returns (200,200,16) bool.

    All rays step together, one voxel boundary per iteration; a ray's grid exit is folded into its
    stop distance, so the loop carries no per-axis indices, and finished rays are dropped.
    """
    nx, ny, nz = GRID_SHAPE
    seen = np.zeros(nx * ny * nz, bool)
    occ = None if occupied is None else occupied.reshape(-1)
    o = (np.asarray(origin, np.float64) - GRID_MIN) / VOXEL_SIZE  # voxel units from here on
    if np.any(o < 0) or np.any(o >= np.array(GRID_SHAPE)):
        raise ValueError("ray origin must lie inside the occupancy grid")
    d = np.asarray(dirs, np.float64).reshape(-1, 3) / VOXEL_SIZE
    n = len(d)
    v0 = np.floor(o).astype(np.int64)
    cur = np.full(n, (v0[0] * ny + v0[1]) * nz + v0[2], np.int64)
    pos = d >= 0
    with np.errstate(divide="ignore"):
        inv = np.where(np.abs(d) > 1e-12, 1.0 / np.abs(d), np.inf)
    tx, ty, tz = (np.where(pos[:, a], v0[a] + 1 - o[a], o[a] - v0[a]) * inv[:, a] for a in range(3))
    dx, dy, dz = inv[:, 0], inv[:, 1], inv[:, 2]
    gx, gy, gz = (np.where(pos[:, a], 1, -1) * st for a, st in enumerate((ny * nz, nz, 1)))  # flat steps
    # Where the ray leaves the grid box (t along dirs, which is also t in the caller's units).
    wall = np.where(pos, np.array(GRID_SHAPE, np.float64), 0.0)
    with np.errstate(invalid="ignore"):
        t_exit = np.nanmin((wall - o) * inv * np.where(pos, 1.0, -1.0), axis=1)
    tstop = t_exit - 1e-6 if t_end is None else np.minimum(np.asarray(t_end, np.float64), t_exit - 1e-6)
    while n:
        seen[cur] = True
        ax = (tx <= ty) & (tx <= tz)
        ay = ~ax & (ty <= tz)
        tnext = np.where(ax, tx, np.where(ay, ty, tz))
        done = tnext > tstop
        if occ is not None:
            done |= occ[cur]
        az = ~ax & ~ay
        # A finished ray stays parked on its last voxel (re-marking it is harmless) until enough
        # have finished to make dropping them worth the copies.
        cur = cur + np.where(ax, gx, np.where(ay, gy, gz)) * ~done
        # where(), not dx * ax: an axis-parallel ray has dx = inf, and inf * 0 is NaN.
        tx, ty, tz = np.where(ax, tx + dx, tx), np.where(ay, ty + dy, ty), np.where(az, tz + dz, tz)
        n_done = int(np.count_nonzero(done))
        if n_done == 0:
            continue
        if 4 * n_done >= n or n < 4096:
            keep = ~done
            cur, tx, ty, tz, dx, dy, dz, gx, gy, gz, tstop = (
                a[keep] for a in (cur, tx, ty, tz, dx, dy, dz, gx, gy, gz, tstop)
            )
            n = len(cur)
        else:
            tstop[done] = -np.inf  # parked: done on every later step
    return seen.reshape(GRID_SHAPE)


def lidar_mask(origin_ego: np.ndarray, points_ego: np.ndarray) -> np.ndarray:
    """Voxels traversed or hit by the rays from the sensor to each return (uint8 0/1)."""
    v = points_ego - origin_ego
    dist = np.linalg.norm(v, axis=1)
    ok = dist > 1e-6
    dirs = v[ok] / dist[ok, None]
    seen = traverse(origin_ego, dirs, dist[ok], None)
    return seen.astype(np.uint8)


def camera_mask(origin_ego: np.ndarray, cam_rot_ego: np.ndarray, K: np.ndarray, hw: tuple[int, int],
                sem: np.ndarray) -> np.ndarray:
    """Voxels seen from the camera: march every CAM_STRIDE-th pixel's ray to its first occupied voxel."""
    h, w = hw
    u = np.arange(CAM_STRIDE / 2, w, CAM_STRIDE)
    v = np.arange(CAM_STRIDE / 2, h, CAM_STRIDE)
    uu, vv = np.meshgrid(u, v)
    d = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dirs = d @ cam_rot_ego.T
    seen = traverse(origin_ego, dirs, None, sem != FREE)
    return seen.astype(np.uint8)
