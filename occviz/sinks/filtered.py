"""A sink wrapper that records only some voxel layers, and pred / GT / errors inside a visibility mask.

Sessions use it to make a Rerun recording show what the session asks for (its ``layers`` and
``mask_mode``), with the same meaning as the Viser app's checkboxes and mask modes.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Iterable

import numpy as np

from occviz.layers import FrameLayers, Voxels

MASK_MODES = ("all", "camera-visible", "LiDAR-visible")


def is_masked(name: str) -> bool:
    """Layers a mask mode applies to: pred, GT and errors. The mask layers already are "GT inside a
    mask", and the model's input and decoder levels are not scored against GT."""
    return name in ("pred", "gt") or name.startswith("errors/")


def in_mask(v: Voxels, mask: np.ndarray) -> Voxels:
    """The voxels of ``v`` (finest grid) whose cell is True in the (200,200,16) ``mask``."""
    keep = mask[v.indices[:, 0], v.indices[:, 1], v.indices[:, 2]] if len(v) else np.zeros(0, bool)
    return Voxels(v.indices[keep], v.size, v.colors[keep], None if v.labels is None else v.labels[keep])


class FilteredSink:
    """``FilteredSink(sink, keep, mask_mode, load_gt)``: forwards frames to ``sink`` with only the voxel
    layers ``keep`` accepts (a predicate on the layer name; None = all), and with pred / GT / errors
    cut to the camera- or LiDAR-visible mask. ``load_gt(layers)`` returns the frame's
    ``OccupancyGT`` (or None: then the frame is not cut)."""

    def __init__(self, sink, keep: Callable[[str], bool] | None = None, mask_mode: str = "all",
                 load_gt: Callable[[FrameLayers], object] | None = None):
        if mask_mode not in MASK_MODES:
            raise ValueError(f"unknown mask mode {mask_mode!r}; expected one of: {', '.join(MASK_MODES)}")
        if mask_mode != "all" and load_gt is None:
            raise ValueError("a mask mode needs load_gt to read the frame's visibility masks")
        self.sink, self.keep, self.mask_mode, self.load_gt = sink, keep, mask_mode, load_gt

    def filter(self, layers: FrameLayers) -> FrameLayers:
        voxels = {k: v for k, v in layers.voxels.items() if self.keep is None or self.keep(k)}
        if self.mask_mode != "all":
            gt = self.load_gt(layers)
            if gt is not None:
                mask = np.asarray(gt.mask_camera if self.mask_mode == "camera-visible" else gt.mask_lidar, bool)
                voxels = {k: (in_mask(v, mask) if is_masked(k) else v) for k, v in voxels.items()}
        return dataclasses.replace(layers, voxels=voxels)

    def log_frame(self, layers: FrameLayers, rank: int | None = None) -> None:
        self.sink.log_frame(self.filter(layers), rank)

    def log_summary(self, markdown: str) -> None:
        self.sink.log_summary(markdown)

    def close(self) -> None:
        self.sink.close()


def layer_predicate(names: Iterable[str] | None) -> Callable[[str], bool] | None:
    """Layer selection -> predicate. Names are layer names ("gt", "errors/fp", "levels/0/kept") or the
    groups "errors", "levels", "all"; None or "all" keeps everything."""
    if names is None:
        return None
    names = set(names)
    if "all" in names:
        return None

    def keep(layer: str) -> bool:
        return layer in names or layer.split("/")[0] in names

    return keep
