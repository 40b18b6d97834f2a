"""Rigid transforms, quaternions, camera projection and the Occ3D voxel grid.

Conventions (the nuScenes devkit's):
- quaternions are stored (w, x, y, z) and rotate a vector from the child frame into the parent frame;
- a 4x4 "a_to_b" matrix maps homogeneous points from frame a into frame b;
- camera frame: x right, y down, z forward (optical axis); pixels (u, v) = (column, row);
- ego frame: x forward, y left, z up, origin at the rear axle on the ground.
"""

from __future__ import annotations

import os
import threading
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

# --- the Occ3D-nuScenes grid -------------------------------------------------------------------
GRID_SHAPE: tuple[int, int, int] = (200, 200, 16)
VOXEL_SIZE: float = 0.4
GRID_MIN = np.array([-40.0, -40.0, -1.0])
GRID_MAX = np.array([40.0, 40.0, 5.4])


def voxel_centers(ijk: np.ndarray, voxel_size: float | np.ndarray = VOXEL_SIZE) -> np.ndarray:
    """(N,3) integer voxel indices -> (N,3) float centres in the ego frame (metres).

    ``voxel_size`` may be per axis: a decoder level at tensor stride s has voxels of 0.4*s metres,
    indexed by the finest-grid index of their lowest corner (MinkowskiEngine's convention).
    """
    vs = np.broadcast_to(np.asarray(voxel_size, dtype=np.float64), (3,))
    return GRID_MIN + (np.asarray(ijk, dtype=np.float64) * VOXEL_SIZE) + vs / 2.0


def points_to_voxels(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,3) ego-frame points -> ((N,3) int64 voxel indices, (N,) bool inside the grid)."""
    ijk = np.floor((np.asarray(xyz, dtype=np.float64) - GRID_MIN) / VOXEL_SIZE).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.array(GRID_SHAPE)), axis=1)
    return ijk, inside


def grid_centers() -> np.ndarray:
    """(200,200,16,3) float32 centres of every voxel of the grid."""
    ii, jj, kk = np.meshgrid(*[np.arange(n) for n in GRID_SHAPE], indexing="ij")
    return voxel_centers(np.stack([ii, jj, kk], -1).reshape(-1, 3)).reshape(*GRID_SHAPE, 3).astype(np.float32)


# --- rotations and transforms ------------------------------------------------------------------
def quat_to_matrix(q_wxyz) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation matrix. The quaternion is normalised first."""
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def yaw_quat(yaw: float) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians as (w, x, y, z)."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def make_transform(translation, rotation_wxyz) -> np.ndarray:
    """(translation (3,), quaternion (w,x,y,z)) -> 4x4 child_to_parent matrix."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(rotation_wxyz)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


_TORCH_POOL_USABLE = True  # False in a forked child: torch's OpenMP pool does not survive a fork


def _forked() -> None:
    global _TORCH_POOL_USABLE
    _TORCH_POOL_USABLE = False


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forked)


_LOCAL = threading.local()


@contextmanager
def numpy_products():
    """Inside (this thread): :func:`points_matmul` is numpy's product. The synthetic data generator runs
    in it, so that its files are byte-identical whichever process writes them (a forked worker has to
    use numpy's, see below, and torch's product may differ from it in the last bit)."""
    prev = getattr(_LOCAL, "numpy", False)
    _LOCAL.numpy = True
    try:
        yield
    finally:
        _LOCAL.numpy = prev


def points_matmul(xyz: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``xyz @ m`` in float64 for (N,3) points, computed by torch. Why not numpy: its BLAS runs a product
    this size on a thread pool of its own, whose threads keep spinning for a while after the call and so
    take a core from the network that runs next (on 2 cores the 360-degree frame's network took ~15 %
    longer right after its fusion than back to back; BENCHMARKS.md). Torch's pool is the network's own.
    Equal to numpy's product up to the last bit. numpy's runs instead inside :func:`numpy_products` and
    in a forked child, where the parent's OpenMP threads cannot be used (the first parallel product
    would hang)."""
    if not _TORCH_POOL_USABLE or getattr(_LOCAL, "numpy", False):
        return np.asarray(xyz, dtype=np.float64) @ m
    a, b = np.ascontiguousarray(xyz, dtype=np.float64), np.ascontiguousarray(m, dtype=np.float64)
    a, b = (t if t.flags.writeable else t.copy() for t in (a, b))  # torch warns on read-only memory
    return (torch.from_numpy(a) @ torch.from_numpy(b)).numpy()


