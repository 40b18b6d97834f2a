"""The model's input: LiDAR points painted with CAM_FRONT colour, voxelised on the Occ3D grid.

Steps (Sze & Kunze, Sec. III-A): project the sweep into CAM_FRONT with the devkit chain, sample RGB
bilinearly at every projected point, keep only the points inside the image, lift them to the ego
frame at the LiDAR timestamp (the GT frame), voxelise at 0.4 m, average the features per voxel.

Feature normalisation (fixed constants, so train and inference agree without dataset statistics):
- RGB: ``rgb/255`` then standardised with the ImageNet mean/std (``RGB_MEAN``, ``RGB_STD``);
- intensity: ``intensity/255`` (nuScenes stores 0..255; the synthetic set writes the same range),
  then standardised with ``INTENSITY_MEAN``/``INTENSITY_STD`` (rough nuScenes values).
Painting six cameras (``cameras`` other than CAM_FRONT alone) samples each image at half size
(``PAINT_REDUCTION``): the JPEG is decoded at that scale (``CameraView.reduced``, libjpeg's DCT
scaling; CAM_FRONT, which the reader decodes at full size anyway, is area-averaged) and the projected
position scaled to it (``reduced_position``), only for the cameras that see some point, on a small
persistent thread pool (the decoder releases the GIL). tests/test_model_fusion_speed.py
bounds what that changes against a full-size bilinear sample on the real images. The front-only input
(the paper's) samples CAM_FRONT at full size, what its checkpoints were trained on.

Order of the work (what keeps a 360-degree frame cheap): every point is projected into every camera in
one float32 product (``_project_all``); the decodes start right then, and the camera choice
(``_pick``) and the voxel grouping (``voxel_groups``: a count over the grid's cells, no sort) run while
they decode; only the points that are kept (in the grid) are painted, each camera's points sampled in
one ``cv2.remap`` call (``sample_colours``: the bilinear sample to 1/32 pixel, rounded to an integer
colour); the raw colour, intensity, flag and lag are averaged per voxel and the normalisation, which is
affine, is applied to the voxel means.
Optional image features (off by default; the paper's ablation found no gain): any callable
``image (H,W,3) uint8 -> 3 feature maps (C_i,H_i,W_i)`` is sampled at the same projected points with
coordinates scaled to each map, and its channels are appended after the 4 base features.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from occmodel import geometry

RGB_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
RGB_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
INTENSITY_MEAN = np.float32(0.1)
INTENSITY_STD = np.float32(0.15)
BASE_CHANNELS = 4
PAINT_REDUCTION = 2  # six-camera painting samples images at 1/2 size (module docstring)
DECODE_THREADS = 2  # JPEG decodes at once when painting several cameras
SWEEPS_360 = 3  # the 360-degree input's sweeps (keyframe + 2 previous), chosen by the ablation in BENCHMARKS.md


@dataclass
class FusedInput:
    """One frame's sparse input on the 200x200x16 grid.

    coords: (N,3) int64 voxel indices [x,y,z]; feats: (N,C) float32 (C = 4 + image-feature channels:
    normalised R, G, B, intensity first); rgb: (N,3) uint8 mean colour per voxel (for display);
    n_points_in_image: LiDAR points that projected into CAM_FRONT (before the grid crop).
    """

    coords: np.ndarray
    feats: np.ndarray
    rgb: np.ndarray
    n_points_in_image: int

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @classmethod
    def empty(cls, channels: int = BASE_CHANNELS) -> "FusedInput":
        return cls(
            np.zeros((0, 3), np.int64), np.zeros((0, channels), np.float32), np.zeros((0, 3), np.uint8), 0
        )


class ImageFeatureExtractor(Protocol):
    """Pluggable 2D backbone: image -> three feature maps (C_i, H_i, W_i) as torch tensors."""

    out_channels: Sequence[int]

    def __call__(self, image: np.ndarray) -> Sequence[torch.Tensor]: ...


def bilinear_sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample of an (H,W,C) array at (M,2) float pixel positions (column, row), pixel centres
    at integer positions; positions are clamped to the image. Returns (M,C) float32."""
    h, w = image.shape[:2]
    u = np.clip(uv[:, 0], 0, w - 1)
    v = np.clip(uv[:, 1], 0, h - 1)
    u0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2 if w > 1 else 0)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2 if h > 1 else 0)
    u1 = np.minimum(u0 + 1, w - 1)
    v1 = np.minimum(v0 + 1, h - 1)
    du = (u - u0).astype(np.float32)[:, None]
    dv = (v - v0).astype(np.float32)[:, None]
    # gather the four neighbours first (np.take on the flattened image: faster than 2-D fancy indexing),
    # then convert: converting the whole image costs more than the sample
    flat = image.reshape(h * w, -1)
    r0, r1 = v0 * w, v1 * w

    def px(idx):
        return np.take(flat, idx, axis=0).astype(np.float32)

    top = px(r0 + u0) * (1 - du) + px(r0 + u1) * du
    bot = px(r1 + u0) * (1 - du) + px(r1 + u1) * du
    return (top * (1 - dv) + bot * dv).astype(np.float32)


