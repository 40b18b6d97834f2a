"""3D boxes as nuScenes annotates them, and the flow (per-voxel velocity) that follows from them.

- An object is annotated in every keyframe where its box centre lies within ``RANGE`` metres of
  the ego along the ego's x and y axes (so every box that can reach the 80 m occupancy grid is
  there); an instance's annotations chain prev/next in time.
- Velocity is the devkit's ``NuScenes.box_velocity``: the central difference of the prev and next
  annotations' translations over their samples' timestamps (one-sided at either end of the chain;
  none for a single annotation or a gap longer than ``MAX_TIME_DIFF``, doubled when centred).
- ``num_lidar_pts``: returns of the keyframe's LIDAR_TOP sweep inside the box (faces included, as
  the devkit's ``points_in_box``); ``num_radar_pts`` is 0: the rig has no radar.
- ``visibility``: nuScenes' four bins of the share of the object visible in the six cameras; here
  the share of its voxels inside mask_camera (an object wholly outside the grid: bin 1).
- Flow (OpenOcc v2): each voxel an annotated object occupies carries that annotation's velocity
  rotated into the keyframe's ego x/y axes (a single annotation: the object's own velocity);
  everything else, the static world included, 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmodel.geometry import GRID_SHAPE
from occmodel.data.synth.objects import SceneObject
from occmodel.data.synth.plan import ScenePlan, token
from occmodel.data.synth.world import World

RANGE = 50.0  # m, along the ego's x and y: the grid's 40 m plus the half length of the longest box
MAX_TIME_DIFF = 1.5  # s, the devkit's default
VISIBILITY = (("1", "v0-40", 0.0), ("2", "v40-60", 0.4), ("3", "v60-80", 0.6), ("4", "v80-100", 0.8))
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")


@dataclass
class BoxSim:
    """One annotation: an object's box at a keyframe (scene-local world frame)."""

    index: int  # into World.objects
    k: int
    center: np.ndarray  # (3,)
    yaw: float
    velocity: np.ndarray  # (3,) the devkit's box_velocity (NaN where it has none)
    own_velocity: np.ndarray  # (2,) the object's velocity over the ground at the keyframe


def ego_poses(world: World, plan: ScenePlan) -> np.ndarray:
    """(n,3) ego x, y, yaw at every keyframe's LiDAR timestamp."""
    return np.array([world.ego_pose(plan.t_of(ts)) for ts in plan.lidar_ts])


def tracks(world: World, plan: ScenePlan) -> dict[int, list[int]]:
    """Object index -> the keyframes where it is annotated (in range), for objects annotated at all."""
    ego = ego_poses(world, plan)
    out = {}
    for i, o in enumerate(world.objects):
        ks = []
        for k, ts in enumerate(plan.lidar_ts):
            c, _ = world.box_at(o, plan.t_of(ts))
            dx, dy = c[0] - ego[k, 0], c[1] - ego[k, 1]
            ce, se = np.cos(ego[k, 2]), np.sin(ego[k, 2])
            if abs(ce * dx + se * dy) <= RANGE and abs(-se * dx + ce * dy) <= RANGE:
                ks.append(k)
        if ks:
            out[i] = ks
    return out


def keyframe_boxes(world: World, plan: ScenePlan, track: dict[int, list[int]], k: int) -> list[BoxSim]:
    """The annotations of keyframe k, with the devkit's velocity of each."""
    out = []
    for i, ks in track.items():
        if k not in ks:
            continue
        o = world.objects[i]
        t = plan.t_of(plan.lidar_ts[k])
        c, yaw = world.box_at(o, t)
        out.append(BoxSim(i, k, c, yaw, _devkit_velocity(world, plan, o, ks, k), world.velocity_at(o, t)))
    return out


def _devkit_velocity(world: World, plan: ScenePlan, o: SceneObject, ks: list[int], k: int) -> np.ndarray:
    pos = ks.index(k)
    has_prev, has_next = pos > 0, pos + 1 < len(ks)
    if not (has_prev or has_next):
        return np.full(3, np.nan)
    k0 = ks[pos - 1] if has_prev else k
    k1 = ks[pos + 1] if has_next else k
    p0, _ = world.box_at(o, plan.t_of(plan.lidar_ts[k0]))
    p1, _ = world.box_at(o, plan.t_of(plan.lidar_ts[k1]))
    dt = (plan.lidar_ts[k1] - plan.lidar_ts[k0]) * 1e-6
    if dt > MAX_TIME_DIFF * (2 if has_prev and has_next else 1):
        return np.full(3, np.nan)
    return (p1 - p0) / dt


