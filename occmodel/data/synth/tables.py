"""nuScenes v1.0 tables and the Occ3D annotations.json, as plain records.

Everything here is a pure function of the scene plans, the rigs and the per-frame poses, so the
files can be written once all frames are done (in any order) and still be byte-identical.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occmodel.geometry import matrix_to_quat
from occmodel.data.synth.plan import ScenePlan, token
from occmodel.data.synth.rig import Rig

VERSION = "v1.0-mini"
EMPTY_TABLES = ("category", "attribute", "visibility", "instance", "sample_annotation")
SENSORS = (("CAM_FRONT", "camera"), ("LIDAR_TOP", "lidar"))
OCC3D_END = "EOF"  # Occ3D's annotations.json marks a scene's first/last keyframe's prev/next so


@dataclass
class FramePoses:
    """What the tables need from one simulated keyframe (poses in the scene's world frame)."""

    lidar_ts: int
    cam_ts: int
    ego_lidar: np.ndarray  # 4x4 ego -> world at the LiDAR timestamp
    ego_cam: np.ndarray  # 4x4 ego -> world at the camera timestamp


def lidar_filename(plan: ScenePlan, ts: int) -> str:
    return f"samples/LIDAR_TOP/{plan.logfile}__LIDAR_TOP__{ts}.pcd.bin"


def cam_filename(plan: ScenePlan, ts: int) -> str:
    return f"samples/CAM_FRONT/{plan.logfile}__CAM_FRONT__{ts}.jpg"


def sample_token(seed: int, plan: ScenePlan, k: int) -> str:
    return token(seed, "sample", plan.index, k)


def gt_path(seed: int, plan: ScenePlan, k: int) -> str:
    return f"gts/{plan.name}/{sample_token(seed, plan, k)}/labels.npz"


def _pose(T: np.ndarray, plan: ScenePlan) -> tuple[list, list]:
    t = [float(T[0, 3] + plan.offset[0]), float(T[1, 3] + plan.offset[1]), float(T[2, 3])]
    q = [float(v) for v in matrix_to_quat(T[:3, :3])]
    return t, q


def build(seed: int, plans: list[ScenePlan], rigs: list[Rig], poses: list[list[FramePoses]],
          descriptions: list[str]) -> dict[str, list]:
    """All nuScenes tables as {name: records}."""
    sensor = [{"token": token(seed, "sensor", ch), "channel": ch, "modality": mod} for ch, mod in SENSORS]
    sensor_tok = {r["channel"]: r["token"] for r in sensor}
    tab: dict[str, list] = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor")}
    by_location: dict[str, list[str]] = {}
    for plan, rig, frames, desc in zip(plans, rigs, poses, descriptions):
        log_tok = token(seed, "log", plan.index)
        by_location.setdefault(plan.location, []).append(log_tok)
        tab["log"].append({"token": log_tok, "logfile": plan.logfile, "vehicle": plan.vehicle,
                           "date_captured": plan.date_captured, "location": plan.location})
        cs = {
            "CAM_FRONT": {"token": token(seed, "calibrated_sensor", plan.index, "CAM_FRONT"),
                          "sensor_token": sensor_tok["CAM_FRONT"], "translation": list(rig.cam_translation),
                          "rotation": list(rig.cam_rotation), "camera_intrinsic": [list(r) for r in rig.intrinsic]},
            "LIDAR_TOP": {"token": token(seed, "calibrated_sensor", plan.index, "LIDAR_TOP"),
                          "sensor_token": sensor_tok["LIDAR_TOP"], "translation": list(rig.lidar_translation),
                          "rotation": list(rig.lidar_rotation), "camera_intrinsic": []},
        }
        tab["calibrated_sensor"] += [cs["CAM_FRONT"], cs["LIDAR_TOP"]]
        n = len(frames)
        samples = [sample_token(seed, plan, k) for k in range(n)]
        scene_tok = token(seed, "scene", plan.index)
        tab["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": n,
                             "first_sample_token": samples[0], "last_sample_token": samples[-1],
                             "name": plan.name, "description": desc})
        for k, fp in enumerate(frames):
            tab["sample"].append({"token": samples[k], "timestamp": fp.lidar_ts,
                                  "prev": samples[k - 1] if k else "", "next": samples[k + 1] if k + 1 < n else "",
                                  "scene_token": scene_tok})
        for ch in ("CAM_FRONT", "LIDAR_TOP"):
            sd = [token(seed, "sample_data", plan.index, k, ch) for k in range(n)]
            for k, fp in enumerate(frames):
                cam = ch == "CAM_FRONT"
                ts = fp.cam_ts if cam else fp.lidar_ts
                trans, rot = _pose(fp.ego_cam if cam else fp.ego_lidar, plan)
                # As in nuScenes, an ego_pose shares its sample_data's token.
                tab["ego_pose"].append({"token": sd[k], "timestamp": ts, "rotation": rot, "translation": trans})
                tab["sample_data"].append({
                    "token": sd[k], "sample_token": samples[k], "ego_pose_token": sd[k],
                    "calibrated_sensor_token": cs[ch]["token"], "timestamp": ts,
                    "fileformat": "jpg" if cam else "pcd", "is_key_frame": True,
                    "height": 900 if cam else 0, "width": 1600 if cam else 0,
                    "filename": cam_filename(plan, ts) if cam else lidar_filename(plan, ts),
                    "prev": sd[k - 1] if k else "", "next": sd[k + 1] if k + 1 < n else "",
                })
    tab["sensor"] = sensor
    # The devkit indexes map[0]["log_tokens"] while loading, so an empty map table would not load.
    # No map raster ships with the synthetic data, hence the empty filename.
    tab["map"] = [{"category": "semantic_prior", "token": token(seed, "map", loc), "filename": "",
                   "log_tokens": logs} for loc, logs in sorted(by_location.items())]
    for name in EMPTY_TABLES:
        tab[name] = []
    return tab


