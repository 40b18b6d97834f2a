"""The 18 Occ3D-nuScenes classes (nuScenes-lidarseg order, 17 = free) and the community palette."""

from __future__ import annotations

import numpy as np

CLASS_NAMES: tuple[str, ...] = (
    "others",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
    "free",
)
NUM_CLASSES = len(CLASS_NAMES)  # 18, free included
FREE = 17
NUM_SEMANTIC = 17  # classes 0..16: the ones mIoU averages over

# RGB, uint8. "free" is never drawn; it gets white so an accidental draw is visible.
PALETTE = np.array(
    [
        (0, 0, 0),
        (255, 120, 50),
        (255, 192, 203),
        (255, 255, 0),
        (0, 150, 245),
        (0, 255, 255),
        (200, 180, 0),
        (255, 0, 0),
        (255, 240, 150),
        (135, 60, 0),
        (160, 32, 240),
        (255, 0, 255),
        (175, 0, 75),
        (75, 0, 75),
        (150, 240, 80),
        (230, 230, 250),
        (0, 175, 0),
        (255, 255, 255),
    ],
    dtype=np.uint8,
)

CLASS_INDEX = {name: i for i, name in enumerate(CLASS_NAMES)}

# nuScenes box categories -> class names: the devkit's category_to_detection_name
# (nuscenes/eval/detection/utils.py), whose names are Occ3D's; every other category is Occ3D's "others"
DETECTION_NAMES = {
    "movable_object.barrier": "barrier", "vehicle.bicycle": "bicycle", "vehicle.bus.bendy": "bus", "vehicle.bus.rigid": "bus",
    "vehicle.car": "car", "vehicle.construction": "construction_vehicle", "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone", "vehicle.trailer": "trailer", "vehicle.truck": "truck",
}


# OpenOcc v2 (the CVPR 2024 occupancy-and-flow track): Occ3D's classes less "others", free = 16.
OPENOCC_V2_NAMES: tuple[str, ...] = (
    "car",
    "truck",
    "trailer",
    "bus",
    "construction_vehicle",
    "bicycle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "barrier",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
    "free",
)
OPENOCC_V2_FREE = 16
# Occ3D id -> OpenOcc v2 id, by name. Occ3D's "others" (nuScenes' noise, animals, debris, racks, ...)
# has no OpenOcc v2 class: it becomes free, as OpenOcc v2 leaves those points unlabelled.
OCC3D_TO_OPENOCC_V2 = np.array(
    [OPENOCC_V2_NAMES.index(n) if n in OPENOCC_V2_NAMES else OPENOCC_V2_FREE for n in CLASS_NAMES], dtype=np.uint8
)
OPENOCC_V2_PALETTE = PALETTE[[CLASS_NAMES.index(n) for n in OPENOCC_V2_NAMES]]


def class_id(name: str) -> int:
    """Index of a class name; raises ValueError naming the valid names."""
    try:
        return CLASS_INDEX[name]
    except KeyError:
        raise ValueError(f"unknown class {name!r}; expected one of: {', '.join(CLASS_NAMES)}") from None
