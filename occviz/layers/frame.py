"""A viewer-neutral description of one keyframe: named voxel sets, images, points and scalars.

Built from a result of the frame pipeline (a Frame, its Predictions, mask and scores); each sink
(Rerun, Viser) turns it into its own calls. Layers are named by ``occviz.layers.names`` (what
exists, how it maps to a Rerun path and a Viser node, what a mask mode cuts, how a layer is labelled,
how a session's layer list selects), so the two backends show the same things by the same names.

With two sources (a comparison), the first drives the usual names (``pred``, ``errors/fp``,
``bev/pred``, ``metrics/miou`` ...); the second's are the same names with ``models/<name>/`` after
the first component (``models/b/pred``, ``bev/models/b/pred``, ``metrics/models/b/miou``), and the
``compare/*`` sets say, inside the evaluation mask, where one is right and the other wrong.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from occmodel import geometry
from occmodel.classes import FREE, PALETTE
from occmodel.data.frame import FRONT, Frame
from occviz.layers import names
from occviz.layers.attribution import stage_layers
from occviz.layers.boxes import BoxSet, box_set, wireframes
from occviz.layers.flow import bev_flow, flow_arrows, flow_error
from occviz.layers.shapes import Arrows, Lines2D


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


class CameraLayers:
    """One camera of a keyframe as the viewers show it: its pose and intrinsics, its image, the LiDAR
    projected onto it (coloured by depth) and the overlays drawn over it.

    - ``cam_to_ego``: 4x4 camera -> ego at the LiDAR time (through the global frame, so the camera's
      own ego pose counts), the pose that makes its image and the voxels agree;
    - ``image``: (H,W,3) uint8 RGB, decoded on first use (the reader checks it then: readable, the
      size its calibration is for); ``image_hw``: (H, W), the size ``intrinsics`` are for;
    - ``encoded()``: the image file's bytes as stored (JPEG), or None (a frame built by hand);
    - ``overlays``: "overlay/pred", "overlay/errors" (and ``overlay/models/<b>/...`` for a second
      model) -> (H,W,3) uint8 images, the prediction / errors drawn over this camera's image;
    - ``lines``: "boxes" -> the frame's 3D boxes as wireframes on this image (where it has boxes);
      drawn with the boxes layer (a frame whose ``FrameLayers.boxes`` is None shows none).
    """

    def __init__(self, channel: str, cam_to_ego: np.ndarray, intrinsics: np.ndarray, image: np.ndarray | Callable[[], np.ndarray],
                 image_hw: tuple[int, int], lidar_2d: "Points", encoded: Callable[[], bytes | None] | None = None):
        self.channel, self.cam_to_ego, self.intrinsics, self.image_hw, self.lidar_2d = channel, cam_to_ego, intrinsics, tuple(image_hw), lidar_2d
        self._image = None if callable(image) else image
        self._load = image if callable(image) else None
        self._encoded = encoded
        self.overlays: dict[str, np.ndarray] = {}
        self.lines: dict[str, Lines2D] = {}

    @property
    def image(self) -> np.ndarray:
        if self._image is None:
            self._image, self._load = self._load(), None
        return self._image

    @image.setter
    def image(self, value: np.ndarray) -> None:
        self._image, self._load = value, None

    def encoded(self) -> bytes | None:
        return self._encoded() if self._encoded is not None else None


@dataclass
class FrameLayers:
    """Everything to show for one keyframe. Poses are relative to the ego at the LiDAR timestamp,
    the frame the Occ3D labels live in. ``cameras``: one group per camera the frame has, in
    nuScenes' order (``occmodel.data.frame.CAMERAS``); ``image``, ``cam_to_ego``, ``intrinsics`` and
    ``lidar_2d`` are CAM_FRONT's (the front camera is every model's)."""

    index: int
    sample_token: str
    scene_name: str
    timestamp_us: int
    ego_to_global: np.ndarray  # 4x4, ego (LiDAR time) -> global
    cameras: dict[str, CameraLayers]
    lidar_3d: Points  # LiDAR in the ego frame, coloured by distance
    voxels: dict[str, Voxels] = field(default_factory=dict)  # "gt", "mask_camera", "pred", "levels/0/kept", ...
    points: dict[str, Points] = field(default_factory=dict)  # 3D points layers in the ego frame: "rays/tp", ...
    arrows: dict[str, Arrows] = field(default_factory=dict)  # 3D arrows in the ego frame: "flow/gt", "flow/pred"
    boxes: BoxSet | None = None  # the keyframe's 3D boxes (None: it has none)
    images: dict[str, np.ndarray] = field(default_factory=dict)  # "bev/gt", "bev/pred", ... (overlays: per camera)
    scalars: dict[str, float] = field(default_factory=dict)  # "metrics/iou", ...
    night: bool = False
    dropped_points: int = 0  # non-finite LiDAR rows the reader dropped (shown when not 0)
    models: list[str] = field(default_factory=list)  # source names, in order (first = the unprefixed layers)
    metrics: list = field(default_factory=list)  # frame metrics per source (None without GT)

    @property
    def front(self) -> CameraLayers:
        return self.cameras[FRONT]

    @property
    def image(self) -> np.ndarray:
        return self.front.image

    @image.setter
    def image(self, value: np.ndarray) -> None:
        self.front.image = value

    @property
    def cam_to_ego(self) -> np.ndarray:
        return self.front.cam_to_ego

    @property
    def intrinsics(self) -> np.ndarray:
        return self.front.intrinsics

    @property
    def lidar_2d(self) -> Points:
        return self.front.lidar_2d


# --- the mask modes and the layer filter --------------------------------------------------------
MASK_MODES = ("all", "camera-visible", "LiDAR-visible")


def in_mask(v: "Voxels", mask: np.ndarray) -> "Voxels":
    """The voxels of ``v`` (finest grid) whose cell is True in the (200,200,16) ``mask``."""
    keep = mask[v.indices[:, 0], v.indices[:, 1], v.indices[:, 2]] if len(v) else np.zeros(0, bool)
    return Voxels(v.indices[keep], v.size, v.colors[keep], None if v.labels is None else v.labels[keep])


def mode_mask(gt, mask_mode: str) -> np.ndarray | None:
    """The (200,200,16) visibility mask of a mask mode (None for "all" or without GT)."""
    if mask_mode not in MASK_MODES:
        raise ValueError(f"unknown mask mode {mask_mode!r}; expected one of: {', '.join(MASK_MODES)}")
    if mask_mode == "all" or gt is None:
        return None
    return np.asarray(gt.mask_camera if mask_mode == "camera-visible" else gt.mask_lidar, bool)


def filter_layers(layers: "FrameLayers", keep: Callable[[str], bool] | None, mask_mode: str = "all", gt=None) -> "FrameLayers":
    """A copy of ``layers`` with only the voxel layers ``keep`` accepts, and pred / GT / errors /
    comparisons cut to the mask of ``mask_mode`` (``gt``: the frame's OccupancyGT; None = not cut)."""
    voxels = {k: v for k, v in layers.voxels.items() if keep is None or keep(k)}
    mask = mode_mask(gt, mask_mode)
    if mask is not None:
        voxels = {k: (in_mask(v, mask) if names.is_masked(k) else v) for k, v in voxels.items()}
    points = {k: v for k, v in layers.points.items() if keep is None or keep(k)}  # rays: not voxels, not masked
    arrows = {k: v for k, v in layers.arrows.items() if keep is None or keep(k)}
    boxes = layers.boxes if keep is None or keep(names.BOXES) else None  # the cameras' wireframes go with it
    return dataclasses.replace(layers, voxels=voxels, points=points, arrows=arrows, boxes=boxes)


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


def camera_in_lidar_ego(frame: Frame, channel: str = FRONT) -> np.ndarray:
    """``channel`` -> ego at the LiDAR timestamp (through the global frame, at that camera's own ego
    pose): the camera pose that makes image and voxels agree."""
    cam = frame.cameras[channel]
    return geometry.invert(frame.ego_to_global_lidar) @ cam.ego_to_global @ cam.cam_to_ego


def camera_layers(frame: Frame, channel: str) -> CameraLayers:
    """One camera's group: pose, intrinsics, (lazy) image and the LiDAR projected onto it with the
    devkit's chain (``Frame.project_lidar``), coloured by depth."""
    cam = frame.cameras[channel]
    proj = frame.project_lidar(channel=channel)
    # the image stays undecoded until a sink or an overlay needs its pixels
    return CameraLayers(channel, camera_in_lidar_ego(frame, channel), cam.intrinsics, lambda: cam.image, cam.image_hw,
                        Points(proj.uv.astype(np.float32), colormap(proj.depth, 1.0, 50.0)), encoded=cam.encoded)


def sensor_layers(frame: Frame) -> FrameLayers:
    """The data layers: every camera (with the LiDAR projected onto it), the LiDAR in 3D and the
    Occ3D ground truth."""
    xyz = frame.points_ego()
    dist = np.linalg.norm(xyz[:, :2], axis=1)
    layers = FrameLayers(
        index=frame.index,
        sample_token=frame.sample_token,
        scene_name=frame.scene_name,
        timestamp_us=frame.timestamp,
        ego_to_global=frame.ego_to_global_lidar,
        cameras={ch: camera_layers(frame, ch) for ch in frame.cameras},
        lidar_3d=Points(xyz.astype(np.float32), colormap(dist, 0.0, 50.0)),
        night=bool(frame.meta.get("night", False)),
        dropped_points=int(getattr(frame, "dropped_points", 0)),
    )
    if frame.gt is not None:
        gt = frame.gt
        layers.voxels[names.GT] = label_voxels(gt.semantics)
        # The visible sets are drawn as the occupied voxels each sensor sees: drawing the free ones too
        # would put ~10^5 boxes per frame on screen and hide the scene.
        layers.voxels[names.MASK_CAMERA] = label_voxels(gt.semantics, gt.mask_camera)
        layers.voxels[names.MASK_LIDAR] = label_voxels(gt.semantics, gt.mask_lidar)
        if gt.flow is not None:
            arrows = layers.arrows[names.FLOW_GT] = flow_arrows(gt.occupied, gt.flow)
            layers.images[names.bev("flow")] = bev_flow(gt.semantics, arrows)
    if frame.boxes:
        layers.boxes = box_set(frame.boxes)
        for cam in layers.cameras.values():
            cam.lines[names.BOXES] = wireframes(layers.boxes, geometry.invert(cam.cam_to_ego), cam.intrinsics, cam.image_hw)
    return layers


# --- model layers ------------------------------------------------------------------------------
# Error colours: none is near a class colour (CIEDE2000 >= 20 from every one of the palette, so an error never
# reads as a class), and they stay apart for protan, deutan and tritan readers too (>= 25 under Machado et al.'s
# simulation); the palette's saturated hues leave muted ones, told apart by lightness as well as hue.
ERROR_COLORS = {
    "tp": np.array([150, 195, 165], np.uint8),  # occupied in both: sage
    "fp": np.array([210, 165, 255], np.uint8),  # predicted occupied, free in GT: light violet
    "fn": np.array([75, 105, 0], np.uint8),  # occupied in GT, predicted free: olive
    "wrong_class": np.array([120, 90, 120], np.uint8),  # occupied in both, labels differ: mauve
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
    # The z-buffer: each pixel keeps the smallest depth rank drawn on it (one unbuffered minimum over
    # the pixel entries; a sort of them cost 3-4x more, and six cameras draw two overlays each).
    by_depth = np.argsort(proj.depth, kind="stable")
    rank = np.empty(len(by_depth), np.int64)
    rank[by_depth] = np.arange(len(by_depth))
    zbuf = np.full(hs * ws, len(by_depth), np.int64)
    np.minimum.at(zbuf, pix, rank[vox])
    winner_pix = np.flatnonzero(zbuf < len(by_depth))
    winner_vox = by_depth[zbuf[winner_pix]]
    small = np.zeros((hs * ws, 3), np.uint8)
    covered = np.zeros(hs * ws, np.uint8)
    small[winner_pix] = colors[proj.index[winner_vox]]
    covered[winner_pix] = 1
    big = cv2.resize(small.reshape(hs, ws, 3), (w, h), interpolation=cv2.INTER_NEAREST)
    mask = cv2.resize(covered.reshape(hs, ws), (w, h), interpolation=cv2.INTER_NEAREST)
    blended = cv2.addWeighted(big, alpha, image, 1 - alpha, 0)  # uint8 arithmetic on whole images: fast
    return cv2.copyTo(blended, mask, out)  # blended where covered, the image elsewhere


def level_voxels(coords: np.ndarray, stride, color) -> Voxels:
    """Voxels of a decoder level: finest-grid corner indices at ``stride`` -> cells of that level."""
    s = np.asarray(stride, dtype=np.int64)
    idx = (np.asarray(coords, dtype=np.int64).reshape(-1, 3) // s).astype(np.int32)
    return Voxels(idx, tuple(float(v) for v in geometry.VOXEL_SIZE * s), np.broadcast_to(np.asarray(color, np.uint8), (len(idx), 3)).copy())


LEVEL_COLORS = {"generated": (180, 180, 180), "kept": (60, 170, 255), "pruned": (255, 90, 60)}


def draw_overlays(layers: FrameLayers, name: str, ijk: np.ndarray, colors: np.ndarray) -> None:
    """Voxels ``ijk`` in ``colors`` drawn over every camera's image, as that camera's overlay ``name``."""
    for cam in layers.cameras.values():
        cam.overlays[name] = project_voxels(cam.image, ijk, colors, geometry.invert(cam.cam_to_ego), cam.intrinsics)


def add_model_layers(layers: FrameLayers, frame: Frame, prediction, mask: np.ndarray | None, scores=None,
                     model: str | None = None) -> dict | None:
    """Add one source's layers (input and decoder levels when it has them, prediction, errors, BEV,
    overlays, metrics) to ``layers``, named for ``model`` (None: the unprefixed names). ``mask`` is the
    evaluation mask and ``scores`` the source's ``FrameScores`` from the pipeline (None without GT).
    Returns the frame's metrics or None."""

    def key(layer: str) -> str:
        return names.prefixed(layer, model)

    fused = prediction.fused
    if fused is not None:  # a prediction folder holds labels only: no input, no levels
        layers.voxels[key(names.INPUT)] = Voxels(np.asarray(fused.coords, np.int32).reshape(-1, 3), (geometry.VOXEL_SIZE,) * 3, np.asarray(fused.rgb, np.uint8).reshape(-1, 3))
    for k, level in enumerate(prediction.levels):
        kept = np.asarray(level.kept, bool)
        layers.voxels[key(names.level(k, "generated"))] = level_voxels(level.coords, level.stride, LEVEL_COLORS["generated"])
        layers.voxels[key(names.level(k, "kept"))] = level_voxels(level.coords[kept], level.stride, LEVEL_COLORS["kept"])
        layers.voxels[key(names.level(k, "pruned"))] = level_voxels(level.coords[~kept], level.stride, LEVEL_COLORS["pruned"])
    pred = prediction.labels
    layers.voxels[key(names.PRED)] = label_voxels(pred)
    layers.images[key(names.bev(names.PRED))] = bev_image(pred)
    occ = np.argwhere(pred != FREE)
    draw_overlays(layers, key(names.overlay(names.PRED)), occ, PALETTE[pred[pred != FREE]])
    flow = getattr(prediction, "flow", None)
    if flow is not None:
        layers.arrows[key(names.FLOW_PRED)] = flow_arrows(pred != FREE, flow)
    if frame.gt is None or mask is None or scores is None:
        return None
    gt = frame.gt.semantics
    layers.images[names.bev(names.GT)] = bev_image(gt)
    sets = error_sets(pred, gt, mask)
    for name, vol in sets.items():
        layers.voxels[key(names.error(name))] = Voxels(np.argwhere(vol).astype(np.int32), (geometry.VOXEL_SIZE,) * 3, np.broadcast_to(ERROR_COLORS[name], (int(vol.sum()), 3)).copy())
    # one colour per voxel for the overlay: class errors drawn over the plain true positives
    err_ijk, err_col = [], []
    for name in names.ERROR_SETS:
        vol = sets[name] if name != "tp" else sets["tp"] & ~sets["wrong_class"]
        err_ijk.append(np.argwhere(vol))
        err_col.append(np.broadcast_to(ERROR_COLORS[name], (int(vol.sum()), 3)))
    draw_overlays(layers, key(names.overlay(names.ERRORS)), np.concatenate(err_ijk), np.concatenate(err_col))
    if flow is not None and frame.gt.flow is not None:
        layers.voxels[key(names.FLOW_ERROR)] = flow_error(sets["tp"], flow, frame.gt.flow)
    m = scores.metrics
    layers.scalars.update({key(k): v for k, v in metric_scalars(m).items()})
    add_stage_layers(layers, stage_layers(scores), key)
    if model is None and scores.rays is not None:  # the first model's rays, from the keyframe's own LiDAR
        from occviz.layers.rays import ray_layers

        layers.points.update(ray_layers(frame, pred))
    return m


def add_stage_layers(layers: FrameLayers, stages, key=lambda name: name) -> None:
    """Where the false negatives were lost (``occviz.layers.attribution``): errors/fn/<stage> voxel sets
    and metrics/levels/<k>/recall scalars, named by ``key`` (the source's prefix). The frame's summary
    is in its metrics already (``metrics["attribution"]``, put there by the pipeline)."""
    if stages is None:
        return
    for name, (ijk, color) in stages.voxels.items():
        layers.voxels[key(name)] = Voxels(ijk, (geometry.VOXEL_SIZE,) * 3, np.broadcast_to(color, (len(ijk), 3)).copy())
    layers.scalars.update({key(k): v for k, v in stages.scalars.items()})


# Comparison colours: green where A alone is right, magenta where B alone is, dark red where neither is.
COMPARE_COLORS = {
    "a_right_b_wrong": np.array([40, 200, 120], np.uint8),
    "b_right_a_wrong": np.array([200, 60, 220], np.uint8),
    "both_wrong": np.array([150, 20, 20], np.uint8),
}


def compare_sets(pred_a: np.ndarray, pred_b: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """(200,200,16) bool volumes inside ``mask``: a voxel is "right" when its label equals GT's (free included)."""
    a, b = (pred_a == gt) & mask, (pred_b == gt) & mask
    return {"a_right_b_wrong": a & ~b, "b_right_a_wrong": b & ~a, "both_wrong": mask & ~a & ~b}


def add_compare_layers(layers: FrameLayers, pred_a: np.ndarray, pred_b: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> None:
    for name, vol in compare_sets(pred_a, pred_b, gt, mask).items():
        layers.voxels[names.compare(name)] = Voxels(np.argwhere(vol).astype(np.int32), (geometry.VOXEL_SIZE,) * 3,
                                                  np.broadcast_to(COMPARE_COLORS[name], (int(vol.sum()), 3)).copy())


def metric_scalars(m: dict) -> dict[str, float]:
    """The per-frame scalars logged under metrics/; classes scored NaN (absent from both) are left out."""
    from occmodel.classes import CLASS_NAMES

    # a label set scored by rays alone (OpenOcc v2) has no voxel metrics; mAVE / Occ Score only with flow
    out = {names.metric(k): float(m[k]) for k in names.METRICS if k in m and np.isfinite(m[k])}
    for name, v in zip(CLASS_NAMES, m.get("class_iou", ())):
        if np.isfinite(v):
            out[names.class_metric(name)] = float(v)
    ray = m.get("rayiou")
    if ray is not None and ray["mean"] is not None:  # None: no ray of this frame saw a scored class
        out[names.rayiou_metric()] = float(ray["mean"])
        out.update({names.rayiou_metric(t): float(ray["at"][t]) for t in names.RAYIOU_THRESHOLDS})
    out.update({names.metric(k): float(m[k]) for k in names.FLOW_METRICS if m.get(k) is not None})
    return out


def source_list(sources) -> list:
    """None, one source, a bare Predictor, or a list of them -> a list of sources."""
    from occmodel.predictions.sources import as_source

    if sources is None:
        return []
    if not isinstance(sources, (list, tuple)):
        sources = [sources]
    return [as_source(s) for s in sources]


def model_keys(sources: list) -> list[str | None]:
    """How each source's layers are named: the first unprefixed, the others by their (path-safe) names."""
    keys: list[str | None] = [None]
    for s in sources[1:]:
        k = names.model_key(s.name)
        while k in keys:
            k += "_"
        keys.append(k)
    return keys[: len(sources)]


def describe_frame(result, sources=None) -> tuple[FrameLayers, dict | None]:
    """Everything to show for one frame of the pipeline (an ``occmodel.pipeline.frames.FrameResult``,
    one prediction per source): sensors and GT, plus each prediction source's layers (and, for two,
    the comparison sets). Returns the layers and the first source's frame metrics (None without a
    source or without GT); ``layers.metrics`` holds every source's."""
    frame = result.frame
    layers = sensor_layers(frame)
    sources = source_list(sources)
    if not sources:
        return layers, None
    mask = result.mask if frame.gt is not None else None
    scores = result.scores or [None] * len(sources)
    for src, key, prediction, sc in zip(sources, model_keys(sources), result.predictions, scores):
        layers.models.append(src.name)
        layers.metrics.append(add_model_layers(layers, frame, prediction, mask, sc, key))
    if len(result.predictions) == 2 and mask is not None:
        add_compare_layers(layers, result.predictions[0].labels, result.predictions[1].labels, frame.gt.semantics, mask)
    return layers, layers.metrics[0]