def reduced_position(uv: np.ndarray, full_hw: tuple[int, int], small_hw: tuple[int, int]) -> np.ndarray:
    """Full-size pixel positions (pixel centres at integers) -> the same points in an image of
    ``small_hw`` covering the same view: centre-aligned, (u + 0.5) * w_small / w - 0.5."""
    sy, sx = small_hw[0] / full_hw[0], small_hw[1] / full_hw[1]
    return np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1)


def sample_colours(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M,3) float32 colours of an (H,W,3) uint8 image at (M,2) pixel positions: the bilinear sample of
    :func:`bilinear_sample` (positions clamped to the image) done by ``cv2.remap`` in one pass, which
    quantises the sub-pixel position to 1/32 pixel and rounds the colour to an integer (within 0.5 of
    the exact bilinear value on a smooth image; tests/test_model_fusion_speed.py)."""
    import cv2

    h, w = image.shape[:2]
    if len(uv) == 0:
        return np.zeros((0, image.shape[2]), np.float32)
    mx = np.clip(uv[:, 0], 0, w - 1).astype(np.float32)[None]
    my = np.clip(uv[:, 1], 0, h - 1).astype(np.float32)[None]
    out = cv2.remap(np.ascontiguousarray(image), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(uv), -1).astype(np.float32)


_POOL: tuple[int, ThreadPoolExecutor] | None = None


def _decode_pool() -> ThreadPoolExecutor:
    """The process's JPEG decode threads (made again in a forked child, whose copy has no threads)."""
    global _POOL
    if _POOL is None or _POOL[0] != os.getpid():
        _POOL = (os.getpid(), ThreadPoolExecutor(DECODE_THREADS, thread_name_prefix="occmodel-decode"))
    return _POOL[1]


def _start_decodes(views: dict, channels: Sequence[str], reduction: int) -> dict:
    """``{channel: future of its image at 1/reduction}`` on the decode threads, when several cameras at
    a reduced size are decoded (else ``{}``: decoded on demand in :func:`paint`)."""
    if len(channels) < 2 or reduction == 1:
        return {}
    pool = _decode_pool()
    return {ch: pool.submit(views[ch].reduced, reduction) for ch in channels}


def paint(views: dict, choice: "CameraChoice", cameras: Sequence[str], reduction: int = 1,
          decodes: dict | None = None) -> np.ndarray:
    """(M,3) float32 RGB 0..255 of each point from the camera ``choice`` picked (0 where none): each
    image bilinearly sampled at the point's position, at 1/``reduction`` size (:func:`sample_colours`).
    Only the cameras that paint some point are decoded, on ``DECODE_THREADS`` threads when there are
    several; ``decodes``: decodes already started (:func:`_start_decodes`)."""
    rgb = np.zeros((len(choice.camera), 3), np.float32)
    per_camera = np.bincount(choice.camera + 1, minlength=len(cameras) + 1)
    used = [(ci, ch) for ci, ch in enumerate(cameras) if per_camera[ci + 1]]
    if not used:
        return rgb
    decodes = dict(decodes or {})
    missing = [ch for _, ch in used if ch not in decodes]
    decodes.update(_start_decodes(views, missing, reduction))
    # the points of each camera, by one stable sort instead of one scan of all points per camera
    order = np.argsort(choice.camera, kind="stable")
    first = np.concatenate([[0], np.cumsum(per_camera)])
    for ci, ch in used:
        image = decodes[ch].result() if ch in decodes else views[ch].reduced(reduction)
        rows = order[first[ci + 1]:first[ci + 2]]
        uv = choice.uv[rows]
        if reduction > 1:
            uv = reduced_position(uv, views[ch].image_hw, image.shape[:2])
        rgb[rows] = sample_colours(image, uv)
    return rgb


