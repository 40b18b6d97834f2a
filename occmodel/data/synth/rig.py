"""The sensor rig: nuScenes' LIDAR_TOP and six cameras, varied by a few millimetres / tenths of a
degree per scene (each real log has its own calibration).

The camera extrinsics (sensor -> ego), intrinsics and firing offsets are those of the real nuScenes
keyframe in ../shared/data/nuscenes-real (v1.0-mini, scene-0061, sample
ca9a282c9e77460f8360f564131a8af5): v1.0-mini/calibrated_sensor.json and sensor.json for the
calibration, sample_data.json for the timestamps. They are copied here because that folder is not
there at run time. CAM_BACK has the wider lens (f = 809 px against ~1,260 px).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occmodel.geometry import make_transform, matrix_to_quat, quat_to_matrix

LIDAR_T = np.array([0.943713, 0.0, 1.84023])
LIDAR_R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # yaw -90 deg: x = ego right

# channel: (translation m, rotation (w,x,y,z) sensor -> ego, (fx, cx, cy) px, offset us from LIDAR_TOP)
# In firing order: the cameras fire one after another as the LiDAR sweeps past them, the last one
# (CAM_BACK_LEFT) half a millisecond before the LiDAR keyframe's timestamp.
REAL_CAMERAS = {
    "CAM_FRONT_LEFT": ((1.5238779783248901, 0.4946313500404358, 1.5093282461166382),
                       (0.6757265048017744, -0.6736266525368336, 0.21214014507815268, -0.2112282711821928),
                       (1272.5979470598488, 826.6154927353808, 479.75165386361925), -43_107),
    "CAM_FRONT": ((1.7007912397384644, 0.01594563201069832, 1.5109575986862183),
                  (0.49980155826420963, -0.5030316194596632, 0.4997798008442294, -0.49737083031532797),
                  (1266.417203046554, 816.2670197447984, 491.50706579294757), -35_491),
    "CAM_FRONT_RIGHT": ((1.5508477687835693, -0.4934048056602478, 1.4957480430603027),
                        (0.2060347909750781, -0.20269405473165586, 0.6824507885520733, -0.6713610848782864),
                        (1260.8474446004698, 807.968244525554, 495.3344268742088), -27_612),
    "CAM_BACK_RIGHT": ((1.0148781538009644, -0.4805682301521301, 1.562395453453064),
                       (0.12280980230506967, -0.1324008405017939, -0.7004305752717893, 0.6904960384510822),
                       (1259.5137405846733, 807.2529053838625, 501.19579884916527), -20_058),
    "CAM_BACK": ((0.02832603082060814, 0.0034513676073402166, 1.5791034698486328),
                 (0.5037872623143601, -0.49740250023684385, -0.49418501567239354, 0.5045496183457234),
                 (809.2209905677063, 829.2196003259838, 481.77842384512485), -10_426),
    "CAM_BACK_LEFT": ((1.0356910228729248, 0.4847950339317322, 1.5909701585769653),
                      (0.692418560095606, -0.7031619402987405, -0.11648342789820015, 0.11203318426039276),
                      (1256.7414812095406, 792.1125740759628, 492.7757465151356), -528),
}
CAMERAS = tuple(REAL_CAMERAS)  # firing order
# nuScenes lists the channels in this order (sensor.json, the devkit's sample["data"]).
CHANNEL_ORDER = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
FIRE_JITTER_US = 300  # each keyframe's camera offsets vary by up to this much


def _small_rotation(rng: np.random.Generator, deg: float) -> np.ndarray:
    a = np.radians(rng.uniform(-deg, deg, 3))
    cx, sx, cy, sy, cz, sz = np.cos(a[0]), np.sin(a[0]), np.cos(a[1]), np.sin(a[1]), np.cos(a[2]), np.sin(a[2])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class CameraCalib:
    translation: tuple
    rotation: tuple  # (w,x,y,z), sensor -> ego
    intrinsic: tuple  # 3x3 nested

    @property
    def to_ego(self) -> np.ndarray:
        return make_transform(self.translation, self.rotation)

    @property
    def K(self) -> np.ndarray:
        return np.array(self.intrinsic, dtype=np.float64)


@dataclass(frozen=True)
class Rig:
    lidar_translation: tuple
    lidar_rotation: tuple  # (w,x,y,z), sensor -> ego
    cameras: dict  # channel -> CameraCalib, in firing order

    @property
    def lidar_to_ego(self) -> np.ndarray:
        return make_transform(self.lidar_translation, self.lidar_rotation)

    @property
    def intrinsic(self) -> tuple:
        return self.cameras["CAM_FRONT"].intrinsic

    @property
    def cam_to_ego(self) -> np.ndarray:
        return self.cameras["CAM_FRONT"].to_ego

    @property
    def K(self) -> np.ndarray:
        return self.cameras["CAM_FRONT"].K


def make_rig(rng: np.random.Generator) -> Rig:
    def q(R):
        # Round-trip through the stored quaternion so the renderer uses exactly what is written.
        return tuple(float(v) for v in matrix_to_quat(R))

    lt = LIDAR_T + rng.uniform(-0.01, 0.01, 3)
    lr = q(_small_rotation(rng, 0.4) @ LIDAR_R)
    cams = {}
    for ch, (t, rot, (f0, cx, cy), _) in REAL_CAMERAS.items():
        ct = np.array(t) + rng.uniform(-0.01, 0.01, 3)
        cr = q(_small_rotation(rng, 0.3) @ quat_to_matrix(rot))
        f = f0 + rng.uniform(-3, 3)
        K = ((f, 0.0, cx + rng.uniform(-2, 2)), (0.0, f, cy + rng.uniform(-2, 2)), (0.0, 0.0, 1.0))
        cams[ch] = CameraCalib(tuple(float(v) for v in ct), cr, tuple(tuple(float(v) for v in r) for r in K))
    return Rig(tuple(float(v) for v in lt), lr, cams)
