"""Virtual cameras for the offline renderer: presets, explicit eye / look-at, and what they yield.

Every camera is a pinhole (or, for the BEV panels, an orthographic) camera in OpenCV axes (x right,
y down, z forward) posed in the ego frame (x forward, y left, z up, metres). Pixel centres sit at
integer coordinates (OpenCV's convention): pixel (u, v) = (column, row) covers [u-0.5, u+0.5).

Presets (``PRESETS``):
- ``chase`` (the default): behind and above the ego, looking ahead;
- ``top``: straight down over the grid, ego forward pointing up the panel (the BEV's orientation),
  high enough that the 80 m grid fits the panel;
- ``orbit``: the chase eye turned about the vertical axis through the look-at point, one full turn
  over the video (angle = 2*pi * frame_index / frame_count).
``eye``, ``look_at`` and ``fov`` (horizontal, degrees) override the preset's values; with ``orbit`` an
explicit eye is the starting point of the turn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occmodel import geometry
from occmodel.runtime.errors import DataError

PRESETS = ("chase", "top", "orbit")
DEFAULT_PRESET = "chase"
DEFAULT_FOV = 60.0  # horizontal, degrees

# (eye, look_at, fov) per preset, ego frame metres; "top"'s eye height is fitted to the panel below.
_CHASE = ((-16.0, 0.0, 10.0), (10.0, 0.0, 0.0), 70.0)
_TOP_LOOK = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Camera:
    """One panel's camera. ``K``: 3x3 intrinsics in the panel's pixels; ``ego_from_camera``: 4x4 pose
    (OpenCV axes); ``size``: (width, height) in pixels; ``projection``: "perspective" or
    "orthographic" (then pixel = K @ [x_cam, y_cam, 1], no division by depth)."""

    K: np.ndarray
    ego_from_camera: np.ndarray
    size: tuple[int, int]
    projection: str = "perspective"

    @property
    def eye(self) -> np.ndarray:
        return self.ego_from_camera[:3, 3]

    def project(self, xyz_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) ego points -> ((N,2) pixel coordinates, (N,) depth along the optical axis)."""
        R, t = self.ego_from_camera[:3, :3], self.ego_from_camera[:3, 3]
        cam = (np.asarray(xyz_ego, np.float64).reshape(-1, 3) - t) @ R  # R^T (x - t)
        if self.projection == "orthographic":
            uv = cam[:, :2] @ self.K[:2, :2].T + self.K[:2, 2]
        else:
            h = cam @ self.K.T
            uv = h[:, :2] / h[:, 2:3]
        return uv, cam[:, 2]

    def sidecar(self) -> dict:
        return {"projection": self.projection, "K": self.K.tolist(), "ego_from_camera": self.ego_from_camera.tolist()}


