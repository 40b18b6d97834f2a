"""One keyframe: poses at the LiDAR and camera timestamps, the sweep, the image and the labels.

This is also the internal API the consistency tests use: :func:`simulate` returns, next to what
is written to disk, the class and object id of the surface every LiDAR return hit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmodel.geometry import invert, make_transform, transform_points, yaw_quat
from occmodel.data.synth import camera, labels, lidar
from occmodel.data.synth.layout import build_world
from occmodel.data.synth.plan import ScenePlan, plan_scenes
from occmodel.data.synth.rig import Rig, make_rig
from occmodel.data.synth.world import World

PRIM_RADIUS = 120.0  # metres around the ego: everything a sensor can see


@dataclass
class SceneSim:
    plan: ScenePlan
    world: World
    rig: Rig
    ground_light: np.ndarray  # day: shadows of the static objects; night: lamp light on the ground
    seed: int


@dataclass
class FrameSim:
    lidar_ts: int
    cam_ts: int
    ego_to_world_lidar: np.ndarray  # scene-local world frame (global = world + plan.offset)
    ego_to_world_cam: np.ndarray
    points: np.ndarray  # (N,5) float32, LiDAR frame, as written to .pcd.bin
    point_cls: np.ndarray  # (N,) uint8
    point_obj: np.ndarray  # (N,) int32 (0 = ground)
    image: np.ndarray  # (900,1600,3) uint8 RGB
    semantics: np.ndarray  # (200,200,16) uint8
    mask_lidar: np.ndarray  # (200,200,16) uint8 0/1
    mask_camera: np.ndarray  # (200,200,16) uint8 0/1


def make_scene(seed: int, plan: ScenePlan, frames: int) -> SceneSim:
    world = build_world(seed, plan.index, frames, plan.night)
    rig = make_rig(np.random.default_rng([int(seed), plan.index, 0xCA1]))
    if plan.night:
        shadow = camera.lamp_raster(world.ground, world.lamps)  # what lights the ground at night
    else:
        shadow = camera.shadow_raster(world.ground, world.static, world.sun)
    return SceneSim(plan, world, rig, shadow, seed)


def scene(seed: int, n_scenes: int, frames: int, index: int) -> SceneSim:
    """Scene ``index`` of the dataset generate(seed, n_scenes, frames) writes."""
    return make_scene(seed, plan_scenes(seed, n_scenes, frames)[index], frames)


def ego_matrix(world: World, t: float) -> np.ndarray:
    x, y, yaw = world.ego_pose(t)
    return make_transform([x, y, 0.0], yaw_quat(yaw))


def _rng(sc: SceneSim, k: int, stream: int) -> np.random.Generator:
    # One independent stream per sensor, so either can be recomputed alone.
    return np.random.default_rng([int(sc.seed), sc.plan.index, k, stream])


def sweep(sc: SceneSim, k: int) -> lidar.Sweep:
    """The LiDAR sweep of keyframe k exactly as :func:`simulate` makes it (points and, per point,
    the class and object it hit), without rendering the image or the labels."""
    t_l = sc.plan.t_of(sc.plan.lidar_ts[k])
    ego_l = ego_matrix(sc.world, t_l)
    prims_l = sc.world.prims_at(t_l, ego_l[:2, 3], PRIM_RADIUS)
    return lidar.scan(prims_l, sc.world.ground, ego_l @ sc.rig.lidar_to_ego, _rng(sc, k, 1))


def simulate(sc: SceneSim, k: int) -> FrameSim:
    plan, world, rig = sc.plan, sc.world, sc.rig
    t_l = plan.t_of(plan.lidar_ts[k])
    t_c = plan.t_of(plan.cam_ts[k])
    ego_l = ego_matrix(world, t_l)
    ego_c = ego_matrix(world, t_c)
    prims_l = world.prims_at(t_l, ego_l[:2, 3], PRIM_RADIUS)
    sw = lidar.scan(prims_l, world.ground, ego_l @ rig.lidar_to_ego, _rng(sc, k, 1))

    prims_c = world.prims_at(t_c, ego_c[:2, 3], PRIM_RADIUS)
    cam_to_world = ego_c @ rig.cam_to_ego
    if world.night:
        shadows = sc.ground_light
    else:
        moving = world.agent_prims_at(t_c, ego_c[:2, 3], PRIM_RADIUS)
        shadows = camera.shadow_raster(world.ground, moving, world.sun, sc.ground_light)
    image, _, _ = camera.render(prims_c, world.ground, cam_to_world, rig.K, world.sun, shadows, world.night,
                                world.lamps, ego_c, _rng(sc, k, 2))

    sem = labels.semantics(prims_l, world.ground, ego_l)
    pts_ego = transform_points(rig.lidar_to_ego, sw.points[:, :3].astype(np.float64))
    mask_lidar = labels.lidar_mask(rig.lidar_to_ego[:3, 3], pts_ego)
    cam_in_ego = invert(ego_l) @ cam_to_world
    mask_camera = labels.camera_mask(cam_in_ego[:3, 3], cam_in_ego[:3, :3], rig.K, (camera.HEIGHT, camera.WIDTH), sem)
    return FrameSim(
        lidar_ts=plan.lidar_ts[k],
        cam_ts=plan.cam_ts[k],
        ego_to_world_lidar=ego_l,
        ego_to_world_cam=ego_c,
        points=sw.points,
        point_cls=sw.cls,
        point_obj=sw.obj,
        image=image,
        semantics=sem,
        mask_lidar=mask_lidar,
        mask_camera=mask_camera,
    )

