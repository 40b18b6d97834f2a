"""3D boxes as the label audit uses them: which points and voxel centres lie inside one, a box carried from
one keyframe's ego frame into another's, and the volume a moving box swept between keyframes.

A box here is (center (3,), size (3,) nuScenes wlh, yaw) in some keyframe's ego frame, as ``Box`` holds it.
"""

from __future__ import annotations

import numpy as np

from occmodel.geometry import GRID_MIN, GRID_SHAPE, VOXEL_SIZE

SWEEP_STEP = 0.2  # metres: a moving box is placed at least this densely along its path between keyframes


def local(xyz: np.ndarray, center, yaw: float) -> np.ndarray:
    """(N,3) points in the box's own axes: x along its length, y its width, z up, origin at its centre."""
    d = np.asarray(xyz, np.float64) - np.asarray(center, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def inside(xyz: np.ndarray, center, size, yaw: float, margin: float = 0.0, floor: float | None = None) -> np.ndarray:
    """(N,) bool: points inside the box grown by ``margin`` on every side. ``floor``: only points more than
    this far above the box's bottom face (the ground it stands on is not inside it)."""
    p = local(xyz, center, yaw)
    w, l, h = (float(v) for v in size)
    ok = (np.abs(p[:, 0]) <= l / 2 + margin) & (np.abs(p[:, 1]) <= w / 2 + margin) & (np.abs(p[:, 2]) <= h / 2 + margin)
    if floor is not None:
        ok &= p[:, 2] > -h / 2 + floor
    return ok


def _candidates(center, size, margin: float) -> np.ndarray:
    """Flat indices of the grid voxels whose centres could lie in the box (its bounding square in x, y)."""
    r = float(np.hypot(size[0], size[1])) / 2 + margin + VOXEL_SIZE
    lo = np.floor((np.asarray(center, np.float64) - [r, r, size[2] / 2 + margin + VOXEL_SIZE] - GRID_MIN) / VOXEL_SIZE)
    hi = np.floor((np.asarray(center, np.float64) + [r, r, size[2] / 2 + margin + VOXEL_SIZE] - GRID_MIN) / VOXEL_SIZE) + 1
    lo = np.maximum(lo, 0).astype(np.int64)
    hi = np.minimum(hi, GRID_SHAPE).astype(np.int64)
    if np.any(hi <= lo):
        return np.zeros((0, 3), np.int64)
    axes = [np.arange(a, b) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def box_voxels(center, size, yaw: float, margin: float = 0.0, floor: float | None = None) -> np.ndarray:
    """(N,3) int64 indices of the voxels whose centres lie inside the box (see :func:`inside`)."""
    ijk = _candidates(center, size, margin)
    if len(ijk) == 0:
        return ijk
    centres = GRID_MIN + (ijk + 0.5) * VOXEL_SIZE
    return ijk[inside(centres, center, size, yaw, margin, floor)]


def volume(boxes, margin: float = 0.0, floor: float | None = None) -> np.ndarray:
    """(200,200,16) bool: the voxels inside any of ``boxes`` (objects with center, size, yaw)."""
    out = np.zeros(GRID_SHAPE, bool)
    for b in boxes:
        ijk = box_voxels(b.center, b.size, b.yaw, margin, floor)
        out[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    return out


def carried(center, yaw: float, a_to_b: np.ndarray) -> tuple[np.ndarray, float]:
    """A box's centre and yaw moved by the 4x4 ``a_to_b`` (one ego frame into another; the yaw about z)."""
    c = a_to_b[:3, :3] @ np.asarray(center, np.float64) + a_to_b[:3, 3]
    return c, float(yaw + np.arctan2(a_to_b[1, 0], a_to_b[0, 0]))


def swept(track: list[tuple[np.ndarray, np.ndarray, float]], floor: float) -> np.ndarray:
    """(200,200,16) bool: the voxels a box passed through along ``track``, its (center, size, yaw) at
    consecutive keyframes in one ego frame, placed every ``SWEEP_STEP`` metres in between (linear
    in centre and yaw: a box's path between two keyframes half a second apart)."""
    out = np.zeros(GRID_SHAPE, bool)
    for k, (c0, size, y0) in enumerate(track):
        stops = [(c0, y0)]
        if k + 1 < len(track):
            c1, _, y1 = track[k + 1]
            dy = (y1 - y0 + np.pi) % (2 * np.pi) - np.pi
            n = max(1, int(np.ceil(np.linalg.norm(c1 - c0) / SWEEP_STEP)))
            stops = [(c0 + (c1 - c0) * t, y0 + dy * t) for t in np.arange(n) / n]
        for c, y in stops:
            ijk = box_voxels(c, size, y, 0.0, floor)
            out[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    return out
