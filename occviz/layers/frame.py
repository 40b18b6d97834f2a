"""A viewer-neutral description of one keyframe: named voxel sets, images, points and scalars.

Built from a Frame (and, when prediction sources are given, their Predictions and metrics); each sink
(Rerun, Viser) turns it into its own calls. Layer names are the entity-path suffixes the Rerun sink logs
under ``world/ego/occ/`` and, per camera, ``world/ego/<channel in lower case>/`` (one ``CameraLayers``
group per camera the frame has: image, projected LiDAR, ``overlay/*``), so the two backends show the
same things by the same names. This module is also the one place that names layers (the vocabulary below: what exists,
what a mask mode cuts, how a layer is labelled, how a session's layer list selects): the Rerun sink,
the Viser sink, sessions and the mask filter all read it, so a new layer is added here once.

With two sources (a comparison), the first drives the usual names (``pred``, ``errors/fp``,
``bev/pred``, ``metrics/miou`` ...); the second's are the same names with ``models/<name>/`` after
the first component (``models/b/pred``, ``bev/models/b/pred``, ``metrics/models/b/miou``), and the
``compare/*`` sets say, inside the evaluation mask, where one is right and the other wrong.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from typing import Callable, Iterable

import cv2
import numpy as np

from occmodel import geometry
from occmodel.classes import FREE, PALETTE
from occmodel.data.frame import FRONT, Frame
from occviz.layers.attribution import FN_PREFIX, fn_layer_names, stage_label, stage_layers
from occmodel.eval.regions import DEFAULT_REGION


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
      model) -> (H,W,3) uint8 images, the prediction / errors drawn over this camera's image.
    """

    def __init__(self, channel: str, cam_to_ego: np.ndarray, intrinsics: np.ndarray, image: np.ndarray | Callable[[], np.ndarray],
                 image_hw: tuple[int, int], lidar_2d: "Points", encoded: Callable[[], bytes | None] | None = None):
        self.channel, self.cam_to_ego, self.intrinsics, self.image_hw, self.lidar_2d = channel, cam_to_ego, intrinsics, tuple(image_hw), lidar_2d
        self._image = None if callable(image) else image
        self._load = image if callable(image) else None
        self._encoded = encoded
        self.overlays: dict[str, np.ndarray] = {}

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
    ``lidar_2d`` are CAM_FRONT's, as before the viewer showed six cameras."""

    index: int
    sample_token: str
    scene_name: str
    timestamp_us: int
    ego_to_global: np.ndarray  # 4x4, ego (LiDAR time) -> global
    cameras: dict[str, CameraLayers]
    lidar_3d: Points  # LiDAR in the ego frame, coloured by distance
    voxels: dict[str, Voxels] = field(default_factory=dict)  # "gt", "mask_camera", "pred", "levels/0/kept", ...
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


# --- the layer vocabulary ----------------------------------------------------------------------
ERROR_SETS = ("tp", "fp", "fn", "wrong_class")
LEVEL_SETS = ("generated", "kept", "pruned")
COMPARE_SETS = ("a_right_b_wrong", "b_right_a_wrong", "both_wrong")
DATA_LAYERS = ("camera", "lidar", "gt", "mask_camera", "mask_lidar")
MODEL_LAYERS = ("input", "pred", *(f"errors/{e}" for e in ERROR_SETS))
LAYER_NAMES = (*DATA_LAYERS, *MODEL_LAYERS)  # fixed names; levels/<k>/<set> and compare/<set> besides
LAYER_GROUPS = ("all", "errors", "levels", "compare")
MASK_MODES = ("all", "camera-visible", "LiDAR-visible")
CAMERA_IMAGES = ("camera", "overlay/pred", "overlay/errors")
_LEVEL = re.compile(r"^levels/\d+/(generated|kept|pruned)$")
_FN_STAGE = re.compile(r"^errors/fn/(not_generated|head_free|pruned/\d+)$")  # occviz.layers.attribution
LABELS = {
    "camera": "cameras (frustums)", "lidar": "LiDAR points", "gt": "ground truth", "mask_camera": "GT camera-visible",
    "mask_lidar": "GT LiDAR-visible", "input": "model input", "pred": "prediction", "errors/tp": "true positive",
    "errors/fp": "false positive", "errors/fn": "false negative", "errors/wrong_class": "wrong class",
    "compare/a_right_b_wrong": "A right, B wrong", "compare/b_right_a_wrong": "B right, A wrong",
    "compare/both_wrong": "both wrong",
}


