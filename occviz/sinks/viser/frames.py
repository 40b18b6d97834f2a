"""What the Viser app keeps per keyframe, and the filters it applies before drawing.

A ``ViewFrame`` is the frame's ``FrameLayers`` (built once by the frame pipeline, which the app is
handed, so inference runs once per frame) plus what the filters need per voxel: whether each voxel of pred / GT / errors lies in
the camera- and LiDAR-visible masks, and its class(es). Filtering is then an index into arrays the
frame already has, cheap enough to run on every GUI change.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from occmodel import geometry
from occmodel.classes import CLASS_NAMES, FREE, NUM_SEMANTIC
from occviz.layers.boxes import draw_wireframes
from occviz.layers.frame import MASK_MODES, FrameLayers, Voxels
from occviz.layers.names import BOXES, PRED, is_compare, is_error, is_masked, model_of, prefixed, unprefixed

ALL_CLASSES = "all classes"
CLASS_CHOICES = (ALL_CLASSES, *CLASS_NAMES[:NUM_SEMANTIC])
IMAGE_WIDTH = 640  # the frustum image: the 1600 px original would cost ~4 MB per frame switch


class Picture:
    """An image kept as JPEG bytes while cached: twelve overlays a frame (two per camera) as arrays
    would hold ~8 MB per visited frame; as JPEG ~0.6 MB. Decoded (about 1 ms) when drawn."""

    def __init__(self, rgb: np.ndarray, quality: int = 90):
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        self.data = buf.tobytes()

    def array(self) -> np.ndarray:
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


@dataclass
class ViewFrame:
    layers: FrameLayers
    metrics: dict | None  # occmodel.eval.metrics.frame_metrics of the frame, first source (None: no model or no GT)
    has_masks: bool  # the frame has Occ3D visibility masks (mask modes apply)
    visible_in: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # layer -> mode -> (N,) bool
    classes: dict[str, np.ndarray] = field(default_factory=dict)  # layer -> (N,k) uint8 class ids (FREE = none)
    seconds: dict[str, float] = field(default_factory=dict)  # load / describe (inference included)
    overlays: dict[tuple[str, str], Picture] = field(default_factory=dict)  # (channel, "overlay/pred") -> image

    def camera_image(self, channel: str, overlay: str | None = None, boxes: bool = False) -> np.ndarray | None:
        """What a camera shows: its image, or ``overlay`` over it where the frame has that overlay
        (a frame without ground truth has no error overlay: the image then), with the 3D boxes'
        wireframes drawn over it when ``boxes`` (and the frame has boxes). None: no such camera."""
        cam = self.layers.cameras.get(channel)
        if cam is None:
            return None
        pic = self.overlays.get((channel, overlay)) if overlay else None
        img = pic.array() if pic is not None else cam.image
        lines = cam.lines.get(BOXES)
        if boxes and self.layers.boxes is not None and lines is not None and len(lines):
            img = np.ascontiguousarray(img).copy()  # the cached picture stays as it is
            h, w = cam.image_hw  # the lines are in the original image's pixels; the shown one is smaller
            draw_wireframes(img, lines, img.shape[1] / w, img.shape[0] / h, 2)
        return img


def shrink(image: np.ndarray, width: int = IMAGE_WIDTH) -> np.ndarray:
    h, w = image.shape[:2]
    if w <= width:
        return image
    return cv2.resize(image, (width, round(h * width / w)), interpolation=cv2.INTER_AREA)


def _lookup(volume: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    return volume[ijk[:, 0], ijk[:, 1], ijk[:, 2]] if len(ijk) else np.zeros(0, volume.dtype)


def _dense(v: Voxels) -> np.ndarray:
    out = np.full(geometry.GRID_SHAPE, FREE, np.uint8)
    if len(v):
        out[v.indices[:, 0], v.indices[:, 1], v.indices[:, 2]] = v.labels
    return out


def build_view_frame(layers: FrameLayers, gt=None, seconds: dict | None = None) -> ViewFrame:
    """A described frame (``gt``: its OccupancyGT, None without) made small for the cache, with the
    filter columns precomputed. ``seconds``: load / describe (inference included)."""
    metrics = layers.metrics[0] if layers.metrics else None
    # Keep only what is drawn, small (the cache holds every visited frame while the page is open): each
    # camera's image scaled down, its overlays scaled down and kept as JPEG in the ViewFrame.
    overlays = {}
    for ch, cam in layers.cameras.items():
        cam.image = shrink(cam.image)
        overlays.update({(ch, k): Picture(shrink(v)) for k, v in cam.overlays.items()})
        cam.overlays = {}
    vf = ViewFrame(layers, metrics, gt is not None, seconds=dict(seconds or {"load": 0.0, "describe": 0.0}), overlays=overlays)
    dense = {k: _dense(v) for k, v in layers.voxels.items() if unprefixed(k) == PRED and v.labels is not None}
    for name, v in layers.voxels.items():
        pred_key = prefixed(PRED, model_of(name))
        if v.labels is not None:
            vf.classes[name] = np.asarray(v.labels, np.uint8).reshape(-1, 1)
        elif gt is not None and is_error(name) and pred_key in dense:
            # An error voxel "involves" a class when GT or the prediction says it: filtering on "car"
            # shows the cars that were missed, the voxels wrongly called car, and class swaps with car.
            vf.classes[name] = np.stack([_lookup(gt.semantics, v.indices), _lookup(dense[pred_key], v.indices)], 1).astype(np.uint8)
        elif gt is not None and is_compare(name):
            # a comparison voxel involves the class GT or either model says
            cols = [_lookup(gt.semantics, v.indices)] + [_lookup(d, v.indices) for d in dense.values()]
            vf.classes[name] = np.stack(cols, 1).astype(np.uint8)
        if is_masked(name) and gt is not None:
            vf.visible_in[name] = {
                "camera-visible": _lookup(np.asarray(gt.mask_camera, bool), v.indices),
                "LiDAR-visible": _lookup(np.asarray(gt.mask_lidar, bool), v.indices),
            }
    return vf


def select(vf: ViewFrame, name: str, mask_mode: str = "all", class_name: str = ALL_CLASSES) -> Voxels:
    """The voxels of layer ``name`` that pass the mask mode and the class filter.

    The mask mode applies to pred / GT / errors (frames without GT masks are not filtered); the class
    filter to every layer that has classes (unlabelled layers -- input, decoder levels -- pass as is)."""
    if mask_mode not in MASK_MODES:
        raise ValueError(f"unknown mask mode {mask_mode!r}; expected one of: {', '.join(MASK_MODES)}")
    if class_name not in CLASS_CHOICES:
        raise ValueError(f"unknown class {class_name!r}; expected one of: {', '.join(CLASS_CHOICES)}")
    v = vf.layers.voxels[name]
    keep = np.ones(len(v), bool)
    if mask_mode != "all" and name in vf.visible_in:
        keep &= vf.visible_in[name][mask_mode]
    if class_name != ALL_CLASSES and name in vf.classes:
        keep &= (vf.classes[name] == CLASS_NAMES.index(class_name)).any(axis=1)
    if keep.all():
        return v
    return Voxels(v.indices[keep], v.size, v.colors[keep], None if v.labels is None else v.labels[keep])
