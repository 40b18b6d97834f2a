"""A CPU voxel rasterizer: voxels drawn as shaded cubes with a per-pixel z-buffer (numpy only).

Only the faces that can be seen are drawn: a face shared with another drawn voxel is culled, and so
is a face turned away from the eye (for axis-aligned cubes: the +x face only when the eye's x is past
it, and so on). Each remaining face is a convex quad on screen; its pixels are the pixel centres
(integer coordinates, OpenCV's convention) inside its four edges (inclusive, so a pixel on an edge two
faces share is never lost). Depth is exact per pixel: 1/z is affine in (u, v) on a plane, so every
fragment gets its own depth from the face's plane, and the nearest fragment of each pixel wins (one
``np.minimum.at`` over (depth bits << 32 | face) keys). A painter's sort of face centres is not exact
for cube faces of different sizes or orientations, so it is not used.

Shading is a fixed factor per face direction (``SHADE``: top brightest, sides darker, bottom darkest),
so a rendered colour is always a positive multiple of the voxel's colour (within rounding).
Voxels whose bounding sphere is outside the view are dropped before any face is made (their
occupancy still culls their neighbours' faces); faces with a corner nearer than ``NEAR`` metres to
the eye are not drawn (no clipping). About 70 ms for a real Occ3D frame (39k voxels) at 640x360 on
two cores.
"""

from __future__ import annotations

import numpy as np

from occmodel import geometry
from occviz.sinks.render.camera import Camera

NEAR = 0.2  # metres
BACKGROUND = (22, 24, 28)
# face directions (axis, sign) in the order +x, -x, +y, -y, +z, -z, and their shading factors
DIRS = ((0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1))
SHADE = np.array([0.80, 0.62, 0.72, 0.68, 1.00, 0.45], np.float32)
_MAX_FRAGMENTS = 1 << 22  # fragments per pass: bounds memory when faces are near the eye
_DENSE_LIMIT = 1 << 26  # occupancy lookup as a dense bool volume up to this many cells


def _corner_offsets(axis: int, sign: int) -> np.ndarray:
    """(4,3) unit-cube corners of one face, in order around it."""
    a, b = [i for i in range(3) if i != axis]
    pts = np.zeros((4, 3))
    pts[:, axis] = 1.0 if sign > 0 else 0.0
    for n, (p, q) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        pts[n, a], pts[n, b] = p, q
    return pts


_CORNERS = np.stack([_corner_offsets(a, s) for a, s in DIRS])  # (6,4,3)


def _neighbour_lookup(ijk: np.ndarray):
    """-> (flat index of each voxel, per-axis flat steps, occupied(flat) -> bool). A dense bool volume
    over the voxels' box (padded by one cell) when it is small, sorted keys else."""
    lo = ijk.min(0) - 1
    shape = ijk.max(0) - lo + 2
    steps = np.array([shape[1] * shape[2], shape[2], 1], np.int64)
    flat = (ijk - lo) @ steps
    if int(np.prod(shape)) <= _DENSE_LIMIT:
        dense = np.zeros(int(np.prod(shape)), bool)
        dense[flat] = True
        return flat, steps, dense.__getitem__
    keys = np.unique(flat)

    def occupied(q):
        pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        return keys[pos] == q

    return flat, steps, occupied


def visible_faces(ijk: np.ndarray, eye: np.ndarray, voxel_size=geometry.VOXEL_SIZE, origin=geometry.GRID_MIN, among=None):
    """Faces that are exposed (no drawn neighbour across them) and turned towards ``eye``, of the
    voxels ``among`` (indices into ``ijk``; default all; the neighbours are always all of ``ijk``).

    Returns (voxel index (F,), direction index (F,) into DIRS)."""
    ijk = np.asarray(ijk, np.int64).reshape(-1, 3)
    if len(ijk) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    vs = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,))
    flat, steps, occupied = _neighbour_lookup(ijk)
    # the eye's position in cell units: the +axis face of cell i is at i+1, the -axis face at i
    e = (np.asarray(eye, np.float64) - np.asarray(origin, np.float64)) / vs
    vox, dirs = [], []
    for d, (axis, sign) in enumerate(DIRS):
        c = ijk[among, axis] if among is not None else ijk[:, axis]
        front = (c + 1 < e[axis]) if sign > 0 else (c > e[axis])
        cand = np.flatnonzero(front) if among is None else among[front]
        cand = cand[~occupied(flat[cand] + sign * steps[axis])]
        vox.append(cand)
        dirs.append(np.full(len(cand), d, np.int64))
    return np.concatenate(vox), np.concatenate(dirs)


