"""Label sets: what the class ids of a ground-truth or prediction volume mean, as data.

Occ3D-nuScenes and OpenOcc v2 label the same 200x200x16 grid (0.4 m over [-40,-40,-1]..[40,40,5.4] m in
the keyframe's ego frame) with different classes: each set names its classes, palette and free id, the
folder its ground truth lives in beside the nuScenes tables, the masks it ships, the scores that apply
to it and, where it has flow, the classes mAVE averages over. A third set (another grid or class list)
is one more ``LabelSet`` here plus its reader in ``occmodel.data``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from occmodel.classes import CLASS_NAMES, FREE, OPENOCC_V2_FREE, OPENOCC_V2_NAMES, OPENOCC_V2_PALETTE, PALETTE
from occmodel.geometry import GRID_MIN, GRID_SHAPE, VOXEL_SIZE
from occmodel.runtime.errors import DataError


@dataclass(frozen=True)
class LabelSet:
    key: str  # what --labels takes
    title: str
    short: str  # in running text ("no Occ3D ground truth")
    folder: str  # the ground truth's folder: <root>/<folder>/<scene name>/<sample token>/labels.npz
    names: tuple[str, ...]  # class names by id, free last
    palette: np.ndarray = field(repr=False, compare=False)  # (len(names), 3) uint8 RGB
    free: int
    masks: tuple[str, ...]  # visibility masks the ground truth ships
    scores: tuple[str, ...]  # "miou" (voxels in mask_camera), "rayiou", "mave", "occscore"
    flow_classes: tuple[str, ...] = ()  # classes mAVE averages over (empty: the set has no flow)
    grid_shape: tuple[int, int, int] = GRID_SHAPE
    grid_min: tuple[float, float, float] = tuple(float(v) for v in GRID_MIN)
    voxel_size: float = VOXEL_SIZE

    @property
    def num_semantic(self) -> int:
        """The classes scores average over: every id below free."""
        return self.free

    @property
    def has_flow(self) -> bool:
        return bool(self.flow_classes)

    @property
    def flow_ids(self) -> np.ndarray:
        return np.array([self.names.index(n) for n in self.flow_classes], np.int64)


OCC3D = LabelSet(
    key="occ3d", title="Occ3D-nuScenes", short="Occ3D", folder="gts", names=CLASS_NAMES, palette=PALETTE, free=FREE,
    masks=("mask_lidar", "mask_camera"), scores=("miou", "rayiou"),
)
# The CVPR 2024 occupancy-and-flow track: no visibility mask, scored by rays alone; mAVE over the
# movable classes (OccNet's ray_metrics.py flow_class_names).
OPENOCC_V2 = LabelSet(
    key="openocc-v2", title="OpenOcc v2", short="OpenOcc v2", folder="openocc_v2", names=OPENOCC_V2_NAMES, palette=OPENOCC_V2_PALETTE,
    free=OPENOCC_V2_FREE, masks=(), scores=("rayiou", "mave", "occscore"),
    flow_classes=("car", "truck", "trailer", "bus", "construction_vehicle", "bicycle", "motorcycle", "pedestrian"),
)
LABEL_SETS: dict[str, LabelSet] = {s.key: s for s in (OCC3D, OPENOCC_V2)}


def label_set(key: str | LabelSet | None) -> LabelSet | None:
    """The set named ``key`` (a set as is, None as None); a DataError naming the valid keys."""
    if key is None or isinstance(key, LabelSet):
        return key
    found = LABEL_SETS.get(key)
    if found is None:
        raise DataError(f"--labels {key}: unknown label set; expected one of {', '.join(LABEL_SETS)}")
    return found
