"""One keyframe: poses at the LiDAR and camera timestamps, the sweep, the image and the labels.

This is also the internal API the consistency tests use: :func:`simulate` returns, next to what
is written to disk, the class and object id of the surface every LiDAR return hit. The non-key
LiDAR sweeps between keyframes come from :func:`sweeps`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmodel.classes import FREE
from occmodel.geometry import invert, make_transform, transform_points, yaw_quat
from occmodel.data import visibility
from occmodel.data.synth import boxes, camera, labels, lidar
from occmodel.data.synth.layout import build_world
from occmodel.data.synth.plan import ScenePlan, plan_scenes
from occmodel.data.synth.rig import CAMERAS, Rig, make_rig
from occmodel.data.synth.tables import sample_token
from occmodel.data.synth.world import World

PRIM_RADIUS = 120.0  # metres around the ego: everything a sensor can see


@dataclass
class SceneSim:
    plan: ScenePlan
    world: World
    rig: Rig
    ground_light: np.ndarray  # day: shadows of the static objects; night: lamp light on the ground
    seed: int
    tracks: dict  # index into world.objects -> the keyframes where it is annotated (boxes.tracks)


@dataclass
class FrameSim:
    lidar_ts: int
    ego_to_world_lidar: np.ndarray  # scene-local world frame (global = world + plan.offset)
    cam_ts: dict  # channel -> timestamp (us), rig.CAMERAS order
    ego_to_world_cam: dict  # channel -> 4x4 ego pose at that camera's timestamp
    points: np.ndarray  # (N,5) float32, LiDAR frame, as written to .pcd.bin
    point_cls: np.ndarray  # (N,) uint8
    point_obj: np.ndarray  # (N,) int32 (0 = ground)
    images: dict  # channel -> (900,1600,3) uint8 RGB
    semantics: np.ndarray  # (200,200,16) uint8
    mask_lidar: np.ndarray  # (200,200,16) uint8 0/1
    mask_camera: np.ndarray  # (200,200,16) uint8 0/1
    objects: np.ndarray  # (200,200,16) int32 object each voxel's label came from (0: ground, free)
    flow: np.ndarray  # (200,200,16,2) float32 OpenOcc v2 flow, m/s along the ego's x and y
    boxes: list  # boxes.BoxSim of the keyframe's annotations
    annotations: list  # their sample_annotation rows

    @property
    def image(self) -> np.ndarray:
        """CAM_FRONT's image."""
        return self.images["CAM_FRONT"]


@dataclass
class SweepSim:
    """A LiDAR sweep between two keyframes (a nuScenes "sweep": is_key_frame false)."""

    ts: int
    ego_to_world: np.ndarray
    points: np.ndarray  # (N,5) float32, LiDAR frame
    point_obj: np.ndarray  # (N,) int32 object each return hit (0 = ground); not written, for tests


def scene_rig(seed: int, index: int) -> Rig:
    """Scene ``index``'s sensor calibration (a stream of its own: no world needs building)."""
    return make_rig(np.random.default_rng([int(seed), index, 0xCA1]))


def make_scene(seed: int, plan: ScenePlan, frames: int) -> SceneSim:
    world = build_world(seed, plan.index, frames, plan.night)
    rig = scene_rig(seed, plan.index)
    if plan.night:
        shadow = camera.lamp_raster(world.ground, world.lamps)  # what lights the ground at night
    else:
        shadow = camera.shadow_raster(world.ground, world.static, world.sun)
    return SceneSim(plan, world, rig, shadow, seed, boxes.tracks(world, plan))


def scene(seed: int, n_scenes: int, frames: int, index: int) -> SceneSim:
    """Scene ``index`` of the dataset generate(seed, n_scenes, frames) writes."""
    return make_scene(seed, plan_scenes(seed, n_scenes, frames)[index], frames)


def ego_matrix(world: World, t: float) -> np.ndarray:
    x, y, yaw = world.ego_pose(t)
    return make_transform([x, y, 0.0], yaw_quat(yaw))


def _rng(sc: SceneSim, k: int, *stream: int) -> np.random.Generator:
    # One independent stream per sensor (and per sweep), so any of them can be recomputed alone.
    return np.random.default_rng([int(sc.seed), sc.plan.index, k, *stream])


_CAM_STREAM = {ch: (2,) if ch == "CAM_FRONT" else (2, i) for i, ch in enumerate(CAMERAS)}


