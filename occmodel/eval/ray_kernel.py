"""RayIoU's cast as a compiled per-ray loop (numba): SparseOcc's ``dvr`` traversal, voxel by voxel,
one ray after another, stopping at the first voxel that is not free.

Every distance is computed as the vectorised cast (:func:`occmodel.eval.rayiou.cast`) computes it,
``(boundary - origin) / direction`` in float64 from the ray's float32-rounded grid coordinates, and
the tie rule is the kernel's: x steps only when its next boundary is strictly nearest, else y when
strictly nearer than z, else z. A ray whose origin lies outside the grid steps until it enters, or
until it moves away from the grid along an axis (it never enters: the kernel's initial values), or
for ``MAX_STEPS`` steps. Without numba :data:`AVAILABLE` is False and the torch cast runs instead.
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is a dependency; a checkout without it still casts, on torch
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is absent
    njit = None

AVAILABLE = njit is not None


def _traverse(lab, nx, ny, nz, o, d, rays, n_dirs, free, max_steps, out_lab, out_t, out_idx):
    """``lab`` flat [x, y, z] uint8 labels; ray ``rays[i]`` leaves origin ``o[rays[i] // n_dirs]``
    along ``d[rays[i]]`` (float64, voxel units); fills ``out_lab`` (label), ``out_t`` (depth in
    voxels, -1 for a ray that never enters) and ``out_idx`` (flat index of the voxel hit; -1 for a
    ray that leaves the grid without a hit, 0 for one that never enters)."""
    inf = math.inf
    size = (nx, ny, nz)
    for i in range(rays.shape[0]):
        r = rays[i]
        t = r // n_dirs
        ox, oy, oz = o[t, 0], o[t, 1], o[t, 2]
        dx, dy, dz = d[r, 0], d[r, 1], d[r, 2]
        sx = 1 if dx >= 0 else -1
        sy = 1 if dy >= 0 else -1
        sz = 1 if dz >= 0 else -1
        px = 1.0 if sx > 0 else 0.0
        py = 1.0 if sy > 0 else 0.0
        pz = 1.0 if sz > 0 else 0.0
        # where the ray leaves the grid (the depth of a ray that hits nothing)
        gx = (px * size[0] - ox) / dx if dx != 0 else inf
        gy = (py * size[1] - oy) / dy if dy != 0 else inf
        gz = (pz * size[2] - oz) / dz if dz != 0 else inf
        t_grid = min(gz, min(gy, gx))
        vx, vy, vz = int(ox), int(oy), int(oz)  # int() truncates, as the kernel's cast does
        # distance to each axis' next boundary, and to the one after it: the division for an axis'
        # following step is done ahead, while the ray walks on, not on the path of its next decision
        tx = (vx + px - ox) / dx if dx != 0 else inf
        ty = (vy + py - oy) / dy if dy != 0 else inf
        tz = (vz + pz - oz) / dz if dz != 0 else inf
        ux = (vx + sx + px - ox) / dx if dx != 0 else inf
        uy = (vy + sy + py - oy) / dy if dy != 0 else inf
        uz = (vz + sz + pz - oz) / dz if dz != 0 else inf
        res_lab, res_t, res_idx = lab[0], -1.0, 0  # the kernel's initial values: voxel (0, 0, 0), depth -1
        was = False
        for it in range(max_steps + 1):
            if 0 <= vx < nx and 0 <= vy < ny and 0 <= vz < nz:
                k = (vx * ny + vy) * nz + vz
                if lab[k] != free:
                    res_lab, res_t, res_idx = lab[k], min(tz, min(ty, tx)), k
                    break
                was = True
            elif was:
                res_lab, res_t, res_idx = free, t_grid, -1
                break
            elif (vx < 0 and sx < 0) or (vx >= nx and sx > 0) or (vy < 0 and sy < 0) or (vy >= ny and sy > 0) \
                    or (vz < 0 and sz < 0) or (vz >= nz and sz > 0):
                break  # outside and moving away: never enters
            if tx < ty and tx < tz:
                vx += sx
                tx = ux
                ux = (vx + sx + px - ox) / dx
            elif ty < tz:
                vy += sy
                ty = uy
                uy = (vy + sy + py - oy) / dy
            else:
                vz += sz
                tz = uz
                uz = (vz + sz + pz - oz) / dz if dz != 0 else inf
        out_lab[i], out_t[i], out_idx[i] = res_lab, res_t, res_idx


def _compile(fn):
    try:  # compiled once per installation, then loaded from numba's cache
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # no writable cache folder anywhere: compiled in each process instead
        return njit(nogil=True)(fn)


_compiled = _compile(_traverse) if AVAILABLE else None


def traverse(labels: np.ndarray, o: np.ndarray, d: np.ndarray, rays: np.ndarray, n_dirs: int, free: int,
             max_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rays ``rays`` (origin-major indices: origin ``o[ray // n_dirs]`` (T, 3), direction
    ``d[ray]`` (T * n_dirs, 3), voxel units) through ``labels`` (X, Y, Z): (labels (N,) uint8, depths
    (N,) float64 in voxels, hit voxel flat [x, y, z] index (N,) int64)."""
    nx, ny, nz = labels.shape
    n = len(rays)
    out_lab, out_t, out_idx = np.empty(n, np.uint8), np.empty(n, np.float64), np.empty(n, np.int64)
    _compiled(np.ascontiguousarray(labels, np.uint8).reshape(-1), nx, ny, nz, np.ascontiguousarray(o, np.float64),
              np.ascontiguousarray(d, np.float64), np.ascontiguousarray(rays, np.int64), int(n_dirs), np.uint8(free),
              max_steps, out_lab, out_t, out_idx)
    return out_lab, out_t, out_idx