def transform_points(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N,3) points; returns float64 (N,3)."""
    out = points_matmul(xyz, T[:3, :3].T)
    out += T[:3, 3]
    return out


@dataclass(frozen=True)
class Projection:
    """LiDAR points projected into a camera image.

    uv: (M,2) float64 pixel coordinates (column, row) of the kept points;
    depth: (M,) float64 metres along the optical axis; index: (M,) int64 rows of the input kept.
    """

    uv: np.ndarray
    depth: np.ndarray
    index: np.ndarray


def lidar_to_camera(
    lidar_to_ego: np.ndarray,
    ego_to_global_at_lidar: np.ndarray,
    ego_to_global_at_cam: np.ndarray,
    cam_to_ego: np.ndarray,
) -> np.ndarray:
    """The devkit's chain: sensor -> ego (LiDAR time) -> global -> ego (camera time) -> camera."""
    return invert(cam_to_ego) @ invert(ego_to_global_at_cam) @ ego_to_global_at_lidar @ lidar_to_ego


def project_to_image(
    xyz_cam: np.ndarray, K: np.ndarray, image_hw: tuple[int, int], min_depth: float = 1.0
) -> Projection:
    """Pinhole projection of camera-frame points.

    Keeps what the devkit's ``map_pointcloud_to_image`` keeps: depth > ``min_depth`` and
    1 < u < W-1, 1 < v < H-1 (a one-pixel margin, so bilinear sampling never leaves the image).
    """
    xyz_cam = np.asarray(xyz_cam, dtype=np.float64)
    depth = xyz_cam[:, 2]
    front = depth > min_depth
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = points_matmul(xyz_cam, np.asarray(K, dtype=np.float64).T)
        uv = uvw[:, :2] / uvw[:, 2:3]
    h, w = image_hw
    inside = front & (uv[:, 0] > 1) & (uv[:, 0] < w - 1) & (uv[:, 1] > 1) & (uv[:, 1] < h - 1)
    idx = np.nonzero(inside)[0]
    return Projection(uv=uv[idx], depth=depth[idx], index=idx)


# --- 3D boxes ------------------------------------------------------------------------------------
# The devkit's Box.corners() order: the four corners of the front face (+x, the box's heading), then
# the four of the back face; each face's corners go (+y,+z), (-y,+z), (-y,-z), (+y,-z).
_BOX_UNIT = np.array([[1, 1, 1, 1, -1, -1, -1, -1], [1, -1, -1, 1, 1, -1, -1, 1], [1, 1, -1, -1, 1, 1, -1, -1]], np.float64).T / 2
# the 12 edges as the devkit's Box.render draws them: front face, back face, the four joining them
BOX_EDGES = np.array([(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)])


def box_corners(center, size_wlh, yaw: float) -> np.ndarray:
    """(8,3) corners of a box (``center`` (3,), nuScenes' ``size`` width, length, height, ``yaw`` about
    +z, 0 = length along +x), in the devkit's corner order."""
    w, l, h = (float(v) for v in size_wlh)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (_BOX_UNIT * (l, w, h)) @ R.T + np.asarray(center, np.float64)


def clip_segments(a: np.ndarray, b: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame segments a[i]-b[i] (N,3) cut to the part with depth z >= ``near``: (a', b', kept (N,)
    bool). A segment wholly behind the plane is not kept; one crossing it ends on it."""
    a, b = np.asarray(a, np.float64).reshape(-1, 3), np.asarray(b, np.float64).reshape(-1, 3)
    za, zb = a[:, 2], b[:, 2]
    kept = (za >= near) | (zb >= near)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(za != zb, (near - za) / (zb - za), 0.0)[:, None]
    cut = a + t * (b - a)
    a2 = np.where((za < near)[:, None], cut, a)
    b2 = np.where((zb < near)[:, None], cut, b)
    return a2, b2, kept


def pinhole(xyz_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,3) camera-frame points with depth > 0 -> (N,2) pixels (K @ p, divided by depth)."""
    uvw = np.asarray(xyz_cam, np.float64).reshape(-1, 3) @ np.asarray(K, np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]
