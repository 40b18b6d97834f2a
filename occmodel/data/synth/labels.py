"""Occ3D ground truth from the world geometry, in the ego frame at the LiDAR timestamp.

Rules (one each, applied everywhere):
- ground: the ground surface z = 0 lies in layer k = GROUND_K (z in [-0.2, 0.2)); that layer takes
  the ground-map class at each voxel column's centre; voxels below it are free (never observed);
- objects: a voxel takes an object's class when the voxel and the primitive intersect (exact for
  boxes and cylinders, exact for spheroids too since their axis is vertical). Where several
  primitives share a voxel, the higher ``PRIORITY`` wins (small things over big, objects over ground);
- surfaces only: a voxel whose part above the ground lies wholly inside a primitive (the inside of
  a building, the ground under it) stays free. Occ3D's labels are the surfaces its accumulated
  LiDAR returned, and no sensor sees into a solid; this is what keeps the occupied count near a
  real frame's;
- the masks follow Occ3D's visibility rules, in occmodel.data.visibility.
"""

from __future__ import annotations

import numpy as np

from occmodel.classes import CLASS_INDEX as C
from occmodel.classes import FREE
from occmodel.geometry import GRID_MIN, GRID_SHAPE, VOXEL_SIZE
from occmodel.data import visibility
from occmodel.data.synth.ground import GroundMap
from occmodel.data.synth.primitives import BOX, CYL, Prims

GROUND_K = int(np.floor((0.0 - GRID_MIN[2]) / VOXEL_SIZE))  # 2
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
    return semantics_and_objects(prims, ground, ego_to_world)[0]


def semantics_and_objects(prims: Prims, ground: GroundMap, ego_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(200,200,16) uint8 labels (17 = free) and int32 object ids: the object whose class each
    voxel took (0: the ground, or free)."""
    sem = np.full(GRID_SHAPE, FREE, np.uint8)
    obj = np.zeros(GRID_SHAPE, np.int32)
    R, t = ego_to_world[:3, :3], ego_to_world[:3, 3]
    gx = t[0] + R[0, 0] * _XC[:, None] + R[0, 1] * _YC[None, :]
    gy = t[1] + R[1, 0] * _XC[:, None] + R[1, 1] * _YC[None, :]
    sem[:, :, GROUND_K] = ground.class_at(gx, gy)
    if len(prims) == 0:
        return sem, obj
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
    hidden = np.zeros(GRID_SHAPE, bool)
    for n in order[inside[order]]:
        sl = (slice(i0[n], i1[n]), slice(j0[n], j1[n]), slice(k0[n], k1[n]))
        xc, yc, zc = _XC[sl[0]], _YC[sl[1]], _ZC[sl[2]]
        m = _overlap(prims.kind[n], prims.half[n], ctr[n], yaw[n], xc, yc, zc)
        if not m.any():
            continue
        hidden[sl] |= _contains(prims.kind[n], prims.half[n], ctr[n], yaw[n], xc, yc, zc)
        p = PRIORITY[prims.cls[n]]
        block = sem[sl]
        pblock = prio_grid[sl]
        w = m & (pblock <= p)
        block[w] = prims.cls[n]
        obj[sl][w] = prims.obj[n]
        pblock[w] = p
    sem[hidden] = FREE
    obj[hidden] = 0
    return sem, obj


def _contains(kind, half, ctr, yaw, xc, yc, zc) -> np.ndarray:
    """Boolean (nx,ny,nz): voxels whose part above the ground (z >= 0) lies wholly inside the
    primitive, so no sensor can see into them: Occ3D labels surfaces (what accumulated LiDAR
    returns), so these stay free. A voxel straddling a surface is never wholly inside."""
    dx = (xc - ctr[0])[:, None, None]
    dy = (yc - ctr[1])[None, :, None]
    # A voxel sharing a face with the primitive holds that face's surface, so it is not "inside":
    # the tests are strict by EPS, except at the ground, which is solid below the voxel's cut.
    eps = 1e-4
    cut = zc - _H < 0.0
    z_lo = np.maximum(zc - _H, 0.0) - ctr[2]
    z_hi = zc + _H - ctr[2]
    zin = (z_hi > z_lo) & np.where(cut, z_lo >= -half[2] - 1e-6, z_lo >= -half[2] + eps) & (z_hi <= half[2] - eps)
    zin = zin[None, None, :]
    H = _H + 1e-4  # the whole voxel, up to its faces
    if kind == BOX:
        c, s = np.cos(yaw), np.sin(yaw)
        reach = H * (abs(c) + abs(s))  # half extent of the voxel along the box's own axes
        ok = (np.abs(c * dx + s * dy) + reach <= half[0] - eps) & (np.abs(-s * dx + c * dy) + reach <= half[1] - eps)
        return ok & zin
    fx, fy = np.abs(dx) + H, np.abs(dy) + H  # the voxel corner farthest from the axis
    r2 = (fx * fx + fy * fy) / half[0] ** 2
    if kind == CYL:
        return (r2 <= 1.0 - eps) & zin
    fz = np.maximum(np.abs(z_lo), np.abs(z_hi))[None, None, :]
    return (r2 + (fz * fz) / half[2] ** 2 <= 1.0 - eps) & (z_hi > z_lo)[None, None, :]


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


# The ray walk moved to occmodel.data.visibility (Occ3D's rules are not the generator's); kept here by name.
traverse = visibility.traverse
