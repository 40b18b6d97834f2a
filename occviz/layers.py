"""A viewer-neutral description of one keyframe: named voxel sets, images, points and scalars.

Built from a Frame (and, when a model ran, its Prediction and metrics); each sink (Rerun, Viser)
turns it into its own calls. Layer names are the entity-path suffixes the Rerun sink logs under
``world/ego/occ/`` and ``world/ego/cam_front/``, so the two backends show the same things by the same names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from occmodel import geometry
from occmodel.classes import FREE, PALETTE
from occmodel.data.frame import Frame
from occviz.attribution_layers import stage_layers


@dataclass
class Voxels:
    """A set of voxels on the Occ3D grid or one of its coarser levels.

    indices: (N,3) int32 cell indices on a grid of cells ``size`` metres starting at GRID_MIN
             (a decoder level at tensor stride s has size 0.4*s and indices = finest index // s);
    size:    (3,) cell edge lengths in metres; colors: (N,3) uint8 RGB;
    labels:  (N,) uint8 class ids where the set has classes (for class filters), else None.
    """

    indices: np.ndarray
    size: tuple[float, float, float]
    colors: np.ndarray
    labels: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def centers(self) -> np.ndarray:
        """(N,3) float32 voxel centres in the ego frame (metres)."""
        return (geometry.GRID_MIN + (self.indices + 0.5) * np.asarray(self.size)).astype(np.float32)


@dataclass
class Points:
    """positions (N,2) pixels or (N,3) ego-frame metres; colors (N,3) uint8."""

    positions: np.ndarray
    colors: np.ndarray


@dataclass
class FrameLayers:
    """Everything to show for one keyframe. Poses are relative to the ego at the LiDAR timestamp,
    the frame the Occ3D labels live in."""

    index: int
    sample_token: str
    scene_name: str
    timestamp_us: int
    ego_to_global: np.ndarray  # 4x4, ego (LiDAR time) -> global
    cam_to_ego: np.ndarray  # 4x4, CAM_FRONT -> ego at LiDAR time (includes ego motion to camera time)
    intrinsics: np.ndarray  # 3x3
    image: np.ndarray  # (H,W,3) uint8 RGB
    lidar_2d: Points  # LiDAR projected onto the image, coloured by depth
    lidar_3d: Points  # LiDAR in the ego frame, coloured by distance
    voxels: dict[str, Voxels] = field(default_factory=dict)  # "gt", "mask_camera", "pred", "levels/0/kept", ...
    images: dict[str, np.ndarray] = field(default_factory=dict)  # "bev/gt", "overlay/pred", ...
    scalars: dict[str, float] = field(default_factory=dict)  # "metrics/iou", ...
    night: bool = False
    dropped_points: int = 0  # non-finite LiDAR rows the reader dropped (shown when not 0)


# --- building blocks ---------------------------------------------------------------------------
def colormap(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Scalars -> (N,3) uint8 RGB on the turbo colormap, reversed so that near (small) is warm."""
    t = np.clip((np.asarray(values, dtype=np.float64) - vmin) / max(vmax - vmin, 1e-9), 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return lut[(255 * (1 - t)).astype(np.uint8)]


def label_voxels(labels: np.ndarray, keep: np.ndarray | None = None) -> Voxels:
    """Dense (200,200,16) labels -> the non-free voxels (within ``keep`` when given) in class colours."""
    occ = labels != FREE
    if keep is not None:
        occ &= keep
    ijk = np.argwhere(occ).astype(np.int32)
    lab = labels[occ]
    return Voxels(ijk, (geometry.VOXEL_SIZE,) * 3, PALETTE[lab], lab)


def camera_in_lidar_ego(frame: Frame) -> np.ndarray:
    """CAM_FRONT -> ego at the LiDAR timestamp: the camera pose that makes image and voxels agree."""
    return geometry.invert(frame.ego_to_global_lidar) @ frame.ego_to_global_cam @ frame.cam_to_ego


def sensor_layers(frame: Frame) -> FrameLayers:
    """The data layers: camera, LiDAR (3D and projected) and the Occ3D ground truth."""
    xyz = frame.points_ego()
    dist = np.linalg.norm(xyz[:, :2], axis=1)
    proj = frame.project_lidar()
    layers = FrameLayers(
        index=frame.index,
        sample_token=frame.sample_token,
        scene_name=frame.scene_name,
        timestamp_us=frame.timestamp,
        ego_to_global=frame.ego_to_global_lidar,
        cam_to_ego=camera_in_lidar_ego(frame),
        intrinsics=frame.intrinsics,
        image=frame.image,
        lidar_2d=Points(proj.uv.astype(np.float32), colormap(proj.depth, 1.0, 50.0)),
        lidar_3d=Points(xyz.astype(np.float32), colormap(dist, 0.0, 50.0)),
        night=bool(frame.meta.get("night", False)),
        dropped_points=int(getattr(frame, "dropped_points", 0)),
    )
    if frame.gt is not None:
        gt = frame.gt
        layers.voxels["gt"] = label_voxels(gt.semantics)
        # The visible sets are drawn as the occupied voxels each sensor sees: drawing the free ones too
        # would put ~10^5 boxes per frame on screen and hide the scene.
        layers.voxels["mask_camera"] = label_voxels(gt.semantics, gt.mask_camera)
        layers.voxels["mask_lidar"] = label_voxels(gt.semantics, gt.mask_lidar)
    return layers


# --- model layers ------------------------------------------------------------------------------
# Error colours: chosen apart from the class palette's dominant hues so errors read as errors.
ERROR_COLORS = {
    "tp": np.array([90, 200, 90], np.uint8),  # occupied in both
    "fp": np.array([240, 40, 40], np.uint8),  # predicted occupied, free in GT
    "fn": np.array([40, 110, 255], np.uint8),  # occupied in GT, predicted free
    "wrong_class": np.array([255, 170, 0], np.uint8),  # occupied in both, labels differ
}


def error_sets(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """(200,200,16) bool volumes of the geometry errors and class errors inside ``mask``.

    tp/fp/fn compare occupancy (label != free); wrong_class is the subset of tp whose labels differ.
    """
    p, g = pred != FREE, gt != FREE
    return {
        "tp": p & g & mask,
        "fp": p & ~g & mask,
        "fn": ~p & g & mask,
        "wrong_class": p & g & (pred != gt) & mask,
    }


def bev_image(labels: np.ndarray, scale: int = 2) -> np.ndarray:
    """Top-down RGB view: the topmost non-free class of each column; ego x points up, y left."""
    occ = labels != FREE
    top = labels.shape[2] - 1 - np.argmax(occ[:, :, ::-1], axis=2)  # highest occupied z per column
    cls = np.take_along_axis(labels, top[..., None], axis=2)[..., 0]
    rgb = np.where(occ.any(axis=2)[..., None], PALETTE[cls], np.uint8(30))
    img = rgb[::-1, ::-1]  # row 0 = far ahead (+x), column 0 = far left (+y)
    return np.ascontiguousarray(np.repeat(np.repeat(img, scale, 0), scale, 1))


def project_voxels(
    image: np.ndarray, ijk: np.ndarray, colors: np.ndarray, ego_to_cam: np.ndarray, K: np.ndarray, alpha: float = 0.55, shrink: int = 4
) -> np.ndarray:
    """Draw voxels over a camera image; where voxels overlap, the nearest one wins (a z-buffer).

    Rendered at 1/``shrink`` resolution for speed: each voxel becomes a square of its projected size
    around its projected centre, then the picture is scaled back and alpha-blended over the image.
    """
    h, w = image.shape[:2]
    out = image.copy()
    if len(ijk) == 0:
        return out
    xyz = geometry.transform_points(ego_to_cam, geometry.voxel_centers(ijk))
    proj = geometry.project_to_image(xyz, K, (h, w), min_depth=0.5)
    if len(proj.index) == 0:
        return out
    hs, ws = h // shrink, w // shrink
    uv = proj.uv / shrink
    half = np.clip(K[0, 0] / shrink * geometry.VOXEL_SIZE / proj.depth / 2, 0.5, 40)
    lo = np.floor(uv - half[:, None]).astype(np.int64)  # (M,2) first covered column/row
    side = np.floor(uv + half[:, None]).astype(np.int64).max(axis=1) - lo.max(axis=1) + 1
    # Expand every voxel to the pixels of its square, one group per square size (few distinct sizes).
    pix, vox = [], []
    for s in np.unique(side):
        members = np.flatnonzero(side == s)
        dy, dx = np.divmod(np.arange(s * s), s)
        px = lo[members, 0:1] + dx[None, :]
        py = lo[members, 1:2] + dy[None, :]
        inside = (px >= 0) & (px < ws) & (py >= 0) & (py < hs)
        pix.append((py * ws + px)[inside])
        vox.append(np.broadcast_to(members[:, None], px.shape)[inside])
    pix, vox = np.concatenate(pix), np.concatenate(vox)
    order = np.lexsort((proj.depth[vox], pix))  # by pixel, nearest first
    first = np.unique(pix[order], return_index=True)[1]
    winner_pix, winner_vox = pix[order][first], vox[order][first]
    small = np.zeros((hs * ws, 3), np.uint8)
    covered = np.zeros(hs * ws, np.uint8)
    small[winner_pix] = colors[proj.index[winner_vox]]
    covered[winner_pix] = 1
    big = cv2.resize(small.reshape(hs, ws, 3), (w, h), interpolation=cv2.INTER_NEAREST)
    mask = cv2.resize(covered.reshape(hs, ws), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    blended = cv2.addWeighted(big, alpha, image, 1 - alpha, 0)  # uint8 arithmetic on whole images: fast
    return np.where(mask[:, :, None], blended, image)


def level_voxels(coords: np.ndarray, stride, color) -> Voxels:
    """Voxels of a decoder level: finest-grid corner indices at ``stride`` -> cells of that level."""
    s = np.asarray(stride, dtype=np.int64)
    idx = (np.asarray(coords, dtype=np.int64).reshape(-1, 3) // s).astype(np.int32)
    return Voxels(idx, tuple(float(v) for v in geometry.VOXEL_SIZE * s), np.broadcast_to(np.asarray(color, np.uint8), (len(idx), 3)).copy())


LEVEL_COLORS = {"generated": (180, 180, 180), "kept": (60, 170, 255), "pruned": (255, 90, 60)}


def add_model_layers(layers: FrameLayers, frame: Frame, prediction, mask: np.ndarray | None) -> dict | None:
    """Add the model's layers (input, decoder levels, prediction, errors, BEV, overlays, metrics) to
    ``layers``. ``mask`` is the evaluation mask (None without GT). Returns the frame's metrics or None."""
    from occmodel.metrics import frame_metrics

    fused = prediction.fused
    layers.voxels["input"] = Voxels(np.asarray(fused.coords, np.int32).reshape(-1, 3), (geometry.VOXEL_SIZE,) * 3, np.asarray(fused.rgb, np.uint8).reshape(-1, 3))
    for k, level in enumerate(prediction.levels):
        kept = np.asarray(level.kept, bool)
        layers.voxels[f"levels/{k}/generated"] = level_voxels(level.coords, level.stride, LEVEL_COLORS["generated"])
        layers.voxels[f"levels/{k}/kept"] = level_voxels(level.coords[kept], level.stride, LEVEL_COLORS["kept"])
        layers.voxels[f"levels/{k}/pruned"] = level_voxels(level.coords[~kept], level.stride, LEVEL_COLORS["pruned"])
    pred = prediction.labels
    layers.voxels["pred"] = label_voxels(pred)
    layers.images["bev/pred"] = bev_image(pred)
    ego_to_cam = geometry.invert(layers.cam_to_ego)
    occ = np.argwhere(pred != FREE)
    layers.images["overlay/pred"] = project_voxels(frame.image, occ, PALETTE[pred[pred != FREE]], ego_to_cam, frame.intrinsics)
    if frame.gt is None or mask is None:
        return None
    gt = frame.gt.semantics
    layers.images["bev/gt"] = bev_image(gt)
    sets = error_sets(pred, gt, mask)
    for name, vol in sets.items():
        layers.voxels[f"errors/{name}"] = Voxels(np.argwhere(vol).astype(np.int32), (geometry.VOXEL_SIZE,) * 3, np.broadcast_to(ERROR_COLORS[name], (int(vol.sum()), 3)).copy())
    # one colour per voxel for the overlay: class errors drawn over the plain true positives
    err_ijk, err_col = [], []
    for name in ("tp", "fp", "fn", "wrong_class"):
        vol = sets[name] if name != "tp" else sets["tp"] & ~sets["wrong_class"]
        err_ijk.append(np.argwhere(vol))
        err_col.append(np.broadcast_to(ERROR_COLORS[name], (int(vol.sum()), 3)))
    ijk = np.concatenate(err_ijk)
    layers.images["overlay/errors"] = project_voxels(frame.image, ijk, np.concatenate(err_col), ego_to_cam, frame.intrinsics)
    m = frame_metrics(pred, gt, mask)
    layers.scalars.update(metric_scalars(m))
    add_stage_layers(layers, m, stage_layers(prediction, gt, mask))
    return m


def add_stage_layers(layers: FrameLayers, metrics: dict, stages) -> None:
    """Where the false negatives were lost (``occviz.attribution_layers``): errors/fn/<stage> voxel sets,
    metrics/levels/<k>/recall scalars, and the frame's summary under ``metrics["attribution"]``."""
    if stages is None:
        return
    for name, (ijk, color) in stages.voxels.items():
        layers.voxels[name] = Voxels(ijk, (geometry.VOXEL_SIZE,) * 3, np.broadcast_to(color, (len(ijk), 3)).copy())
    layers.scalars.update(stages.scalars)
    metrics["attribution"] = stages.summary


def metric_scalars(m: dict) -> dict[str, float]:
    """The per-frame scalars logged under metrics/; classes scored NaN (absent from both) are left out."""
    from occmodel.classes import CLASS_NAMES

    out = {f"metrics/{k}": float(m[k]) for k in ("iou", "miou", "precision", "recall") if np.isfinite(m[k])}
    for name, v in zip(CLASS_NAMES, m["class_iou"]):
        if np.isfinite(v):
            out[f"metrics/class/{name}"] = float(v)
    return out


def describe_frame(frame: Frame, predictor=None, region: str = "front") -> tuple[FrameLayers, dict | None]:
    """Everything to show for one frame: sensors and GT, plus the model's layers when a predictor
    is given. Returns the layers and the frame's metrics (None without a model or without GT)."""
    layers = sensor_layers(frame)
    if predictor is None:
        return layers, None
    from occmodel.metrics import evaluation_mask

    prediction = predictor.predict(frame)
    mask = evaluation_mask(frame, region) if frame.gt is not None else None
    return layers, add_model_layers(layers, frame, prediction, mask)
