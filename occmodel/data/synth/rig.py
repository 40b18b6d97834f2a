"""The sensor rig: nuScenes-like LIDAR_TOP and CAM_FRONT extrinsics and intrinsics, varied by a
few millimetres / tenths of a degree per scene (each real log has its own calibration)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmodel.geometry import make_transform, matrix_to_quat

LIDAR_T = np.array([0.943713, 0.0, 1.84023])
CAM_T = np.array([1.70079, 0.015946, 1.51096])
# Camera axes in the ego frame: z forward = ego x, x = ego -y, y = ego -z.
CAM_R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
LIDAR_R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # yaw -90 deg: x = ego right
FX, CX, CY = 1266.417, 816.267, 491.507


def _small_rotation(rng: np.random.Generator, deg: float) -> np.ndarray:
    a = np.radians(rng.uniform(-deg, deg, 3))
    cx, sx, cy, sy, cz, sz = np.cos(a[0]), np.sin(a[0]), np.cos(a[1]), np.sin(a[1]), np.cos(a[2]), np.sin(a[2])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class Rig:
    lidar_translation: tuple
    lidar_rotation: tuple  # (w,x,y,z), sensor -> ego
    cam_translation: tuple
    cam_rotation: tuple
    intrinsic: tuple  # 3x3 nested

    @property
    def lidar_to_ego(self) -> np.ndarray:
        return make_transform(self.lidar_translation, self.lidar_rotation)

    @property
    def cam_to_ego(self) -> np.ndarray:
        return make_transform(self.cam_translation, self.cam_rotation)

    @property
    def K(self) -> np.ndarray:
        return np.array(self.intrinsic, dtype=np.float64)


def make_rig(rng: np.random.Generator) -> Rig:
    def q(R):
        # Round-trip through the stored quaternion so the renderer uses exactly what is written.
        return tuple(float(v) for v in matrix_to_quat(R))

    lt = LIDAR_T + rng.uniform(-0.01, 0.01, 3)
    ct = CAM_T + rng.uniform(-0.01, 0.01, 3)
    lr = q(_small_rotation(rng, 0.4) @ LIDAR_R)
    cr = q(_small_rotation(rng, 0.3) @ CAM_R)
    f = FX + rng.uniform(-3, 3)
    K = ((f, 0.0, CX + rng.uniform(-2, 2)), (0.0, f, CY + rng.uniform(-2, 2)), (0.0, 0.0, 1.0))
    return Rig(tuple(float(v) for v in lt), lr, tuple(float(v) for v in ct), cr, K)
