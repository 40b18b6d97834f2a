"""nuScenes v1.0 tables and the Occ3D annotations.json, as plain records.

Everything here is a pure function of the scene plans, the rigs and the per-frame poses, so the
files can be written once all frames are done (in any order) and still be byte-identical.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occmodel.geometry import matrix_to_quat
from occmodel.data.synth import boxes
from occmodel.data.synth.objects import CATEGORY
from occmodel.data.synth.plan import ScenePlan, token
from occmodel.data.synth.rig import CHANNEL_ORDER, Rig

VERSION = "v1.0-mini"
# nuScenes-lidarseg's index of each category the generator boxes (category.json's "index").
LIDARSEG_INDEX = {"human.pedestrian.adult": 2, "movable_object.barrier": 9, "movable_object.pushable_pullable": 11,
                  "movable_object.trafficcone": 12, "vehicle.bicycle": 14, "vehicle.bus.rigid": 16, "vehicle.car": 17,
                  "vehicle.construction": 18, "vehicle.motorcycle": 21, "vehicle.trailer": 22, "vehicle.truck": 23}
SENSORS = tuple((ch, "camera") for ch in CHANNEL_ORDER) + (("LIDAR_TOP", "lidar"),)
OCC3D_END = "EOF"  # Occ3D's annotations.json marks a scene's first/last keyframe's prev/next so


@dataclass
class FramePoses:
    """What the tables need from one simulated keyframe (poses in the scene's world frame)."""

    lidar_ts: int
    cam_ts: dict  # channel -> timestamp
    ego_lidar: np.ndarray  # 4x4 ego -> world at the LiDAR timestamp
    ego_cam: dict  # channel -> 4x4 ego -> world at that camera's timestamp
    sweeps: list = field(default_factory=list)  # [(timestamp, 4x4 ego -> world)] after this keyframe
    annotations: list = field(default_factory=list)  # the keyframe's sample_annotation rows

    def to_json(self) -> dict:
        """Plain JSON (floats round-trip exactly, so tables built from it are byte-identical)."""
        return {"lidar_ts": int(self.lidar_ts), "cam_ts": {ch: int(t) for ch, t in self.cam_ts.items()},
                "ego_lidar": np.asarray(self.ego_lidar).tolist(),
                "ego_cam": {ch: np.asarray(T).tolist() for ch, T in self.ego_cam.items()},
                "sweeps": [[int(ts), np.asarray(T).tolist()] for ts, T in self.sweeps], "annotations": self.annotations}

    @classmethod
    def from_json(cls, d: dict) -> "FramePoses":
        return cls(int(d["lidar_ts"]), {str(ch): int(t) for ch, t in d["cam_ts"].items()}, _matrix(d["ego_lidar"]),
                   {str(ch): _matrix(T) for ch, T in d["ego_cam"].items()},
                   [(int(ts), _matrix(T)) for ts, T in d["sweeps"]], list(d["annotations"]))


def _matrix(v) -> np.ndarray:
    m = np.array(v, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError("not a 4x4 pose")
    return m


def lidar_filename(plan: ScenePlan, ts: int, key: bool = True) -> str:
    return f"{'samples' if key else 'sweeps'}/LIDAR_TOP/{plan.logfile}__LIDAR_TOP__{ts}.pcd.bin"


def cam_filename(plan: ScenePlan, ts: int, channel: str = "CAM_FRONT") -> str:
    return f"samples/{channel}/{plan.logfile}__{channel}__{ts}.jpg"


def sample_token(seed: int, plan: ScenePlan, k: int) -> str:
    return token(seed, "sample", plan.index, k)


def gt_path(seed: int, plan: ScenePlan, k: int) -> str:
    return f"gts/{plan.name}/{sample_token(seed, plan, k)}/labels.npz"


def openocc_path(seed: int, plan: ScenePlan, k: int) -> str:
    return f"openocc_v2/{plan.name}/{sample_token(seed, plan, k)}/labels.npz"


def _pose(T: np.ndarray, plan: ScenePlan) -> tuple[list, list]:
    t = [float(T[0, 3] + plan.offset[0]), float(T[1, 3] + plan.offset[1]), float(T[2, 3])]
    q = [float(v) for v in matrix_to_quat(T[:3, :3])]
    return t, q


def _sd_token(seed: int, plan: ScenePlan, k: int, ch: str, sweep: int | None = None) -> str:
    # Keyframe tokens keep their old key, so CAM_FRONT/LIDAR_TOP keyframe tokens stay stable.
    return token(seed, "sample_data", plan.index, k, ch) if sweep is None else token(seed, "sweep", plan.index, k, ch, sweep)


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
        cs = {ch: {"token": token(seed, "calibrated_sensor", plan.index, ch), "sensor_token": sensor_tok[ch],
                   "translation": list(rig.cameras[ch].translation), "rotation": list(rig.cameras[ch].rotation),
                   "camera_intrinsic": [list(r) for r in rig.cameras[ch].intrinsic]} for ch in CHANNEL_ORDER}
        cs["LIDAR_TOP"] = {"token": token(seed, "calibrated_sensor", plan.index, "LIDAR_TOP"),
                           "sensor_token": sensor_tok["LIDAR_TOP"], "translation": list(rig.lidar_translation),
                           "rotation": list(rig.lidar_rotation), "camera_intrinsic": []}
        tab["calibrated_sensor"] += [cs[ch] for ch, _ in SENSORS]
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
        # One chain per channel, in time order: (token, sample, timestamp, ego pose, filename, key?).
        chains = {ch: [(_sd_token(seed, plan, k, ch), samples[k], fp.cam_ts[ch], fp.ego_cam[ch],
                        cam_filename(plan, fp.cam_ts[ch], ch), True) for k, fp in enumerate(frames)]
                  for ch in CHANNEL_ORDER}
        lidar = []
        for k, fp in enumerate(frames):
            lidar.append((_sd_token(seed, plan, k, "LIDAR_TOP"), samples[k], fp.lidar_ts, fp.ego_lidar,
                          lidar_filename(plan, fp.lidar_ts), True))
            # A sweep belongs to the next keyframe's sample, as the real nuScenes tables link them
            # (a sweep's sample_token names the keyframe that follows it).
            for m, (ts, ego) in enumerate(fp.sweeps):
                lidar.append((_sd_token(seed, plan, k, "LIDAR_TOP", m), samples[min(k + 1, n - 1)], ts, ego,
                              lidar_filename(plan, ts, key=False), False))
        chains["LIDAR_TOP"] = lidar
        for ch, _ in SENSORS:
            chain = chains[ch]
            cam = ch != "LIDAR_TOP"
            for i, (tok, smp, ts, ego, fname, key) in enumerate(chain):
                trans, rot = _pose(ego, plan)
                # As in nuScenes, an ego_pose shares its sample_data's token.
                tab["ego_pose"].append({"token": tok, "timestamp": ts, "rotation": rot, "translation": trans})
                tab["sample_data"].append({
                    "token": tok, "sample_token": smp, "ego_pose_token": tok,
                    "calibrated_sensor_token": cs[ch]["token"], "timestamp": ts,
                    "fileformat": "jpg" if cam else "pcd", "is_key_frame": key,
                    "height": 900 if cam else 0, "width": 1600 if cam else 0, "filename": fname,
                    "prev": chain[i - 1][0] if i else "", "next": chain[i + 1][0] if i + 1 < len(chain) else "",
                })
    tab["sensor"] = sensor
    # The devkit indexes map[0]["log_tokens"] while loading, so an empty map table would not load.
    # No map raster ships with the synthetic data, hence the empty filename.
    tab["map"] = [{"category": "semantic_prior", "token": token(seed, "map", loc), "filename": "",
                   "log_tokens": logs} for loc, logs in sorted(by_location.items())]
    tab.update(_annotation_tables(seed, [a for frames in poses for fp in frames for a in fp.annotations]))
    return tab


def _annotation_tables(seed: int, anns: list[dict]) -> dict[str, list]:
    """category, attribute, visibility and instance, around the keyframes' sample_annotation rows."""
    names = sorted(set(CATEGORY.values()))
    category = [{"token": boxes.category_token(seed, n), "name": n, "description": "", "index": LIDARSEG_INDEX[n]}
                for n in names]
    attribute = [{"token": boxes.attribute_token(seed, n), "name": n, "description": ""} for n in boxes.ATTRIBUTES]
    visibility = [{"token": tok, "level": level, "description": f"visibility of whole object is between "
                   f"{level[1:].split('-')[0]} and {level.split('-')[1]}%"} for tok, level, _ in boxes.VISIBILITY]
    by_instance: dict[str, list[dict]] = {}
    for a in anns:
        by_instance.setdefault(a["instance_token"], []).append(a)
    instance = []
    for tok, rows in by_instance.items():
        first = next(a for a in rows if a["prev"] == "")
        last = next(a for a in rows if a["next"] == "")
        instance.append({"token": tok, "category_token": boxes.category_token(seed, rows[0]["category"]),
                         "nbr_annotations": len(rows), "first_annotation_token": first["token"],
                         "last_annotation_token": last["token"]})
    sample_annotation = [{k: v for k, v in a.items() if k != "category"} for a in anns]
    return {"category": category, "attribute": attribute, "visibility": visibility, "instance": instance,
            "sample_annotation": sample_annotation}


def annotations(seed: int, plans: list[ScenePlan], rigs: list[Rig], poses: list[list[FramePoses]]) -> dict:
    """Occ3D-nuScenes annotations.json."""
    infos: dict[str, dict] = {}
    for plan, rig, frames in zip(plans, rigs, poses):
        n = len(frames)
        samples = [sample_token(seed, plan, k) for k in range(n)]
        scene: dict[str, dict] = {}
        for k, fp in enumerate(frames):
            t_l, q_l = _pose(fp.ego_lidar, plan)
            cams = {}
            for ch in CHANNEL_ORDER:
                t_c, q_c = _pose(fp.ego_cam[ch], plan)
                c = rig.cameras[ch]
                cams[ch] = {
                    "img_path": cam_filename(plan, fp.cam_ts[ch], ch),
                    "intrinsics": [list(r) for r in c.intrinsic],
                    "extrinsic": {"translation": list(c.translation), "rotation": list(c.rotation)},
                    "ego_pose": {"translation": t_c, "rotation": q_c},
                }
            scene[samples[k]] = {
                "timestamp": fp.lidar_ts,
                "camera_sensor": cams,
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
    from occmodel.runtime.atomic import write_bytes

    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, data)


def write_tables(out: Path, tables: dict[str, list], ann: dict) -> None:
    for name, records in tables.items():
        atomic_write(out / VERSION / f"{name}.json", json.dumps(records, indent=0).encode())
    atomic_write(out / "annotations.json", json.dumps(ann).encode())
