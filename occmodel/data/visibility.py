"""Occ3D's visibility masks (Tian et al., *Occ3D*, Sec. 3, "visibility and occlusion reasoning").

- ``mask_lidar``: for every LiDAR return, the voxels on the ray from the sensor to the return are
  observed (free), and the voxel holding the return is observed.
- ``mask_camera``: for every occupied voxel and every camera that sees its centre (in front of the
  camera, projecting inside the image), a ray is cast from the camera centre to the voxel centre;
  the voxels on it up to and including the first occupied one are observed. The union over the
  cameras is the mask; a voxel no ray reaches is unobserved (open sky, space behind walls).

These are the dataset's rules, not the generator's: they take a label volume and sensor poses in
the ego frame and know nothing of how the volume was made. Both walk rays through the grid with one
vectorised 3D-DDA (Amanatides & Woo), all rays stepping together.
"""

from __future__ import annotations

import numpy as np

from occmodel.geometry import GRID_MIN, GRID_SHAPE, VOXEL_SIZE, grid_centers


def traverse(origin: np.ndarray, dirs: np.ndarray, t_end: np.ndarray | None, occupied: np.ndarray | None) -> np.ndarray:
    """Voxels visited by rays origin + t*dirs (3D DDA, Amanatides & Woo), each ray stopping after
    the voxel containing t_end (if given), after its first ``occupied`` voxel (if given), or at the
    grid's edge. The origin must lie inside the grid (every nuScenes sensor does). Returns
    (200,200,16) bool.

    All rays step together, one voxel boundary per iteration; a ray's grid exit is folded into its
    stop distance, so the loop carries no per-axis indices, and finished rays are dropped.
    """
    nx, ny, nz = GRID_SHAPE
    seen = np.zeros(nx * ny * nz, bool)
    occ = None if occupied is None else np.ascontiguousarray(occupied, bool).reshape(-1)
    o = (np.asarray(origin, np.float64) - GRID_MIN) / VOXEL_SIZE  # voxel units from here on
    if np.any(o < 0) or np.any(o >= np.array(GRID_SHAPE)):
        raise ValueError("ray origin must lie inside the occupancy grid")
    d = np.asarray(dirs, np.float64).reshape(-1, 3) / VOXEL_SIZE
    n = len(d)
    if n == 0:
        return seen.reshape(GRID_SHAPE)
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


def lidar_mask(origin_ego: np.ndarray, points_ego: np.ndarray, crop: bool = True) -> np.ndarray:
    """Occ3D mask_lidar (uint8 0/1): the voxels on each ray from the sensor to its return, the
    return's own voxel included.

    With ``crop`` (the default) only returns inside the grid cast rays: Occ3D works on the point
    cloud cropped to the occupancy range ([-40, -40, -1, 40, 40, 5.4] m, its point_cloud_range).
    Without it, a return beyond the grid marks its ray up to the grid's edge."""
    pts = np.asarray(points_ego, np.float64)[:, :3]
    if crop:
        pts = pts[np.all((pts >= GRID_MIN) & (pts < GRID_MIN + VOXEL_SIZE * np.array(GRID_SHAPE)), axis=1)]
    v = pts - origin_ego
    dist = np.linalg.norm(v, axis=1)
    ok = dist > 1e-6
    dirs = v[ok] / dist[ok, None]
    return traverse(origin_ego, dirs, dist[ok], None).astype(np.uint8)


_CENTRES: np.ndarray | None = None


def _centres() -> np.ndarray:
    global _CENTRES
    if _CENTRES is None:
        _CENTRES = grid_centers().reshape(-1, 3).astype(np.float64)
    return _CENTRES


def in_view(centres: np.ndarray, cam_to_ego: np.ndarray, K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(N,) bool: which ego-frame points lie in front of the camera and project inside its image."""
    R, t = cam_to_ego[:3, :3], cam_to_ego[:3, 3]
    pc = (centres - t) @ R  # camera frame (row vectors: p_c = R^T (p - t))
    z = pc[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = K[0, 0] * pc[:, 0] / zs + K[0, 2]
    v = K[1, 1] * pc[:, 1] / zs + K[1, 2]
    h, w = hw
    return front & (u >= 0) & (u < w) & (v >= 0) & (v < h)


def camera_mask(occupied: np.ndarray, cameras) -> np.ndarray:
    """Occ3D mask_camera (uint8 0/1) of an occupancy volume seen by ``cameras``, an iterable of
    (cam_to_ego 4x4, K 3x3, (height, width)) in the ego frame of the labels.

    For each camera, a ray goes from its centre to the centre of every occupied voxel it sees; the
    ray marks voxels until the first occupied one (the target itself when nothing is in the way).
    """
    occ = np.asarray(occupied, bool)
    flat = np.flatnonzero(occ.reshape(-1))
    seen = np.zeros(GRID_SHAPE, bool)
    if flat.size == 0:
        return seen.astype(np.uint8)
    centres = _centres()[flat]
    for cam_to_ego, K, hw in cameras:
        cam_to_ego = np.asarray(cam_to_ego, np.float64)
        sel = in_view(centres, cam_to_ego, np.asarray(K, np.float64), hw)
        if not sel.any():
            continue
        o = cam_to_ego[:3, 3]
        v = centres[sel] - o
        dist = np.linalg.norm(v, axis=1)
        seen |= traverse(o, v / np.maximum(dist, 1e-9)[:, None], dist, occ)
    return seen.astype(np.uint8)
