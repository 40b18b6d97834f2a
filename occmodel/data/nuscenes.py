"""nuScenes tables (v1.0-mini, v1.0-trainval) read straight from ``<dataroot>/<version>/*.json``.

Only the tables this tool needs are read: scene, sample, sample_data, calibrated_sensor, sensor,
ego_pose, log. They are loaded on first use, and from sample_data only the keyframes of CAM_FRONT and
LIDAR_TOP are kept (trainval's sample_data has millions of rows: sweeps are dropped while indexing).
The raw ``sample`` table has no ``data`` field: sample -> keyframe sample_data per channel is built here,
the channel coming from calibrated_sensor -> sensor. Quaternions are (w, x, y, z); timestamps are µs.
"""

from __future__ import annotations

import difflib
import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from occmodel.data.errors import DataError
from occmodel.data.frame import Frame
from occmodel.data.occ3d import Occ3D
from occmodel.geometry import make_transform

VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
CAMERA = "CAM_FRONT"
LIDAR = "LIDAR_TOP"
POINT_DIMS = 5  # x, y, z, intensity, ring (float32)

# The devkit's v1.0-mini split (nuscenes/utils/splits.py), used when no annotations.json is present.
MINI_SPLITS = {
    "train": ["scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094", "scene-1100"],
    "val": ["scene-0103", "scene-0916"],
}


@dataclass(frozen=True)
class SceneRecord:
    token: str
    name: str
    description: str
    nbr_samples: int
    first_sample_token: str
    log_token: str

    @property
    def is_night(self) -> bool:
        return "night" in self.description.lower()


def detect_version(dataroot: Path, shown: str) -> str:
    found = [v for v in VERSIONS if (dataroot / v).is_dir()]
    if not found:
        raise DataError(
            f"{shown}: no nuScenes tables found (expected a folder {' or '.join(VERSIONS[:2])} inside); "
            "pass --dataroot pointing at the nuScenes root"
        )
    if len(found) > 1:
        raise DataError(f"{shown} holds several versions ({', '.join(found)}); choose one with --version")
    return found[0]


