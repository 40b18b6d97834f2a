"""What one 3D panel of a rendered picture shows, beside what the rasteriser draws of given voxels with the
camera the picture's JSON sidecar records for that panel (the tests' way to check a panel pixel for pixel)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np


def panel_and_expected(png: Path, panel_name: str, ijk: np.ndarray, colors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the panel's pixels in ``png``, ``ijk`` voxels in ``colors`` drawn with that panel's camera), both RGB."""
    from occviz.sinks.render.camera import Camera
    from occviz.sinks.render.raster import render_voxels

    side = json.loads(png.with_suffix(".json").read_text())
    panel = next(p for p in side["frames"][0]["panels"] if p["name"] == panel_name)
    x, y, w, h = panel["rect"]
    cam = Camera(np.array(panel["K"]), np.array(panel["ego_from_camera"]), (w, h))
    picture = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    return picture[y:y + h, x:x + w], render_voxels(ijk, colors, cam, voxel_size=0.4)
