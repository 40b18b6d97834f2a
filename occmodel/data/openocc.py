"""OpenOcc v2 ground truth (the CVPR 2024 occupancy-and-flow track) and which label set a root holds.

``openocc_v2/<scene_name>/<sample_token>/labels.npz`` holds ``semantics`` (200,200,16), OpenOcc v2 class
ids 0..16 (16 = free), and ``flow`` (200,200,16,2) float, each voxel's velocity in m/s along the
keyframe's ego x and y (its box's velocity; 0 for the static world). The grid is Occ3D's. OpenOcc v2
ships no visibility mask: every voxel is scored, so both masks read as all True.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from occmodel.data.frame import OccupancyGT
from occmodel.data.labelsets import LABEL_SETS, OCC3D, OPENOCC_V2, LabelSet, label_set
from occmodel.data.occ3d import Occ3D
from occmodel.runtime.errors import DataError

FLOW_SHAPE = (*OPENOCC_V2.grid_shape, 2)


def check_semantics(arr: np.ndarray, shown: str, labels: LabelSet, what: str = "'semantics'") -> np.ndarray:
    """uint8 class ids of ``labels`` on its grid, or a one-line DataError naming ``shown``."""
    if arr.shape != labels.grid_shape:
        raise DataError(f"{shown}: {what} has shape {arr.shape}, expected {labels.grid_shape} (the {labels.title} grid)")
    if arr.dtype.kind not in "ui":
        raise DataError(f"{shown}: {what} has dtype {arr.dtype}, expected integer class ids (uint8)")
    if arr.size:
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi > labels.free:
            other = [s.key for s in LABEL_SETS.values() if s is not labels and 0 <= lo and hi <= s.free]
            hint = f"; is it {other[0]}? pass --labels {other[0]}" if other else ""
            raise DataError(f"{shown}: {what} has class ids {lo}..{hi}, expected 0..{labels.free} "
                            f"({labels.title}, {labels.free} = free){hint}")
    return arr.astype(np.uint8, copy=False)


def check_flow(arr: np.ndarray, shown: str) -> np.ndarray:
    """float32 (200,200,16,2) finite m/s, or a one-line DataError naming ``shown``."""
    if arr.shape != FLOW_SHAPE:
        raise DataError(f"{shown}: 'flow' has shape {arr.shape}, expected {FLOW_SHAPE} (vx, vy per voxel)")
    if arr.dtype.kind != "f":
        raise DataError(f"{shown}: 'flow' has dtype {arr.dtype}, expected float (m/s)")
    if not np.isfinite(arr).all():
        raise DataError(f"{shown}: 'flow' holds {int((~np.isfinite(arr)).sum())} values that are not finite; "
                        "write 0 where a voxel does not move")
    return arr.astype(np.float32, copy=False)


def load_openocc_labels(path: str | Path, shown: str | None = None) -> OccupancyGT:
    """One OpenOcc v2 ``labels.npz`` -> semantics, flow and all-True masks."""
    path = Path(path)
    shown = shown or str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("semantics", "flow") if k not in z.files]
            if missing:
                raise DataError(f"{shown}: missing {', '.join(missing)} (has {', '.join(z.files) or 'nothing'}); "
                                "an OpenOcc v2 labels.npz holds semantics and flow")
            sem, flow = z["semantics"], z["flow"]
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(f"{shown}: not found") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise DataError(f"{shown}: not a readable OpenOcc v2 labels file ({e})") from None
    sem = check_semantics(sem, shown, OPENOCC_V2)
    everywhere = np.ones(OPENOCC_V2.grid_shape, bool)
    return OccupancyGT(sem, everywhere, everywhere, flow=check_flow(flow, shown))


class OpenOccV2(Occ3D):
    """Index of an OpenOcc v2 folder: ``root/openocc_v2/...`` (splits from ``root/annotations.json``, as Occ3D)."""

    labels = OPENOCC_V2

    def path(self, scene_name: str, sample_token: str) -> Path | None:
        p = self.gts / scene_name / sample_token / "labels.npz"
        return p if p.is_file() else None

    def load(self, scene_name: str, sample_token: str) -> OccupancyGT | None:
        p = self.path(scene_name, sample_token)
        if p is None:
            return None
        return load_openocc_labels(p, shown=f"{self.shown_root}/{p.relative_to(self.root)}".lstrip("/"))


READERS: dict[str, type[Occ3D]] = {OCC3D.key: Occ3D, OPENOCC_V2.key: OpenOccV2}


def open_ground_truth(root: str | Path, shown_root: str | None = None, labels: str | LabelSet | None = None) -> Occ3D:
    """The ground-truth reader of ``root``: the label set asked for, else the one whose folder ``root``
    holds (Occ3D when it holds none, so a dataroot without ground truth still reads). A root that holds
    both (the embedded set does, as the real Occ3D-nuScenes and OpenOcc v2 releases do side by side) is
    read as the first of :data:`LABEL_SETS`, Occ3D-nuScenes; the reader's ``also`` names the others, so
    that a command can say which it scored and how to choose another."""
    shown = shown_root if shown_root is not None else str(root)
    base = Path(root)
    found = [s for s in LABEL_SETS.values() if (base / s.folder).is_dir() or base.name == s.folder]
    chosen = label_set(labels) or (found[0] if found else OCC3D)
    reader = READERS[chosen.key](root, shown_root=shown)
    reader.also = tuple(s for s in found if s is not chosen)
    return reader
