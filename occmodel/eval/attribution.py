"""Why was a ground-truth voxel missed? Trace each one through the completion decoder's levels.

The completion U-Net decodes coarse to fine: level k generates every child of the sites kept at level
k-1 (plus the encoder's skip sites), scores each with an occupancy logit and prunes logit <= 0; the
finest level's survivors go to the semantic head, which may still call them free. So a voxel that is
occupied in the ground truth but missed by the prediction, inside the evaluation mask, was lost at the
first of these stages that applies (scanning the levels coarse to fine):

- ``not_generated`` at level k: the cell containing it at level k's stride was never generated;
- ``pruned`` at level k: the cell was generated at level k but its logit was <= 0;
- ``head_free``: its cell survived every level, and the semantic head labelled it free;
- ``wrong_class``: predicted occupied, but with another class (not a geometry miss; listed apart).

The first loss is reported even where a skip connection later re-creates the cell: it is where the
network first let the voxel go. Also per level: the recall of the level, the share of ground-truth
cells at its stride (cells holding a GT-occupied voxel inside the mask) whose cell was kept.

It needs the per-level records of ``occmodel.model.predictor.Predictor`` (any checkpoint of this
architecture, any decoder depth). Predictions read from files have no levels: ``attribute`` refuses
them with :class:`AttributionUnavailable` rather than guessing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmodel.classes import FREE

NOT_GENERATED, PRUNED, HEAD_FREE, WRONG_CLASS = 0, 1, 2, 3
NO_LEVEL = -1  # the ``level`` of head_free / wrong_class voxels

NO_LEVELS_MESSAGE = (
    "attribution needs the model's per-level decoder records; this prediction has none "
    "(predictions loaded from a directory have no levels): run the model to see where voxels were lost"
)


class AttributionUnavailable(ValueError):
    """The prediction has no decoder levels (e.g. it was read from files), so nothing can be traced."""


def stage_names(n_levels: int) -> list[str]:
    """Stage names in the order of the pipeline; they are also the viewer's layer suffixes under
    ``errors/fn/`` (wrong_class stays ``errors/wrong_class``)."""
    return ["not_generated", *(f"pruned/{k}" for k in range(n_levels)), "head_free", "wrong_class"]


@dataclass
class Attribution:
    """The missed voxels of one frame and where each was lost.

    ijk: (N,3) int32 finest-grid indices; stage: (N,) int8 NOT_GENERATED / PRUNED / HEAD_FREE / WRONG_CLASS;
    level: (N,) int8 decoder level of a not_generated / pruned voxel (coarse = 0), else NO_LEVEL;
    gt_class, pred_class: (N,) uint8. Per level (coarse to fine): gt_cells = GT cells at its stride,
    gt_cells_kept = those kept; ``recall`` = their ratio.
    """

    ijk: np.ndarray
    stage: np.ndarray
    level: np.ndarray
    gt_class: np.ndarray
    pred_class: np.ndarray
    strides: list[tuple[int, int, int]]
    gt_cells: np.ndarray  # (L,) int64
    gt_cells_kept: np.ndarray  # (L,) int64

    @property
    def n_levels(self) -> int:
        return len(self.strides)

    @property
    def recall(self) -> np.ndarray:
        """(L,) float64 per-level recall; NaN where the frame has no GT cell."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.gt_cells > 0, self.gt_cells_kept / np.maximum(self.gt_cells, 1), np.nan)

    def stage_index(self) -> np.ndarray:
        """(N,) int: each voxel's position in ``stage_names(n_levels)``."""
        return np.select(
            [self.stage == NOT_GENERATED, self.stage == PRUNED, self.stage == HEAD_FREE],
            [0, 1 + self.level.astype(np.int64), 1 + self.n_levels],
            2 + self.n_levels,
        )

    def select(self, name: str) -> np.ndarray:
        """(N,) bool: the voxels lost at stage ``name`` (one of ``stage_names``)."""
        names = stage_names(self.n_levels)
        if name not in names:
            raise ValueError(f"unknown stage {name!r}; expected one of: {', '.join(names)}")
        return self.stage_index() == names.index(name)


