"""Offline rendering for ``occviz render``: pictures and videos with no display, OpenGL, GPU or browser.

- ``camera``: virtual cameras (presets chase / top / orbit, explicit eye / look-at / fov) and the
  BEV panels' orthographic camera;
- ``raster``: the CPU voxel rasterizer (shaded cubes, culled faces, per-pixel z-buffer);
- ``bev``: BEV pictures fitted to square panels;
- ``compose``: one keyframe's picture (cameras 2x3, 3D views, BEV, strip) and its panel descriptions;
- ``video``: the MP4 / PNG / PNG-folder outputs and their sidecar JSON, all written atomically.

A render loop::

    spec = camera_spec(preset, eye, look_at, fov)          # DataError on bad options
    size = parse_size(size_text, even=path.endswith(".mp4"))
    with open_output(path, size, fps) as out:
        for n, layers in enumerate(keyframes):
            frame = frame_from_layers(layers, camera_image="camera")
            picture, panels = compose(frame, size, spec, n, len(keyframes))
            out.add(picture, sidecar_frame(frame, panels))
"""

from occviz.sinks.render.camera import PRESETS, Camera, CameraSpec, bev_camera, camera_spec, parse_vec3
from occviz.sinks.render.compose import (DEFAULT_SIZE, CameraView, RenderFrame, compose, frame_from_layers, layout,
                                         parse_size, sidecar_frame)
from occviz.sinks.render.raster import render_voxels
from occviz.sinks.render.video import KEYFRAME_FPS, Mp4Writer, Output, open_output, sidecar_path, write_png

__all__ = [
    "PRESETS", "Camera", "CameraSpec", "bev_camera", "camera_spec", "parse_vec3",
    "DEFAULT_SIZE", "CameraView", "RenderFrame", "compose", "frame_from_layers", "layout", "parse_size", "sidecar_frame",
    "render_voxels", "KEYFRAME_FPS", "Mp4Writer", "Output", "open_output", "sidecar_path", "write_png",
]
