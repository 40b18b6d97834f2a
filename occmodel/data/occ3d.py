"""Occ3D-nuScenes ground truth: ``gts/<scene_name>/<sample_token>/labels.npz``.

``labels.npz`` holds ``semantics``, ``mask_lidar``, ``mask_camera``, each uint8 (200,200,16), indexed
[x, y, z] in the ego frame at the LiDAR timestamp; the masks are 0/1 and are returned as bool.
An older release stored three files in the same folder (``semantics.npz``, ``mask_lidar.npz``,
``mask_camera.npz``), each with a single array ``arr_0``; both layouts are read.
``annotations.json`` (beside ``gts/``) carries the train/val split and per-sample ``gt_path``.
"""

from __future__ import annotations

import zipfile
from functools import cached_property
from pathlib import Path

import msgspec
import numpy as np

from occmodel.runtime.errors import DataError
from occmodel.data.frame import OccupancyGT
from occmodel.data.labelsets import OCC3D, LabelSet
from occmodel.geometry import GRID_SHAPE

KEYS = ("semantics", "mask_lidar", "mask_camera")


class _Splits(msgspec.Struct):
    train_split: list[str] | None = None
    val_split: list[str] | None = None


def _check(name: str, arr: np.ndarray, shown: str) -> np.ndarray:
    if arr.shape != GRID_SHAPE:
        raise DataError(f"{shown}: '{name}' has shape {arr.shape}, expected {GRID_SHAPE} (Occ3D-nuScenes grid)")
    if arr.dtype.kind not in "uib":
        raise DataError(f"{shown}: '{name}' has dtype {arr.dtype}; Occ3D stores it as uint8")
    if name == "semantics":
        bad = (arr < 0) | (arr > 17)
        if bad.any():
            vals = np.unique(arr[bad])
            listed = ", ".join(str(int(v)) for v in vals[:5]) + (" ..." if len(vals) > 5 else "")
            raise DataError(
                f"{shown}: 'semantics' holds {listed} in {int(bad.sum())} voxels; Occ3D-nuScenes class ids are 0..17 (17 = free)"
            )
        return arr.astype(np.uint8, copy=False)
    bad = (arr != 0) & (arr != 1)
    if bad.any():
        vals = np.unique(arr[bad])
        listed = ", ".join(str(int(v)) for v in vals[:5]) + (" ..." if len(vals) > 5 else "")
        raise DataError(f"{shown}: '{name}' holds {listed} in {int(bad.sum())} voxels; a visibility mask holds only 0 and 1")
    return arr.astype(bool)  # masks are stored as 0/1 uint8: index with bool, never with the raw bytes


def load_labels(path: str | Path, shown: str | None = None) -> OccupancyGT:
    """Read one ground-truth frame (``labels.npz`` or the folder of the three-file layout).

    ``shown`` is how the path appears in error messages (relative to what the user passed)."""
    path = Path(path)
    shown = shown or str(path)
    if path.is_file() and path.stat().st_size == 0:
        raise DataError(f"{shown}: empty file (0 bytes); an Occ3D labels.npz holds semantics, mask_lidar and mask_camera")
    try:
        if path.is_dir():
            arrays = {}
            for key in KEYS:
                with np.load(path / f"{key}.npz") as z:
                    arrays[key] = z["arr_0"]
        else:
            with np.load(path) as z:
                missing = [k for k in KEYS if k not in z.files]
                if missing:
                    raise DataError(
                        f"{shown}: missing {', '.join(missing)} (has {', '.join(z.files) or 'nothing'}); "
                        "an Occ3D labels.npz holds semantics, mask_lidar and mask_camera"
                    )
                arrays = {k: z[k] for k in KEYS}
    except DataError:
        raise
    except FileNotFoundError as e:
        raise DataError(f"{shown}: not found ({Path(e.filename).name if e.filename else 'file'} missing)") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise DataError(f"{shown}: not a readable Occ3D labels file ({e})") from None
    return OccupancyGT(**{k: _check(k, arrays[k], shown) for k in KEYS})


class Occ3D:
    """Index of an Occ3D ground-truth folder: ``root/gts/...`` and optionally ``root/annotations.json``.
    Another label set's reader is a subclass with its own ``labels`` (whose ``folder`` replaces
    ``gts``), ``path`` and ``load``."""

    labels: LabelSet = OCC3D
    also: tuple = ()  # the other label sets the same root holds (set by open_ground_truth)

    def __init__(self, root: str | Path, shown_root: str | None = None):
        self.root = Path(root)
        # accept the labels folder itself as well as its parent
        folder = self.labels.folder
        if self.root.name == folder and not (self.root / folder).is_dir():
            self.root = self.root.parent
        self.shown_root = shown_root if shown_root is not None else str(root)

    @property
    def gts(self) -> Path:
        return self.root / self.labels.folder

    def exists(self) -> bool:
        return self.gts.is_dir()

    @cached_property
    def splits(self) -> dict[str, list[str]] | None:
        """{"train": [...], "val": [...]} from annotations.json, or None without one. Only the two
        split lists are decoded: trainval's ``scene_infos`` (hundreds of MB) is skipped unread."""
        path = self.root / "annotations.json"
        if not path.is_file():
            return None
        shown = f"{self.shown_root}/annotations.json"
        try:
            ann = msgspec.json.decode(path.read_bytes(), type=_Splits)
        except OSError as e:
            raise DataError(f"{shown}: cannot be read ({e.strerror})") from None
        except msgspec.ValidationError as e:
            raise DataError(f"{shown}: not an Occ3D annotations file ({e})") from None
        except msgspec.DecodeError as e:
            raise DataError(f"{shown}: not valid JSON ({e})") from None
        return {k: v for k, v in (("train", ann.train_split), ("val", ann.val_split)) if v is not None}

    def split(self, name: str) -> list[str] | None:
        """Scene names of ``train`` or ``val`` from annotations.json, or None without one."""
        splits = self.splits
        if splits is None:
            return None
        if name not in splits:
            raise DataError(f"{self.shown_root}/annotations.json has no '{name}_split' (splits: train, val)")
        return list(splits[name])

    def path(self, scene_name: str, sample_token: str) -> Path | None:
        """Where this sample's labels are, or None when it has none."""
        folder = self.gts / scene_name / sample_token
        if (folder / "labels.npz").is_file():
            return folder / "labels.npz"
        if (folder / "semantics.npz").is_file():
            return folder
        return None

    def load(self, scene_name: str, sample_token: str) -> OccupancyGT | None:
        p = self.path(scene_name, sample_token)
        if p is None:
            return None
        return load_labels(p, shown=f"{self.shown_root}/{p.relative_to(self.root)}".lstrip("/"))
