"""The model's input: LiDAR points painted with CAM_FRONT colour, voxelised on the Occ3D grid.

Steps (Sze & Kunze, Sec. III-A): project the sweep into CAM_FRONT with the devkit chain, sample RGB
bilinearly at every projected point, keep only the points inside the image, lift them to the ego
frame at the LiDAR timestamp (the GT frame), voxelise at 0.4 m, average the features per voxel.

Feature normalisation (fixed constants, so train and inference agree without dataset statistics):
- RGB: ``rgb/255`` then standardised with the ImageNet mean/std (``RGB_MEAN``, ``RGB_STD``);
- intensity: ``intensity/255`` (nuScenes stores 0..255; the synthetic set writes the same range),
  then standardised with ``INTENSITY_MEAN``/``INTENSITY_STD`` (rough nuScenes values).
Optional image features (off by default; the paper's ablation found no gain): any callable
``image (H,W,3) uint8 -> 3 feature maps (C_i,H_i,W_i)`` is sampled at the same projected points with
coordinates scaled to each map, and its channels are appended after the 4 base features.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from occmodel import geometry

RGB_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
RGB_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
INTENSITY_MEAN = np.float32(0.1)
INTENSITY_STD = np.float32(0.15)
BASE_CHANNELS = 4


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
    img = image.astype(np.float32, copy=False)
    top = img[v0, u0] * (1 - du) + img[v0, u1] * du
    bot = img[v1, u0] * (1 - du) + img[v1, u1] * du
    return (top * (1 - dv) + bot * dv).astype(np.float32)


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
        ).view(1, 1, -1, 2)
        s = F.grid_sample(fm[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
        out.append(s[0, :, 0].T.numpy())
    return np.concatenate(out, axis=1) if out else np.zeros((len(uv), 0), np.float32)


def normalise_features(rgb: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """(M,3) float RGB 0..255 and (M,) intensity 0..255 -> (M,4) float32 normalised features."""
    rgbn = (rgb / 255.0 - RGB_MEAN) / RGB_STD
    inten = (np.asarray(intensity, np.float32) / 255.0 - INTENSITY_MEAN) / INTENSITY_STD
    return np.concatenate([rgbn, inten[:, None]], axis=1).astype(np.float32)


def voxel_mean(ijk: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Average ``values`` (M,C) over points sharing a voxel. Returns (coords (N,3) int64, means (N,C))."""
    if len(ijk) == 0:
        return np.zeros((0, 3), np.int64), np.zeros((0, values.shape[1]), np.float32)
    X, Y, Z = geometry.GRID_SHAPE
    lin = (ijk[:, 0] * Y + ijk[:, 1]) * Z + ijk[:, 2]
    uniq, inv = np.unique(lin, return_inverse=True)
    counts = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    sums = np.zeros((len(uniq), values.shape[1]), np.float64)
    np.add.at(sums, inv, values.astype(np.float64))
    coords = np.stack([uniq // (Y * Z), (uniq // Z) % Y, uniq % Z], axis=1).astype(np.int64)
    return coords, (sums / counts[:, None]).astype(np.float32)


def fuse(frame, image_features: ImageFeatureExtractor | None = None) -> FusedInput:
    """Paint the frame's LiDAR sweep with CAM_FRONT and voxelise it (see the module docstring)."""
    extra = sum(image_features.out_channels) if image_features is not None else 0
    if frame.points is None or len(frame.points) == 0 or frame.image is None or frame.image.size == 0:
        return FusedInput.empty(BASE_CHANNELS + extra)
    proj = frame.project_lidar()
    if len(proj.index) == 0:
        return FusedInput.empty(BASE_CHANNELS + extra)
    rgb = bilinear_sample(frame.image, proj.uv)
    intensity = frame.points[proj.index, 3]
    xyz = geometry.transform_points(frame.lidar_to_ego, frame.points[proj.index, :3])
    ijk, inside = geometry.points_to_voxels(xyz)
    feats = normalise_features(rgb, intensity)
    if image_features is not None:
        maps = image_features(frame.image)
        feats = np.concatenate([feats, sample_feature_maps(maps, proj.uv, frame.image.shape[:2])], axis=1)
    values = np.concatenate([feats, rgb], axis=1)[inside]
    coords, means = voxel_mean(ijk[inside], values)
    colour = np.clip(np.rint(means[:, -3:]), 0, 255).astype(np.uint8)
    return FusedInput(coords, means[:, :-3].copy(), colour, int(len(proj.index)))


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
        x = self.stem(x[None])
        maps = []
        for stage in self.stages:
            x = stage(x)
            maps.append(x[0])
        return maps
