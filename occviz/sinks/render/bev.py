"""BEV panels: the viewer's top-down pictures (``occviz.layers.bev_image``: the topmost non-free
class of each column, ego +x up, +y left), the same from a voxel list, and their fit to a square
panel. A BEV panel's camera is ``camera.bev_camera`` (orthographic)."""

from __future__ import annotations

import cv2
import numpy as np

from occmodel import geometry
from occviz.layers.frame import bev_image  # noqa: F401  (re-exported: dense labels -> BEV picture)

EMPTY = 30  # the grey of an empty column, as bev_image draws it


def bev_from_voxels(ijk: np.ndarray, colors: np.ndarray, shape=geometry.GRID_SHAPE, scale: int = 2) -> np.ndarray:
    """(N,3) voxel indices on the grid + (N,3) colours -> the colour of the topmost voxel of each
    column, oriented and scaled as ``bev_image`` (for sets without labels, such as the errors)."""
    nx, ny = shape[0], shape[1]
    img = np.full((nx, ny, 3), EMPTY, np.uint8)
    ijk = np.asarray(ijk, np.int64).reshape(-1, 3)
    inside = (ijk[:, 0] >= 0) & (ijk[:, 0] < nx) & (ijk[:, 1] >= 0) & (ijk[:, 1] < ny)
    ijk, colors = ijk[inside], np.asarray(colors, np.uint8).reshape(-1, 3)[inside]
    if len(ijk):
        order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))  # by column, then height: the last wins
        img[ijk[order, 0], ijk[order, 1]] = colors[order]
    img = img[::-1, ::-1]
    return np.ascontiguousarray(np.repeat(np.repeat(img, scale, 0), scale, 1))


def fit_bev(image: np.ndarray, side: int) -> np.ndarray:
    """A BEV picture of any scale -> (side, side, 3), nearest-neighbour (cells stay crisp)."""
    interp = cv2.INTER_NEAREST if side >= image.shape[0] else cv2.INTER_AREA
    return cv2.resize(np.ascontiguousarray(image), (side, side), interpolation=interp)