def layer_names(decoder_depth: int | None, has_input: bool = True, compare: bool = False) -> list[str]:
    """Every layer a view can show, in panel order; ``decoder_depth`` None = no model."""
    names = list(DATA_LAYERS)
    if decoder_depth is not None:
        names += [n for n in MODEL_LAYERS if has_input or n != "input"]
        names += [f"levels/{k}/{s}" for k in range(decoder_depth) for s in LEVEL_SETS]
        if decoder_depth:  # where the false negatives were lost: only a model with levels has them
            names += fn_layer_names(decoder_depth)
        if compare:
            names += [f"compare/{c}" for c in COMPARE_SETS]
    return names


def known_layer(name: str) -> bool:
    """A name a session may list: a fixed layer, a decoder level set, a comparison set or a group."""
    return name in LAYER_NAMES or name in LAYER_GROUPS or bool(_LEVEL.match(name)) or bool(_FN_STAGE.match(name)) or name in (f"compare/{c}" for c in COMPARE_SETS)


def layer_label(layer: str) -> str:
    """The checkbox label of a layer (unique, so a client can find each checkbox by its label)."""
    if layer in LABELS:
        return LABELS[layer]
    if layer.startswith(FN_PREFIX):
        return stage_label(layer)
    if _LEVEL.match(layer):
        _, k, s = layer.split("/")
        return f"level {k} {s}"
    return layer  # a layer added without a label still gets a unique one


def is_masked(name: str) -> bool:
    """Layers a mask mode applies to: pred, GT, errors and comparisons (of every model). The mask
    layers already are "GT inside a mask", and the model's input and decoder levels are not scored."""
    base = unprefixed(name)
    return base in ("pred", "gt") or base.startswith(("errors/", "compare/"))


def is_model_layer(name: str) -> bool:
    """Layers each prediction source has its own of (what a model selector switches): input, pred,
    errors, decoder levels, its camera overlays, its BEV and its metrics. GT, masks, sensors and the
    comparison sets are shared."""
    head = name.split("/")[0]
    return name != "bev/gt" and (name in ("input", "pred") or head in ("errors", "levels", "overlay", "bev", "metrics"))


def model_key(name: str) -> str:
    """A source's name as an entity-path component: names come from users and folders, not code."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "model"


def prefixed(layer: str, model: str | None) -> str:
    """``pred`` of the second model -> ``models/<model>/pred``; ``bev/pred`` -> ``bev/models/<model>/pred``."""
    if model is None:
        return layer
    head, _, rest = layer.partition("/")
    if head in ("bev", "overlay", "metrics") and rest:
        return f"{head}/models/{model}/{rest}"
    return f"models/{model}/{layer}"


def unprefixed(layer: str) -> str:
    parts = layer.split("/")
    if parts[0] == "models" and len(parts) > 2:
        return "/".join(parts[2:])
    if len(parts) > 3 and parts[1] == "models":
        return "/".join([parts[0], *parts[3:]])
    return layer


def layer_predicate(names: Iterable[str] | None) -> Callable[[str], bool] | None:
    """Layer selection -> predicate. Names are layer names ("gt", "errors/fp", "levels/0/kept") or the
    groups "errors", "levels", "compare", "all"; None or "all" keeps everything. A selection applies to
    every model's layers alike (``pred`` keeps ``models/b/pred`` too)."""
    if names is None:
        return None
    names = set(names)
    if "all" in names:
        return None

    def keep(layer: str) -> bool:
        base = unprefixed(layer)
        return base in names or base.split("/")[0] in names

    return keep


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
        voxels = {k: (in_mask(v, mask) if is_masked(k) else v) for k, v in voxels.items()}
    return dataclasses.replace(layers, voxels=voxels)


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


