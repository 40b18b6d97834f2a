"""What a keyframe holds, worked out here from the files alone (the tables' JSON, labels.npz read with np.load),
for the content index and `occviz find` tests: voxel centres, distances, camera views by a pinhole projection
written out in this file, and counts by np.bincount."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from test_boxes_reader import quat_matrix

CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
FREE = 17
NAMES = ("others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian", "traffic_cone",
         "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation")


class Tables:
    """The JSON tables of a dataroot: keyframes in scene order, each one's scene, cameras and LiDAR ego pose."""

    def __init__(self, root: Path, version: str = "v1.0-mini"):
        self.root = Path(root)
        load = lambda t: json.loads((self.root / version / f"{t}.json").read_text())  # noqa: E731
        self.scenes = load("scene")
        samples = {s["token"]: s for s in load("sample")}
        self.keyframes = []  # (scene name, index, sample token)
        for sc in self.scenes:
            tok, i = sc["first_sample_token"], 0
            while tok:
                self.keyframes.append((sc["name"], i, tok))
                tok, i = samples[tok]["next"], i + 1
        sensors = {s["token"]: s["channel"] for s in load("sensor")}
        self.calib = {c["token"]: c for c in load("calibrated_sensor")}
        self.channel = {t: sensors[c["sensor_token"]] for t, c in self.calib.items()}
        poses = {p["token"]: p for p in load("ego_pose")}
        self.sd: dict[str, dict[str, dict]] = {}
        for r in load("sample_data"):
            if r["is_key_frame"]:
                r = {**r, "pose": poses[r["ego_pose_token"]], "calib": self.calib[r["calibrated_sensor_token"]]}
                self.sd.setdefault(r["sample_token"], {})[self.channel[r["calibrated_sensor_token"]]] = r
        self.description = {sc["name"]: sc["description"] for sc in self.scenes}

    def labels(self, scene: str, token: str) -> dict:
        with np.load(self.root / "gts" / scene / token / "labels.npz", allow_pickle=False) as z:
            return {k: z[k] for k in ("semantics", "mask_camera")}

    def in_view(self, token: str, xyz_ego: np.ndarray) -> np.ndarray:
        """(N, 6) bool: ego-frame point n projects into camera c's image (depth > 0.1 m, one-pixel margin)."""
        out = np.zeros((len(xyz_ego), len(CAMS)), bool)
        for c, ch in enumerate(CAMS):
            r = self.sd[token].get(ch)
            if r is None:
                continue
            R, t = quat_matrix(r["calib"]["rotation"]), np.array(r["calib"]["translation"])
            cam = (xyz_ego - t) @ R  # R^T (p - t) per row
            K = np.array(r["calib"]["camera_intrinsic"])
            z = cam[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = (K[0, 0] * cam[:, 0] + K[0, 1] * cam[:, 1]) / z + K[0, 2]
                v = K[1, 1] * cam[:, 1] / z + K[1, 2]
            out[:, c] = (z > 0.1) & (u > 1) & (u < r["width"] - 1) & (v > 1) & (v < r["height"] - 1)
        return out

    def ego_pose(self, token: str) -> tuple[np.ndarray, np.ndarray]:
        p = self.sd[token]["LIDAR_TOP"]["pose"]
        return quat_matrix(p["rotation"]), np.array(p["translation"])


def centres() -> np.ndarray:
    """(200*200*16, 3) voxel centres in the ego frame: 0.4 m voxels from (-40, -40, -1)."""
    i, j, k = np.meshgrid(np.arange(200), np.arange(200), np.arange(16), indexing="ij")
    return np.stack([-40 + (i + 0.5) * 0.4, -40 + (j + 0.5) * 0.4, -1 + (k + 0.5) * 0.4], -1).reshape(-1, 3)


class Truth:
    """Per keyframe (in scene order): which voxels are in which camera, band and mask, and counts of them."""

    def __init__(self, tables: Tables):
        self.t = tables
        c = centres()
        self.radius = np.hypot(c[:, 0], c[:, 1])
        self._views = {}
        self._centres = c

    def views(self, token: str) -> np.ndarray:
        key = json.dumps({ch: r["calibrated_sensor_token"] for ch, r in self.t.sd[token].items()}, sort_keys=True)
        if key not in self._views:
            self._views[key] = self.t.in_view(token, self._centres)
        return self._views[key]

    def count(self, scene: str, token: str, cls: str, within: float | None = None, camera: str | None = None,
              any_camera: bool = False, outside: bool = False) -> int:
        lab = self.t.labels(scene, token)
        sem, mask = lab["semantics"].reshape(-1), lab["mask_camera"].reshape(-1).astype(bool)
        keep = (sem == NAMES.index(cls)) & (~mask if outside else mask)
        if within is not None:
            keep &= self.radius < within
        if camera is not None:
            keep &= self.views(token)[:, CAMS.index(camera)]
        elif any_camera:
            keep &= self.views(token).any(1)
        return int(keep.sum())

    def per_class(self, scene: str, token: str) -> np.ndarray:
        """(17,) voxels of each class inside mask_camera, anywhere: np.bincount."""
        lab = self.t.labels(scene, token)
        sem = lab["semantics"][lab["mask_camera"].astype(bool)]
        return np.bincount(sem.reshape(-1), minlength=18)[:FREE]
