"""nuScenes tables (v1.0-mini, v1.0-trainval) read straight from ``<dataroot>/<version>/*.json``.

Only the tables this tool needs are read: scene, sample, sample_data, calibrated_sensor, sensor,
ego_pose, and the annotation tables where they exist (sample_annotation, instance, category,
attribute, visibility: ``Frame.boxes``, see :mod:`occmodel.data.boxes`). :mod:`occmodel.data.index` turns them into a compact index on first use (cached for large
tables), keeping each keyframe's six cameras and LIDAR_TOP and every LIDAR_TOP sweep. The raw
``sample`` table has no ``data`` field: sample -> keyframe sample_data per channel is built there,
the channel coming from calibrated_sensor -> sensor. Quaternions are (w, x, y, z); timestamps are µs.

Data is parsed as data: a sample_data filename that is absolute or climbs out with ``..`` is
refused, so nothing outside the dataroot is ever read.
"""

from __future__ import annotations

import difflib
import functools
import os
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from occmodel.runtime.errors import DataError
from occmodel.data.boxes import frame_boxes
from occmodel.data.frame import CAMERAS, Box, CameraView, Frame, Sweep
from occmodel.data.index import CHANNELS, DANGLING, LIDAR, LIDAR_COL, NO_ROW, TableIndex, open_index
from occmodel.data.openocc import open_ground_truth
from occmodel.geometry import make_transform

VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
CAMERA = "CAM_FRONT"
POINT_DIMS = 5  # x, y, z, intensity, ring (float32)
DEFAULT_HW = (900, 1600)  # nuScenes' camera size, for rows that do not say theirs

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
    """``.pcd.bin`` -> ((N,5) float32 finite points, number of non-finite rows dropped).

    An empty file is refused: an empty scan cannot be fused, scored or drawn honestly, and a
    nuScenes sweep always holds tens of thousands of points, so 0 bytes means a broken copy."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{shown}: LiDAR file not found") from None
    except IsADirectoryError:
        raise DataError(f"{shown}: is a folder, not a LiDAR .pcd.bin") from None
    if not raw:
        raise DataError(f"{shown}: the LiDAR scan is empty (0 bytes); the file is damaged or was not copied completely")
    row = 4 * POINT_DIMS
    if len(raw) % row:
        raise DataError(
            f"{shown}: size {len(raw)} bytes is not a multiple of {row} (5 float32 per point); the file is truncated or not a nuScenes .pcd.bin"
        )
    pts = np.frombuffer(raw, dtype=np.float32).reshape(-1, POINT_DIMS)
    finite = np.isfinite(pts).all(axis=1)
    return np.ascontiguousarray(pts[finite]), int((~finite).sum())


# cv2's decode-at-a-smaller-scale flags (libjpeg's DCT scaling for JPEG files)
_REDUCED_FLAGS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def read_image(path: Path, shown: str, expect_wh: tuple[int, int] | None = None, reduce: int = 1) -> np.ndarray:
    """JPEG -> (H,W,3) uint8 RGB. ``expect_wh``: the size sample_data gives for it (the calibration
    is for that size, so an image of another size would be projected wrongly). ``reduce`` (2, 4 or 8):
    decode at that fraction of the size, (ceil(H/reduce), ceil(W/reduce)), the size still checked."""
    if not path.is_file():
        raise DataError(f"{shown}: camera image not found")
    bgr = cv2.imread(str(path), _REDUCED_FLAGS[reduce] if reduce > 1 else cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{shown}: not a readable image")
    if expect_wh and all(expect_wh):
        w, h = expect_wh
        if (bgr.shape[1], bgr.shape[0]) != (-(-w // reduce), -(-h // reduce)):
            got = f"{bgr.shape[1]}x{bgr.shape[0]}" + (f" at 1/{reduce} size" if reduce > 1 else "")
            raise DataError(
                f"{shown}: image is {got} but sample_data says {w}x{h}, the size its "
                "calibration is for; use the original images (resized ones would be projected wrongly)"
            )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)  # one vectorised pass (a reversed-channel copy costs as much as the decode)


def _read_reduced(path: Path, shown: str, expect_wh: tuple[int, int], factor: int) -> np.ndarray:
    return read_image(path, shown, expect_wh, reduce=factor)


def read_bytes(path: Path, shown: str) -> bytes:
    """A sensor file's bytes as stored (a camera's JPEG, for viewers that log it as is)."""
    try:
        return path.read_bytes()
    except OSError as e:
        raise DataError(f"{shown}: cannot be read ({e.strerror or e})") from None


class NuScenes:
    """Reader of one nuScenes version plus its occupancy ground truth (Occ3D's or OpenOcc v2's).

    ``occ_root``: folder holding Occ3D's ``gts/`` or OpenOcc v2's ``openocc_v2/`` (and ``annotations.json``);
    defaults to the dataroot. ``labels``: which of the two (``occmodel.data.labelsets``; default: the one
    the folder holds; Occ3D's where it holds both).
    ``cache``: keep the table index in the user cache (True), never (False), or when the tables are
    large (None, the default; see :mod:`occmodel.data.index`).
    """

    def __init__(self, dataroot: str | Path, version: str | None = None, occ_root: str | Path | None = None,
                 cache: bool | None = None, labels=None):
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
        self.occ = open_ground_truth(occ, str(occ), labels)
        self._cache = cache

    # --- tables -----------------------------------------------------------------------------
    def _shown(self, rel: str | Path) -> str:
        return os.path.join(self.shown_root, str(rel))

    def _table_shown(self, table: str) -> str:
        return self._shown(Path(self.version) / f"{table}.json")

    @cached_property
    def index(self) -> TableIndex:
        return open_index(self.dataroot / self.version, self._shown(self.version), self._cache)

    @cached_property
    def _sample_pos(self) -> dict[str, int]:
        return {t: i for i, t in enumerate(self.index.meta["samples"])}

    # --- scenes and tokens ------------------------------------------------------------------
    @cached_property
    def scenes(self) -> list[SceneRecord]:
        return [SceneRecord(t, n, d, int(k), f, log) for t, n, d, k, f, log in self.index.meta["scenes"]]

    @cached_property
    def _scene_pos(self) -> dict[str, int]:
        pos = {}
        for i, s in enumerate(self.scenes):
            pos.setdefault(s.name, i)
            pos[s.token] = i
        return pos

    def scene(self, token_or_name: str) -> SceneRecord:
        """A scene by token or name."""
        i = self._scene_pos.get(token_or_name)
        if i is None:
            raise self._unknown(token_or_name)
        return self.scenes[i]

    def _unknown(self, token: str) -> DataError:
        names = [s.name for s in self.scenes]
        close = difflib.get_close_matches(token, names, n=3, cutoff=0.5)
        if not close and len(token) >= 16:  # a mistyped or cut token: the nearest scene or sample token
            tokens = [s.token for s in self.scenes] + list(self.index.meta["samples"])
            close = difflib.get_close_matches(token, tokens, n=1, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; scenes are {', '.join(names[:5])}{' ...' if len(names) > 5 else ''}"
        return DataError(
            f"{token!r} is not a scene token, scene name or sample token of {self.shown_root} ({self.version}){hint} (occviz list shows them)"
        )

    def _scene_of_sample(self, i: int) -> SceneRecord:
        k = int(self.index.sample_scene[i])
        if k < 0:
            raise DataError(f"{self._table_shown('sample')}: sample {self.index.meta['samples'][i]}'s scene_token is not in scene.json")
        return self.scenes[k]

    def resolve(self, token: str | None) -> tuple[SceneRecord, int]:
        """Scene token, scene name or sample token -> (scene, index of the first keyframe to show).
        None means the first scene."""
        if token is None:
            if not self.scenes:
                raise DataError(f"{self._table_shown('scene')}: no scenes")
            return self.scenes[0], 0
        if token in self._scene_pos:
            return self.scene(token), 0
        i = self._sample_pos.get(token)
        if i is None:
            raise self._unknown(token)
        scene = self._scene_of_sample(i)
        tokens = self.sample_tokens(scene.token)
        if token not in tokens:
            raise DataError(f"sample {token} names {scene.name} as its scene, but that scene's next chain in {self._table_shown('sample')} does not reach it")
        return scene, tokens.index(token)

    def sample_tokens(self, scene: str) -> list[str]:
        """Keyframe sample tokens of a scene (token or name), in time order."""
        rec = self.scene(scene)
        k = self._scene_pos[rec.token]
        problem = self.index.meta["scene_problems"][k]
        if problem:
            where = self._table_shown("sample")
            kind = problem[0]
            if kind == "first":
                raise DataError(f"{self._table_shown('scene')}: {rec.name}'s first_sample_token {problem[1]} is not in sample.json")
            if kind == "dangling":
                raise DataError(f"{where}: sample {problem[1]} of {rec.name} has next {problem[2]}, which is not a sample token")
            raise DataError(f"{where}: the next chain of {rec.name} loops: sample {problem[1]} leads back to {problem[2]} after {problem[3]} samples")
        lo, hi = self.index.scene_chain_offsets[k], self.index.scene_chain_offsets[k + 1]
        samples = self.index.meta["samples"]
        return [samples[i] for i in self.index.scene_chain[lo:hi]]

    def split_scenes(self, split: str) -> list[str]:
        """Scene names of ``train`` or ``val``: annotations.json's, else v1.0-mini's devkit split."""
        if split not in ("train", "val"):
            raise DataError(f"unknown split {split!r}; expected train or val")
        names = {s.name for s in self.scenes}
        # annotations.json splits every label set's folder alike: read it even where that folder is absent
        listed = self.occ.split(split) if self.occ.exists() or (self.occ.root / "annotations.json").is_file() else None
        if listed is None:
            if self.version != "v1.0-mini":
                raise DataError(f"{self.occ.shown_root}: no annotations.json to take the {split} split from (Occ3D ships one beside gts/)")
            listed = MINI_SPLITS[split]
        return [n for n in listed if n in names]

    def has_gt(self, sample_token: str) -> bool:
        i = self._sample_pos.get(sample_token)
        if i is None:
            raise self._unknown(sample_token)
        return self.occ.path(self._scene_of_sample(i).name, sample_token) is not None

    def lidar_pose(self, sample_token: str) -> tuple[np.ndarray, np.ndarray]:
        """(ego_to_global at the keyframe's LiDAR timestamp, lidar_to_ego), from the tables alone (no
        sensor file is read): what a scene-wide computation over keyframe poses needs (RayIoU's origins)."""
        _, _, rows = self._keyframe_rows(sample_token)
        row = int(rows[LIDAR_COL])
        return self._pose(row), self._extrinsic(row)

    def calibration(self, sample_token: str) -> tuple[int, dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]]]:
        """(the keyframe's LiDAR timestamp in µs, {camera channel: (cam_to_ego 4x4, K 3x3, (H, W))}) from the
        tables alone (no sensor file is read), for the cameras the keyframe has: what a computation over
        camera frusta in the ego frame needs."""
        _, _, rows = self._keyframe_rows(sample_token)
        cams = {}
        for c, ch in enumerate(CAMERAS):
            row = int(rows[c])
            if row == NO_ROW:
                continue
            K = self.index.calib_K[self.index.sd_calib[row]]
            if np.isnan(K).any():
                continue
            w, h = (int(v) for v in self.index.sd_wh[row])
            cams[ch] = (self._extrinsic(row), np.array(K), (h, w) if w > 0 and h > 0 else DEFAULT_HW)
        return int(self.index.sd_timestamp[int(rows[LIDAR_COL])]), cams

    def boxes(self, sample_token: str) -> list[Box]:
        """The keyframe's 3D boxes in its ego frame at the LiDAR timestamp (empty where the tables have
        none); a reference in its annotations that does not resolve is a DataError naming the row."""
        i, _, rows = self._keyframe_rows(sample_token)
        problem = self.index.meta["box_problems"].get(str(i))
        if problem:
            raise DataError(problem)
        return frame_boxes(self.index, i, self._pose(int(rows[LIDAR_COL])))

    # --- sample_data rows -------------------------------------------------------------------
    def _file(self, row: int) -> tuple[Path, str]:
        """(path, shown) of a sample_data row's file, refusing names that would leave the dataroot."""
        name = self.index.sd_filename[row]
        parts = re.split(r"[\\/]", name)
        bad = None
        if not name:
            bad = "is empty"
        elif os.path.isabs(name) or name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
            bad = "is absolute"
        elif ".." in parts:
            bad = "contains '..'"
        if bad:
            raise DataError(
                f"{self._table_shown('sample_data')}: row {self.index.sd_token[row]} has filename {name!r}, which {bad}; "
                "nuScenes filenames are relative to the dataroot, and nothing outside it is read"
            )
        return self.dataroot / name, self._shown(name)

    def _pose(self, row: int) -> np.ndarray:
        p = self.index.sd_pose[row]
        if np.isnan(p).any():
            raise DataError(f"{self._table_shown('sample_data')}: row {self.index.sd_token[row]}'s ego_pose_token is not in ego_pose.json")
        return make_transform(p[:3], p[3:])

    def _extrinsic(self, row: int) -> np.ndarray:
        c = self.index.calib_pose[self.index.sd_calib[row]]
        return make_transform(c[:3], c[3:])

    def _camera(self, row: int, channel: str, with_image: bool, lazy: bool = False) -> CameraView:
        K = self.index.calib_K[self.index.sd_calib[row]]
        if np.isnan(K).any():
            tok = self.index.meta["calib_tokens"][self.index.sd_calib[row]]
            raise DataError(f"{self._table_shown('calibrated_sensor')}: row {tok} ({channel}) has no 3x3 camera_intrinsic")
        path, shown = self._file(row)
        w, h = (int(v) for v in self.index.sd_wh[row])
        hw = (h, w) if w > 0 and h > 0 else None
        reduced = None
        if not with_image:  # callers that only need geometry skip the JPEG decode; the shape stays right, no memory used
            image = np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (*(hw or DEFAULT_HW), 3))
        elif lazy and hw is not None:
            if not path.is_file():  # a missing file is said at once; decoding waits for first use
                raise DataError(f"{shown}: camera image not found")
            image = functools.partial(read_image, path, shown, (w, h))  # picklable, unlike a lambda
        else:
            image = read_image(path, shown, (w, h))
        if callable(image):  # not decoded yet: the fusion's colours come from the file decoded at a smaller scale
            reduced = functools.partial(_read_reduced, path, shown, (w, h))
        encoded = functools.partial(read_bytes, path, shown) if with_image else None
        return CameraView(channel, image, np.array(K), self._extrinsic(row), self._pose(row),
                          int(self.index.sd_timestamp[row]), self.index.sd_filename[row], image_hw=hw, encoded=encoded,
                          reduced=reduced)

    def _sweep_rows(self, lidar_row: int, n: int) -> list[int]:
        rows, seen, row = [], {lidar_row}, lidar_row
        while len(rows) < n:
            prev = int(self.index.sd_prev[row])
            if prev == NO_ROW:
                break
            if prev == DANGLING:
                missing = self.index.meta["dangling_prev"][str(row)]
                raise DataError(f"{self._table_shown('sample_data')}: row {self.index.sd_token[row]} has prev {missing}, which is not a LIDAR_TOP sample_data token")
            if prev in seen:
                raise DataError(f"{self._table_shown('sample_data')}: the LIDAR_TOP prev chain loops at row {self.index.sd_token[prev]}")
            seen.add(prev)
            rows.append(prev)
            row = prev
        return rows

    def _keyframe_rows(self, sample_token: str) -> tuple[int, SceneRecord, np.ndarray]:
        i = self._sample_pos.get(sample_token)
        if i is None:
            raise self._unknown(sample_token)
        scene = self._scene_of_sample(i)
        rows = self.index.sample_sd[i]
        for ch in (CAMERA, LIDAR):
            if rows[CHANNELS.index(ch)] == NO_ROW:
                raise DataError(f"sample {sample_token} of {scene.name} has no {ch} keyframe in {self._table_shown('sample_data')}")
        return i, scene, rows

    def sweeps(self, sample_token: str, n: int, available_only: bool = False) -> list[Sweep]:
        """Up to ``n`` LiDAR sweeps before this keyframe, newest first (sample_data's prev chain).
        ``available_only``: a sweep whose file is absent ends the list (a copy without ``sweeps/``, as
        keyframe-only downloads are) instead of being an error."""
        _, _, rows = self._keyframe_rows(sample_token)
        out = []
        for r in self._sweep_rows(int(rows[LIDAR_COL]), n):
            path, shown = self._file(r)
            if available_only and not path.exists():
                break
            pts, dropped = read_pcd_bin(path, shown)
            out.append(Sweep(pts, self._extrinsic(r), self._pose(r), int(self.index.sd_timestamp[r]),
                             self.index.sd_filename[r], bool(self.index.sd_key[r]), dropped))
        return out

    # --- frames -----------------------------------------------------------------------------
    def frame(self, sample_token: str, with_image: bool = True, index: int | None = None, sweeps: int = 0,
              cameras: Iterable[str] | None = None) -> Frame:
        """Read one keyframe: its cameras, LIDAR_TOP, poses, calibration and Occ3D ground truth.

        ``cameras``: the channels to read (default: every camera the dataset has for it; CAM_FRONT
        is always read). Images other than CAM_FRONT's are decoded when first used. ``sweeps``: how many earlier LiDAR sweeps to read into ``Frame.sweeps``.
        ``Frame.boxes``: :meth:`boxes`."""
        _, scene, rows = self._keyframe_rows(sample_token)
        wanted = set(CAMERAS if cameras is None else cameras) | {CAMERA}
        unknown = wanted - set(CAMERAS)
        if unknown:
            raise DataError(f"unknown camera {', '.join(sorted(unknown))}; nuScenes has {', '.join(CAMERAS)}")
        lidar = int(rows[LIDAR_COL])
        path, shown = self._file(lidar)
        points, dropped = read_pcd_bin(path, shown)
        views = {ch: self._camera(int(rows[c]), ch, with_image, lazy=ch != CAMERA)
                 for c, ch in enumerate(CAMERAS) if ch in wanted and rows[c] != NO_ROW}
        if index is None:
            index = self.sample_tokens(scene.token).index(sample_token)
        frame = Frame(
            sample_token=sample_token,
            scene_token=scene.token,
            scene_name=scene.name,
            index=index,
            timestamp=int(self.index.sd_timestamp[lidar]),
            cameras=views,
            lidar_to_ego=self._extrinsic(lidar),
            ego_to_global_lidar=self._pose(lidar),
            points=points,
            gt=self.occ.load(scene.name, sample_token),
            dropped_points=dropped,
            lidar_path=self.index.sd_filename[lidar],
            sweeps=self.sweeps(sample_token, sweeps) if sweeps > 0 else [],
            meta={"night": scene.is_night, "camera_timestamp": views[CAMERA].timestamp, "sweeps_requested": sweeps},
            boxes=self.boxes(sample_token),
        )
        # a consumer that needs more sweeps than were read (a multi-sweep model) reads them on demand
        # (the sweeps there are: a model is not refused a frame whose older sweeps were not downloaded)
        frame.sweep_reader = lambda n, tok=sample_token: self.sweeps(tok, n, available_only=True)
        return frame