def read_pcd_bin(path: Path, shown: str) -> tuple[np.ndarray, int]:
    """``.pcd.bin`` -> ((N,5) float32 finite points, number of non-finite rows dropped)."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{shown}: LiDAR file not found") from None
    row = 4 * POINT_DIMS
    if len(raw) % row:
        raise DataError(
            f"{shown}: size {len(raw)} bytes is not a multiple of {row} (5 float32 per point); the file is truncated or not a nuScenes .pcd.bin"
        )
    pts = np.frombuffer(raw, dtype=np.float32).reshape(-1, POINT_DIMS)
    finite = np.isfinite(pts).all(axis=1)
    return np.ascontiguousarray(pts[finite]), int((~finite).sum())


def read_image(path: Path, shown: str) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{shown}: camera image not found")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{shown}: not a readable image")
    return np.ascontiguousarray(bgr[:, :, ::-1])


class NuScenes:
    """Lazy reader of one nuScenes version plus its Occ3D ground truth.

    ``occ_root``: folder holding Occ3D's ``gts/`` (and ``annotations.json``); defaults to the dataroot.
    """

    def __init__(self, dataroot: str | Path, version: str | None = None, occ_root: str | Path | None = None):
        self.shown_root = str(dataroot)
        self.dataroot = Path(dataroot)
        if not self.dataroot.is_dir():
            raise DataError(f"{self.shown_root}: dataroot not found; pass --dataroot pointing at the nuScenes root")
        if version is not None and version not in VERSIONS:
            raise DataError(f"unknown version {version!r}; expected one of {', '.join(VERSIONS)}")
        self.version = version or detect_version(self.dataroot, self.shown_root)
        if not (self.dataroot / self.version).is_dir():
            raise DataError(f"{self._shown(self.version)}: table folder not found; is {self.shown_root} the nuScenes root?")
        occ = occ_root if occ_root is not None else self.dataroot
        self.occ = Occ3D(occ, shown_root=str(occ))

    # --- tables -----------------------------------------------------------------------------
    def _shown(self, rel: str | Path) -> str:
        return os.path.join(self.shown_root, str(rel))

    def _table(self, name: str) -> list[dict]:
        path = self.dataroot / self.version / f"{name}.json"
        shown = self._shown(Path(self.version) / f"{name}.json")
        try:
            with open(path) as f:
                rows = json.load(f)
        except FileNotFoundError:
            raise DataError(f"{shown}: table missing; a nuScenes {self.version} folder holds {name}.json") from None
        except (OSError, json.JSONDecodeError) as e:
            raise DataError(f"{shown}: not valid JSON ({e})") from None
        if not isinstance(rows, list):
            raise DataError(f"{shown}: expected a JSON list of records")
        return rows

    @staticmethod
    def _by_token(rows: list[dict]) -> dict[str, dict]:
        return {r["token"]: r for r in rows}

    @cached_property
    def _scenes(self) -> list[dict]:
        return self._table("scene")

    @cached_property
    def _samples(self) -> dict[str, dict]:
        return self._by_token(self._table("sample"))

    @cached_property
    def _calibrated(self) -> dict[str, dict]:
        return self._by_token(self._table("calibrated_sensor"))

    @cached_property
    def _ego_poses(self) -> dict[str, dict]:
        return self._by_token(self._table("ego_pose"))

    @cached_property
    def _keyframe_data(self) -> dict[str, dict[str, dict]]:
        """sample token -> {channel: keyframe sample_data record}, for CAM_FRONT and LIDAR_TOP only."""
        sensors = {r["token"]: r["channel"] for r in self._table("sensor")}
        channel_of = {tok: sensors.get(cs["sensor_token"]) for tok, cs in self._calibrated.items()}
        index: dict[str, dict[str, dict]] = {}
        for sd in self._table("sample_data"):
            if not sd.get("is_key_frame", False):
                continue
            ch = channel_of.get(sd["calibrated_sensor_token"])
            if ch in (CAMERA, LIDAR):
                index.setdefault(sd["sample_token"], {})[ch] = sd
        return index

    # --- scenes and tokens ------------------------------------------------------------------
    @cached_property
    def scenes(self) -> list[SceneRecord]:
        return [
            SceneRecord(s["token"], s["name"], s.get("description", ""), int(s["nbr_samples"]), s["first_sample_token"], s.get("log_token", ""))
            for s in self._scenes
        ]

    def scene(self, token_or_name: str) -> SceneRecord:
        """A scene by token or name."""
        for s in self.scenes:
            if token_or_name in (s.token, s.name):
                return s
        raise self._unknown(token_or_name)

    def _unknown(self, token: str) -> DataError:
        names = [s.name for s in self.scenes]
        close = difflib.get_close_matches(token, names, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; scenes are {', '.join(names[:5])}{' ...' if len(names) > 5 else ''}"
        return DataError(
            f"{token!r} is not a scene token, scene name or sample token of {self.shown_root} ({self.version}){hint} (occviz list shows them)"
        )

    def resolve(self, token: str | None) -> tuple[SceneRecord, int]:
        """Scene token, scene name or sample token -> (scene, index of the first keyframe to show).
        None means the first scene."""
        if token is None:
            if not self.scenes:
                raise DataError(f"{self._shown(Path(self.version) / 'scene.json')}: no scenes")
            return self.scenes[0], 0
        for s in self.scenes:
            if token in (s.token, s.name):
                return s, 0
        sample = self._samples.get(token)
        if sample is None:
            raise self._unknown(token)
        scene = next(s for s in self.scenes if s.token == sample["scene_token"])
        return scene, self.sample_tokens(scene.token).index(token)

    def sample_tokens(self, scene: str) -> list[str]:
        """Keyframe sample tokens of a scene (token or name), in time order."""
        rec = self.scene(scene)
        tokens, tok = [], rec.first_sample_token
        while tok:
            tokens.append(tok)
            tok = self._samples[tok]["next"]
        return tokens

    def split_scenes(self, split: str) -> list[str]:
        """Scene names of ``train`` or ``val``: annotations.json's, else v1.0-mini's devkit split."""
        if split not in ("train", "val"):
            raise DataError(f"unknown split {split!r}; expected train or val")
        names = {s.name for s in self.scenes}
        listed = self.occ.split(split) if self.occ.exists() else None
        if listed is None:
            if self.version != "v1.0-mini":
                raise DataError(f"{self.occ.shown_root}: no annotations.json to take the {split} split from (Occ3D ships one beside gts/)")
            listed = MINI_SPLITS[split]
        return [n for n in listed if n in names]

    def has_gt(self, sample_token: str) -> bool:
        sample = self._samples[sample_token]
        scene = next(s for s in self.scenes if s.token == sample["scene_token"])
        return self.occ.path(scene.name, sample_token) is not None

    # --- frames -----------------------------------------------------------------------------
    def _extrinsic(self, sd: dict) -> np.ndarray:
        cs = self._calibrated[sd["calibrated_sensor_token"]]
        return make_transform(cs["translation"], cs["rotation"])

    def _ego_pose(self, sd: dict) -> np.ndarray:
        pose = self._ego_poses[sd["ego_pose_token"]]
        return make_transform(pose["translation"], pose["rotation"])

    def frame(self, sample_token: str, with_image: bool = True, index: int | None = None) -> Frame:
        """Read one keyframe: CAM_FRONT, LIDAR_TOP, poses, calibration and Occ3D ground truth."""
        sample = self._samples.get(sample_token)
        if sample is None:
            raise self._unknown(sample_token)
        scene = next(s for s in self.scenes if s.token == sample["scene_token"])
        data = self._keyframe_data.get(sample_token, {})
        for ch in (CAMERA, LIDAR):
            if ch not in data:
                raise DataError(f"sample {sample_token} of {scene.name} has no {ch} keyframe in {self._shown(self.version)}/sample_data.json")
        cam, lidar = data[CAMERA], data[LIDAR]
        K = np.asarray(self._calibrated[cam["calibrated_sensor_token"]]["camera_intrinsic"], dtype=np.float64)
        if K.shape != (3, 3):
            raise DataError(f"{CAMERA} calibration of sample {sample_token} has no 3x3 camera_intrinsic")
        points, dropped = read_pcd_bin(self.dataroot / lidar["filename"], self._shown(lidar["filename"]))
        if with_image:
            image = read_image(self.dataroot / cam["filename"], self._shown(cam["filename"]))
        else:  # callers that only need geometry skip the JPEG decode; the shape stays right
            image = np.zeros((int(cam.get("height") or 900), int(cam.get("width") or 1600), 3), np.uint8)
        if index is None:
            index = self.sample_tokens(scene.token).index(sample_token)
        return Frame(
            sample_token=sample_token,
            scene_token=scene.token,
            scene_name=scene.name,
            index=index,
            timestamp=int(lidar["timestamp"]),
            image=image,
            intrinsics=K,
            cam_to_ego=self._extrinsic(cam),
            lidar_to_ego=self._extrinsic(lidar),
            ego_to_global_cam=self._ego_pose(cam),
            ego_to_global_lidar=self._ego_pose(lidar),
            points=points,
            gt=self.occ.load(scene.name, sample_token),
            dropped_points=dropped,
            image_path=cam["filename"],
            lidar_path=lidar["filename"],
            meta={"night": scene.is_night, "camera_timestamp": int(cam["timestamp"])},
        )

    def iter_frames(self, scene: str, start: int = 0, with_image: bool = True, stop: int | None = None) -> Iterator[Frame]:
        """The one loop that walks a scene's keyframes (viewer, training, evaluation, export all use it)."""
        tokens = self.sample_tokens(scene)
        for i in range(start, len(tokens) if stop is None else min(stop, len(tokens))):
            yield self.frame(tokens[i], with_image=with_image, index=i)

    def iter_split(self, split: str, with_image: bool = True) -> Iterator[Frame]:
        for name in self.split_scenes(split):
            yield from self.iter_frames(name, with_image=with_image)
