"""Shapes the voxel-free layers are made of: 3D arrows (box velocities, flow) and 2D line segments
(box wireframes on a camera image)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Arrows:
    """3D arrows in the ego frame: origins (N,3), vectors (N,3) metres, colors (N,3) uint8."""

    origins: np.ndarray
    vectors: np.ndarray
    colors: np.ndarray

    def __len__(self) -> int:
        return len(self.origins)


@dataclass
class Lines2D:
    """Line segments on an image: segments (M,2,2) pixels (column, row) float32, colors (M,3) uint8."""

    segments: np.ndarray
    colors: np.ndarray

    def __len__(self) -> int:
        return len(self.segments)

    @classmethod
    def empty(cls) -> "Lines2D":
        return cls(np.zeros((0, 2, 2), np.float32), np.zeros((0, 3), np.uint8))
