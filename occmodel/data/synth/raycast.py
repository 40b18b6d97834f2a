"""Exact ray/primitive intersection for rays sharing one origin (a sensor), vectorised over rays.

Sensors only ever cast from one point, so every primitive is tested against just the rays of a
window (a slice of the sensor's ray grid) that can reach it; the caller computes the windows
(LiDAR: azimuth/elevation bounds; camera: projected bounding box).
"""

from __future__ import annotations

import numpy as np

from occmodel.data.synth.primitives import BOX, CYL, ELL, Prims

EPS = 1e-4  # metres along the ray: ignore hits at the origin itself


def intersect(prims: Prims, i: int, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameter t of the first hit of primitive ``i`` for rays o + t*d (d: (...,3)); inf = miss.

    t is in units of |d| (callers pass unit vectors for metres, or z=1 camera rays for depth).
    """
    k = prims.kind[i]
    rel = o - prims.center[i]
    hx, hy, hz = prims.half[i]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if k == BOX:
            c, s = np.cos(prims.yaw[i]), np.sin(prims.yaw[i])
            ox, oy, oz = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            tmin = None
            for oa, da, h in ((ox, lx, hx), (oy, ly, hy), (oz, dz, hz)):
                # 1/0 = inf keeps axis-parallel rays right: +-inf slabs, or NaN (a miss) exactly on a face.
                inv = 1.0 / da
                t1 = (-h - oa) * inv
                t2 = (h - oa) * inv
                lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
                if tmin is None:
                    tmin, tmax = lo, hi
                else:
                    tmin = np.maximum(tmin, lo)
                    tmax = np.minimum(tmax, hi)
            return np.where((tmax >= tmin) & (tmin > EPS), tmin, np.inf)
        if k == CYL:
            ox, oy, oz = rel
            a = dx * dx + dy * dy
            b = 2.0 * (ox * dx + oy * dy)
            cc = ox * ox + oy * oy - hx * hx
            disc = b * b - 4.0 * a * cc
            ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * np.maximum(a, 1e-12))
            zs = oz + ts * dz
            t = np.where((disc >= 0) & (a > 1e-12) & (ts > EPS) & (np.abs(zs) <= hz), ts, np.inf)
            for zc in (hz, -hz):
                tc = (zc - oz) / dz
                px, py = ox + tc * dx, oy + tc * dy
                ok = (tc > EPS) & (px * px + py * py <= hx * hx)
                t = np.where(ok & (tc < t), tc, t)
            return t
        if k == ELL:
            ox, oy, oz = rel[0] / hx, rel[1] / hy, rel[2] / hz
            sx, sy, sz = dx / hx, dy / hy, dz / hz
            a = sx * sx + sy * sy + sz * sz
            b = 2.0 * (ox * sx + oy * sy + oz * sz)
            cc = ox * ox + oy * oy + oz * oz - 1.0
            disc = b * b - 4.0 * a * cc
            t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
            return np.where((disc >= 0) & (t > EPS), t, np.inf)
    raise ValueError(f"unknown primitive kind {k}")


def cast_windows(prims: Prims, origin: np.ndarray, dirs: np.ndarray, windows, t_best, id_best) -> None:
    """For each (primitive index, window, near) triple, keep the nearest hit per ray in place.

    ``windows`` yields (i, slices, near): ``slices`` indexes the leading axes of ``dirs``, ``t_best``
    and ``id_best`` with basic slices (views, so updates land in the caller's arrays); ``near`` is a
    lower bound of t for any hit on primitive i. Windows should come nearest first: a primitive
    behind everything already found in its window is then skipped without a test.
    """
    origin = origin.astype(dirs.dtype)
    for i, sl, near in windows:
        tb = t_best[sl]
        if tb.size == 0 or near >= tb.max():
            continue
        d = dirs[sl]
        t = intersect(prims, i, origin, d)
        m = t < tb
        if m.any():
            tb[m] = t[m]
            id_best[sl][m] = i


def surface(prims: Prims, idx: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals (M,3) and object-frame hit coordinates (M,3) (relative to each
    primitive's centre, rotated into its own axes) for hit points p (M,3) on primitives idx (M,)."""
    dt = p.dtype  # the camera works in float32, the LiDAR in float64
    # Cast the (few) primitives first, then gather per hit.
    ctr = prims.center.astype(dt)[idx]
    yaw = prims.yaw.astype(dt)[idx]
    half = prims.half.astype(dt)[idx]
    kind = prims.kind[idx]
    c, s = np.cos(yaw), np.sin(yaw)
    rel = p - ctr
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
    n_local = np.zeros_like(local)
    # Box: the face whose normalised coordinate is largest.
    q = local / np.maximum(half, 1e-9)
    aq = np.abs(q)
    on_x = (aq[:, 0] >= aq[:, 1]) & (aq[:, 0] >= aq[:, 2])
    on_y = ~on_x & (aq[:, 1] >= aq[:, 2])
    on_z = ~on_x & ~on_y
    n_local[:, 0] = np.where(on_x, np.sign(q[:, 0]), 0)
    n_local[:, 1] = np.where(on_y, np.sign(q[:, 1]), 0)
    n_local[:, 2] = np.where(on_z, np.sign(q[:, 2]), 0)
    # Cylinder: caps when at the top/bottom, radial otherwise.
    cyl = kind == CYL
    if cyl.any():
        r = np.hypot(local[cyl, 0], local[cyl, 1])
        cap = np.abs(np.abs(local[cyl, 2]) - half[cyl, 2]) < 1e-3
        nl = np.zeros((int(cyl.sum()), 3), dt)
        nl[:, 0] = local[cyl, 0] / np.maximum(r, 1e-9)
        nl[:, 1] = local[cyl, 1] / np.maximum(r, 1e-9)
        nl[cap] = 0.0
        nl[cap, 2] = np.sign(local[cyl][cap, 2])
        n_local[cyl] = nl
    ell = kind == ELL
    if ell.any():
        g = local[ell] / np.maximum(half[ell], 1e-9) ** 2
        n_local[ell] = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    normal = np.stack(
        [c * n_local[:, 0] - s * n_local[:, 1], s * n_local[:, 0] + c * n_local[:, 1], n_local[:, 2]], axis=1
    )
    return normal, local