def ann_token(seed: int, plan: ScenePlan, o: SceneObject, k: int) -> str:
    return token(seed, "sample_annotation", plan.index, o.obj, k)


def instance_token(seed: int, plan: ScenePlan, o: SceneObject) -> str:
    return token(seed, "instance", plan.index, o.obj)


def category_token(seed: int, name: str) -> str:
    return token(seed, "category", name)


def attribute_token(seed: int, name: str) -> str:
    return token(seed, "attribute", name)


def points_in_box(points: np.ndarray, center: np.ndarray, yaw: float, size_lwh) -> np.ndarray:
    """(N,) bool: world points inside the box, faces included."""
    d = points[:, :3] - center
    c, s = np.cos(yaw), np.sin(yaw)
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    lx, ly, lz = (x / 2 for x in size_lwh)
    return (np.abs(u) <= lx) & (np.abs(v) <= ly) & (np.abs(d[:, 2]) <= lz)


def visibility_token(share: float) -> str:
    return [tok for tok, _, lo in VISIBILITY if share >= lo][-1]


def records(seed: int, plan: ScenePlan, world: World, track: dict[int, list[int]], boxes: list[BoxSim],
            points_world: np.ndarray, obj_grid: np.ndarray, mask_camera: np.ndarray, sample: str) -> list[dict]:
    """The keyframe's sample_annotation rows (devkit schema, global frame, quaternion w x y z)."""
    ids, counts = np.unique(obj_grid[obj_grid > 0], return_counts=True)
    seen_ids, seen_counts = np.unique(obj_grid[(obj_grid > 0) & (mask_camera > 0)], return_counts=True)
    total = dict(zip(ids.tolist(), counts.tolist()))
    seen = dict(zip(seen_ids.tolist(), seen_counts.tolist()))
    rows = []
    for b in boxes:
        o = world.objects[b.index]
        ks = track[b.index]
        pos = ks.index(b.k)
        share = seen.get(o.obj, 0) / total[o.obj] if o.obj in total else 0.0
        l, w, h = o.size
        rows.append({
            "token": ann_token(seed, plan, o, b.k),
            "sample_token": sample,
            "instance_token": instance_token(seed, plan, o),
            "visibility_token": visibility_token(share),
            "attribute_tokens": [] if o.attribute is None else [attribute_token(seed, o.attribute)],
            "translation": [float(b.center[0] + plan.offset[0]), float(b.center[1] + plan.offset[1]), float(b.center[2])],
            "size": [float(w), float(l), float(h)],
            "rotation": [float(np.cos(b.yaw / 2)), 0.0, 0.0, float(np.sin(b.yaw / 2))],
            "prev": ann_token(seed, plan, o, ks[pos - 1]) if pos > 0 else "",
            "next": ann_token(seed, plan, o, ks[pos + 1]) if pos + 1 < len(ks) else "",
            "num_lidar_pts": int(points_in_box(points_world, b.center, b.yaw, o.size).sum()),
            "num_radar_pts": 0,
            "category": o.category,  # for the instance table; not a sample_annotation field
        })
    return rows


def flow(world: World, boxes: list[BoxSim], obj_grid: np.ndarray, ego_yaw: float) -> np.ndarray:
    """(200,200,16,2) float32: each boxed object's velocity, in the ego's x/y axes, on its voxels."""
    out = np.zeros((*GRID_SHAPE, 2), np.float32)
    if not boxes:
        return out
    lut_ids = np.array([world.objects[b.index].obj for b in boxes])
    vel = np.array([b.velocity[:2] if np.isfinite(b.velocity[0]) else b.own_velocity for b in boxes])
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    vel_ego = np.stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1]], axis=1)
    lut = np.zeros((int(max(obj_grid.max(), lut_ids.max())) + 1, 2), np.float32)
    lut[lut_ids] = vel_ego
    return lut[obj_grid]