def _keys(coords: np.ndarray) -> np.ndarray:
    """(M,3) int64 -> (M,) int64 keys, one per cell, valid for any coordinate in +-2^20."""
    c = np.asarray(coords, np.int64).reshape(-1, 3) + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


class _LevelIndex:
    """One level's generated cells, sorted by key, to look cells up with ``searchsorted``."""

    def __init__(self, level):
        keys = _keys(level.coords)
        order = np.argsort(keys, kind="stable")
        self.keys = keys[order]
        self.kept = np.asarray(level.kept, bool)[order]
        self.stride = np.asarray(level.stride, np.int64)

    def cell_keys(self, ijk: np.ndarray) -> np.ndarray:
        """Keys of the cells (at this level's stride) that contain the finest-grid voxels ``ijk``."""
        return _keys(np.asarray(ijk, np.int64) // self.stride * self.stride)

    def lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(generated, kept) of each cell key at this level."""
        if len(self.keys) == 0:
            return np.zeros(len(keys), bool), np.zeros(len(keys), bool)
        pos = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        found = self.keys[pos] == keys
        return found, found & self.kept[pos]


def attribute(labels: np.ndarray, levels, gt: np.ndarray, mask: np.ndarray) -> Attribution:
    """Trace the false negatives (and the wrong-class voxels) of one frame.

    ``labels``: (X,Y,Z) predicted classes (``Prediction.labels``); ``levels``: ``Prediction.levels``
    (LevelRecords coarse to fine); ``gt``: (X,Y,Z) GT classes; ``mask``: (X,Y,Z) bool evaluation mask.
    Raises AttributionUnavailable when ``levels`` is None or empty.
    """
    if not levels:
        raise AttributionUnavailable(NO_LEVELS_MESSAGE)
    labels, gt = np.asarray(labels), np.asarray(gt)
    mask = np.asarray(mask, bool)
    if not labels.shape == gt.shape == mask.shape:
        raise ValueError(f"prediction {labels.shape}, ground truth {gt.shape} and mask {mask.shape} must have one shape")
    # one pass over the grid (flat, the fast nonzero), then everything on the GT voxels in the mask
    flat = np.flatnonzero((gt != FREE).ravel() & mask.ravel())
    g, p = gt.ravel()[flat], labels.ravel()[flat]
    gt_ijk = np.stack(np.unravel_index(flat, gt.shape), 1).astype(np.int64)
    fn_ijk = gt_ijk[p == FREE]
    w_ijk = gt_ijk[(p != FREE) & (p != g)]
    n_levels = len(levels)

    stage = np.full(len(fn_ijk), HEAD_FREE, np.int8)
    level = np.full(len(fn_ijk), NO_LEVEL, np.int8)
    open_ = np.arange(len(fn_ijk))  # voxels whose cell survived every level so far
    gt_cells = np.zeros(n_levels, np.int64)
    gt_kept = np.zeros(n_levels, np.int64)
    for k, rec in enumerate(levels):
        index = _LevelIndex(rec)
        found, kept = index.lookup(index.cell_keys(fn_ijk[open_]))
        lost = ~kept
        stage[open_[lost]] = np.where(found[lost], PRUNED, NOT_GENERATED)
        level[open_[lost]] = k
        open_ = open_[kept]
        # per-level recall on the GT cells at this stride (one count per cell, not per voxel)
        cells = np.unique(index.cell_keys(gt_ijk))
        gt_cells[k], gt_kept[k] = len(cells), int(index.lookup(cells)[1].sum())

    ijk = np.concatenate([fn_ijk, w_ijk]).astype(np.int32)
    return Attribution(
        ijk=ijk,
        stage=np.concatenate([stage, np.full(len(w_ijk), WRONG_CLASS, np.int8)]),
        level=np.concatenate([level, np.full(len(w_ijk), NO_LEVEL, np.int8)]),
        gt_class=gt[tuple(ijk.T)].astype(np.uint8) if len(ijk) else np.zeros(0, np.uint8),
        pred_class=labels[tuple(ijk.T)].astype(np.uint8) if len(ijk) else np.zeros(0, np.uint8),
        strides=[tuple(int(v) for v in rec.stride) for rec in levels],
        gt_cells=gt_cells,
        gt_cells_kept=gt_kept,
    )
