"""One picture per keyframe: the layout, the panels drawn into it, and their sidecar descriptions.

Layout of a W x H picture (``layout``), top to bottom:
- the strip (scene, frame, timestamp, IoU / mIoU / RayIoU, the error colours);
- the 3D views from one virtual camera, side by side: ``3d/gt | 3d/pred | 3d/errors`` (with a second
  model B: ``3d/gt | 3d/pred | 3d/models/<B>/pred | 3d/errors | 3d/compare``);
- bottom left, the six cameras as 2x3: front-left, front, front-right over back-left, back,
  back-right (``cam/<channel in lower case>``), each fitted into its cell keeping its aspect;
- bottom right, the BEV panels ``bev/gt | bev/pred`` (and ``bev/models/<B>/pred``), square.

Every panel is described for the sidecar as ``{"name", "rect": [x, y, w, h], "projection", "K",
"ego_from_camera"}``: K in the panel's own pixels (origin its top-left corner, pixel centres at
integer coordinates), ego_from_camera 4x4 in OpenCV axes. ``projection`` is "perspective" for the
3D and camera panels (pixel ~ K @ X_cam) and "orthographic" for the BEV panels, whose K maps
camera-frame metres without the division by depth: [u, v, 1] = K @ [x_cam, y_cam, 1], the camera
looking straight down (x_cam = -y_ego, y_cam = -x_ego). A panel with nothing to show (no GT, a
missing camera) is still laid out and described, and its picture says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from occmodel.runtime.errors import DataError
from occviz.layers import names
from occviz.layers.boxes import BoxSet, draw_wireframes
from occviz.layers.frame import COMPARE_COLORS, ERROR_COLORS, Voxels
from occviz.layers.shapes import Lines2D
from occviz.sinks.render.bev import fit_bev
from occviz.sinks.render.boxes import draw_boxes_3d, draw_footprints
from occviz.sinks.render.camera import Camera, CameraSpec, bev_camera, scaled_intrinsics
from occviz.sinks.render.raster import BACKGROUND, render_voxels

DEFAULT_SIZE = (1920, 1080)
BOX_PANELS = (names.panel_3d(names.GT), names.panel_3d(names.PRED))  # the 3D panels the boxes are drawn over (errors stay uncluttered)
MIN_SIZE = (1280, 720)
CAMERA_GRID = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
PANEL_BG = (40, 42, 46)
STRIP_BG = (12, 12, 14)
TEXT = (235, 235, 235)
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass
class CameraView:
    """One real camera: its picture (H,W,3) uint8 RGB (the image itself or an overlay drawn on it),
    its 3x3 intrinsics for that picture's size and its 4x4 pose in the ego frame (OpenCV axes)."""

    image: np.ndarray
    K: np.ndarray
    ego_from_camera: np.ndarray
    lines: Lines2D | None = None  # the boxes' wireframes on this picture (its pixels), drawn over it


@dataclass
class RenderFrame:
    """Everything one picture shows, as plain data (build it with ``frame_from_layers`` from the
    viewer's FrameLayers, or by hand). Voxel sets are ``occviz.layers.Voxels`` (indices, size,
    colours); a None set or image draws a panel saying it is missing."""

    sample_token: str
    timestamp_us: int
    scene: str = ""
    index: int = 0
    cameras: dict[str, CameraView] = field(default_factory=dict)  # by channel, e.g. "CAM_FRONT"
    gt: Voxels | None = None
    pred: Voxels | None = None
    errors: Voxels | None = None  # one colour per voxel (ERROR_COLORS)
    bev_gt: np.ndarray | None = None
    bev_pred: np.ndarray | None = None
    iou: float | None = None
    miou: float | None = None
    rayiou: float | None = None
    model: str | None = None  # the first model's name, for the captions
    # a second model (a comparison)
    model_b: str | None = None  # its path-safe key (occviz.layers.model_key), names its panels
    pred_b: Voxels | None = None
    bev_pred_b: np.ndarray | None = None
    compare: Voxels | None = None  # one colour per voxel (COMPARE_COLORS)
    iou_b: float | None = None
    miou_b: float | None = None
    rayiou_b: float | None = None
    boxes: BoxSet | None = None  # drawn over the 3D panels and the BEV panels
    bev_flow: np.ndarray | None = None  # the ground truth's flow arrows over its BEV: a panel of its own
    audit: Voxels | None = None  # the label audit's flagged voxels (AUDIT_COLORS), drawn over the 3D ground truth


