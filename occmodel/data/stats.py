"""Occ3D label statistics of a dataset, beside the real Occ3D frame's.

Per frame: occupied voxels, occupied and inside mask_camera, mask_camera and mask_lidar sizes,
driveable_surface inside mask_camera, class shares among the occupied voxels inside mask_camera,
and the z-profile (occupied voxels per layer k). The dataset's figures are means over its frames.

The reference is ../shared/data/occ3d-real/labels.npz when present (computed from it), else the
four counts its SOURCE.md states. Its ground lies in layer k = 0 (an early file; see that
SOURCE.md), while nuScenes' ego frame puts the ground in layer k = 2: compare z-profiles with that
two-layer shift in mind.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occmodel.classes import CLASS_NAMES, FREE
from occmodel.runtime.errors import DataError
from occmodel.geometry import GRID_SHAPE

# ../shared/data/occ3d-real/SOURCE.md, for when the file itself is not there.
REAL_SOURCE_FIGURES = {"occupied": 39_092, "occupied_in_camera": 22_864, "mask_camera": 43_355, "mask_lidar": 56_601}
COUNTS = ("occupied", "occupied_in_camera", "mask_camera", "mask_lidar", "driveable_in_camera")
DRIVEABLE = CLASS_NAMES.index("driveable_surface")


@dataclass
class Stats:
    frames: int
    counts: dict  # name -> mean per frame (NaN where unknown)
    class_share: np.ndarray | None  # (17,) share of each class among occupied voxels inside mask_camera
    z_profile: np.ndarray | None  # (16,) mean occupied voxels per layer k
    extra: dict = field(default_factory=dict)


def frame_stats(semantics: np.ndarray, mask_lidar: np.ndarray, mask_camera: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray]:
    occ = semantics != FREE
    mc, ml = mask_camera.astype(bool), mask_lidar.astype(bool)
    counts = {
        "occupied": int(occ.sum()),
        "occupied_in_camera": int((occ & mc).sum()),
        "mask_camera": int(mc.sum()),
        "mask_lidar": int(ml.sum()),
        "driveable_in_camera": int(((semantics == DRIVEABLE) & mc).sum()),
    }
    cls = np.bincount(semantics[occ & mc].reshape(-1), minlength=FREE + 1)[:FREE]
    return counts, cls, occ.sum(axis=(0, 1))


def _load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        with np.load(path) as z:
            arrs = tuple(np.asarray(z[k]) for k in ("semantics", "mask_lidar", "mask_camera"))
    except (OSError, ValueError, KeyError) as e:
        raise DataError(f"{path}: not an Occ3D labels.npz with semantics, mask_lidar and mask_camera ({e})") from None
    if any(a.shape != GRID_SHAPE for a in arrs):
        raise DataError(f"{path}: arrays are not {GRID_SHAPE}")
    return arrs


def of_files(paths: list[Path]) -> Stats:
    if not paths:
        raise DataError("no labels.npz found")
    sums = dict.fromkeys(COUNTS, 0)
    cls = np.zeros(FREE, np.int64)
    z = np.zeros(GRID_SHAPE[2], np.int64)
    for p in paths:
        c, k, zp = frame_stats(*_load(p))
        for name in COUNTS:
            sums[name] += c[name]
        cls += k
        z += zp
    n = len(paths)
    return Stats(n, {k: v / n for k, v in sums.items()}, cls / max(cls.sum(), 1), z / n)


def of_dataset(dataroot: Path, shown: str | None = None) -> Stats:
    """Mean statistics over the keyframes listed in ``dataroot``/annotations.json (Occ3D's index)."""
    root = Path(dataroot)
    shown = shown or str(dataroot)
    ann = root / "annotations.json"
    if not ann.is_file():
        raise DataError(f"{shown}: no annotations.json (Occ3D's index of gts/); pass a dataset root made by occviz synth or Occ3D")
    try:
        infos = json.loads(ann.read_text())["scene_infos"]
        rels = [info["gt_path"] for scene in infos.values() for info in scene.values()]
    except (ValueError, KeyError, TypeError, AttributeError):
        raise DataError(f"{shown}/annotations.json: not Occ3D's annotations (scene_infos -> gt_path)") from None
    paths = []
    for rel in rels:
        p = Path(rel)
        if p.is_absolute() or ".." in p.parts:  # names from data are not trusted as paths
            raise DataError(f"{shown}/annotations.json: gt_path {rel!r} leaves the dataset folder")
        if not (root / p).is_file():
            raise DataError(f"{shown}/{rel}: missing (listed in annotations.json)")
        paths.append(root / p)
    return of_files(paths)


def real_frame(labels: Path | None) -> Stats:
    """The real Occ3D frame's figures: from its labels.npz when there, else from its SOURCE.md."""
    if labels is not None and Path(labels).is_file():
        return of_files([Path(labels)])
    counts = {k: float(REAL_SOURCE_FIGURES.get(k, np.nan)) for k in COUNTS}
    return Stats(1, counts, None, None, {"source": "SOURCE.md"})


def table(ds: Stats, real: Stats) -> list[tuple[str, str, str, str]]:
    """Rows (figure, real, dataset, dataset / real) for printing."""
    names = {"occupied": "occupied voxels", "occupied_in_camera": "occupied and inside mask_camera",
             "mask_camera": "mask_camera voxels", "mask_lidar": "mask_lidar voxels",
             "driveable_in_camera": "driveable_surface inside mask_camera"}
    rows = []
    for k in COUNTS:
        r, d = real.counts[k], ds.counts[k]
        ratio = f"{d / r:.2f}" if np.isfinite(r) and r > 0 else "-"
        rows.append((names[k], "-" if not np.isfinite(r) else f"{r:,.0f}", f"{d:,.0f}", ratio))
    return rows


def default_real_labels() -> Path:
    """Where a checkout keeps the real frame: ../shared/data/occ3d-real/labels.npz beside it."""
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "occ3d-real" / "labels.npz"


def report(ds: Stats, real: Stats, what: str) -> str:
    """The comparison as Markdown tables (the same text goes into BENCHMARKS.md)."""
    src = "SOURCE.md's figures" if real.extra.get("source") else "its labels.npz"
    lines = [f"{what}: {ds.frames} frames (means per frame) beside the real Occ3D frame ({src})", "",
             "| per frame | real Occ3D frame | this dataset | ratio |", "|---|---:|---:|---:|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in table(ds, real)]
    if ds.class_share is not None:
        lines += ["", "Class shares among the occupied voxels inside mask_camera:", "",
                  "| class | real | this dataset |", "|---|---:|---:|"]
        for i in np.argsort(-ds.class_share):
            r = "-" if real.class_share is None else f"{100 * real.class_share[i]:.1f} %"
            if ds.class_share[i] > 0 or (real.class_share is not None and real.class_share[i] > 0):
                lines.append(f"| {CLASS_NAMES[i]} | {r} | {100 * ds.class_share[i]:.1f} % |")
    if ds.z_profile is not None:
        lines += ["", "Occupied voxels per layer k (voxel k centred at z = -1 + 0.4 (k + 0.5) m; the real",
                  "frame's ground is in k = 0, an early file's convention, nuScenes' ego frame puts it in k = 2):", "",
                  "| k | " + " | ".join(str(k) for k in range(GRID_SHAPE[2])) + " |",
                  "|---|" + "---:|" * GRID_SHAPE[2]]
        if real.z_profile is not None:
            lines.append("| real | " + " | ".join(f"{v:,.0f}" for v in real.z_profile) + " |")
        lines.append("| this | " + " | ".join(f"{v:,.0f}" for v in ds.z_profile) + " |")
    return "\n".join(lines)
