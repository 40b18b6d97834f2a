"""Occupancy metrics in the shape of Occ3D / Sze & Kunze: per-class IoU, mIoU and completion IoU.

Everything derives from ONE 18x18 confusion matrix (rows ground truth, columns prediction) summed
over the voxels inside the evaluation mask of every frame, so a dataset-level figure is never a mean
of per-frame figures (frames with few voxels of a class would otherwise weigh as much as full ones).

- ``class_iou[c]`` (c = 0..16) = TP / (TP + FP + FN) from the matrix; NaN when the class occurs in
  neither the prediction nor the ground truth inside the mask (it cannot be scored, and must not
  count as 0 or 1 in the mean).
- ``miou`` = nanmean of ``class_iou`` (free, class 17, is not averaged, as in Occ3D).
- completion ``iou``/``precision``/``recall``/``f1``: occupied = label != 17 (free), class-agnostic.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from occmodel import geometry
from occmodel.classes import FREE, NUM_CLASSES, NUM_SEMANTIC
from occmodel.eval.regions import DEFAULT_REGION, REGIONS, region_error  # noqa: F401 (REGIONS: importable from here)

# Distance bands of the tables (Occ3D-style breakdown): radial distance of the voxel centre from the
# ego origin in the xy plane. The grid's corners (40..56.6 m) fall in no band.
DISTANCE_BANDS: dict[str, tuple[float, float]] = {"0-20m": (0.0, 20.0), "20-40m": (20.0, 40.0)}


class MetricsError(ValueError):
    """Bad input to a metric: wrong shape, dtype range, or a frame without ground truth."""


def _check(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.shape != gt.shape:
        raise MetricsError(f"prediction has shape {pred.shape} but ground truth has {gt.shape}; they must match")
    if mask is None:
        mask = np.ones(gt.shape, dtype=bool)
    mask = np.asarray(mask).astype(bool, copy=False)
    if mask.shape != gt.shape:
        raise MetricsError(f"mask has shape {mask.shape} but ground truth has {gt.shape}; they must match")
    p = pred[mask].astype(np.int64, copy=False)
    g = gt[mask].astype(np.int64, copy=False)
    for name, v in (("prediction", p), ("ground truth", g)):
        if v.size and (v.min() < 0 or v.max() >= NUM_CLASSES):
            raise MetricsError(f"{name} has labels outside 0..{NUM_CLASSES - 1} (found {v.min()}..{v.max()})")
    return g, p


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """18x18 int64 confusion matrix (rows gt, cols pred) of the voxels inside ``mask``."""
    g, p = _check(pred, gt, mask)
    return np.bincount(g * NUM_CLASSES + p, minlength=NUM_CLASSES * NUM_CLASSES).reshape(
        NUM_CLASSES, NUM_CLASSES
    ).astype(np.int64)


def metrics_from_confusion(conf: np.ndarray) -> dict:
    """All figures of the module docstring from one confusion matrix."""
    conf = np.asarray(conf, dtype=np.int64)
    tp = np.diag(conf).astype(np.float64)
    fp = conf.sum(axis=0) - tp
    fn = conf.sum(axis=1) - tp
    denom = tp + fp + fn
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(denom > 0, tp / np.where(denom > 0, denom, 1), np.nan)
    class_iou = [float(v) for v in iou[:NUM_SEMANTIC]]
    valid = [v for v in class_iou if not np.isnan(v)]
    miou = float(np.mean(valid)) if valid else float("nan")

    occ = np.arange(NUM_CLASSES) != FREE
    c_tp = float(conf[np.ix_(occ, occ)].sum())
    pred_occ = float(conf[:, occ].sum())
    gt_occ = float(conf[occ, :].sum())
    union = pred_occ + gt_occ - c_tp
    c_iou = c_tp / union if union > 0 else float("nan")
    precision = c_tp / pred_occ if pred_occ > 0 else float("nan")
    recall = c_tp / gt_occ if gt_occ > 0 else float("nan")
    f1 = (
        2 * precision * recall / (precision + recall)
        if pred_occ > 0 and gt_occ > 0 and (precision + recall) > 0
        else float("nan")
    )
    return {
        "miou": miou,
        "class_iou": class_iou,
        "iou": c_iou,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "confusion": conf.copy(),
    }


def frame_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """Metrics of one frame (same keys as :meth:`OccMetrics.compute`)."""
    return metrics_from_confusion(confusion_matrix(pred, gt, mask))


class OccMetrics:
    """Accumulates one confusion matrix over frames; ``compute()`` gives the dataset figures."""

    def __init__(self) -> None:
        self.confusion = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)
        self.frames = 0

    def update(self, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> None:
        self.confusion += confusion_matrix(pred, gt, mask)
        self.frames += 1

    def reset(self) -> None:
        self.confusion[:] = 0
        self.frames = 0

    def compute(self) -> dict:
        return metrics_from_confusion(self.confusion)


@lru_cache(maxsize=1)
def _grid_centers_flat() -> np.ndarray:
    # 640k centres; computed once per process (the viewer calls evaluation_mask per frame)
    return geometry.grid_centers().reshape(-1, 3).astype(np.float64)


def front_visible(frame, min_depth: float = 0.1, within: np.ndarray | None = None) -> np.ndarray:
    """(200,200,16) bool: voxels whose centres project into CAM_FRONT.

    The GT grid lives in the ego frame at the LiDAR timestamp, so the chain is the devkit's:
    ego(lidar time) -> global -> ego(camera time) -> camera, then the pinhole model with the
    image bounds of ``frame.image`` (one-pixel margin, as ``geometry.project_to_image``).
    ``within`` (bool volume) limits the test to those voxels: the viewer asks per frame, and
    projecting only the camera-visible voxels is several times cheaper than all 640k centres.
    """
    ego_lidar_to_cam = (
        geometry.invert(frame.cam_to_ego) @ geometry.invert(frame.ego_to_global_cam) @ frame.ego_to_global_lidar
    )
    centers = _grid_centers_flat()
    rows = np.flatnonzero(within) if within is not None else np.arange(len(centers))
    xyz_cam = geometry.transform_points(ego_lidar_to_cam, centers[rows])
    proj = geometry.project_to_image(xyz_cam, frame.intrinsics, frame.image.shape[:2], min_depth=min_depth)
    out = np.zeros(int(np.prod(geometry.GRID_SHAPE)), dtype=bool)
    out[rows[proj.index]] = True
    return out.reshape(geometry.GRID_SHAPE)


def check_region(region: str) -> str:
    """``region`` if it is one of ``REGIONS``, else a MetricsError saying what the choices mean."""
    if region not in REGIONS:
        raise MetricsError(region_error(region))
    return region


def evaluation_mask(frame, region: str = DEFAULT_REGION) -> np.ndarray:
    """(200,200,16) bool voxels to score: ``mask_camera`` over the whole grid (``region="all"``, Occ3D's
    protocol and the default), and for ``region="front"`` only voxels whose centres also project into
    CAM_FRONT (the only camera the paper's front model sees)."""
    check_region(region)
    if frame.gt is None:
        raise MetricsError(f"frame {frame.sample_token} has no occupancy ground truth; cannot build its mask")
    mask = np.asarray(frame.gt.mask_camera).astype(bool)
    if region == "front":
        mask = front_visible(frame, within=mask)
    return mask


def native_region(cameras) -> str:
    """The region a model with these cameras is trained and scored in by its own standard:
    ``front`` for the paper's CAM_FRONT-only input, ``all`` (the whole grid) otherwise."""
    return "front" if tuple(cameras) == ("CAM_FRONT",) else "all"


@lru_cache(maxsize=1)
def distance_band_masks() -> dict[str, np.ndarray]:
    """(200,200,16) bool volume of each band in ``DISTANCE_BANDS``."""
    c = geometry.grid_centers()
    r = np.hypot(c[..., 0], c[..., 1])
    out = {}
    for name, (lo, hi) in DISTANCE_BANDS.items():
        m = (r >= lo) & (r < hi)
        m.flags.writeable = False
        out[name] = m
    return out


@lru_cache(maxsize=1)
def _band_index() -> np.ndarray:
    """(200,200,16) int64: the position of each voxel's band in ``DISTANCE_BANDS``, or len(bands) beyond them."""
    idx = np.full(geometry.GRID_SHAPE, len(DISTANCE_BANDS), np.int64)
    for i, m in enumerate(distance_band_masks().values()):
        idx[m] = i
    idx.flags.writeable = False
    return idx


def banded_confusion(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(len(DISTANCE_BANDS) + 1, 18, 18) int64 confusion matrices of the voxels inside ``mask``, one per
    distance band, the last for the voxels beyond every band (the grid's corners). Their sum over the
    first axis is :func:`confusion_matrix` of the same voxels; one bincount makes them all."""
    g, p = _check(pred, gt, mask)
    m = np.ones(gt.shape, bool) if mask is None else np.asarray(mask).astype(bool, copy=False)
    b = _band_index()[m]
    n = len(DISTANCE_BANDS) + 1
    k = NUM_CLASSES * NUM_CLASSES
    return np.bincount(b * k + g * NUM_CLASSES + p, minlength=n * k).reshape(n, NUM_CLASSES, NUM_CLASSES).astype(np.int64)


def band_figures(band_conf: np.ndarray) -> dict:
    """{band name: {iou, precision, recall, f1, miou, class_iou}} from :func:`banded_confusion` sums."""
    out = {}
    for name, conf in zip(DISTANCE_BANDS, band_conf):
        f = metrics_from_confusion(conf)
        out[name] = {k: f[k] for k in ("iou", "precision", "recall", "f1", "miou", "class_iou")}
    return out


class BandedMetrics:
    """One confusion matrix over the whole evaluation mask plus one per distance band, so the tables
    can say how a model does near (0-20 m) and far (20-40 m). ``compute()`` returns the whole-mask
    figures with ``bands = {name: {iou, precision, recall, f1, miou, class_iou}}`` added."""

    def __init__(self) -> None:
        self.band_confusion = np.zeros((len(DISTANCE_BANDS) + 1, NUM_CLASSES, NUM_CLASSES), np.int64)
        self.frames = 0

    def update(self, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> None:
        self.band_confusion += banded_confusion(pred, gt, mask)
        self.frames += 1

    def compute(self) -> dict:
        res = metrics_from_confusion(self.band_confusion.sum(0))
        res["bands"] = band_figures(self.band_confusion)
        return res
