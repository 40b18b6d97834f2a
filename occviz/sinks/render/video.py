"""Writers for rendered pictures: an H.264 MP4, one PNG, or a folder of PNGs, each with its sidecar.

Everything is atomic (``occmodel.runtime.atomic``'s pattern): written under a hidden ``.partial`` name in
the target's folder and renamed into place only when complete, so an error, Ctrl-C or SIGTERM
(once ``occmodel.terminate`` is installed) leaves nothing behind and an existing target unchanged.

- MP4: H.264 (libx264, yuv420p, ``+faststart``: plays in browsers) through the static ffmpeg inside
  the ``imageio-ffmpeg`` wheel, run as a child that never outlives this process
  (``occviz.system.children``: killed on any error, and by the kernel if this process dies). yuv420p needs
  even sizes: an odd one is refused (``compose.parse_size(..., even=True)``), never rounded, so the
  sidecar's rects always match the pixels. Rate: the keyframe rate, 2 Hz, unless given.
- PNG: one picture (exactly one frame).
- folder: ``<folder>/000000.png, 000001.png, ...`` one per keyframe, the whole folder built under a
  hidden name and renamed at the end; an existing non-empty folder is refused unless ``overwrite``.

Sidecar: ``{"size": [W, H], "frames": [{"sample_token", "timestamp", ..., "panels": [...]}]}``
(the MP4's also has "fps"; a folder's frames also name their "file"). It lies beside the output
with the extension replaced (``out.mp4`` -> ``out.json``, ``pic.png`` -> ``pic.json``), or, for a
folder, inside it as ``frames.json`` (the folder moves as one piece).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path

import cv2
import numpy as np

from occmodel.runtime.atomic import PARTIAL, atomic_path, check_writable, disk_full, full_disk_cause, umask, write_bytes
from occmodel.runtime.errors import DataError, OutputExistsError
from occviz.system import children

KEYFRAME_FPS = 2.0
FOLDER_SIDECAR = "frames.json"


def sidecar_path(path: str | Path) -> Path:
    """Where the sidecar of an MP4 or PNG output goes: the same path with ``.json`` as extension."""
    return Path(path).with_suffix(".json")


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise DataError("could not encode a PNG picture")
    return buf.tobytes()


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """One (H,W,3) uint8 RGB picture -> ``path``, atomically."""
    return write_bytes(path, encode_png(rgb), str(path))


def ffmpeg_exe() -> str:
    try:
        import imageio_ffmpeg
    except ImportError:
        raise DataError("writing MP4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); or write PNGs instead") from None
    return imageio_ffmpeg.get_ffmpeg_exe()


class Mp4Writer:
    """H.264 MP4 of (H,W,3) uint8 RGB pictures, all of ``size``; a context manager: the file appears
    at ``path`` only when the block ends without an error."""

    def __init__(self, path: str | Path, size: tuple[int, int], fps: float = KEYFRAME_FPS, crf: int = 20, preset: str = "veryfast"):
        w, h = int(size[0]), int(size[1])
        if w % 2 or h % 2 or w < 2 or h < 2:
            raise DataError(f"{path}: an H.264 video needs an even width and height; got {w}x{h}")
        if not (0 < float(fps) <= 120):
            raise DataError(f"--fps: expected a rate between 0 and 120 frames per second; got {fps}")
        self.path, self.size, self.fps, self.count = Path(path), (w, h), float(fps), 0
        self._args = (crf, preset)
        self._stack = contextlib.ExitStack()
        self._proc = None

    def __enter__(self) -> "Mp4Writer":
        exe = ffmpeg_exe()
        tmp = self._stack.enter_context(atomic_path(self.path, str(self.path)))
        self._stack.callback(self._kill)  # runs before the temporary file is removed
        self._log = self._stack.enter_context(tempfile.TemporaryFile())
        w, h = self.size
        crf, preset = self._args
        args = [exe, "-hide_banner", "-loglevel", "error", "-nostdin", "-y",
                "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", f"{self.fps:g}", "-i", "pipe:0",
                "-an", "-c:v", "libx264", "-preset", preset, "-crf", str(crf), "-pix_fmt", "yuv420p",
                "-movflags", "+faststart", "-f", "mp4", str(tmp)]
        self._proc = children.spawn(args, stdin=subprocess.PIPE, stdout=self._log, stderr=self._log)
        return self

    def write(self, rgb: np.ndarray) -> None:
        w, h = self.size
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"expected a ({h}, {w}, 3) uint8 picture, got {rgb.shape} {rgb.dtype}")
        try:
            self._proc.stdin.write(np.ascontiguousarray(rgb).tobytes())
        except (BrokenPipeError, OSError):
            raise self._failure("stopped") from None
        self.count += 1

    def _stderr(self) -> str:
        with contextlib.suppress(Exception):
            self._log.seek(0)
            text = self._log.read().decode(errors="replace").strip().splitlines()
            return text[-1] if text else f"exit code {self._proc.poll()}"
        return "unknown error"

    def _failure(self, what: str) -> DataError:
        """The encoder's end as one line: a full disk (its message, or SIGXFSZ: killed at a file-size
        limit) reads as every other writer's full disk."""
        text = self._stderr()
        if self._proc.poll() == -signal.SIGXFSZ:
            return disk_full(str(self.path), OSError(errno.EFBIG, os.strerror(errno.EFBIG)))
        full = full_disk_cause(OSError(text))
        if full is not None:
            return disk_full(str(self.path), full)
        return DataError(f"{self.path}: the video encoder {what}: {text}")

    def _finish(self) -> None:
        """Close the encoder's input and wait for it to write the file (stopped if the wait is interrupted)."""
        self._proc.stdin.close()
        code = children.wait(self._proc)
        if code != 0:
            raise self._failure("failed")
        if self.count == 0:
            raise DataError(f"{self.path}: no frames to write")

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            with contextlib.suppress(Exception):
                self._proc.stdin.close()
            children.stop(self._proc, grace_s=1.0)

    def __exit__(self, et, ev, tb) -> bool:
        if et is None:
            try:
                self._finish()
            except BaseException as e:
                self._stack.__exit__(type(e), e, e.__traceback__)
                raise
        return bool(self._stack.__exit__(et, ev, tb))