def parse_size(text: str | tuple, even: bool = False) -> tuple[int, int]:
    """"WxH" (or a pair) -> (W, H), at least MIN_SIZE; ``even`` (an MP4: yuv420p halves the chroma)
    refuses odd sizes rather than rounding them, so the sidecar's rects always match the pixels."""
    try:
        if isinstance(text, str):
            a, b = text.lower().replace(" ", "").split("x")
            w, h = int(a), int(b)
        else:
            w, h = (int(v) for v in text)
    except (ValueError, TypeError):
        raise DataError(f"--size: expected WIDTHxHEIGHT in pixels, e.g. 1920x1080; got {text!r}") from None
    if w < MIN_SIZE[0] or h < MIN_SIZE[1] or w > 7680 or h > 4320:
        raise DataError(f"--size: {w}x{h} is outside {MIN_SIZE[0]}x{MIN_SIZE[1]} .. 7680x4320; choose another size")
    if even and (w % 2 or h % 2):
        raise DataError(f"--size: {w}x{h} has an odd side; an H.264 video needs even sizes (e.g. {w + w % 2}x{h + h % 2})")
    return w, h


def strip_height(size) -> int:
    return max(28, round(size[1] * 0.04))


def layout(size=DEFAULT_SIZE, model_b: str | None = None, flow: bool = False) -> dict[str, list[int]]:
    """Panel name -> [x, y, w, h] cell in a picture of ``size``; deterministic, non-overlapping.
    ``flow``: a BEV flow panel beside the other BEV panels."""
    W, H = size
    sh = strip_height(size)
    cw = (2 * W) // 9
    ch = (cw * 9) // 16
    rects: dict[str, list[int]] = {names.STRIP: [0, 0, W, sh]}
    names3d = names.panels_3d(model_b)
    w3, h3 = W // len(names3d), H - sh - 2 * ch
    for n, name in enumerate(names3d):
        rects[name] = [n * w3, sh, w3, h3]
    y0 = H - 2 * ch
    for r, row in enumerate(CAMERA_GRID):
        for c, channel in enumerate(row):
            rects[names.camera_panel(channel)] = [c * cw, y0 + r * ch, cw, ch]
    bnames = names.bev_panels(model_b, flow)
    ax, aw, ah = 3 * cw, W - 3 * cw, 2 * ch
    gap = max(4, aw // 40)
    side = min((aw - gap * (len(bnames) + 1)) // len(bnames), ah - 2 * gap)
    top = y0 + (ah - side) // 2
    span = len(bnames) * side + (len(bnames) - 1) * gap
    left = ax + (aw - span) // 2
    for n, name in enumerate(bnames):
        rects[name] = [left + n * (side + gap), top, side, side]
    return rects


def _caption(img: np.ndarray, text: str, x: int, y: int, scale: float) -> None:
    (tw, th), base = cv2.getTextSize(text, FONT, scale, 1)
    pad = max(2, int(4 * scale))
    cv2.rectangle(img, (x, y), (x + tw + 2 * pad, y + th + base + 2 * pad), (0, 0, 0), -1)
    cv2.putText(img, text, (x + pad, y + pad + th), FONT, scale, TEXT, 1, cv2.LINE_AA)


def _message(img: np.ndarray, rect, text: str, scale: float) -> None:
    x, y, w, h = rect
    (tw, th), _ = cv2.getTextSize(text, FONT, scale, 1)
    cv2.putText(img, text, (x + max(0, (w - tw) // 2), y + (h + th) // 2), FONT, scale, (150, 150, 150), 1, cv2.LINE_AA)


def _fmt(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{100 * v:.1f} %"  # percent, as every table prints it


def strip_text(frame: RenderFrame) -> str:
    """The strip's scores in percent; in a comparison each score as "A | <B's name> B"."""
    parts = [frame.scene or "scene ?", f"frame {frame.index}", f"t {frame.timestamp_us / 1e6:.6f} s"]
    for label, a, b in (("IoU", frame.iou, frame.iou_b), ("mIoU", frame.miou, frame.miou_b), ("RayIoU", frame.rayiou, frame.rayiou_b)):
        if label == "RayIoU" and a is None and b is None:
            continue
        parts.append(f"{label} {_fmt(a)}" + (f" | {frame.model_b} {_fmt(b)}" if frame.model_b is not None else ""))
    return "   ".join(parts)


def _draw_strip(img: np.ndarray, rect, frame: RenderFrame) -> None:
    x, y, w, h = rect
    img[y:y + h, x:x + w] = STRIP_BG
    scale = h / 60.0
    (_, th), _ = cv2.getTextSize("Ag", FONT, scale, 1)
    base_y = y + (h + th) // 2
    cv2.putText(img, strip_text(frame), (x + h // 3, base_y), FONT, scale, TEXT, 1, cv2.LINE_AA)
    legend = dict(ERROR_COLORS)
    if frame.compare is not None:
        legend.update(COMPARE_COLORS)
    # the legend from the right edge leftwards: a colour chip, then its name
    cx = x + w - h // 3
    for name, color in reversed(list(legend.items())):
        label = name.replace("_", " ")
        (tw, _), _ = cv2.getTextSize(label, FONT, scale * 0.85, 1)
        cx -= tw
        cv2.putText(img, label, (cx, base_y), FONT, scale * 0.85, TEXT, 1, cv2.LINE_AA)
        cx -= th + 6
        cv2.rectangle(img, (cx, base_y - th), (cx + th, base_y), tuple(int(c) for c in color), -1)
        cx -= h // 3


def _panel(name: str, rect, cam: Camera | None) -> dict:
    d = {"name": name, "rect": [int(v) for v in rect]}
    if cam is None:
        d.update({"projection": None, "K": None, "ego_from_camera": None})
    else:
        d.update(cam.sidecar())
    return d


def _fit(image: np.ndarray, rect) -> tuple[np.ndarray, list[int], float, float]:
    """Fit an image into a cell keeping its aspect: (resized, drawn rect, sx, sy)."""
    x, y, w, h = rect
    ih, iw = image.shape[:2]
    s = min(w / iw, h / ih)
    nw, nh = max(1, round(iw * s)), max(1, round(ih * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    small = cv2.resize(np.ascontiguousarray(image), (nw, nh), interpolation=interp)
    ox, oy = x + (w - nw) // 2, y + (h - nh) // 2
    return small, [ox, oy, nw, nh], nw / iw, nh / ih


def compose(
    frame: RenderFrame,
    size=DEFAULT_SIZE,
    camera: CameraSpec | None = None,
    video_index: int = 0,
    video_count: int = 1,
) -> tuple[np.ndarray, list[dict]]:
    """Draw one keyframe. ``camera``: the virtual camera of the 3D views (default: chase);
    ``video_index`` / ``video_count``: this picture's place in the video (the orbit's angle).
    Returns the (H, W, 3) uint8 RGB picture and the panels' sidecar descriptions."""
    W, H = int(size[0]), int(size[1])
    camera = camera or CameraSpec()
    rects = layout((W, H), frame.model_b, frame.bev_flow is not None)
    line = max(1, round(W / 1280))
    img = np.empty((H, W, 3), np.uint8)
    img[:] = PANEL_BG
    scale = strip_height((W, H)) / 75.0
    panels: list[dict] = []
    _draw_strip(img, rects[names.STRIP], frame)

    # 3D views: one virtual camera, the same for every panel
    names3d = names.panels_3d(frame.model_b)
    _, _, w3, h3 = rects[names3d[0]]
    vcam = camera.camera((w3, h3), video_index, video_count)
    a, b = frame.model or "prediction", frame.model_b
    panel = names.panel_3d
    sets = {
        panel(names.GT): (frame.gt, "ground truth", "no ground truth"),
        panel(names.PRED): (frame.pred, a if frame.model else "prediction", "no prediction"),
        panel(names.ERRORS): (frame.errors, "errors", "no errors (needs ground truth and a prediction)"),
    }
    if b is not None:
        sets[panel(names.prefixed(names.PRED, b))] = (frame.pred_b, str(b), "no prediction")
        sets[panel(names.COMPARE)] = (frame.compare, f"{a} vs {b}", "no comparison (needs ground truth)")
    if frame.audit is not None:
        sets[panel(names.GT)] = (over(frame.gt, frame.audit), "ground truth + label audit", "no ground truth")
    for name in names3d:
        x, y, w, h = rects[name]
        vox, caption, missing = sets[name]
        view = img[y:y + h, x:x + w]
        view[:] = BACKGROUND
        if vox is not None and len(vox):
            render_voxels(vox.indices, vox.colors, vcam, voxel_size=vox.size, out=view)
        elif vox is None:
            _message(img, rects[name], missing, scale)
        if frame.boxes is not None and name in BOX_PANELS:
            draw_boxes_3d(view, frame.boxes, vcam, line)
        _caption(img, caption, x + 4, y + 4, scale)
        cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), PANEL_BG, 1)  # a thin frame between views
        panels.append(_panel(name, rects[name], vcam))

    # the six cameras
    for row in CAMERA_GRID:
        for channel in row:
            name = names.camera_panel(channel)
            view = frame.cameras.get(channel)
            if view is None:
                _message(img, rects[name], f"{channel}: no image", scale)
                panels.append(_panel(name, rects[name], None))
                continue
            small, r, sx, sy = _fit(view.image, rects[name])
            if view.lines is not None:
                draw_wireframes(small, view.lines, sx, sy, line)
            x, y, w, h = r
            img[y:y + h, x:x + w] = small
            _caption(img, channel.removeprefix("CAM_").replace("_", " ").lower(), x + 2, y + 2, scale * 0.8)
            K = scaled_intrinsics(np.asarray(view.K, np.float64), sx, sy)
            panels.append(_panel(name, r, Camera(K, np.asarray(view.ego_from_camera, np.float64), (w, h))))

    # BEV
    captions = [(frame.bev_gt, "BEV ground truth"), (frame.bev_pred, f"BEV {a}")]
    captions += [(frame.bev_pred_b, f"BEV {b}")] if b is not None else []
    captions += [(frame.bev_flow, "BEV flow")] if frame.bev_flow is not None else []
    for name, (bev, caption) in zip(names.bev_panels(b, frame.bev_flow is not None), captions):
        x, y, w, h = rects[name]
        if bev is None:
            _message(img, rects[name], "no " + caption, scale)
        else:
            img[y:y + h, x:x + w] = fit_bev(bev, w)
            if frame.boxes is not None:
                draw_footprints(img[y:y + h, x:x + w], frame.boxes, bev_camera(w), line)
        _caption(img, caption, x + 2, y + 2, scale * 0.8)
        panels.append(_panel(name, rects[name], bev_camera(w)))
    return img, panels


def sidecar_frame(frame: RenderFrame, panels: list[dict], **extra) -> dict:
    """One entry of the sidecar's "frames" list."""
    return {"sample_token": frame.sample_token, "timestamp": int(frame.timestamp_us), "scene": frame.scene,
            "index": int(frame.index), **extra, "panels": panels}


def frame_from_layers(layers, camera_image: str = names.CAMERA, rayiou: float | None = None) -> RenderFrame:
    """The viewer's ``occviz.layers.FrameLayers`` -> a RenderFrame. ``camera_image``: "camera",
    "overlay/pred" or "overlay/errors" (what the six camera panels show; the image where a camera
    lacks that overlay)."""
    def errors(key):
        parts = []
        for name in names.ERROR_SETS:  # wrong_class drawn over (after) the plain true positives
            v = layers.voxels.get(names.prefixed(names.error(name), key))
            if v is not None:
                parts.append(v)
        if not parts:
            return None
        if len(parts) == len(names.ERROR_SETS):  # tp includes wrong_class: keep the class error colour
            tp, wrong = parts[0], parts[-1]
            keep = ~_isin(tp.indices, wrong.indices)
            parts[0] = Voxels(tp.indices[keep], tp.size, tp.colors[keep])
        return Voxels(np.concatenate([p.indices for p in parts]), parts[0].size, np.concatenate([p.colors for p in parts]))

    def joined(is_part):
        parts = [v for k, v in layers.voxels.items() if is_part(k)]
        if not parts:
            return None
        return Voxels(np.concatenate([p.indices for p in parts]), parts[0].size, np.concatenate([p.colors for p in parts]))

    cams = {}
    boxes = getattr(layers, "boxes", None)
    for ch, cam in layers.cameras.items():
        image = cam.overlays.get(camera_image) if camera_image != names.CAMERA else None
        lines = cam.lines.get(names.BOXES) if boxes is not None else None
        cams[ch] = CameraView(cam.image if image is None else image, cam.intrinsics, cam.cam_to_ego, lines)
    s = layers.scalars
    models = list(getattr(layers, "models", []) or [])
    kb = names.model_key(models[1]) if len(models) > 1 else None
    return RenderFrame(
        sample_token=layers.sample_token, timestamp_us=int(layers.timestamp_us), scene=layers.scene_name, index=int(layers.index),
        cameras=cams, gt=layers.voxels.get(names.GT), pred=layers.voxels.get(names.PRED), errors=errors(None),
        bev_gt=layers.images.get(names.bev(names.GT)), bev_pred=layers.images.get(names.bev(names.PRED)),
        iou=s.get(names.metric("iou")), miou=s.get(names.metric("miou")), rayiou=rayiou, model=models[0] if models else None,
        model_b=kb, pred_b=layers.voxels.get(names.prefixed(names.PRED, kb)) if kb else None,
        bev_pred_b=layers.images.get(names.prefixed(names.bev(names.PRED), kb)) if kb else None,
        compare=joined(names.is_compare) if kb else None,
        iou_b=s.get(names.prefixed(names.metric("iou"), kb)) if kb else None, miou_b=s.get(names.prefixed(names.metric("miou"), kb)) if kb else None,
        rayiou_b=s.get(names.prefixed(names.rayiou_metric(), kb)) if kb else None,
        boxes=boxes, bev_flow=layers.images.get(names.bev("flow")), audit=joined(names.is_audit),
    )


def over(base: Voxels | None, top: Voxels) -> Voxels:
    """``top``'s voxels in their colours, and ``base``'s where ``top`` has none (one colour per voxel)."""
    if base is None or len(base) == 0:
        return top
    keep = ~_isin(base.indices, top.indices)
    return Voxels(np.concatenate([base.indices[keep], top.indices]), base.size, np.concatenate([base.colors[keep], top.colors]))


def _isin(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rows of (N,3) int ``a`` that are rows of ``b``."""
    if len(b) == 0:
        return np.zeros(len(a), bool)
    key = lambda v: (v[:, 0].astype(np.int64) * 4096 + v[:, 1]) * 4096 + v[:, 2]  # noqa: E731
    return np.isin(key(a), key(b))
