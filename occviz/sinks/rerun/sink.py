"""FrameLayers -> Rerun entities.

Every path is built by ``occviz.layers.names`` (its ``ENTITY_TEMPLATES`` is the list, the README's
table documents it): layer ids map to paths one to one, voxel layers under ``world/ego/occ/``, each
camera's image, LiDAR and overlays under its ``world/ego/<cam>/``, everything else (bev/*,
metrics/*, summary) at the root.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from occmodel import geometry
from occmodel.runtime.errors import DataError
from occviz.layers import names
from occviz.layers.frame import CameraLayers, FrameLayers, Voxels
from occviz.layers.names import OCC, camera_path  # noqa: F401 (importable from here)

# What a stored image file starts with -> its media type (anything else is re-encoded from the pixels).
MAGIC = {b"\xff\xd8\xff": "image/jpeg", b"\x89PNG\r\n\x1a\n": "image/png"}


def _jpeg(rgb: np.ndarray, quality: int = 85) -> rr.EncodedImage:
    # cvtColor: ~0.6 ms for 1600x900; a reversed-channel copy took ~9 ms, twice the encode itself
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")


def camera_image(cam: CameraLayers) -> rr.EncodedImage:
    """The camera's image file as stored: six cameras a frame, re-encoding each would cost time and
    lose quality; a camera without its file (built by hand) is encoded from its pixels."""
    # Decoded first all the same: the reader then refuses, in one line naming the file, an image that
    # is unreadable or not the size its calibration is for, rather than it going into the recording.
    cam.image  # noqa: B018 (the decode is the check)
    data = cam.encoded()
    if data:
        for magic, media_type in MAGIC.items():
            if data.startswith(magic):
                return rr.EncodedImage(contents=data, media_type=media_type)
    return _jpeg(cam.image)


def _transform(T: np.ndarray) -> rr.Transform3D:
    w, x, y, z = geometry.matrix_to_quat(T[:3, :3])
    return rr.Transform3D(translation=T[:3, 3], quaternion=rr.Quaternion(xyzw=[x, y, z, w]))


def voxel_grid(v: Voxels) -> rr.VoxelGridMap:
    # One VoxelGridMap per set: indices + one cell size + the grid's corner. Measured against
    # Points3D and Boxes3D (README, "Why VoxelGridMap"): smaller files and faster logging.
    return rr.VoxelGridMap(v.indices, v.size, colors=v.colors, translation=geometry.GRID_MIN)


class RerunSink:
    """Streams frames to one Rerun recording: spawned viewer, web viewer, or an .rrd file."""

    def __init__(self, recording: rr.RecordingStream, file: "RecordingFile | None" = None):
        self.rec, self.file = recording, file
        self.rec.log(names.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._optional: set[str] = set()  # paths of layers a frame may lack (boxes, arrows), logged last frame
        self._now: set[str] = set()

    def _log_optional(self, path: str, archetype) -> None:
        """Log a layer that some frames lack; ``log_frame`` clears it on the frames that do."""
        self.rec.log(path, archetype)
        self._now.add(path)

    def _clear_stale(self) -> None:
        for path in sorted(self._optional - self._now):
            self.rec.log(path, rr.Clear(recursive=False))
        self._optional, self._now = self._now, set()

    # --- one function per thing logged ----------------------------------------------------
    def log_time(self, layers: FrameLayers, rank: int | None = None) -> None:
        self.rec.set_time("frame", sequence=layers.index)
        self.rec.set_time("timestamp", timestamp=np.datetime64(int(layers.timestamp_us), "us"))
        if rank is not None:
            self.rec.set_time("rank", sequence=rank)

    def log_ego(self, layers: FrameLayers) -> None:
        self.rec.log(names.EGO, _transform(layers.ego_to_global))

    def log_camera(self, cam: CameraLayers, boxes_on: bool = True) -> None:
        path = camera_path(cam.channel)
        h, w = cam.image_hw
        self.rec.log(path, _transform(cam.cam_to_ego))
        self.rec.log(path, rr.Pinhole(image_from_camera=cam.intrinsics, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=2.0))
        self.rec.log(names.camera_entity(cam.channel, names.IMAGE), camera_image(cam))
        self.rec.log(names.camera_entity(cam.channel, names.LIDAR_POINTS), rr.Points2D(cam.lidar_2d.positions, colors=cam.lidar_2d.colors, radii=2.0))
        for name, img in cam.overlays.items():
            self.rec.log(names.camera_entity(cam.channel, name), _jpeg(img))
        lines = cam.lines.get(names.BOXES)
        if boxes_on and lines is not None:
            self._log_optional(names.camera_entity(cam.channel, names.BOXES),
                               rr.LineStrips2D(lines.segments, colors=lines.colors, radii=rr.Radius.ui_points(1.5)))

    def log_cameras(self, layers: FrameLayers) -> None:
        for cam in layers.cameras.values():
            self.log_camera(cam, layers.boxes is not None)

    def log_lidar(self, layers: FrameLayers) -> None:
        self.rec.log(names.LIDAR, rr.Points3D(layers.lidar_3d.positions, colors=layers.lidar_3d.colors, radii=0.04))

    def log_voxels(self, layers: FrameLayers) -> None:
        for name, v in layers.voxels.items():
            self.rec.log(names.voxel_path(name), voxel_grid(v))

    def log_points(self, layers: FrameLayers) -> None:
        for name, pts in layers.points.items():
            self.rec.log(names.points_path(name), rr.Points3D(pts.positions, colors=pts.colors, radii=0.06))

    def log_boxes(self, layers: FrameLayers) -> None:
        """The 3D boxes (class colours, category + instance labels) and their velocity arrows."""
        b = layers.boxes
        if b is None:
            return
        quats = [rr.Quaternion(xyzw=[0.0, 0.0, float(np.sin(y / 2)), float(np.cos(y / 2))]) for y in b.yaws]
        self._log_optional(names.BOXES_PATH, rr.Boxes3D(centers=b.centers, half_sizes=b.sizes / 2, quaternions=quats,
                                                        colors=b.colors, labels=b.labels))
        arrows = b.arrows()
        self._log_optional(names.BOX_VELOCITY_PATH, rr.Arrows3D(origins=arrows.origins, vectors=arrows.vectors, colors=arrows.colors))

    def log_arrows(self, layers: FrameLayers) -> None:
        for name, a in layers.arrows.items():
            self._log_optional(names.points_path(name), rr.Arrows3D(origins=a.origins, vectors=a.vectors, colors=a.colors))

    def log_images(self, layers: FrameLayers) -> None:
        for name, img in layers.images.items():
            self.rec.log(name, _jpeg(img))

    def log_scalars(self, layers: FrameLayers) -> None:
        for name, value in layers.scalars.items():
            self.rec.log(name, rr.Scalars(float(value)))

    def log_frame(self, layers: FrameLayers, rank: int | None = None) -> None:
        self.log_time(layers, rank)
        self.log_ego(layers)
        self.log_cameras(layers)
        self.log_lidar(layers)
        self.log_voxels(layers)
        self.log_points(layers)
        self.log_boxes(layers)
        self.log_arrows(layers)
        self.log_images(layers)
        self.log_scalars(layers)
        self._clear_stale()

    def log_summary(self, markdown: str) -> None:
        self.rec.log(names.SUMMARY, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)

    def close(self) -> None:
        self.rec.flush()
        if self.file is not None:
            self.file.close()
        self.rec.disconnect()


class RecordingFile:
    """A recording's bytes written to ``path`` by this process when it is complete: a full disk is then an
    OSError at the write that found no room, where Rerun's own file sink reports it only as a log line of
    its writer thread and leaves the file short. The encoded recording is held in memory until then (about
    the size of the .rrd); the stream is read once, since Rerun 0.47 closes a binary stream's footer at
    each read."""

    def __init__(self, rec: rr.RecordingStream, path: Path, blueprint=None):
        self.stream = rr.binary_stream(recording=rec)  # before anything is logged
        if blueprint is not None:
            rr.send_blueprint(blueprint, make_active=False, make_default=True, recording=rec)
        self.path = path

    def close(self) -> None:
        data = self.stream.read(flush=True) or b""
        with open(self.path, "wb") as out:
            out.write(data)

    def __enter__(self) -> "RecordingFile":
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is not None:  # abandoned: what was encoded goes nowhere, without Rerun's warning about dropping it
            with contextlib.suppress(Exception):
                self.stream.read(flush=True)


def has_display() -> bool:
    """Can a native viewer window open here? (Linux needs X11 or Wayland.)"""
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_executable() -> str:
    """The viewer binary itself. The ``rerun`` on PATH is a Python wrapper that runs the binary as
    its own child: stopping the wrapper left the binary serving, so we run the binary directly."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    with contextlib.suppress(ImportError):
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.is_file():
            return str(binary)
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def spawn_viewer(port: int = 9876, host: str = "127.0.0.1", timeout_s: float = 20.0) -> str:
    """Start the native viewer with its gRPC server bound to ``host`` (the SDK's own spawn listens on
    every interface) and return the URI to stream to."""
    from occviz.system import children

    # our child, not a detached one: it ends with occviz (the caller waits for the window to close)
    children.spawn([rerun_executable(), "--bind", host, "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.5):
            return f"rerun+http://{host}:{port}/proxy"
        time.sleep(0.2)
    raise DataError(f"the Rerun viewer did not start on {host}:{port} within {timeout_s:.0f} s; try --save FILE.rrd")


def open_recording(name: str, save: Path | None = None, blueprint=None, viewer_uri: str | None = None) -> rr.RecordingStream:
    """A recording to a file (``save``) or to a running viewer (``viewer_uri``)."""
    rec = rr.RecordingStream(application_id="occviz", recording_id=name)
    if save is not None:
        rec.save(str(save), default_blueprint=blueprint)
    elif viewer_uri is not None:
        rec.connect_grpc(viewer_uri, default_blueprint=blueprint)
    return rec
