"""The typed keyframe every consumer (viewer, training, evaluation, export) works on."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from occmodel import geometry


@dataclass
class OccupancyGT:
    """Occ3D ground truth of one keyframe, indexed [x, y, z] on the 200x200x16 grid in the ego
    frame at the LiDAR timestamp.

    semantics:   (200,200,16) uint8, class ids 0..17 (17 = free)
    mask_lidar:  (200,200,16) bool, voxels observed by LiDAR rays (traversed or hit)
    mask_camera: (200,200,16) bool, voxels visible from the cameras
    """

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray

    @property
    def occupied(self) -> np.ndarray:
        """(200,200,16) bool, label != free."""
        return self.semantics != 17


@dataclass
class Frame:
    """One nuScenes keyframe with CAM_FRONT, LIDAR_TOP and (when present) Occ3D ground truth.

    Frames and what they mean (4x4 float64 "a_to_b" matrices map points from a into b):
    - ``image``: (H,W,3) uint8 RGB of CAM_FRONT; ``intrinsics``: (3,3) float64 K.
    - ``cam_to_ego``, ``lidar_to_ego``: sensor extrinsics (calibrated_sensor).
    - ``ego_to_global_cam``, ``ego_to_global_lidar``: ego poses at the camera's and the LiDAR's
      timestamps (ego_pose of each sample_data).
    - ``points``: (N,5) float32 x, y, z (LiDAR sensor frame, metres), intensity, ring index,
      as stored in ``.pcd.bin``; non-finite rows already dropped (``dropped_points`` counts them).
    - ``gt``: Occ3D labels in the ego frame at the LiDAR timestamp, or None.
    - ``timestamp``: microseconds (LiDAR sample_data of the keyframe).
    """

    sample_token: str
    scene_token: str
    scene_name: str
    index: int  # position of this keyframe in its scene, 0-based
    timestamp: int
    image: np.ndarray
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    lidar_to_ego: np.ndarray
    ego_to_global_cam: np.ndarray
    ego_to_global_lidar: np.ndarray
    points: np.ndarray
    gt: OccupancyGT | None = None
    dropped_points: int = 0
    image_path: str = ""
    lidar_path: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def lidar_to_cam(self) -> np.ndarray:
        """4x4 LiDAR sensor -> camera, by the devkit's chain through the global frame."""
        return geometry.lidar_to_camera(
            self.lidar_to_ego, self.ego_to_global_lidar, self.ego_to_global_cam, self.cam_to_ego
        )

    def points_ego(self) -> np.ndarray:
        """(N,3) float64 LiDAR points in the ego frame at the LiDAR timestamp."""
        return geometry.transform_points(self.lidar_to_ego, self.points[:, :3])

    def project_lidar(self, min_depth: float = 1.0) -> geometry.Projection:
        """LiDAR points projected into CAM_FRONT (devkit chain, depth > min_depth, inside image)."""
        xyz_cam = geometry.transform_points(self.lidar_to_cam, self.points[:, :3])
        return geometry.project_to_image(xyz_cam, self.intrinsics, self.image.shape[:2], min_depth)
