"""A viewer-neutral description of one keyframe: named voxel sets, images, points and scalars.

Built from a Frame (and, when a model ran, its Prediction and metrics); each sink (Rerun, Viser)
turns it into its own calls. Layer names are the entity-path suffixes the Rerun sink logs under
``world/ego/occ/`` and ``world/ego/cam_front/``, so the two backends show the same things by the same names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from occmodel import geometry
from occmodel.classes import FREE, PALETTE
from occmodel.data.frame import Frame


@dataclass
class Voxels:
    """A set of voxels on the Occ3D grid or one of its coarser levels.

    indices: (N,3) int32 cell indices on a grid of cells ``size`` metres starting at GRID_MIN
             (a decoder level at tensor stride s has size 0.4*s and indices = finest index // s);
    size:    (3,) cell edge lengths in metres; colors: (N,3) uint8 RGB;
    labels:  (N,) uint8 class ids where the set has classes (for class filters), else None.
    """

    indices: np.ndarray
    size: tuple[float, float, float]
    colors: np.ndarray
    labels: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def centers(self) -> np.ndarray:
        """(N,3) float32 voxel centres in the ego frame (metres)."""
        return (geometry.GRID_MIN + (self.indices + 0.5) * np.asarray(self.size)).astype(np.float32)


@dataclass
class Points:
    """positions (N,2) pixels or (N,3) ego-frame metres; colors (N,3) uint8."""

    positions: np.ndarray
    colors: np.ndarray


@dataclass
class FrameLayers:
    """Everything to show for one keyframe. Poses are relative to the ego at the LiDAR timestamp,
    the frame the Occ3D labels live in."""

    index: int
    sample_token: str
    scene_name: str
    timestamp_us: int
    ego_to_global: np.ndarray  # 4x4, ego (LiDAR time) -> global
    cam_to_ego: np.ndarray  # 4x4, CAM_FRONT -> ego at LiDAR time (includes ego motion to camera time)
    intrinsics: np.ndarray  # 3x3
    image: np.ndarray  # (H,W,3) uint8 RGB
    lidar_2d: Points  # LiDAR projected onto the image, coloured by depth
    lidar_3d: Points  # LiDAR in the ego frame, coloured by distance
    voxels: dict[str, Voxels] = field(default_factory=dict)  # "gt", "mask_camera", "pred", "levels/0/kept", ...
    images: dict[str, np.ndarray] = field(default_factory=dict)  # "bev/gt", "overlay/pred", ...
    scalars: dict[str, float] = field(default_factory=dict)  # "metrics/iou", ...
    night: bool = False


# --- building blocks ---------------------------------------------------------------------------
def colormap(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Scalars -> (N,3) uint8 RGB on the turbo colormap (near = red... far = blue reversed: near is warm)."""
    t = np.clip((np.asarray(values, dtype=np.float64) - vmin) / max(vmax - vmin, 1e-9), 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return lut[(255 * (1 - t)).astype(np.uint8)]


def label_voxels(labels: np.ndarray, keep: np.ndarray | None = None) -> Voxels:
    """Dense (200,200,16) labels -> the non-free voxels (within ``keep`` when given) in class colours."""
    occ = labels != FREE
    if keep is not None:
        occ &= keep
    ijk = np.argwhere(occ).astype(np.int32)
    lab = labels[occ]
    return Voxels(ijk, (geometry.VOXEL_SIZE,) * 3, PALETTE[lab], lab)


def camera_in_lidar_ego(frame: Frame) -> np.ndarray:
    """CAM_FRONT -> ego at the LiDAR timestamp: the camera pose that makes image and voxels agree."""
    return geometry.invert(frame.ego_to_global_lidar) @ frame.ego_to_global_cam @ frame.cam_to_ego


def sensor_layers(frame: Frame) -> FrameLayers:
    """The data layers: camera, LiDAR (3D and projected) and the Occ3D ground truth."""
    xyz = frame.points_ego()
    dist = np.linalg.norm(xyz[:, :2], axis=1)
    proj = frame.project_lidar()
    layers = FrameLayers(
        index=frame.index,
        sample_token=frame.sample_token,
        scene_name=frame.scene_name,
        timestamp_us=frame.timestamp,
        ego_to_global=frame.ego_to_global_lidar,
        cam_to_ego=camera_in_lidar_ego(frame),
        intrinsics=frame.intrinsics,
        image=frame.image,
        lidar_2d=Points(proj.uv.astype(np.float32), colormap(proj.depth, 1.0, 50.0)),
        lidar_3d=Points(xyz.astype(np.float32), colormap(dist, 0.0, 50.0)),
        night=bool(frame.meta.get("night", False)),
    )
    if frame.gt is not None:
        gt = frame.gt
        layers.voxels["gt"] = label_voxels(gt.semantics)
        # The visible sets are drawn as the occupied voxels each sensor sees: drawing the free ones too
        # would put ~10^5 boxes per frame on screen and hide the scene.
        layers.voxels["mask_camera"] = label_voxels(gt.semantics, gt.mask_camera)
        layers.voxels["mask_lidar"] = label_voxels(gt.semantics, gt.mask_lidar)
    return layers
