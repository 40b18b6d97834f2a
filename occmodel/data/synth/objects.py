"""The objects a nuScenes annotator boxes: every vehicle, person, cyclist, barrier, cone and
pushable object the layout places, with its box in its own frame and how it moves.

Buildings, trees, poles and signs are the static world (no box), as in nuScenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmodel.classes import CLASS_INDEX as C
from occmodel.data.synth.primitives import Prims

# Occ3D class of an object's parts -> nuScenes category (the names nuScenes-lidarseg maps to that class).
CATEGORY = {
    C["car"]: "vehicle.car",
    C["truck"]: "vehicle.truck",
    C["bus"]: "vehicle.bus.rigid",
    C["trailer"]: "vehicle.trailer",
    C["construction_vehicle"]: "vehicle.construction",
    C["motorcycle"]: "vehicle.motorcycle",
    C["bicycle"]: "vehicle.bicycle",
    C["pedestrian"]: "human.pedestrian.adult",
    C["barrier"]: "movable_object.barrier",
    C["traffic_cone"]: "movable_object.trafficcone",
    C["others"]: "movable_object.pushable_pullable",
}
RIDER_HEIGHT = 1.3  # m: a bicycle or motorcycle is at most 1.1 m tall; with its rider on, 1.7 m or more


@dataclass(frozen=True)
class SceneObject:
    obj: int  # object id (Prims.obj)
    category: str  # nuScenes category name
    center: tuple[float, float, float]  # box centre in the object frame (origin on the ground)
    size: tuple[float, float, float]  # box extent along the object's x (length), y (width), z (height)
    attribute: str | None  # nuScenes attribute name, None for barriers, cones and pushable objects
    agent: int = -1  # index into World.agents; -1: stands where it was put
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (x, y, yaw) in the world when it stands


def from_parts(parts: Prims, *, agent: int = -1, pose=(0.0, 0.0, 0.0), state: str = "parked") -> list[SceneObject]:
    """The boxed objects among ``parts`` (object frame, one object per id), each with the box that
    encloses its parts down to the ground (wheels are modelled a little above it). ``state`` is
    how a standing vehicle stands: "parked" or "stopped"."""
    out = []
    lo_all, hi_all = parts.aabb()
    for oid in np.unique(parts.obj):
        sel = parts.obj == oid
        cls = int(parts.cls[sel][0])
        if cls not in CATEGORY:
            continue
        lo, hi = lo_all[sel].min(0), hi_all[sel].max(0)
        lo[2] = min(lo[2], 0.0)
        category = CATEGORY[cls]
        out.append(SceneObject(int(oid), category, tuple(float(v) for v in (lo + hi) / 2),
                               tuple(float(v) for v in hi - lo), _attribute(category, agent >= 0, hi[2] - lo[2], state),
                               agent, tuple(float(v) for v in pose)))
    return out


def _attribute(category: str, moving: bool, height: float, state: str) -> str | None:
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider" if height > RIDER_HEIGHT else "cycle.without_rider"
    if category.startswith("vehicle."):
        return "vehicle.moving" if moving else f"vehicle.{state}"
    if category.startswith("human."):
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return None
