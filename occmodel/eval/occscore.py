"""mAVE and Occ Score, the CVPR 2024 occupancy-and-flow track's scores (OccNet's ray_metrics.py).

- **mAVE**: over the rays that are true positives of RayIoU at 2 m (ground truth not free, the same
  class, |depth error| < 2 m), each ray's flow read from the voxel it hit, in the prediction and in
  the ground truth; per class the mean L2 norm of the (vx, vy) error, summed over all frames before
  dividing; mAVE is the mean over the label set's flow classes (car, truck, trailer, bus,
  construction_vehicle, bicycle, motorcycle, pedestrian for OpenOcc v2) that have at least one such
  ray (``numpy.nanmean`` in the reference). m/s; lower is better.
- **Occ Score** = 0.9 * RayIoU + 0.1 * max(1 - mAVE, 0), RayIoU the mean over 1, 2 and 4 m.

A prediction without flow has no mAVE (None), not 0, and then no Occ Score either.
"""

from __future__ import annotations

import numpy as np

from occmodel.data.labelsets import LabelSet

MAVE_THRESHOLD = 2.0  # metres: the RayIoU threshold whose true positives mAVE is taken over


def flow_counts(gt_label, gt_flow, pred_flow, labels: LabelSet) -> tuple[np.ndarray, np.ndarray]:
    """One frame's mAVE sums over its true-positive rays of flow classes: ``gt_label`` (M,) their class,
    ``gt_flow``, ``pred_flow`` (M, 2) the flow of the voxels they hit -> (sum of L2 errors (C,) float64,
    rays (C,) int64) per class id."""
    gl = np.asarray(gt_label, np.int64).reshape(-1)
    err = np.linalg.norm(np.asarray(pred_flow, np.float64).reshape(-1, 2) - np.asarray(gt_flow, np.float64).reshape(-1, 2), axis=1)
    take = np.isin(gl, labels.flow_ids)
    n = labels.num_semantic
    return (np.bincount(gl[take], weights=err[take], minlength=n)[:n].astype(np.float64),
            np.bincount(gl[take], minlength=n)[:n].astype(np.int64))


def occ_score(rayiou: float | None, mave: float | None) -> float | None:
    """0.9 * RayIoU + 0.1 * max(1 - mAVE, 0); None when either is absent."""
    if rayiou is None or mave is None:
        return None
    return 0.9 * rayiou + 0.1 * max(1.0 - mave, 0.0)


class FlowErrors:
    """mAVE over many frames: error sums and ray counts summed, divided at the end.

    ``result()``: ``{"mave": x, "class": {name: x or None}, "rays": n, "frames": n}`` over the flow
    classes; a class with no true-positive ray is None and left out of the mean; "mave" is None when
    every class is (or no frame was added)."""

    def __init__(self, labels: LabelSet) -> None:
        self.labels = labels
        self.sum = np.zeros(labels.num_semantic, np.float64)
        self.count = np.zeros(labels.num_semantic, np.int64)
        self.frames = 0

    def add_counts(self, err_sum, count) -> None:
        self.sum += err_sum
        self.count += count
        self.frames += 1

    def result(self) -> dict:
        ids = self.labels.flow_ids
        per = {self.labels.names[c]: (float(self.sum[c] / self.count[c]) if self.count[c] else None) for c in ids}
        vals = [v for v in per.values() if v is not None]
        return {"mave": float(np.mean(vals)) if vals else None, "class": per, "rays": int(self.count[ids].sum()),
                "frames": self.frames}


def frame_flow(counts, labels: LabelSet) -> dict:
    """:meth:`FlowErrors.result` of one frame's :func:`flow_counts`."""
    acc = FlowErrors(labels)
    acc.add_counts(*counts)
    return acc.result()