def add_model_layers(layers: FrameLayers, frame: Frame, prediction, mask: np.ndarray | None, model: str | None = None) -> dict | None:
    """Add one source's layers (input and decoder levels when it has them, prediction, errors, BEV,
    overlays, metrics) to ``layers``, named for ``model`` (None: the unprefixed names). ``mask`` is the
    evaluation mask (None without GT). Returns the frame's metrics or None."""
    from occmodel.eval.metrics import frame_metrics

    def key(layer: str) -> str:
        return prefixed(layer, model)

    fused = prediction.fused
    if fused is not None:  # a prediction folder holds labels only: no input, no levels
        layers.voxels[key("input")] = Voxels(np.asarray(fused.coords, np.int32).reshape(-1, 3), (geometry.VOXEL_SIZE,) * 3, np.asarray(fused.rgb, np.uint8).reshape(-1, 3))
    for k, level in enumerate(prediction.levels):
        kept = np.asarray(level.kept, bool)
        layers.voxels[key(f"levels/{k}/generated")] = level_voxels(level.coords, level.stride, LEVEL_COLORS["generated"])
        layers.voxels[key(f"levels/{k}/kept")] = level_voxels(level.coords[kept], level.stride, LEVEL_COLORS["kept"])
        layers.voxels[key(f"levels/{k}/pruned")] = level_voxels(level.coords[~kept], level.stride, LEVEL_COLORS["pruned"])
    pred = prediction.labels
    layers.voxels[key("pred")] = label_voxels(pred)
    layers.images[key("bev/pred")] = bev_image(pred)
    occ = np.argwhere(pred != FREE)
    draw_overlays(layers, key("overlay/pred"), occ, PALETTE[pred[pred != FREE]])
    if frame.gt is None or mask is None:
        return None
    gt = frame.gt.semantics
    layers.images["bev/gt"] = bev_image(gt)
    sets = error_sets(pred, gt, mask)
    for name, vol in sets.items():
        layers.voxels[key(f"errors/{name}")] = Voxels(np.argwhere(vol).astype(np.int32), (geometry.VOXEL_SIZE,) * 3, np.broadcast_to(ERROR_COLORS[name], (int(vol.sum()), 3)).copy())
    # one colour per voxel for the overlay: class errors drawn over the plain true positives
    err_ijk, err_col = [], []
    for name in ("tp", "fp", "fn", "wrong_class"):
        vol = sets[name] if name != "tp" else sets["tp"] & ~sets["wrong_class"]
        err_ijk.append(np.argwhere(vol))
        err_col.append(np.broadcast_to(ERROR_COLORS[name], (int(vol.sum()), 3)))
    draw_overlays(layers, key("overlay/errors"), np.concatenate(err_ijk), np.concatenate(err_col))
    m = frame_metrics(pred, gt, mask)
    layers.scalars.update({key(k): v for k, v in metric_scalars(m).items()})
    add_stage_layers(layers, m, stage_layers(prediction, gt, mask), key)
    return m


def add_stage_layers(layers: FrameLayers, metrics: dict, stages, key=lambda name: name) -> None:
    """Where the false negatives were lost (``occviz.layers.attribution``): errors/fn/<stage> voxel sets,
    metrics/levels/<k>/recall scalars (named by ``key``, the source's prefix), and the frame's summary
    under ``metrics["attribution"]``."""
    if stages is None:
        return
    for name, (ijk, color) in stages.voxels.items():
        layers.voxels[key(name)] = Voxels(ijk, (geometry.VOXEL_SIZE,) * 3, np.broadcast_to(color, (len(ijk), 3)).copy())
    layers.scalars.update({key(k): v for k, v in stages.scalars.items()})
    metrics["attribution"] = stages.summary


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
        layers.voxels[f"compare/{name}"] = Voxels(np.argwhere(vol).astype(np.int32), (geometry.VOXEL_SIZE,) * 3,
                                                  np.broadcast_to(COMPARE_COLORS[name], (int(vol.sum()), 3)).copy())


def metric_scalars(m: dict) -> dict[str, float]:
    """The per-frame scalars logged under metrics/; classes scored NaN (absent from both) are left out."""
    from occmodel.classes import CLASS_NAMES

    out = {f"metrics/{k}": float(m[k]) for k in ("iou", "miou", "precision", "recall") if np.isfinite(m[k])}
    for name, v in zip(CLASS_NAMES, m["class_iou"]):
        if np.isfinite(v):
            out[f"metrics/class/{name}"] = float(v)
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
        k = model_key(s.name)
        while k in keys:
            k += "_"
        keys.append(k)
    return keys[: len(sources)]


def describe_frame(frame: Frame, sources=None, region: str = DEFAULT_REGION) -> tuple[FrameLayers, dict | None]:
    """Everything to show for one frame: sensors and GT, plus each prediction source's layers (and,
    for two, the comparison sets). Returns the layers and the first source's frame metrics (None
    without a source or without GT); ``layers.metrics`` holds every source's."""
    layers = sensor_layers(frame)
    sources = source_list(sources)
    if not sources:
        return layers, None
    from occmodel.eval.metrics import evaluation_mask

    mask = evaluation_mask(frame, region) if frame.gt is not None else None
    labels = []
    for src, key in zip(sources, model_keys(sources)):
        prediction = src.predict(frame)
        layers.models.append(src.name)
        layers.metrics.append(add_model_layers(layers, frame, prediction, mask, key))
        labels.append(prediction.labels)
    if len(labels) == 2 and mask is not None:
        add_compare_layers(layers, labels[0], labels[1], frame.gt.semantics, mask)
    return layers, layers.metrics[0]