def annotations(seed: int, plans: list[ScenePlan], rigs: list[Rig], poses: list[list[FramePoses]]) -> dict:
    """Occ3D-nuScenes annotations.json."""
    infos: dict[str, dict] = {}
    for plan, rig, frames in zip(plans, rigs, poses):
        n = len(frames)
        samples = [sample_token(seed, plan, k) for k in range(n)]
        scene: dict[str, dict] = {}
        for k, fp in enumerate(frames):
            t_l, q_l = _pose(fp.ego_lidar, plan)
            t_c, q_c = _pose(fp.ego_cam, plan)
            scene[samples[k]] = {
                "timestamp": fp.lidar_ts,
                "camera_sensor": {"CAM_FRONT": {
                    "img_path": cam_filename(plan, fp.cam_ts),
                    "intrinsics": [list(r) for r in rig.intrinsic],
                    "extrinsic": {"translation": list(rig.cam_translation), "rotation": list(rig.cam_rotation)},
                    "ego_pose": {"translation": t_c, "rotation": q_c},
                }},
                "ego_pose": {"translation": t_l, "rotation": q_l},
                "gt_path": gt_path(seed, plan, k),
                "prev": samples[k - 1] if k else OCC3D_END,
                "next": samples[k + 1] if k + 1 < n else OCC3D_END,
            }
        infos[plan.name] = scene
    return {
        "train_split": [p.name for p in plans if p.split == "train"],
        "val_split": [p.name for p in plans if p.split == "val"],
        "scene_infos": infos,
    }


def atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary name in the same folder, then rename into place."""
    from occmodel.atomic import write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, data)


def write_tables(out: Path, tables: dict[str, list], ann: dict) -> None:
    for name, records in tables.items():
        atomic_write(out / VERSION / f"{name}.json", json.dumps(records, indent=0).encode())
    atomic_write(out / "annotations.json", json.dumps(ann).encode())