def sample_feature_maps(maps: Sequence[torch.Tensor], uv: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """Sample each (C,H_i,W_i) map bilinearly at the image pixel positions ``uv`` scaled to the map."""
    h, w = image_hw
    out = []
    for fm in maps:
        hi, wi = fm.shape[-2:]
        # pixel centre convention of grid_sample(align_corners=False): x_norm = (2u+1)/W - 1 in map pixels
        us = (uv[:, 0] + 0.5) * (wi / w) - 0.5
        vs = (uv[:, 1] + 0.5) * (hi / h) - 0.5
        grid = torch.from_numpy(
            np.stack([(2 * us + 1) / wi - 1, (2 * vs + 1) / hi - 1], -1).astype(np.float32)
        ).view(1, 1, -1, 2).to(fm.device)  # sampled where the encoder ran (a GPU's maps stay there)
        s = F.grid_sample(fm[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
        out.append(s[0, :, 0].T.cpu().numpy())  # one device -> host copy of the sampled rows only
    return np.concatenate(out, axis=1) if out else np.zeros((len(uv), 0), np.float32)


def voxel_groups(ijk: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-grid voxel indices (M,3) -> (coords (N,3) int64 of the distinct voxels in x,y,z order, the
    group of each point (M,) int64, points per voxel (N,)): ``np.unique`` of the linear index, by one
    count over the grid's cells instead of a sort."""
    X, Y, Z = geometry.GRID_SHAPE
    lin = (ijk[:, 0] * Y + ijk[:, 1]) * Z + ijk[:, 2]
    per_cell = np.bincount(lin, minlength=X * Y * Z)
    uniq = np.flatnonzero(per_cell)
    slot = np.zeros(X * Y * Z, np.int64)
    slot[uniq] = np.arange(len(uniq))
    coords = np.stack([uniq // (Y * Z), (uniq // Z) % Y, uniq % Z], axis=1).astype(np.int64)
    return coords, slot[lin], per_cell[uniq]


def group_mean(inv: np.ndarray, counts: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(N,C) float32 mean of ``values`` (M,C) per group (``voxel_groups``): one weighted bincount per
    channel, the same float64 sums in the same order as np.add.at, several times faster."""
    sums = np.stack([np.bincount(inv, weights=values[:, c], minlength=len(counts))
                     for c in range(values.shape[1])], axis=1) if values.shape[1] else np.zeros((len(counts), 0))
    return (sums / counts[:, None]).astype(np.float32)


CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
FRONT_ONLY = ("CAM_FRONT",)


def input_channels(cameras: Sequence[str] = FRONT_ONLY, sweeps: int = 1) -> int:
    """Base feature channels of a fusion setting (image-encoder channels come on top).

    Front-only (the paper): R, G, B, intensity; points outside CAM_FRONT are dropped.
    Several cameras: + a "painted" flag (1 when a camera coloured the point, 0 when none saw it), because
    every in-grid point is kept. Several sweeps: + the point's time lag behind the keyframe in seconds.
    """
    return BASE_CHANNELS + (0 if tuple(cameras) == FRONT_ONLY else 1) + (1 if sweeps > 1 else 0)


@dataclass(frozen=True)
class CameraChoice:
    """For each of M points: the camera that paints it (index into the cameras, -1 = none) and where."""

    camera: np.ndarray  # (M,) int64
    uv: np.ndarray  # (M,2) float64 pixel position in that camera (undefined where camera == -1)


def _products_t(xyz: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``(xyz @ m).T`` as a C-contiguous (K, N) float32 array, on torch's threads where usable (the
    reasons of ``geometry.points_matmul``), else numpy's."""
    a = np.ascontiguousarray(xyz, dtype=np.float32)
    b = np.ascontiguousarray(m.T, dtype=np.float32)
    if geometry._TORCH_POOL_USABLE and not getattr(geometry._LOCAL, "numpy", False):
        return (torch.from_numpy(b) @ torch.from_numpy(a).T).numpy()
    return b @ a.T


@dataclass
class _Projections:
    """Every point in every camera: (C,M) float32 pixel positions and whether the camera sees it."""

    u: np.ndarray
    v: np.ndarray
    seen: np.ndarray  # (C,M) bool: where geometry.project_to_image keeps the point
    K: np.ndarray  # (C,3,3)


def _project_all(xyz_ego: np.ndarray, frame, cameras: Sequence[str], min_depth: float = 1.0) -> _Projections:
    views, mats = [], []
    for channel in cameras:
        view = frame.cameras.get(channel)
        if view is None:
            raise ValueError(f"frame {frame.sample_token} has no {channel}; the model needs {', '.join(cameras)}")
        views.append(view)
        chain = geometry.invert(view.cam_to_ego) @ geometry.invert(view.ego_to_global) @ frame.ego_to_global_lidar
        P = np.eye(4)
        P[:3, :3] = np.asarray(view.intrinsics, np.float64)
        mats.append((P @ chain)[:3])  # ego (keyframe LiDAR time) -> homogeneous pixel (u w, v w, w)
    n = len(views)
    K = np.stack([np.asarray(view.intrinsics, np.float64) for view in views])
    # rows grouped by coordinate: [u w] of every camera, then [v w], then [w]; the translation is added
    # in float64 before the product (centred on the points' mean) so float32 keeps its precision
    order = [3 * ci + k for k in range(3) for ci in range(n)]
    A = np.concatenate([T[:, :3].T for T in mats], axis=1)[:, order]
    centre = xyz_ego.mean(axis=0) if len(xyz_ego) else np.zeros(3)
    b = (np.concatenate([T[:, 3] for T in mats])[order] + centre @ A).astype(np.float32)
    proj = _products_t(xyz_ego - centre, A)
    proj += b[:, None]
    uw, vw, w = proj[:n], proj[n:2 * n], proj[2 * n:]
    hw = np.array([view.image_hw for view in views], np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = np.float32(1.0) / w
        u, v = uw * inv, vw * inv
        seen = (w > min_depth) & (u > 1) & (u < _col(hw[:, 1] - 1)) & (v > 1) & (v < _col(hw[:, 0] - 1))
    return _Projections(u, v, seen, K)


def _col(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, np.float32)[:, None]


def _pick(p: _Projections) -> CameraChoice:
    n, m = p.seen.shape
    with np.errstate(invalid="ignore", over="ignore"):
        off = np.square((p.u - _col(p.K[:, 0, 2])) * _col(1.0 / p.K[:, 0, 0]))
        off += np.square((p.v - _col(p.K[:, 1, 2])) * _col(1.0 / p.K[:, 1, 1]))
    off[~p.seen] = np.inf
    best = np.argmin(off, axis=0) if n > 1 else np.zeros(m, np.int64)
    hit = np.flatnonzero(p.seen[best, np.arange(m)])
    cam = np.full(m, -1, np.int64)
    cam[hit] = best[hit]
    uv = np.zeros((m, 2))
    uv[hit, 0] = p.u[best[hit], hit]
    uv[hit, 1] = p.v[best[hit], hit]
    return CameraChoice(cam, uv)


def lidar_points(frame, sweeps: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keyframe's LiDAR points in the ego frame at the keyframe's LiDAR time, with the previous
    ``sweeps - 1`` sweeps motion-compensated into it through the global frame (the standard nuScenes
    multi-sweep input, ``Frame.multisweep``; read the frame with ``sweeps=N-1``). Returns (xyz (M,3) float64, intensity (M,) float32, time lag (M,) float32 s)."""
    if sweeps <= 1:
        return frame.points_ego(), frame.points[:, 3].astype(np.float32), np.zeros(len(frame.points), np.float32)
    ms = frame.multisweep(sweeps)
    return ms.xyz, ms.intensity.astype(np.float32), ms.time_lag.astype(np.float32)


def fuse(
    frame,
    image_features: ImageFeatureExtractor | None = None,
    cameras: Sequence[str] = FRONT_ONLY,
    sweeps: int = 1,
) -> FusedInput:
    """Paint the frame's LiDAR with its cameras and voxelise it (see the module docstring).

    Front-only (``cameras=("CAM_FRONT",)``, the paper): only points inside CAM_FRONT are kept.
    With several cameras every in-grid point is kept: a point no camera sees gets the "no colour"
    features R = G = B = 0 after normalisation (the ImageNet mean colour, so it carries no colour
    signal) and painted flag 0. Image features (front-only) are sampled from CAM_FRONT.
    """
    cameras = tuple(cameras)
    front_only = cameras == FRONT_ONLY
    extra = sum(image_features.out_channels) if image_features is not None else 0
    channels = input_channels(cameras, sweeps) + extra
    if frame.points is None or len(frame.points) == 0:
        return FusedInput.empty(channels)
    xyz, intensity, lag = lidar_points(frame, sweeps)
    proj = _project_all(xyz, frame, cameras)
    reduction = 1 if front_only else PAINT_REDUCTION
    # decoding starts now, on the decode threads, for every camera that sees a point (in practice the ones
    # that paint one: a camera sees a point and is nearer its centre than all others for none of them
    # only where fields of view nest); the camera choice and the voxel grouping run meanwhile
    sees = proj.seen.any(axis=1)
    decodes = _start_decodes(frame.cameras, [ch for ch, s in zip(cameras, sees) if s], reduction)
    choice = _pick(proj)
    del proj
    painted = choice.camera >= 0
    n_in_image = int(painted.sum())
    # only the points that are kept are painted and averaged: in the grid (and, front-only, in the image)
    ijk, inside = geometry.points_to_voxels(xyz)
    rows = np.flatnonzero(inside & painted if front_only else inside)
    if len(rows) == 0:
        return FusedInput(np.zeros((0, 3), np.int64), np.zeros((0, channels), np.float32),
                          np.zeros((0, 3), np.uint8), n_in_image)
    painted = painted[rows]
    choice = CameraChoice(choice.camera[rows], choice.uv[rows])
    coords, inv, counts = voxel_groups(ijk[rows])
    rgb = paint(frame.cameras, choice, cameras, reduction, decodes=decodes)
    # per-point values whose voxel means the features are made of; the normalisation is affine, so it is
    # applied to the means (7k voxels, not 90k points): the same numbers up to float rounding
    raw = [rgb, intensity[rows, None]]
    if not front_only:
        raw.append(painted.astype(np.float32)[:, None])
    if sweeps > 1:
        raw.append(lag[rows, None])
    if image_features is not None:
        if not front_only:
            raise ValueError("image features are only defined for the front-only input")
        maps = image_features(frame.image)
        raw.append(sample_feature_maps(maps, choice.uv, frame.image.shape[:2]))
    means = group_mean(inv, counts, np.concatenate(raw, axis=1))
    mean_rgb, rest = means[:, :3], means[:, 3:]
    # R, G, B: 0 for a point no camera painted (its rgb is 0 too), so a voxel's mean of the normalised
    # colour is (mean rgb / 255 - share painted * RGB_MEAN) / RGB_STD
    share = rest[:, 1:2] if not front_only else np.float32(1.0)
    feats = [((mean_rgb / 255.0 - share * RGB_MEAN) / RGB_STD).astype(np.float32),
             ((rest[:, :1] / 255.0 - INTENSITY_MEAN) / INTENSITY_STD).astype(np.float32), rest[:, 1:]]
    colour = np.clip(np.rint(mean_rgb), 0, 255).astype(np.uint8)
    return FusedInput(coords, np.ascontiguousarray(np.concatenate(feats, axis=1), np.float32), colour, n_in_image)


class TinyImageEncoder(torch.nn.Module):
    """A small torchvision-free 2D CNN giving 3 maps at 1/4, 1/8, 1/16 of the image (an example of the
    protocol; untrained unless ``weights`` names a local safetensors file of its state dict)."""

    def __init__(self, channels: Sequence[int] = (8, 16, 32), weights: str | Path | None = None):
        super().__init__()
        self.out_channels = tuple(channels)
        cin = [channels[0], *channels[:-1]]  # the stem (stride 2) feeds stage 0; stages halve again
        self.stem = torch.nn.Sequential(torch.nn.Conv2d(3, channels[0], 3, 2, 1), torch.nn.ReLU())
        self.stages = torch.nn.ModuleList(
            torch.nn.Sequential(torch.nn.Conv2d(cin[i], channels[i], 3, 2, 1), torch.nn.ReLU()) for i in range(3)
        )
        if weights is not None:
            from safetensors.torch import load_file

            path = Path(weights)
            if not path.is_file():
                raise FileNotFoundError(f"image encoder weights {weights} not found")
            self.load_state_dict(load_file(str(path)))
        self.eval()

    @torch.no_grad()
    def __call__(self, image: np.ndarray) -> list[torch.Tensor]:
        x = torch.from_numpy(((image.astype(np.float32) / 255.0 - RGB_MEAN) / RGB_STD).transpose(2, 0, 1).copy())
        # the encoder travels with the model (to a GPU under --device cuda): its input goes where its weights are
        x = self.stem(x[None].to(self.stem[0].weight.device))
        maps = []
        for stage in self.stages:
            x = stage(x)
            maps.append(x[0])
        return maps
