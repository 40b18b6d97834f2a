"""Occ3D label statistics of a dataset, beside Occ3D-nuScenes' train-split means and a real frame's.

Per frame: occupied voxels, occupied and inside mask_camera, mask_camera and mask_lidar sizes,
driveable_surface inside mask_camera, class shares among the occupied voxels inside mask_camera,
and the z-profile (occupied voxels per layer k). The dataset's figures are means over its frames.

The first reference is the train split's per-frame means, from the per-class voxel counts published
in models' configurations (OCC3D_TRAIN_*): what "like Occ3D" means. Beside each figure, the ratio
and whether it lies within the bound a dataset is held to (``BOUND``). The second reference is
../shared/data/occ3d-real/labels.npz when present (computed from it), else the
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

# Occ3D-nuScenes train split: 28,130 keyframes; voxels per class (0 others ... 16 vegetation, 17 free)
# inside mask_camera (FB-OCC's, FlashOcc's and SparseOcc's class-balanced losses) and over all voxels
# (SuperOcc's "womask" configuration).
OCC3D_TRAIN_FRAMES = 28_130
OCC3D_TRAIN_IN_MASK = (944004, 1897170, 152386, 2391677, 16957802, 724139, 189027, 2074468, 413451, 2384460,
                       5916653, 175883646, 4275424, 51393615, 61411620, 105975596, 116424404, 1892500630)
OCC3D_TRAIN_ALL = (2082349, 3012970, 234046, 5385402, 34146494, 2044124, 325765, 3330253, 543815, 5785079,
                   13521112, 198278651, 4895895, 56540471, 66504617, 227803562, 252374615, 17126390780)
# How near a dataset's per-frame figures must be to be called Occ3D-like (a ratio either way): the
# three counts 1.5x; class shares 1.5x from 1 % up, 2x from 0.1 %, and present below that.
BOUND_COUNTS = 1.5
MIN_VISIBLE_SHARE = 0.5  # of the occupied voxels, inside mask_camera


def class_bound(occ3d_share: float) -> float | None:
    """The ratio bound of a class whose Occ3D in-mask share is ``occ3d_share`` (None: present only)."""
    return 1.5 if occ3d_share >= 0.01 else 2.0 if occ3d_share >= 0.001 else None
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


def occ3d_train() -> Stats:
    """Occ3D-nuScenes' train-split means per frame (mask_lidar's is not published)."""
    n = OCC3D_TRAIN_FRAMES
    mask, full = np.array(OCC3D_TRAIN_IN_MASK, np.float64), np.array(OCC3D_TRAIN_ALL, np.float64)
    counts = {"occupied": full[:FREE].sum() / n, "occupied_in_camera": mask[:FREE].sum() / n,
              "mask_camera": mask.sum() / n, "mask_lidar": np.nan, "driveable_in_camera": mask[DRIVEABLE] / n}
    return Stats(n, counts, mask[:FREE] / mask[:FREE].sum(), None, {"source": "train split"})


def _within(ratio: float, bound: float | None, present: bool) -> str:
    if bound is None:
        return "yes" if present else "no (absent)"
    return "yes" if 1 / bound <= ratio <= bound else f"no (bound {bound:g}x)"


def train_rows(ds: Stats) -> list[tuple[str, str, str, str, str]]:
    """Rows (figure, Occ3D train mean, dataset, ratio, within the bound) for printing."""
    ref = occ3d_train()
    rows = []
    for k, name in (("occupied", "occupied voxels"), ("occupied_in_camera", "occupied and camera-visible"),
                    ("mask_camera", "camera-visible (mask_camera)")):
        r, d = ref.counts[k], ds.counts[k]
        rows.append((name, f"{r:,.0f}", f"{d:,.0f}", f"{d / r:.2f}", _within(d / r, BOUND_COUNTS, True)))
    r = ref.counts["occupied_in_camera"] / ref.counts["occupied"]
    d = ds.counts["occupied_in_camera"] / max(ds.counts["occupied"], 1)
    rows.append(("share of occupied that is camera-visible", f"{100 * r:.0f} %", f"{100 * d:.0f} %", f"{d / r:.2f}",
                 "yes" if d >= MIN_VISIBLE_SHARE else f"no (at least {100 * MIN_VISIBLE_SHARE:.0f} %)"))
    if ds.class_share is not None:
        for i in range(FREE):
            r, d = ref.class_share[i], ds.class_share[i]
            rows.append((f"in-mask share: {CLASS_NAMES[i]}", f"{100 * r:.2f} %", f"{100 * d:.2f} %", f"{d / r:.2f}",
                         _within(d / r, class_bound(r), d > 0)))
    return rows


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
    lines = [f"{what}: {ds.frames} frames (means per frame) beside Occ3D-nuScenes' train split "
             f"({OCC3D_TRAIN_FRAMES:,} keyframes)", "",
             "| per frame | Occ3D train | this dataset | ratio | within |", "|---|---:|---:|---:|---|"]
    lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in train_rows(ds)]
    lines += ["", f"Beside the real Occ3D frame ({src}):", "",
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
