"""BEV panels: the viewer's top-down pictures (``occviz.layers.bev_image``: the topmost non-free
class of each column, ego +x up, +y left) and their fit to a square panel. A BEV panel's camera is
``camera.bev_camera`` (orthographic)."""

from __future__ import annotations

import cv2
import numpy as np

from occviz.layers.frame import bev_image  # noqa: F401  (re-exported: dense labels -> BEV picture)


def fit_bev(image: np.ndarray, side: int) -> np.ndarray:
    """A BEV picture of any scale -> (side, side, 3), nearest-neighbour (cells stay crisp)."""
    interp = cv2.INTER_NEAREST if side >= image.shape[0] else cv2.INTER_AREA
    return cv2.resize(np.ascontiguousarray(image), (side, side), interpolation=interp)
