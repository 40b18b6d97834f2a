"""OpenOcc v2 test data written by hand beside a synthetic nuScenes dataroot, and the track's scores
re-derived ray by ray in plain Python (the oracle the vectorised scoring is checked against)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from occmodel.classes import OCC3D_TO_OPENOCC_V2, OPENOCC_V2_NAMES

# (vx, vy) m/s per OpenOcc v2 class, multiples of 1/4 so that sums, differences and float16 are exact
CLASS_FLOW = {"car": (2.0, -1.5), "truck": (1.25, 0.5), "bus": (-3.0, 0.25), "pedestrian": (0.75, 0.5),
              "bicycle": (1.5, 1.0), "motorcycle": (4.0, -0.25), "trailer": (0.5, 0.5),
              "construction_vehicle": (0.25, 0.0)}


def hand_flow(semantics: np.ndarray) -> np.ndarray:
    flow = np.zeros((*semantics.shape, 2), np.float32)
    for name, v in CLASS_FLOW.items():
        flow[semantics == OPENOCC_V2_NAMES.index(name)] = v
    return flow


def openocc_copy(src: Path, dst: Path) -> Path:
    """A copy of the synthetic dataset ``src`` at ``dst`` (without its sweeps) whose ground truth is OpenOcc v2's
    (:func:`add_openocc`) instead of gts/."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("sweeps"))
    add_openocc(dst)
    return dst


def add_openocc(root: Path, keep_gts: bool = False) -> dict[str, Path]:
    """openocc_v2/<scene>/<token>/labels.npz beside ``root``'s gts/, converted from it by class name with
    :func:`hand_flow`; gts/ removed unless ``keep_gts``. Returns token -> the file written."""
    written = {}
    for f in sorted((root / "gts").glob("*/*/labels.npz")):
        with np.load(f) as z:
            sem = OCC3D_TO_OPENOCC_V2[z["semantics"]]
        dst = root / "openocc_v2" / f.parent.parent.name / f.parent.name / "labels.npz"
        dst.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(dst, semantics=sem, flow=hand_flow(sem))
        written[f.parent.name] = dst
    if not keep_gts:
        shutil.rmtree(root / "gts")
    return written


# --- the track's definition, one ray at a time ----------------------------------------------------
GRID_MIN = (-40.0, -40.0, -1.0)
VOXEL = 0.4
SHAPE = (200, 200, 16)


def directions() -> list[tuple[float, float, float]]:
    """The 14,040 directions as the reference's generate_lidar_rays lists them (float32)."""
    pitches = [-(math.pi / 2 - math.atan(k + 1)) for k in range(10)]
    while pitches[-1] < 0.21:
        pitches.append(pitches[-1] + (pitches[-1] - pitches[-2]))
    out = []
    for p in pitches:
        for a in range(360):
            r = math.radians(a)
            out.append((math.cos(p) * math.cos(r), math.cos(p) * math.sin(r), math.sin(p)))
    return [tuple(float(np.float32(c)) for c in d) for d in out]


def trace(labels: np.ndarray, origin, direction, free: int) -> tuple[int, float, tuple[int, int, int]]:
    """One ray as the dvr kernel walks it: voxel by voxel from int(origin) in grid units; the first
    voxel not free gives (label, distance in metres where the ray leaves it, its index); a ray that
    leaves the grid gets free and the distance where it left."""
    o = [float(np.float32((origin[i] - GRID_MIN[i]) / VOXEL)) for i in range(3)]
    e = [float(np.float32((origin[i] + direction[i] - GRID_MIN[i]) / VOXEL)) for i in range(3)]
    r = [e[i] - o[i] for i in range(3)]
    norm = math.sqrt(sum(c * c for c in r))
    d = [c / norm for c in r]
    v = [int(c) for c in o]
    step = [1 if c >= 0 else -1 for c in d]
    t_max = [((v[i] + (step[i] > 0)) - o[i]) / d[i] if d[i] != 0 else math.inf for i in range(3)]
    t_delta = [step[i] / d[i] if d[i] != 0 else math.inf for i in range(3)]
    last = (free, 0.0, tuple(v))
    while all(0 <= v[i] < SHAPE[i] for i in range(3)):
        if t_max[0] < t_max[1] and t_max[0] < t_max[2]:
            ax = 0
        elif t_max[1] < t_max[2]:
            ax = 1
        else:
            ax = 2
        here, t = tuple(v), t_max[ax]
        if labels[here] != free:
            return int(labels[here]), t * VOXEL, here
        last = (free, t * VOXEL, here)
        v[ax] += step[ax]
        t_max[ax] += t_delta[ax]
    return last


def oracle_scores(frames, free: int, flow_classes: tuple[str, ...]) -> dict:
    """RayIoU, mAVE and Occ Score over ``frames`` = [(gt volume, gt flow, pred volume, pred flow or
    None, origins)], counted as OccNet's ray_metrics.calc_metrics counts them."""
    dirs = directions()
    n_cls = free
    gt_cnt, pred_cnt = [0] * n_cls, [0] * n_cls
    tp_cnt = {t: [0] * n_cls for t in (1, 2, 4)}
    ave, ave_n = [0.0] * n_cls, [0] * n_cls
    flow_ids = [OPENOCC_V2_NAMES.index(n) for n in flow_classes]
    for gt, gflow, pred, pflow, origins in frames:
        for o in origins:
            for dvec in dirs:
                gl, gd, gi = trace(gt, o, dvec, free)
                if gl == free:
                    continue
                pl, pd, pi = trace(pred, o, dvec, free)
                gt_cnt[gl] += 1
                if pl != free:
                    pred_cnt[pl] += 1
                for t in (1, 2, 4):
                    if pl == gl and abs(float(np.float32(pd)) - float(np.float32(gd))) < t:
                        tp_cnt[t][gl] += 1
                        if t == 2 and gl in flow_ids and pflow is not None:
                            ave[gl] += math.hypot(*(float(pflow[pi][k]) - float(gflow[gi][k]) for k in range(2)))
                            ave_n[gl] += 1
    ious = []
    for t in (1, 2, 4):
        row = [tp_cnt[t][c] / (gt_cnt[c] + pred_cnt[c] - tp_cnt[t][c]) for c in range(n_cls) if gt_cnt[c] + pred_cnt[c] > 0]
        ious.append(sum(row) / len(row))
    rayiou = sum(ious) / 3
    per = [ave[c] / ave_n[c] for c in flow_ids if ave_n[c]]
    mave = sum(per) / len(per) if per and frames[0][3] is not None else None
    occ = None if mave is None else 0.9 * rayiou + 0.1 * max(1 - mave, 0.0)
    return {"rayiou": rayiou, "mave": mave, "occscore": occ}
