"""A sink wrapper that records only some voxel layers, and pred / GT / errors inside a visibility mask.

Sessions use it to make a Rerun recording show what the session asks for (its ``layers`` and
``mask_mode``), with the same meaning as the Viser app's checkboxes and mask modes: both apply
``occviz.layers.frame.filter_layers`` and the vocabulary of ``occviz.layers.names``.
"""

from __future__ import annotations

from typing import Callable

from occviz.layers.frame import MASK_MODES, FrameLayers, filter_layers, in_mask
from occviz.layers.names import is_masked, layer_predicate

__all__ = ["FilteredSink", "MASK_MODES", "in_mask", "is_masked", "layer_predicate"]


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
        gt = self.load_gt(layers) if self.mask_mode != "all" else None
        return filter_layers(layers, self.keep, self.mask_mode, gt)

    def log_frame(self, layers: FrameLayers, rank: int | None = None) -> None:
        self.sink.log_frame(self.filter(layers), rank)

    def log_summary(self, markdown: str) -> None:
        self.sink.log_summary(markdown)

    def close(self) -> None:
        self.sink.close()