def parse_vec3(text: str, name: str = "--eye") -> tuple[float, float, float]:
    """"X,Y,Z" (metres) -> a 3-tuple of finite floats; anything else raises DataError naming ``name``."""
    parts = str(text).replace(" ", "").split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise DataError(f"{name}: expected three numbers X,Y,Z in metres (ego frame), e.g. -16,0,10; got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise DataError(f"{name}: expected three finite numbers X,Y,Z; got {text!r}")
    return vals  # type: ignore[return-value]


def intrinsics(size: tuple[int, int], fov_deg: float) -> np.ndarray:
    """Pinhole K for a panel of ``size`` = (w, h) with horizontal field of view ``fov_deg``, square
    pixels, principal point at the panel centre."""
    w, h = size
    f = (w / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 ego_from_camera of a camera at ``eye`` looking at ``target`` (OpenCV axes: the image's
    up is ``up`` projected; looking straight along ``up`` the image's up is ego +x)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise DataError("camera: the eye and the look-at point coincide; give a look-at point away from the eye")
    z /= n
    if np.linalg.norm(np.cross(z, up)) < 1e-6:  # looking straight down (or up): ego forward is image up
        up = np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image down
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


@dataclass(frozen=True)
class CameraSpec:
    """What the user asked for: a preset and optional overrides. ``camera()`` makes the per-frame camera."""

    preset: str = DEFAULT_PRESET
    eye: tuple[float, float, float] | None = None
    look_at: tuple[float, float, float] | None = None
    fov: float | None = None

    def camera(self, size: tuple[int, int], frame_index: int = 0, frame_count: int = 1) -> Camera:
        w, h = int(size[0]), int(size[1])
        if self.preset == "top":
            fov = self.fov if self.fov is not None else DEFAULT_FOV
            target = np.array(self.look_at if self.look_at is not None else _TOP_LOOK, np.float64)
            if self.eye is not None:
                eye = np.array(self.eye, np.float64)
            else:  # high enough that +-42 m fits both the panel's width and its height
                half = math.tan(math.radians(fov) / 2.0) * min(1.0, h / w)
                eye = target + (0.0, 0.0, 42.0 / half + geometry.GRID_MAX[2])
        else:
            eye0, target0, fov0 = _CHASE
            fov = self.fov if self.fov is not None else fov0
            target = np.array(self.look_at if self.look_at is not None else target0, np.float64)
            eye = np.array(self.eye if self.eye is not None else eye0, np.float64)
            if self.preset == "orbit":
                if self.look_at is None:
                    target = np.zeros(3)  # turn about the ego
                a = 2.0 * math.pi * (frame_index % max(frame_count, 1)) / max(frame_count, 1)
                c, s = math.cos(a), math.sin(a)
                d = eye - target
                eye = target + (c * d[0] - s * d[1], s * d[0] + c * d[1], d[2])
        return Camera(intrinsics((w, h), fov), look_at(eye, target), (w, h))


def camera_spec(preset: str | None = None, eye=None, look_at=None, fov=None) -> CameraSpec:
    """Validate the command line's camera options (strings or values) into a CameraSpec; bad input
    raises DataError with one line naming the option."""
    preset = DEFAULT_PRESET if preset in (None, "") else str(preset)
    if preset not in PRESETS:
        raise DataError(f"--view {preset}: unknown preset; expected one of: {', '.join(PRESETS)}")
    e = parse_vec3(eye, "--eye") if isinstance(eye, str) else (None if eye is None else tuple(float(v) for v in eye))
    t = parse_vec3(look_at, "--look-at") if isinstance(look_at, str) else (None if look_at is None else tuple(float(v) for v in look_at))
    f = None
    if fov is not None:
        try:
            f = float(fov)
        except (TypeError, ValueError):
            raise DataError(f"--fov: expected a number of degrees between 1 and 170; got {fov!r}") from None
        if not (1.0 <= f <= 170.0):
            raise DataError(f"--fov: expected a number of degrees between 1 and 170; got {fov!r}")
    if e is not None and t is not None and np.allclose(e, t):
        raise DataError("--eye and --look-at are the same point; the camera needs a direction to look in")
    return CameraSpec(preset, e, t, f)


def bev_camera(side: int, grid_min=geometry.GRID_MIN, grid_max=geometry.GRID_MAX) -> Camera:
    """The orthographic camera of a square BEV panel of ``side`` pixels showing the grid's x-y extent
    (``occviz.layers.bev_image``'s orientation: ego +x up the panel, +y to the left): looking straight
    down from above the grid, x_cam = -y_ego, y_cam = -x_ego; pixel = K @ [x_cam, y_cam, 1]."""
    span_x, span_y = grid_max[0] - grid_min[0], grid_max[1] - grid_min[1]
    cx_ego, cy_ego = (grid_max[0] + grid_min[0]) / 2, (grid_max[1] + grid_min[1]) / 2
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
    T[:3, 3] = (cx_ego, cy_ego, float(grid_max[2]))
    sx, sy = side / span_y, side / span_x
    K = np.array([[sx, 0.0, (side - 1) / 2.0], [0.0, sy, (side - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Camera(K, T, (side, side), "orthographic")


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy), pixel centres at integer coordinates: u' = (u + 0.5) sx - 0.5."""
    K2 = np.array(K, np.float64).copy()
    K2[0, :] *= sx
    K2[1, :] *= sy
    K2[0, 2] += 0.5 * sx - 0.5
    K2[1, 2] += 0.5 * sy - 0.5
    return K2