def sweep(sc: SceneSim, k: int) -> lidar.Sweep:
    """The LiDAR sweep of keyframe k exactly as :func:`simulate` makes it (points and, per point,
    the class and object it hit), without rendering the images or the labels."""
    t_l = sc.plan.t_of(sc.plan.lidar_ts[k])
    ego_l = ego_matrix(sc.world, t_l)
    prims_l = sc.world.prims_at(t_l, ego_l[:2, 3], PRIM_RADIUS)
    return lidar.scan(prims_l, sc.world.ground, ego_l @ sc.rig.lidar_to_ego, _rng(sc, k, 1))


def sweeps(sc: SceneSim, k: int) -> list[SweepSim]:
    """The non-key LiDAR sweeps after keyframe k (until keyframe k+1), the ego moving between them."""
    out = []
    for m, ts in enumerate(sc.plan.sweep_ts[k]):
        t = sc.plan.t_of(ts)
        ego = ego_matrix(sc.world, t)
        prims = sc.world.prims_at(t, ego[:2, 3], PRIM_RADIUS)
        sw = lidar.scan(prims, sc.world.ground, ego @ sc.rig.lidar_to_ego, _rng(sc, k, 3, m))
        out.append(SweepSim(ts, ego, sw.points, sw.obj))
    return out


def render_camera(sc: SceneSim, k: int, ch: str, with_depth: bool = False) -> tuple:
    """(timestamp, ego pose at it, RGB image) of camera ``ch`` at keyframe k, and with
    ``with_depth`` the (H,W) camera depth of every pixel (inf: sky) after them."""
    world, calib = sc.world, sc.rig.cameras[ch]
    ts = sc.plan.cam_ts[ch][k]
    t_c = sc.plan.t_of(ts)
    ego_c = ego_matrix(world, t_c)
    prims_c = world.prims_at(t_c, ego_c[:2, 3], PRIM_RADIUS)
    if world.night:
        shadows = sc.ground_light
    else:
        moving = world.agent_prims_at(t_c, ego_c[:2, 3], PRIM_RADIUS)
        shadows = camera.shadow_raster(world.ground, moving, world.sun, sc.ground_light)
    image, depth, _ = camera.render(prims_c, world.ground, ego_c @ calib.to_ego, calib.K, world.sun, shadows, world.night,
                                    world.lamps, ego_c, _rng(sc, k, *_CAM_STREAM[ch]))
    return (ts, ego_c, image, depth) if with_depth else (ts, ego_c, image)


def simulate(sc: SceneSim, k: int) -> FrameSim:
    plan, world, rig = sc.plan, sc.world, sc.rig
    t_l = plan.t_of(plan.lidar_ts[k])
    ego_l = ego_matrix(world, t_l)
    prims_l = world.prims_at(t_l, ego_l[:2, 3], PRIM_RADIUS)
    sw = lidar.scan(prims_l, world.ground, ego_l @ rig.lidar_to_ego, _rng(sc, k, 1))
    cam_ts, ego_c, images = {}, {}, {}
    for ch in CAMERAS:
        cam_ts[ch], ego_c[ch], images[ch] = render_camera(sc, k, ch)

    sem, obj = labels.semantics_and_objects(prims_l, world.ground, ego_l)
    pts_ego = transform_points(rig.lidar_to_ego, sw.points[:, :3].astype(np.float64))
    mask_lidar = visibility.lidar_mask(rig.lidar_to_ego[:3, 3], pts_ego)
    # Each camera where it was when it fired, in the ego frame at the LiDAR timestamp (the labels').
    world_to_ego = invert(ego_l)
    cams = [(world_to_ego @ ego_c[ch] @ rig.cameras[ch].to_ego, rig.cameras[ch].K, (camera.HEIGHT, camera.WIDTH))
            for ch in CAMERAS]
    mask_camera = visibility.camera_mask(sem != FREE, cams)
    bx = boxes.keyframe_boxes(world, plan, sc.tracks, k)
    pts_world = transform_points(ego_l @ rig.lidar_to_ego, sw.points[:, :3].astype(np.float64))
    rows = boxes.records(sc.seed, plan, world, sc.tracks, bx, pts_world, obj, mask_camera, sample_token(sc.seed, plan, k))
    ego_yaw = float(np.arctan2(ego_l[1, 0], ego_l[0, 0]))
    return FrameSim(
        lidar_ts=plan.lidar_ts[k],
        ego_to_world_lidar=ego_l,
        cam_ts=cam_ts,
        ego_to_world_cam=ego_c,
        points=sw.points,
        point_cls=sw.cls,
        point_obj=sw.obj,
        images=images,
        semantics=sem,
        mask_lidar=mask_lidar,
        mask_camera=mask_camera,
        objects=obj,
        flow=boxes.flow(world, bx, obj, ego_yaw),
        boxes=bx,
        annotations=rows,
    )