def render_voxels(
    ijk: np.ndarray,
    colors: np.ndarray,
    camera: Camera,
    voxel_size=geometry.VOXEL_SIZE,
    origin=geometry.GRID_MIN,
    background=BACKGROUND,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Voxels ``ijk`` (N,3) int (cell (i,j,k) spans origin + [i,i+1]*size ...) in ``colors`` (N,3) uint8
    RGB, seen by a perspective ``camera`` -> (H,W,3) uint8 RGB. ``out`` (H,W,3) is drawn over instead
    of a fresh ``background`` image when given."""
    w, h = camera.size
    img = np.empty((h, w, 3), np.uint8) if out is None else out
    if out is None:
        img[:] = np.asarray(background, np.uint8)
    face, depth_key = rasterize(ijk, camera, voxel_size, origin)
    if face is None:
        return img
    vox, dirs, pix, win = face
    colors = np.asarray(colors, np.uint8).reshape(-1, 3)
    shaded = np.minimum(colors[vox].astype(np.float32) * SHADE[dirs][:, None] + 0.5, 255).astype(np.uint8)
    if img.flags.c_contiguous:
        img.reshape(-1, 3)[pix] = shaded[win]
    else:  # a panel cut out of a larger picture: reshape would copy, so write through rows / columns
        img[pix // w, pix % w] = shaded[win]
    return img


def _in_frustum(ijk: np.ndarray, camera: Camera, vs: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Indices of the voxels whose bounding sphere reaches into the panel's view (a conservative cull)."""
    K, (w, h) = np.asarray(camera.K, np.float64), camera.size
    R, t = camera.ego_from_camera[:3, :3], camera.ego_from_camera[:3, 3]
    c = ((origin + (ijk + 0.5) * vs) - t) @ R
    r = 0.5 * float(np.linalg.norm(vs))
    # inward normals of the four side planes through the eye: u >= -0.5, u <= w - 0.5, v likewise
    planes = np.stack([K[0] + 0.5 * K[2], (w - 0.5) * K[2] - K[0], K[1] + 0.5 * K[2], (h - 0.5) * K[2] - K[1]])
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    keep = c[:, 2] > NEAR - r
    for n in planes:
        keep &= c @ n >= -r
    return np.flatnonzero(keep)


def rasterize(ijk: np.ndarray, camera: Camera, voxel_size=geometry.VOXEL_SIZE, origin=geometry.GRID_MIN):
    """The z-buffer pass. Returns ((face voxel (F,), face direction (F,), covered pixels (P,) as
    row * W + column, winning face per covered pixel (P,)), depth per covered pixel (P,) float32), or
    (None, None) when nothing is drawn."""
    if camera.projection != "perspective":
        raise ValueError("render_voxels draws perspective cameras only")
    w, h = camera.size
    ijk = np.asarray(ijk, np.int64).reshape(-1, 3)
    vs = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,))
    origin = np.asarray(origin, np.float64)
    T = camera.ego_from_camera
    R, t = T[:3, :3], T[:3, 3]
    vox, dirs = visible_faces(ijk, t, vs, origin, among=_in_frustum(ijk, camera, vs, origin))
    if len(vox) == 0:
        return None, None
    # corners in camera coordinates: (voxel corner) + (face corner offset), both through R^T
    base = ((origin + ijk[vox] * vs) - t) @ R  # (F,3)
    offs = ((_CORNERS * vs) @ R)[dirs]  # (F,4,3)
    X, Y, Z = (base[:, None, i] + offs[..., i] for i in range(3))  # (F,4) each
    K = np.asarray(camera.K, np.float64)
    ok = (Z > NEAR).all(1)
    W_ = K[2, 0] * X + K[2, 1] * Y + K[2, 2] * Z
    W_ = np.where(ok[:, None], W_, 1.0)
    U = (K[0, 0] * X + K[0, 1] * Y + K[0, 2] * Z) / W_
    V = (K[1, 0] * X + K[1, 1] * Y + K[1, 2] * Z) / W_
    lo_u, lo_v = np.maximum(np.ceil(U.min(1) - 1e-6), 0), np.maximum(np.ceil(V.min(1) - 1e-6), 0)
    hi_u, hi_v = np.minimum(np.floor(U.max(1) + 1e-6), w - 1), np.minimum(np.floor(V.max(1) + 1e-6), h - 1)
    ok &= (hi_u >= lo_u) & (hi_v >= lo_v)
    keep = np.flatnonzero(ok)
    if len(keep) == 0:
        return None, None
    vox, dirs, X, Y, Z, U, V = vox[keep], dirs[keep], X[keep], Y[keep], Z[keep], U[keep], V[keep]
    lo_u, lo_v, hi_u, hi_v = (a[keep].astype(np.int64) for a in (lo_u, lo_v, hi_u, hi_v))
    F = len(vox)
    # Edge functions A du + B dv + C >= 0 inside, in coordinates relative to the face's first pixel
    # (small numbers: float32 stays exact enough); the sign follows the quad's winding on screen.
    U0, V0 = U - lo_u[:, None], V - lo_v[:, None]
    U1, V1 = np.roll(U0, -1, axis=1), np.roll(V0, -1, axis=1)
    ex, ey = U1 - U0, V1 - V0
    A, B, C = -ey, ex, ey * U0 - ex * V0
    s = np.where((U0 * V1 - U1 * V0).sum(1) >= 0, 1.0, -1.0)[:, None]
    # tolerance: an edge through a pixel centre counts for both faces that share it (no cracks)
    A, B, C = A * s, B * s, C * s + 1e-3 * np.sqrt(A * A + B * B)
    # 1/z on the face's plane n.X = d, with X = z K^-1 [u v 1]: 1/z = (n^T K^-1 [u v 1]) / d
    axis = np.array([a for a, _ in DIRS])[dirs]
    n_cam = R[axis, :]  # the face normal's axis in camera coordinates (its sign cancels in n / d)
    d = n_cam[:, 0] * X[:, 0] + n_cam[:, 1] * Y[:, 0] + n_cam[:, 2] * Z[:, 0]
    plane = (n_cam @ np.linalg.inv(K)) / d[:, None]  # (F,3): 1/z = a u + b v + c
    plane[:, 2] += plane[:, 0] * lo_u + plane[:, 1] * lo_v  # ... relative to the first pixel
    params = np.ascontiguousarray(np.concatenate([A, B, C, plane], axis=1).T, np.float32)  # (15,F)
    bw, bh = hi_u - lo_u + 1, hi_v - lo_v + 1
    counts = bw * bh
    first_pix = lo_v * w + lo_u
    zbuf = np.full(w * h, np.iinfo(np.int64).max, np.int64)
    ends = np.cumsum(counts)
    start = 0
    while start < F:  # passes of at most _MAX_FRAGMENTS fragments (a larger face goes alone)
        base_n = int(ends[start - 1]) if start else 0
        stop = max(int(np.searchsorted(ends, base_n + _MAX_FRAGMENTS, side="right")), start + 1)
        c = counts[start:stop]
        n = int(ends[stop - 1]) - base_n
        local = np.arange(n, dtype=np.int32) - np.repeat((ends[start:stop] - c - base_n).astype(np.int32), c)
        dy, dx = np.divmod(local, np.repeat(bw[start:stop].astype(np.int32), c))
        p = np.repeat(params[:, start:stop], c, axis=1)  # (15, n): one contiguous row per parameter
        fx, fy = dx.astype(np.float32), dy.astype(np.float32)
        inside = p[0] * fx + p[4] * fy + p[8] >= 0
        for k in range(1, 4):
            inside &= p[k] * fx + p[4 + k] * fy + p[8 + k] >= 0
        sel = np.flatnonzero(inside)
        fx, fy, p = fx[sel], fy[sel], p[12:, sel]
        inv_z = p[0] * fx + p[1] * fy + p[2]
        z = (1.0 / np.maximum(inv_z, 1e-9)).astype(np.float32)
        fid = np.repeat(np.arange(start, stop, dtype=np.int64), c)[sel]
        key = (z.view(np.int32).astype(np.int64) << 32) | fid
        pix = np.repeat(first_pix[start:stop], c)[sel] + dy[sel].astype(np.int64) * w + dx[sel]
        np.minimum.at(zbuf, pix, key)
        start = stop
    covered = np.flatnonzero(zbuf != np.iinfo(np.int64).max)
    keys = zbuf[covered]
    win = keys & 0xFFFFFFFF
    depth = (keys >> 32).astype(np.int32).view(np.float32)
    return (vox, dirs, covered, win), depth
