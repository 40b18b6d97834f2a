"""Training losses: per-level completion BCE + lambda x semantic cross-entropy (class-balanced by default).

Targets (what the model is asked for)
- the *loss region* of a frame is the evaluation region of the model's cameras
  (``evaluation_mask(frame, native_region(cameras))`` in ``occmodel.model.train``): ``mask_camera`` ∩ voxels
  whose centres project into CAM_FRONT for the paper's front-only model, ``mask_camera`` over the whole
  grid (Occ3D's protocol, what ``occmodel eval`` scores by default) for a six-camera one;
  10 % of the region's voxels are dropped from it at random each time a frame is used (augmentation);
- completion level at stride s: a generated voxel is scored when its s-block contains at least one
  region voxel; its target is 1 when the block contains a GT-occupied region voxel
  (``spf.target_lookup`` of the level's coordinates in the occupied/region coordinate sets);
- semantics: every completed stride-1 voxel inside the region, label = GT class (free = 17 included,
  so the semantic head learns to overrule false completions).

Class-balanced weights (Cui et al. 2019): ``w_c = (1 - beta) / (1 - beta ** n_c)`` where ``n_c`` is
class c's *share* (0..1) of all loss-region voxels over the training split and beta = 0.9; classes
absent from the split get weight 0; the weights are rescaled to mean 1 over the present classes, so
lambda keeps its meaning whatever the class mix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from occmodel.classes import FREE, NUM_CLASSES
from occmodel.sparse import functional as spf


def class_balanced_weights(counts, beta: float = 0.9) -> np.ndarray:
    """(18,) voxel counts per class -> (18,) float64 weights (see the module docstring)."""
    counts = np.asarray(counts, dtype=np.float64)
    if counts.shape != (NUM_CLASSES,):
        raise ValueError(f"class counts must have shape ({NUM_CLASSES},), got {counts.shape}")
    if not 0.0 < beta < 1.0:
        raise ValueError(f"beta must be in (0, 1), got {beta}")
    total = counts.sum()
    if total <= 0:
        raise ValueError("class counts are all zero: no ground-truth voxels in the training split")
    share = counts / total
    present = share > 0
    w = np.zeros(NUM_CLASSES)
    w[present] = (1.0 - beta) / (1.0 - beta ** share[present])
    w[present] /= w[present].mean()
    return w


@dataclass
class Targets:
    """Targets of one batch; coordinates are (M,4) long [b,x,y,z] on the finest grid."""

    occupied: torch.Tensor  # GT occupied voxels inside the loss region (also the teacher-forcing set)
    region: torch.Tensor  # every voxel of the loss region
    labels: torch.Tensor  # (B,200,200,16) long GT classes
    region_dense: torch.Tensor  # (B,200,200,16) bool loss region


class OccupancyLoss(torch.nn.Module):
    """``loss(out: NetworkOutput, targets: Targets) -> dict`` with ``total`` and each term."""

    def __init__(self, kind: str = "cb", lam: float = 0.5, class_weights=None, focal_gamma: float = 2.0):
        super().__init__()
        if kind == "cb" and class_weights is None:
            raise ValueError("the class-balanced loss needs class_weights (computed from the training split)")
        self.kind, self.lam, self.gamma = kind, float(lam), float(focal_gamma)
        w = torch.as_tensor(np.asarray(class_weights if class_weights is not None else np.ones(NUM_CLASSES)),
                            dtype=torch.float32)
        self.register_buffer("class_weights", w)

    def semantic(self, logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Mean semantic loss over the rows where ``mask`` holds (all rows without one). A masked mean
        instead of boolean indexing: the selected row count never has to be read back to the host, so a
        training step on a GPU does not wait on it. No selected row (or zero weight) gives 0."""
        mask = torch.ones_like(labels, dtype=torch.bool) if mask is None else mask
        m = mask.float()
        if self.kind == "focal":
            logp = F.log_softmax(logits.float(), dim=1).gather(1, labels[:, None])[:, 0]
            per = -((1 - logp.exp()) ** self.gamma) * logp
            return (per * m).sum() / m.sum().clamp_min(1.0)
        nll = F.cross_entropy(logits.float(), labels, reduction="none")
        w = m * (self.class_weights.to(logits.device)[labels] if self.kind == "cb" else 1.0)
        # F.cross_entropy(weight=...)'s mean: sum(w_y * nll) / sum(w_y)
        return (nll * w).sum() / w.sum().clamp_min(torch.finfo(torch.float32).tiny)

    def forward(self, out, t: Targets) -> dict:
        terms: dict[str, torch.Tensor] = {}
        total = out.semantic_logits.sum() * 0.0
        for lv in out.levels:
            in_region = spf.target_lookup(lv.tensor, t.region).to(lv.logits.dtype)
            target = spf.target_lookup(lv.tensor, t.occupied).to(lv.logits.dtype)
            per = F.binary_cross_entropy_with_logits(lv.logits, target, reduction="none")
            bce = (per * in_region).sum() / in_region.sum().clamp_min(1.0)  # 0 when no site is in the region
            terms["bce_s%d" % lv.stride[0]] = bce
            total = total + bce
        c = out.completed.coords
        b, x, y, z = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
        sem = self.semantic(out.semantic_logits, t.labels[b, x, y, z], t.region_dense[b, x, y, z])
        terms["sem"] = sem
        terms["total"] = total + self.lam * sem
        return terms


def batch_iou_counts(out, t: Targets) -> torch.Tensor:
    """(3,) long tensor on the batch's device: (true positives, predicted occupied, GT occupied) inside
    the loss region, for a running IoU; summed on the device and read back once per logging interval."""
    c = out.completed.coords
    b, x, y, z = c[:, 0], c[:, 1], c[:, 2], c[:, 3]
    pred_occ = (out.semantic_logits.argmax(1) != FREE) & t.region_dense[b, x, y, z]
    tp = (pred_occ & (t.labels[b, x, y, z] != FREE)).sum()
    n_gt = torch.full_like(tp, t.occupied.shape[0])
    return torch.stack([tp, pred_occ.sum(), n_gt])
