"""The rays layer: what the prediction saw along each ray of the keyframe's own LiDAR origin.

Every ray (SparseOcc's 14,040 directions) from the LiDAR's position whose ground truth hits a surface
is drawn as that hit point, coloured by its outcome at the 2 m threshold (``occmodel.eval.rayiou
.ray_outcomes``: missed, tp, wrong_class, early, late, decided in that order, so every such ray is in
exactly one set). RayIoU itself scores up to 8 origins of the scene; one origin is what a person can
read in 3D."""

from __future__ import annotations

import numpy as np

from occviz.layers import names

RAY_COLORS = {
    "tp": np.array([90, 200, 90], np.uint8),  # the right class within 2 m (the errors' tp green)
    "early": np.array([240, 40, 40], np.uint8),  # the prediction's surface >= 2 m before the ground truth's
    "late": np.array([40, 110, 255], np.uint8),  # >= 2 m behind it
    "wrong_class": np.array([255, 170, 0], np.uint8),  # within 2 m, another class (the errors' orange)
    "missed": np.array([200, 40, 200], np.uint8),  # the prediction sees nothing along the ray
}
THRESHOLD_M = 2.0


def own_origin(frame) -> np.ndarray:
    """The keyframe's LiDAR position in its ego frame (1, 3)."""
    return np.asarray(frame.lidar_to_ego, np.float64)[:3, 3][None]


def ray_layers(frame, pred_labels: np.ndarray) -> dict:
    """``rays/<outcome>`` -> Points (ego-frame hit points of the ground truth, the outcome's colour)."""
    from occmodel.eval import rayiou
    from occviz.layers.frame import Points

    origin = own_origin(frame)
    dirs = rayiou.ray_directions()
    gl, gd = (np.asarray(a) for a in rayiou.cast(frame.gt.semantics, origin, dirs))
    keep = np.flatnonzero(gl != rayiou.FREE)
    pl, pd = (np.asarray(a) for a in rayiou.cast(pred_labels, origin, dirs, rays=keep))
    full_pl, full_pd = np.full_like(gl, rayiou.FREE), np.full_like(gd, -1.0)
    full_pl[keep], full_pd[keep] = pl, pd
    sets = rayiou.ray_outcomes(gl, gd, full_pl, full_pd, THRESHOLD_M)
    out = {}
    for outcome in names.RAY_OUTCOMES:
        idx = sets[outcome]
        xyz = rayiou.hit_points(origin, dirs, gd, idx) if len(idx) else np.zeros((0, 3), np.float32)
        out[names.ray(outcome)] = Points(np.asarray(xyz, np.float32), np.broadcast_to(RAY_COLORS[outcome], (len(idx), 3)).copy())
    return out
