"""The typed keyframe every consumer (viewer, training, evaluation, export) works on.

Matrices are 4x4 float64 "a_to_b": they map homogeneous points from frame a into frame b.
Timestamps are microseconds. ``Frame`` is built by :class:`occmodel.data.nuscenes.NuScenes`; tests
and tools may build one by hand with the CAM_FRONT keywords (``image=``, ``intrinsics=``, ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from occmodel import geometry

# nuScenes' camera order (the devkit's and Occ3D's): front, then clockwise-ish as the rig is listed.
CAMERAS: tuple[str, ...] = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
FRONT = "CAM_FRONT"


@dataclass
class OccupancyGT:
    """Occ3D ground truth of one keyframe, indexed [x, y, z] on the 200x200x16 grid in the ego
    frame at the LiDAR timestamp.

    semantics:   (200,200,16) uint8, class ids 0..17 (17 = free)
    mask_lidar:  (200,200,16) bool, voxels observed by LiDAR rays (traversed or hit)
    mask_camera: (200,200,16) bool, voxels visible from the cameras
    flow:        (200,200,16,2) float32 or None: OpenOcc v2's per-voxel velocity over the ground (m/s,
                 along the keyframe's ego x and y axes; 0 for the static world), where the dataset has it
    """

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray
    flow: np.ndarray | None = None

    @property
    def occupied(self) -> np.ndarray:
        """(200,200,16) bool, label != free."""
        return self.semantics != 17


@dataclass(frozen=True)
class Box:
    """One 3D box of a keyframe (a nuScenes ``sample_annotation``), in the keyframe's ego frame at the
    LiDAR timestamp.

    - ``center`` (3,) metres; ``size`` (3,) width, length, height as nuScenes stores ``size`` (wlh);
      ``yaw`` radians about ego z (0 = the box's length along ego x).
    - ``velocity`` (2,) m/s along ego x, y, as the devkit's ``box_velocity`` rotated into the ego axes
      (NaN where the devkit's is NaN: an annotation with neither neighbour).
    - ``category``: the nuScenes category name (e.g. ``vehicle.car``); ``instance_token``, ``token``
      (the annotation's); ``attributes``: attribute names; ``visibility``: the visibility token
      ('1'..'4'); ``num_lidar_pts``, ``num_radar_pts``.
    """

    token: str
    instance_token: str
    category: str
    center: np.ndarray
    size: np.ndarray
    yaw: float
    velocity: np.ndarray
    attributes: tuple[str, ...] = ()
    visibility: str = ""
    num_lidar_pts: int = 0
    num_radar_pts: int = 0


class CameraView:
    """One camera of a keyframe.

    - ``channel``: e.g. ``CAM_FRONT_LEFT``.
    - ``image``: (H,W,3) uint8 RGB. The reader decodes CAM_FRONT at once and the other cameras on
      first access (most consumers never look at them), so a broken image of those cameras raises
      its DataError there. Read with ``with_image=False`` it is a read-only all-zero array of the
      right shape (no JPEG decoded).
    - ``image_hw``: (H, W), known without decoding.
    - ``reduced(f)``: the image at 1/f size (for sampling colours cheaply; see the method).
    - ``intrinsics``: (3,3) float64 K.
    - ``cam_to_ego``: camera -> ego (calibrated_sensor).
    - ``ego_to_global``: ego pose at this camera's own timestamp (cameras fire in sequence, so
      each camera has its own pose).
    - ``timestamp``: µs; ``path``: the image file relative to the dataroot.
    - ``encoded()``: the image file's bytes as stored (the JPEG), read on call, or None for a camera
      built by hand: a viewer logs these rather than re-encoding the decoded pixels.
    """

    def __init__(self, channel: str, image: np.ndarray | Callable[[], np.ndarray], intrinsics: np.ndarray,
                 cam_to_ego: np.ndarray, ego_to_global: np.ndarray, timestamp: int = 0, path: str = "",
                 image_hw: tuple[int, int] | None = None, encoded: Callable[[], bytes] | None = None,
                 reduced: Callable[[int], np.ndarray] | None = None):
        self._encoded = encoded
        self.channel, self.intrinsics, self.cam_to_ego, self.ego_to_global = channel, intrinsics, cam_to_ego, ego_to_global
        self.timestamp, self.path = timestamp, path
        self._image: np.ndarray | None = None
        self._load: Callable[[], np.ndarray] | None = None
        self._load_reduced = reduced  # factor -> the file decoded at 1/factor size (the reader's)
        self._reduced: dict[int, np.ndarray] = {}
        if callable(image):
            if image_hw is None:
                raise TypeError("a lazily read image needs image_hw")
            self._load, self._hw = image, (int(image_hw[0]), int(image_hw[1]))
        else:
            self.image = image

    @property
    def image(self) -> np.ndarray:
        if self._image is None:
            self.image = self._load()
        return self._image

    @image.setter
    def image(self, value: np.ndarray) -> None:
        self._image, self._load = value, None
        self._hw = (int(value.shape[0]), int(value.shape[1]))

    @property
    def image_hw(self) -> tuple[int, int]:
        return self._hw

    def reduced(self, factor: int) -> np.ndarray:
        """(ceil(H/f), ceil(W/f), 3) uint8 RGB: the image at 1/``factor`` size, cached. A view the
        reader built undecoded (every camera but CAM_FRONT) reads it from the file, the JPEG decoded at
        that scale by libjpeg's DCT scaling (a fraction of a full decode), whether or not the full image
        was decoded since, so a frame's pixels never depend on who looked first; a view built decoded
        (CAM_FRONT, hand-built ones) area-averages its image (``cv2.INTER_AREA``, about 1 ms). Pixel (i, j)
        covers full-size pixels f*i .. f*i + f - 1: sample it at ((u + 0.5) / f - 0.5, (v + 0.5) / f - 0.5)."""
        if factor == 1:
            return self.image
        if factor not in self._reduced:
            if self._load_reduced is not None:
                small = self._load_reduced(factor)
            else:
                import cv2

                h, w = self._hw
                small = cv2.resize(np.ascontiguousarray(self.image), (-(-w // factor), -(-h // factor)),
                                   interpolation=cv2.INTER_AREA)
            self._reduced[factor] = small
        return self._reduced[factor]

    def encoded(self) -> bytes | None:
        return self._encoded() if self._encoded is not None else None

    def __repr__(self) -> str:
        return f"CameraView({self.channel}, {self._hw[1]}x{self._hw[0]}, t={self.timestamp}, {self.path!r})"


@dataclass(eq=False)
class Sweep:
    """One LiDAR sweep before a keyframe, from sample_data's ``prev`` chain.

    - ``points``: (N,5) float32 x, y, z (sensor frame, metres), intensity, ring; non-finite rows
      dropped (``dropped_points`` counts them).
    - ``lidar_to_ego``, ``ego_to_global``: extrinsic and ego pose at the sweep's timestamp.
    - ``timestamp``: µs; ``path``: relative to the dataroot (``sweeps/LIDAR_TOP/...``, or
      ``samples/LIDAR_TOP/...`` when the chain passes an earlier keyframe, as in nuScenes);
      ``is_key_frame``: the sample_data flag.
    """

    points: np.ndarray
    lidar_to_ego: np.ndarray
    ego_to_global: np.ndarray
    timestamp: int
    path: str = ""
    is_key_frame: bool = False
    dropped_points: int = 0


@dataclass(frozen=True, eq=False)
class MultiSweep:
    """Several sweeps motion-compensated into the keyframe's ego frame (at the LiDAR timestamp).

    - ``xyz``: (M,3) float64 ego-frame points; ``intensity``, ``ring``: (M,) float32;
    - ``time_lag``: (M,) float64 seconds, keyframe time minus the point's sweep time (0 for the
      keyframe, > 0 for earlier sweeps), as the devkit's ``from_file_multisweep`` defines it;
    - ``sweep``: (M,) int16, 0 for the keyframe, k for the k-th sweep before it.
    """

    xyz: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    time_lag: np.ndarray
    sweep: np.ndarray


@dataclass(init=False, eq=False)
class Frame:
    """One nuScenes keyframe: its cameras, LIDAR_TOP, poses and (when present) Occ3D ground truth.

    - ``cameras``: {channel: CameraView} in :data:`CAMERAS` order, holding the cameras the dataset
      has; CAM_FRONT is always there.
    - ``image``, ``intrinsics``, ``cam_to_ego``, ``ego_to_global_cam``, ``image_path``: CAM_FRONT's
      (views of ``cameras["CAM_FRONT"]``; assigning to them updates that camera).
    - ``lidar_to_ego``: LiDAR extrinsic; ``ego_to_global_lidar``: ego pose at the LiDAR timestamp.
    - ``points``: (N,5) float32 x, y, z (LiDAR sensor frame, metres), intensity, ring index,
      as stored in ``.pcd.bin``; non-finite rows already dropped (``dropped_points`` counts them).
    - ``sweeps``: earlier LiDAR sweeps, newest first, when read with ``sweeps=N`` (else empty).
    - ``gt``: Occ3D labels in the ego frame at the LiDAR timestamp, or None.
    - ``boxes``: the keyframe's 3D boxes (:class:`Box`, ego frame), empty where the tables have none.
    - ``timestamp``: µs (LiDAR sample_data of the keyframe).
    """

    sample_token: str
    scene_token: str
    scene_name: str
    index: int  # position of this keyframe in its scene, 0-based
    timestamp: int
    cameras: dict[str, CameraView]
    lidar_to_ego: np.ndarray
    ego_to_global_lidar: np.ndarray
    points: np.ndarray
    gt: OccupancyGT | None
    dropped_points: int
    lidar_path: str
    sweeps: list[Sweep]
    meta: dict
    boxes: list[Box]

    def __init__(
        self,
        sample_token: str,
        scene_token: str,
        scene_name: str,
        index: int,
        timestamp: int,
        lidar_to_ego: np.ndarray,
        ego_to_global_lidar: np.ndarray,
        points: np.ndarray,
        cameras: dict[str, CameraView] | None = None,
        gt: OccupancyGT | None = None,
        dropped_points: int = 0,
        lidar_path: str = "",
        sweeps: list[Sweep] | None = None,
        meta: dict | None = None,
        *,
        boxes: list[Box] | None = None,
        image: np.ndarray | None = None,
        intrinsics: np.ndarray | None = None,
        cam_to_ego: np.ndarray | None = None,
        ego_to_global_cam: np.ndarray | None = None,
        image_path: str = "",
    ):
        legacy = (image, intrinsics, cam_to_ego, ego_to_global_cam)
        if cameras is None:
            if any(a is None for a in legacy):
                raise TypeError("Frame needs cameras=, or image=, intrinsics=, cam_to_ego= and ego_to_global_cam= for CAM_FRONT")
            cam_ts = int((meta or {}).get("camera_timestamp", timestamp))
            cameras = {FRONT: CameraView(FRONT, image, intrinsics, cam_to_ego, ego_to_global_cam, cam_ts, image_path)}
        elif any(a is not None for a in legacy) or image_path:
            raise TypeError("Frame takes either cameras= or the CAM_FRONT keywords, not both")
        if FRONT not in cameras:
            raise TypeError(f"Frame needs a {FRONT} camera (has {', '.join(cameras) or 'none'})")
        self.sample_token, self.scene_token, self.scene_name = sample_token, scene_token, scene_name
        self.index, self.timestamp = index, timestamp
        self.cameras = cameras
        self.lidar_to_ego, self.ego_to_global_lidar = lidar_to_ego, ego_to_global_lidar
        self.points, self.gt, self.dropped_points, self.lidar_path = points, gt, dropped_points, lidar_path
        self.sweeps = list(sweeps or [])
        self.boxes = list(boxes or [])
        # set by the reader: n -> the n sweeps before this keyframe, so multisweep() can read on demand
        self.sweep_reader = None
        self.meta = dict(meta or {})
        self.meta.setdefault("sweeps_requested", len(self.sweeps))

    # --- CAM_FRONT, as every consumer before the six-camera reader knew it ------------------
    @property
    def front(self) -> CameraView:
        return self.cameras[FRONT]

    @property
    def image(self) -> np.ndarray:
        return self.front.image

    @image.setter
    def image(self, value: np.ndarray) -> None:
        self.front.image = value

    @property
    def intrinsics(self) -> np.ndarray:
        return self.front.intrinsics

    @intrinsics.setter
    def intrinsics(self, value: np.ndarray) -> None:
        self.front.intrinsics = value

    @property
    def cam_to_ego(self) -> np.ndarray:
        return self.front.cam_to_ego

    @cam_to_ego.setter
    def cam_to_ego(self, value: np.ndarray) -> None:
        self.front.cam_to_ego = value

    @property
    def ego_to_global_cam(self) -> np.ndarray:
        return self.front.ego_to_global

    @ego_to_global_cam.setter
    def ego_to_global_cam(self, value: np.ndarray) -> None:
        self.front.ego_to_global = value

    @property
    def image_path(self) -> str:
        return self.front.path

    # --- geometry ---------------------------------------------------------------------------
    def lidar_to_camera(self, channel: str = FRONT) -> np.ndarray:
        """4x4 LiDAR sensor -> ``channel``'s camera frame, by the devkit's chain through the global
        frame (ego at LiDAR time -> global -> ego at that camera's time)."""
        cam = self._camera(channel)
        return geometry.lidar_to_camera(self.lidar_to_ego, self.ego_to_global_lidar, cam.ego_to_global, cam.cam_to_ego)

    def points_ego(self) -> np.ndarray:
        """(N,3) float64 LiDAR points in the ego frame at the LiDAR timestamp."""
        return geometry.transform_points(self.lidar_to_ego, self.points[:, :3])

    def project_lidar(self, min_depth: float = 1.0, channel: str = FRONT) -> geometry.Projection:
        """LiDAR points projected into ``channel`` (devkit chain, depth > min_depth, inside the
        image with the devkit's one-pixel margin)."""
        cam = self._camera(channel)
        xyz_cam = geometry.transform_points(self.lidar_to_camera(channel), self.points[:, :3])
        return geometry.project_to_image(xyz_cam, cam.intrinsics, cam.image_hw, min_depth)

    def multisweep(self, n: int) -> MultiSweep:
        """The keyframe plus its ``n - 1`` previous sweeps, each moved into the keyframe's ego
        frame through the global frame (sweep sensor -> ego at sweep time -> global -> ego at the
        keyframe's LiDAR time), with each point's time lag. A frame from the reader reads missing
        sweeps on demand; a hand-built one must carry ``sweeps >= n - 1``; near the start of a scene the chain may hold fewer, and then all it
        holds are used (``len(frame.sweeps)`` says how many).
        """
        if n < 1:
            raise ValueError("multisweep needs n >= 1 (the keyframe itself)")
        if n - 1 > self.meta.get("sweeps_requested", 0) and self.sweep_reader is not None:
            self.sweeps = self.sweep_reader(n - 1)
            self.meta["sweeps_requested"] = n - 1
        if n - 1 > self.meta.get("sweeps_requested", 0):
            raise ValueError(f"frame was read with sweeps={self.meta.get('sweeps_requested', 0)}; read it with sweeps={n - 1}")
        global_to_key = geometry.invert(self.ego_to_global_lidar)
        parts = [(self.points, self.lidar_to_ego, 0.0)]
        for s in self.sweeps[: n - 1]:
            parts.append((s.points, global_to_key @ s.ego_to_global @ s.lidar_to_ego, (self.timestamp - s.timestamp) * 1e-6))
        xyz = [geometry.transform_points(T, p[:, :3]) for p, T, _ in parts]
        lag = [np.full(len(p), dt) for p, _, dt in parts]
        idx = [np.full(len(p), k, np.int16) for k, (p, _, _) in enumerate(parts)]
        pts = np.concatenate([p for p, _, _ in parts])
        return MultiSweep(
            xyz=np.concatenate(xyz), intensity=pts[:, 3].copy(), ring=pts[:, 4].copy(),
            time_lag=np.concatenate(lag), sweep=np.concatenate(idx),
        )

    def _camera(self, channel: str) -> CameraView:
        try:
            return self.cameras[channel]
        except KeyError:
            raise KeyError(f"frame has no {channel} (has {', '.join(self.cameras)})") from None
