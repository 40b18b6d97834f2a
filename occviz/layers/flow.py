"""The flow layers: per-voxel velocity (OpenOcc v2's ``flow``, m/s along the keyframe's ego x, y) as
arrows, and the error of a predicted flow.

- ``flow/gt``, ``flow/pred``: arrows on the occupied voxels that move (speed > ``MIN_SPEED``), coloured
  by speed (``SPEED_RANGE``). Thinned to one arrow per 2x2 column block of the grid (0.8 m x 0.8 m):
  the highest moving voxel of the block (the lowest x, then y index among equals), so a car carries a
  handful of arrows, not hundreds. Each arrow is ``ARROW_SECONDS`` of the motion, from the voxel's centre.
- ``flow/error``: the true-positive voxels (occupied in both, inside the evaluation mask) coloured by
  |predicted flow - ground-truth flow| (m/s, ``ERROR_RANGE``), for a source whose prediction has flow.
- ``bev/flow``: the ground truth's BEV, dimmed, with the ground-truth arrows over it, thinned again to one
  per ``BEV_BLOCK`` square and ``BEV_SECONDS`` long (a BEV panel is a few hundred pixels wide).
"""

from __future__ import annotations

import cv2
import numpy as np

from occmodel import geometry
from occviz.layers.shapes import Arrows

MIN_SPEED = 0.1  # m/s: slower voxels are the static world (flow 0) up to rounding
BLOCK = 2  # arrows: one per BLOCK x BLOCK columns
ARROW_SECONDS = 0.25  # an arrow shows this much motion: at 10 m/s 2.5 m, readable between blocks
SPEED_RANGE = (0.0, 15.0)  # m/s, the colour scale (urban traffic)
ERROR_RANGE = (0.0, 2.0)  # m/s
BEV_SCALE = 2  # pixels per voxel of the BEV flow picture (bev_image's)
BEV_BLOCK = 1.6  # metres: the BEV keeps one arrow per square this wide (its panel is a few hundred pixels)
BEV_SECONDS = 1.0  # a BEV arrow shows this much motion


def _speed_colors(speed: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Fast / large is warm: the viewer's turbo map (which puts small values at its warm end) on minus the speed."""
    from occviz.layers.frame import colormap

    return colormap(-np.asarray(speed, np.float64), -hi, -lo)


def moving_voxels(occupied: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """(N,3) indices of the occupied voxels whose speed exceeds MIN_SPEED."""
    speed = np.hypot(flow[..., 0], flow[..., 1])
    return np.argwhere(occupied & (speed > MIN_SPEED))


def thin(ijk: np.ndarray) -> np.ndarray:
    """Rows of ``ijk`` kept: one per BLOCK x BLOCK column block, the highest (then lowest i, j) voxel."""
    if len(ijk) == 0:
        return np.zeros(0, np.int64)
    block = (ijk[:, 0] // BLOCK) * (geometry.GRID_SHAPE[1] // BLOCK + 1) + ijk[:, 1] // BLOCK
    order = np.lexsort((ijk[:, 1], ijk[:, 0], -ijk[:, 2], block))  # by block, highest first, then i, j
    first = np.ones(len(order), bool)
    first[1:] = block[order][1:] != block[order][:-1]
    return order[first]


def flow_arrows(occupied: np.ndarray, flow: np.ndarray) -> Arrows:
    """The arrows of one flow volume ((200,200,16) bool ``occupied``, (200,200,16,2) ``flow``)."""
    ijk = moving_voxels(occupied, flow)
    ijk = ijk[thin(ijk)]
    v = flow[ijk[:, 0], ijk[:, 1], ijk[:, 2]].astype(np.float32).reshape(-1, 2)
    vec = np.zeros((len(ijk), 3), np.float32)
    vec[:, :2] = v * ARROW_SECONDS
    return Arrows(geometry.voxel_centers(ijk).astype(np.float32).reshape(-1, 3), vec,
                  _speed_colors(np.hypot(v[:, 0], v[:, 1]), *SPEED_RANGE))


def flow_error(tp: np.ndarray, pred_flow: np.ndarray, gt_flow: np.ndarray):
    """``flow/error`` as Voxels: the true positives ``tp`` coloured by |pred - gt| (m/s)."""
    from occviz.layers.frame import Voxels

    ijk = np.argwhere(tp)
    d = pred_flow[tp].astype(np.float64) - gt_flow[tp].astype(np.float64)
    err = np.hypot(d[:, 0], d[:, 1]) if len(d) else np.zeros(0)
    return Voxels(ijk.astype(np.int32), (geometry.VOXEL_SIZE,) * 3, _speed_colors(err, *ERROR_RANGE))


def bev_flow(labels: np.ndarray, arrows: Arrows) -> np.ndarray:
    """The BEV (``bev_image``'s orientation: ego +x up, +y left) dimmed, with ``arrows`` drawn on it."""
    from occviz.layers.frame import bev_image

    img = (bev_image(labels, BEV_SCALE).astype(np.uint16) * 2 // 5).astype(np.uint8)
    if not len(arrows):
        return img
    n = geometry.GRID_SHAPE[0] * BEV_SCALE
    per_m = BEV_SCALE / geometry.VOXEL_SIZE

    def pixel(xy: np.ndarray) -> np.ndarray:  # ego x, y (m) -> (column, row) of the flipped picture
        col = n - (xy[:, 1] - geometry.GRID_MIN[1]) * per_m
        row = n - (xy[:, 0] - geometry.GRID_MIN[0]) * per_m
        return np.stack([col, row], axis=1)

    xy = arrows.origins[:, :2].astype(np.float64)
    _, first = np.unique(np.floor((xy - geometry.GRID_MIN[:2]) / BEV_BLOCK).astype(np.int64), axis=0, return_index=True)
    keep = np.sort(first)
    a = pixel(xy[keep])
    b = pixel(xy[keep] + arrows.vectors[keep, :2] * (BEV_SECONDS / ARROW_SECONDS))
    for p, q, c in zip(np.rint(a).astype(int), np.rint(b).astype(int), arrows.colors[keep]):
        cv2.arrowedLine(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), tuple(int(x) for x in c), 2, cv2.LINE_AA, tipLength=0.3)
    return img
