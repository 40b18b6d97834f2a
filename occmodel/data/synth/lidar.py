"""A rotating 32-beam LiDAR (HDL-32E-like) ray-cast into the world.

Beams from -30 to +10 degrees (ring 0 = lowest), ``N_AZ`` azimuth steps per turn, returns up to
``MAX_RANGE``. The sweep is taken at one instant (no rolling-shutter motion). Each return keeps the
exact class and object it hit, which the consistency tests compare with the labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmodel.data.synth.ground import GroundMap
from occmodel.data.synth.primitives import BOX, Prims
from occmodel.data.synth.raycast import cast_windows, surface

N_BEAMS = 32
N_AZ = 1084
MAX_RANGE = 70.0
MIN_RANGE = 1.0
RANGE_NOISE = 0.015  # metres, 1 sigma
ELEVATION = np.radians(np.linspace(-30.0, 10.0, N_BEAMS))  # ascending: ring 0 is the lowest beam
AZIMUTH = np.arange(N_AZ) * (2 * np.pi / N_AZ) - np.pi


def sensor_dirs() -> np.ndarray:
    """(B,A,3) unit ray directions in the LiDAR frame (x right of the ego, y forward, z up)."""
    ce, se = np.cos(ELEVATION)[:, None], np.sin(ELEVATION)[:, None]
    ca, sa = np.cos(AZIMUTH)[None, :], np.sin(AZIMUTH)[None, :]
    return np.stack([ce * ca, ce * sa, np.broadcast_to(se, (N_BEAMS, N_AZ))], axis=-1)


_DIRS = sensor_dirs()


@dataclass
class Sweep:
    points: np.ndarray  # (N,5) float32: x, y, z (sensor frame), intensity 0..255, ring
    cls: np.ndarray  # (N,) uint8 class of the surface each return hit
    obj: np.ndarray  # (N,) int32 object id (0 = ground)
    dirs_sensor: np.ndarray  # (N,3) float64 unit ray direction of each return (sensor frame)
    range_true: np.ndarray  # (N,) float64 noiseless range


def _windows(prims: Prims, origin: np.ndarray, R: np.ndarray):
    """Per primitive: the beam rows and azimuth columns whose rays can reach it."""
    if len(prims) == 0:
        return
    corners = prims.corners()  # (N,8,3) world
    local = (corners - origin) @ R  # sensor frame (row vectors: p_s = R^T (p - o))
    horiz = np.hypot(local[..., 0], local[..., 1])
    dmax = horiz.max(1)
    # Nearest horizontal distance from the sensor axis to each footprint.
    rel = origin[:2] - prims.center[:, :2]
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    lx, ly = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]
    box = prims.kind == BOX
    dx = np.maximum(np.abs(lx) - prims.half[:, 0], 0.0)
    dy = np.maximum(np.abs(ly) - prims.half[:, 1], 0.0)
    dmin = np.where(box, np.hypot(dx, dy), np.maximum(np.hypot(rel[:, 0], rel[:, 1]) - prims.half[:, 0], 0.0))
    zlo = prims.center[:, 2] - prims.half[:, 2] - origin[2]
    zhi = prims.center[:, 2] + prims.half[:, 2] - origin[2]
    e_hi = np.arctan2(zhi, np.where(zhi > 0, dmin, dmax))
    e_lo = np.arctan2(zlo, np.where(zlo < 0, dmin, dmax))
    b_lo = np.searchsorted(ELEVATION, e_lo - 1e-9)
    b_hi = np.searchsorted(ELEVATION, e_hi + 1e-9, side="right")
    ctr = (prims.center - origin) @ R
    a_c = np.arctan2(ctr[:, 1], ctr[:, 0])
    az = np.arctan2(local[..., 1], local[..., 0])
    delta = (az - a_c[:, None] + np.pi) % (2 * np.pi) - np.pi
    a_lo, a_hi = a_c + delta.min(1), a_c + delta.max(1)
    full = (dmin < 0.05) | (a_hi - a_lo > np.pi)
    step = 2 * np.pi / N_AZ
    j_lo = np.ceil((a_lo + np.pi) / step - 1e-9).astype(np.int64)
    j_hi = np.floor((a_hi + np.pi) / step + 1e-9).astype(np.int64)
    todo = np.nonzero((dmin < MAX_RANGE) & (b_hi > b_lo))[0]
    for i in todo[np.argsort(dmin[todo], kind="stable")]:  # nearest first: lets hidden ones be skipped
        rows = slice(int(b_lo[i]), int(b_hi[i]))
        near = float(dmin[i])  # range >= horizontal distance
        if full[i]:
            yield i, (rows, slice(0, N_AZ)), near
            continue
        lo, hi = int(j_lo[i]), int(j_hi[i]) + 1
        if hi <= lo:
            continue
        lo_m = lo % N_AZ
        hi_m = lo_m + (hi - lo)
        if hi_m <= N_AZ:
            yield i, (rows, slice(lo_m, hi_m)), near
        else:
            yield i, (rows, slice(lo_m, N_AZ)), near
            yield i, (rows, slice(0, hi_m - N_AZ)), near


def scan(prims: Prims, ground: GroundMap, lidar_to_world: np.ndarray, rng: np.random.Generator) -> Sweep:
    R = lidar_to_world[:3, :3]
    o = lidar_to_world[:3, 3]
    dirs = _DIRS @ R.T  # world frame (B,A,3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dirs[..., 2] < -1e-9, -o[2] / dirs[..., 2], np.inf)
    t = np.where(t_ground <= MAX_RANGE, t_ground, np.inf)
    idx = np.full(t.shape, -1, np.int64)
    cast_windows(prims, o, dirs, _windows(prims, o, R), t, idx)
    # Scanner order: one column of 32 beams per azimuth step.
    t, idx, dirs_w = t.T.reshape(-1), idx.T.reshape(-1), dirs.transpose(1, 0, 2).reshape(-1, 3)
    ring = np.broadcast_to(np.arange(N_BEAMS), (N_AZ, N_BEAMS)).reshape(-1)
    d_s = _DIRS.transpose(1, 0, 2).reshape(-1, 3)
    keep = np.isfinite(t) & (t >= MIN_RANGE) & (t <= MAX_RANGE)
    t, idx, dirs_w, ring, d_s = t[keep], idx[keep], dirs_w[keep], ring[keep], d_s[keep]
    hit = o + t[:, None] * dirs_w
    obj_hit = idx >= 0
    cls = np.empty(len(t), np.uint8)
    obj = np.zeros(len(t), np.int32)
    refl = np.empty(len(t), np.float64)
    normal = np.zeros((len(t), 3))
    normal[:, 2] = 1.0
    g = ~obj_hit
    cls[g] = ground.class_at(hit[g, 0], hit[g, 1])
    refl[g] = ground.refl_at(hit[g, 0], hit[g, 1])
    if obj_hit.any():
        ii = idx[obj_hit]
        cls[obj_hit] = prims.cls[ii]
        obj[obj_hit] = prims.obj[ii]
        refl[obj_hit] = prims.reflect[ii]
        normal[obj_hit], _ = surface(prims, ii, hit[obj_hit])
    # Dropouts: a few random misses, more for dark surfaces far away.
    cos_inc = np.abs((normal * dirs_w).sum(1))
    p_drop = 0.02 + 0.25 * np.clip(t / MAX_RANGE, 0, 1) ** 2 * (1.0 - np.clip(refl * 3, 0, 1))
    keep = rng.random(len(t)) >= p_drop
    t_noisy = t + rng.normal(0.0, RANGE_NOISE, len(t))
    intensity = 255.0 * refl * (0.3 + 0.7 * cos_inc) / (1.0 + (t / 80.0) ** 2)
    intensity = np.clip(np.round(intensity + rng.normal(0.0, 1.5, len(t))), 0, 255)
    xyz = t_noisy[:, None] * d_s
    pts = np.concatenate([xyz, intensity[:, None], ring[:, None].astype(np.float64)], axis=1)
    return Sweep(
        points=pts[keep].astype(np.float32),
        cls=cls[keep],
        obj=obj[keep],
        dirs_sensor=d_s[keep],
        range_true=t[keep],
    )