class Output:
    """Where ``occviz render`` writes: ``open_output(path, size, fps)`` picks the kind from the path
    (``.mp4``: a video, ``.png``: one picture, anything else: a folder of PNGs). Use as a context
    manager; ``add(picture, frame_entry)`` per keyframe (``frame_entry``: ``compose.sidecar_frame``)."""

    def __init__(self, path: str | Path, size: tuple[int, int], fps: float = KEYFRAME_FPS, overwrite: bool = False):
        self.path, self.size, self.fps, self.overwrite = Path(path), (int(size[0]), int(size[1])), float(fps), overwrite
        suffix = self.path.suffix.lower()
        self.kind = "mp4" if suffix == ".mp4" else "png" if suffix == ".png" else "folder"
        self.frames: list[dict] = []
        self._stack = contextlib.ExitStack()
        if self.kind != "folder":
            check_writable(self.path, str(self.path), example="scene.mp4")
        if self.kind == "mp4":
            self._video = Mp4Writer(self.path, self.size, fps)
        elif self.kind == "folder" and self.path.exists():
            if not self.path.is_dir():
                raise OutputExistsError(f"{self.path}: is a file; give a folder, or a name ending in .mp4 or .png")
            if any(self.path.iterdir()) and not overwrite:
                raise OutputExistsError(f"{self.path}: the folder is not empty; choose another or allow overwriting")

    def sidecar(self) -> dict:
        d = {"size": list(self.size), "frames": self.frames}
        if self.kind == "mp4":
            d = {"size": list(self.size), "fps": self.fps, "frames": self.frames}
        return d

    def __enter__(self) -> "Output":
        if self.kind == "mp4":
            self._stack.enter_context(self._video)
        elif self.kind == "folder":
            parent = self.path.parent if str(self.path.parent) else Path(".")
            parent.mkdir(parents=True, exist_ok=True)
            self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=PARTIAL, dir=parent))
            self._stack.callback(shutil.rmtree, self._tmpdir, True)
        self._picture = None
        return self

    def add(self, picture: np.ndarray, frame: dict) -> None:
        if picture.shape[:2] != (self.size[1], self.size[0]):
            raise ValueError(f"picture {picture.shape[1]}x{picture.shape[0]} != output size {self.size[0]}x{self.size[1]}")
        if self.kind == "mp4":
            self._video.write(picture)
        elif self.kind == "png":
            if self._picture is not None:
                raise DataError(f"{self.path}: a PNG holds one picture; give a folder or an .mp4 for several keyframes")
            self._picture = encode_png(picture)
        else:
            name = f"{len(self.frames):06d}.png"
            (self._tmpdir / name).write_bytes(encode_png(picture))
            frame = {**frame, "file": name}
        self.frames.append(frame)

    def _commit(self) -> None:
        if not self.frames:
            raise DataError(f"{self.path}: no keyframes to render")
        text = json.dumps(self.sidecar())
        if self.kind == "folder":
            (self._tmpdir / FOLDER_SIDECAR).write_text(text, encoding="utf-8")
            os.chmod(self._tmpdir, 0o777 & ~umask())
            for f in self._tmpdir.iterdir():
                os.chmod(f, 0o666 & ~umask())
            old = None
            if self.path.exists():  # empty, or overwriting: moved aside, then removed
                old = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.old.", dir=self.path.parent))
                os.replace(self.path, old / "x")
            try:
                os.replace(self._tmpdir, self.path)
            except BaseException:
                if old is not None:
                    os.replace(old / "x", self.path)
                raise
            finally:
                if old is not None:
                    shutil.rmtree(old, ignore_errors=True)
            return
        # the sidecar first, under a hidden name; both renamed once the picture / video is complete
        with atomic_path(sidecar_path(self.path)) as js:
            js.write_text(text, encoding="utf-8")
            if self.kind == "png":
                with atomic_path(self.path) as tmp:
                    tmp.write_bytes(self._picture)
            else:
                self._stack.__exit__(None, None, None)  # finishes and renames the video

    def __exit__(self, et, ev, tb) -> bool:
        if et is None:
            try:
                self._commit()
            except BaseException as e:
                self._stack.__exit__(type(e), e, e.__traceback__)
                raise
            self._stack.__exit__(None, None, None)
            return False
        return bool(self._stack.__exit__(et, ev, tb))


def open_output(path: str | Path, size: tuple[int, int], fps: float = KEYFRAME_FPS, overwrite: bool = False) -> Output:
    return Output(path, size, fps, overwrite)
