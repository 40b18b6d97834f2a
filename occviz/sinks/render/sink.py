"""FrameLayers -> pictures: the sink ``occviz render`` puts behind the pipeline.

Each keyframe the pipeline describes becomes one composed picture (``compose``) added to the output
(``video.Output``: an MP4, one PNG or a folder of PNGs, with its sidecar); the camera panels show the
image, its LiDAR projection or an overlay of the prediction / errors, as the viewer draws them."""

from __future__ import annotations

import time

import cv2
import numpy as np

from occviz.layers import names
from occviz.sinks.render.camera import CameraSpec
from occviz.sinks.render.compose import compose, frame_from_layers, sidecar_frame

OVERLAYS = ("lidar", "pred", "errors", "none")


def draw_lidar(image: np.ndarray, positions: np.ndarray, colors: np.ndarray, radius: int = 2) -> np.ndarray:
    """The camera's projected LiDAR points (pixels of its image, the viewer's devkit-chain projection)
    drawn as filled dots in their depth colours, farthest first so nearer points stay on top."""
    out = np.ascontiguousarray(image.copy())
    if len(positions) == 0:
        return out
    px = np.rint(positions[:, :2]).astype(np.int32)
    for (u, v), c in zip(px[::-1], colors[::-1]):  # the viewer sorts nearest first
        cv2.circle(out, (int(u), int(v)), radius, tuple(int(x) for x in c), -1, lineType=cv2.LINE_8)
    return out


class RenderSink:
    """``log_frame(layers)`` composes and adds one picture per keyframe to ``output``; ``count`` is the
    number of keyframes to come (the orbit's angle runs over it)."""

    def __init__(self, output, size: tuple[int, int], camera: CameraSpec, overlay: str = "lidar", count: int = 1):
        if overlay not in OVERLAYS:
            raise ValueError(f"unknown overlay {overlay!r}")
        self.output, self.size, self.camera, self.overlay, self.count = output, size, camera, overlay, count
        self.frames = 0
        self.seconds = {"draw": 0.0, "write": 0.0}  # composing pictures; encoding and writing them

    def log_frame(self, layers, rank: int | None = None) -> None:
        t0 = time.perf_counter()
        image = names.overlay(self.overlay) if self.overlay in names.CAMERA_OVERLAYS else names.CAMERA
        frame = frame_from_layers(layers, camera_image=image, rayiou=layers.scalars.get(names.rayiou_metric()))
        if self.overlay == "lidar":
            for channel, view in frame.cameras.items():
                pts = layers.cameras[channel].lidar_2d
                view.image = draw_lidar(view.image, pts.positions, pts.colors, radius=max(1, round(view.image.shape[1] / 640)))
        picture, panels = compose(frame, self.size, self.camera, self.frames, self.count)
        t1 = time.perf_counter()
        self.output.add(picture, sidecar_frame(frame, panels))
        self.seconds["draw"] += t1 - t0
        self.seconds["write"] += time.perf_counter() - t1
        self.frames += 1

    def log_summary(self, markdown: str) -> None:
        """Pictures carry their scores in the strip; a summary document has no place in them."""

    def close(self) -> None:
        """The output is committed by its own context manager (atomically)."""
