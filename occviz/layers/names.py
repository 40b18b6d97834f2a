"""The one vocabulary of layer ids, Rerun entity paths and Viser node names.

A layer id is what ``FrameLayers`` keys its voxels, images and scalars by (``pred``, ``errors/fp``,
``levels/0/kept``, ``bev/pred``, ``metrics/miou``, a camera's ``overlay/errors``); the Rerun sink logs
voxel layers under ``world/ego/occ/``, overlays under their camera's ``world/ego/<cam>/`` and the rest
at the root; the Viser app draws each under ``node_name``. The second model of a comparison has the
same ids with ``models/<B>/`` after the first component of bev/overlay/metrics ids, before the
others (``prefixed``). ``ENTITY_TEMPLATES`` lists every Rerun path (docs/entities.md, checked by a
test); ``occviz render``'s sidecar names its picture's panels by ``panels_3d``, ``camera_panel`` and
``bev_panels``. Everything that builds or parses these names asks this module, and code spells the
fixed layers by their constants (``GT``, ``PRED`` ...): tests/test_vocabulary.py fails on a name
spelled anywhere else.
"""

from __future__ import annotations

import re
from typing import Callable, Iterable

# --- the fixed layers, by name (code spells these, never the strings) ----------------------------------
CAMERA = "camera"  # the frustums, one per camera; also what a camera panel shows without an overlay
LIDAR_POINTS = "lidar"  # the LiDAR in 3D (and, under each camera, projected onto its image)
GT = "gt"
MASK_CAMERA, MASK_LIDAR = "mask_camera", "mask_lidar"
INPUT = "input"  # the model's fused sparse input
PRED = "pred"
ERRORS, LEVELS, COMPARE = "errors", "levels", "compare"  # groups (and the all-errors / comparison render panels)

# --- the sets -------------------------------------------------------------------------------------
ERROR_SETS = ("tp", "fp", "fn", "wrong_class")
LEVEL_SETS = ("generated", "kept", "pruned")
COMPARE_SETS = ("a_right_b_wrong", "b_right_a_wrong", "both_wrong")
FN_PREFIX = "errors/fn/"
METRICS = ("iou", "miou", "precision", "recall")
RAYIOU_THRESHOLDS = ("1", "2", "4")  # metres, SparseOcc's
RAY_OUTCOMES = ("tp", "early", "late", "wrong_class", "missed")  # decided in this order (occmodel.eval.rayiou)
CAMERA_OVERLAYS = ("pred", "errors")
BOXES = "boxes"  # the keyframe's 3D boxes (with their velocity arrows and their wireframes on every camera)
FLOW_GT, FLOW_PRED, FLOW_ERROR = "flow/gt", "flow/pred", "flow/error"
FLOW_ARROWS = (FLOW_GT, FLOW_PRED)  # arrow layers; flow/error is a voxel layer
AUDIT_ROOT = "audit"  # the label audit's flagged voxels, one layer per check (occmodel.eval.audit)


def error(name: str) -> str:
    return f"{ERRORS}/{name}"


def level(k, name: str) -> str:
    return f"{LEVELS}/{k}/{name}"


def fn_stage(stage: str) -> str:
    """``not_generated`` / ``pruned/<k>`` / ``head_free`` -> ``errors/fn/<stage>``."""
    return FN_PREFIX + stage


def compare(name: str) -> str:
    return f"{COMPARE}/{name}"


def audit(check: str) -> str:
    """The layer id of one audit check's flagged voxels: ``audit/<check>``."""
    return f"{AUDIT_ROOT}/{check}"


def is_audit(name: str) -> bool:
    return name.startswith(AUDIT_ROOT + "/")


def audit_layers() -> tuple[str, ...]:
    from occmodel.eval.audit import CHECKS

    return tuple(audit(c) for c in CHECKS)


def bev(name: str) -> str:
    return f"bev/{name}"


def overlay(name: str) -> str:
    return f"overlay/{name}"


METRICS_ROOT = "metrics"


def metric(name: str) -> str:
    return f"{METRICS_ROOT}/{name}"


def class_metric(class_name: str) -> str:
    return metric(f"class/{class_name}")


def level_recall(k) -> str:
    return metric(f"levels/{k}/recall")


def rayiou_metric(threshold: str | None = None) -> str:
    """``metrics/rayiou`` (the mean of the three thresholds) or ``metrics/rayiou/<t>``."""
    return metric("rayiou" if threshold is None else f"rayiou/{threshold}")


FLOW_METRICS = ("mave", "occscore")  # OpenOcc v2's per-frame mAVE and Occ Score (occmodel.eval.occscore)


def ray(outcome: str) -> str:
    """The layer id of one ray outcome: ``rays/<outcome>``."""
    return f"rays/{outcome}"


RAY_LAYERS = tuple(ray(o) for o in RAY_OUTCOMES)


COMPARE_LAYERS = tuple(compare(c) for c in COMPARE_SETS)
DATA_LAYERS = (CAMERA, LIDAR_POINTS, GT, MASK_CAMERA, MASK_LIDAR, BOXES, FLOW_GT)
MODEL_LAYERS = (INPUT, PRED, *(error(e) for e in ERROR_SETS), *RAY_LAYERS, FLOW_PRED, FLOW_ERROR)
LAYER_NAMES = (*DATA_LAYERS, *MODEL_LAYERS)  # fixed names; levels/<k>/<set>, errors/fn/<stage> and compare/<set> besides
LAYER_GROUPS = ("all", ERRORS, LEVELS, COMPARE, "flow", AUDIT_ROOT)
CAMERA_IMAGES = (CAMERA, *(overlay(o) for o in CAMERA_OVERLAYS))
_LEVEL = re.compile(r"^levels/(\d+)/(generated|kept|pruned)$")
_FN_STAGE = re.compile(r"^errors/fn/(not_generated|head_free|pruned/\d+)$")


def fn_stage_names(n_levels: int) -> list[str]:
    """The stage layers of a model with ``n_levels`` decoder levels, in pipeline order."""
    from occmodel.eval.attribution import stage_names  # the decoder's stage order (wrong_class is errors/wrong_class)

    return [fn_stage(s) for s in stage_names(n_levels) if s != "wrong_class"]


def layer_names(decoder_depth: int | None, has_input: bool = True, compare: bool = False) -> list[str]:
    """Every layer a view can show, in panel order; ``decoder_depth`` None = no model."""
    names = list(DATA_LAYERS)
    if decoder_depth is not None:
        names += [n for n in MODEL_LAYERS if has_input or n != "input"]
        names += [level(k, s) for k in range(decoder_depth) for s in LEVEL_SETS]
        if decoder_depth:  # where the false negatives were lost: only a model with levels has them
            names += fn_stage_names(decoder_depth)
        if compare:
            names += list(COMPARE_LAYERS)
    return names


def known_layer(name: str) -> bool:
    """A name a session may list: a fixed layer, a decoder level set, a stage, a comparison set or a group."""
    return (name in LAYER_NAMES or name in LAYER_GROUPS or bool(_LEVEL.match(name)) or bool(_FN_STAGE.match(name))
            or name in COMPARE_LAYERS or name in audit_layers())


def is_level(name: str) -> bool:
    return bool(_LEVEL.match(name))


def is_fn_stage(name: str) -> bool:
    return name.startswith(FN_PREFIX)


def is_compare(name: str) -> bool:
    """A comparison set (``compare/<set>``)."""
    return name.startswith(COMPARE + "/")


def is_error(name: str) -> bool:
    """A layer of the errors group: errors/<set> and the false-negative stages (of any model)."""
    return unprefixed(name).startswith("errors/")


LABELS = {
    "camera": "cameras (frustums)", "lidar": "LiDAR points", "gt": "ground truth", "mask_camera": "GT camera-visible",
    "mask_lidar": "GT LiDAR-visible", "input": "model input", "pred": "prediction", "errors/tp": "true positive",
    "errors/fp": "false positive", "errors/fn": "false negative", "errors/wrong_class": "wrong class",
    "compare/a_right_b_wrong": "A right, B wrong", "compare/b_right_a_wrong": "B right, A wrong",
    "compare/both_wrong": "both wrong", "rays/tp": "rays: right (2 m)", "rays/early": "rays: surface early",
    "rays/late": "rays: surface late", "rays/wrong_class": "rays: wrong class", "rays/missed": "rays: missed",
    BOXES: "3D boxes", FLOW_GT: "flow: ground truth", FLOW_PRED: "flow: prediction", FLOW_ERROR: "flow: error (true positives)",
    audit("missing"): "audit: LiDAR hit, labelled free", audit("unsupported"): "audit: label without a return",
    audit("outside_box"): "audit: movable outside every box", audit("trail"): "audit: trail of a moving box",
    audit("unobserved"): "audit: label outside both masks", audit("mask_camera"): "audit: mask_camera vs the rule",
}


def stage_label(layer: str) -> str:
    """The checkbox label of a stage layer (``errors/fn/pruned/1`` -> "FN pruned at level 1")."""
    stage = layer[len(FN_PREFIX):]
    return {"not_generated": "FN never generated", "head_free": "FN head said free"}.get(stage, f"FN {stage.replace('/', ' at level ')}")


def layer_label(layer: str) -> str:
    """The checkbox label of a layer (unique, so a client can find each checkbox by its label)."""
    if layer in LABELS:
        return LABELS[layer]
    if layer.startswith(FN_PREFIX):
        return stage_label(layer)
    m = _LEVEL.match(layer)
    if m:
        return f"level {m.group(1)} {m.group(2)}"
    return layer  # a layer added without a label still gets a unique one


# --- models ----------------------------------------------------------------------------------------
_ROOTED = ("bev", "overlay", "metrics")  # ids whose model prefix goes after their first component


def model_key(name: str) -> str:
    """A source's name as an entity-path component: names come from users and folders, not code."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "model"


def prefixed(layer: str, model: str | None) -> str:
    """``pred`` of the second model -> ``models/<model>/pred``; ``bev/pred`` -> ``bev/models/<model>/pred``."""
    if model is None:
        return layer
    head, _, rest = layer.partition("/")
    if head in _ROOTED and rest:
        return f"{head}/models/{model}/{rest}"
    return f"models/{model}/{layer}"


def model_of(layer: str) -> str | None:
    """The model key of a prefixed id (None: the first model's, or a shared layer)."""
    parts = layer.split("/")
    if parts[0] == "models" and len(parts) > 2:
        return parts[1]
    if len(parts) > 3 and parts[1] == "models":
        return parts[2]
    return None


def unprefixed(layer: str) -> str:
    parts = layer.split("/")
    if parts[0] == "models" and len(parts) > 2:
        return "/".join(parts[2:])
    if len(parts) > 3 and parts[1] == "models":
        return "/".join([parts[0], *parts[3:]])
    return layer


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
    return name not in (bev("gt"), bev("flow")) and (name in ("input", "pred", FLOW_PRED, FLOW_ERROR)
                                                     or head in ("errors", "levels", "overlay", "bev", "metrics"))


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


# --- Rerun entity paths ----------------------------------------------------------------------------
WORLD = "world"
EGO = "world/ego"
OCC = "world/ego/occ"
LIDAR = "world/ego/lidar"
SUMMARY = "summary"


IMAGE = "image"  # under a camera's path: its picture (beside its projected LiDAR and its overlays)


def camera_path(channel: str) -> str:
    """``CAM_FRONT_LEFT`` -> ``world/ego/cam_front_left`` (CAM_FRONT keeps ``world/ego/cam_front``)."""
    return f"{EGO}/{channel.lower()}"


def camera_entity(channel: str, what: str) -> str:
    """``image``, ``lidar`` or an overlay id of one camera -> its path."""
    return f"{camera_path(channel)}/{what}"


def voxel_path(layer: str) -> str:
    """Where a voxel layer is logged: ``world/ego/occ/<layer>``; the audit's beside it, ``world/ego/audit/<check>``."""
    if is_audit(layer):
        return f"{EGO}/{layer}"
    return f"{OCC}/{layer}"


def points_path(layer: str) -> str:
    """Where a 3D points or arrows layer (``rays/<outcome>``, ``flow/gt``) is logged: under the ego, beside ``occ``."""
    return f"{EGO}/{layer}"


BOXES_PATH = f"{EGO}/{BOXES}"
BOX_VELOCITY_PATH = f"{BOXES_PATH}/velocity"


def _templates() -> tuple[str, ...]:
    cam, k, b = "<cam>", "<k>", "<B>"
    occ = [voxel_path(n) for n in ("gt", "mask_camera", "mask_lidar", "input")]
    occ += [voxel_path(level(k, s)) for s in LEVEL_SETS] + [voxel_path("pred")]
    occ += [voxel_path(error(e)) for e in ERROR_SETS]
    occ += [voxel_path(fn_stage(s)) for s in ("not_generated", f"pruned/{k}", "head_free")]
    occ += [voxel_path(compare(c)) for c in COMPARE_SETS]
    second = [voxel_path(prefixed("pred", b)), voxel_path(prefixed("errors/...", b)),
              *(camera_entity(cam, prefixed(overlay(o), b)) for o in CAMERA_OVERLAYS),
              prefixed(bev("pred"), b), prefixed(metric("..."), b)]
    return (WORLD, EGO, camera_path(cam), camera_entity(cam, IMAGE), camera_entity(cam, LIDAR_POINTS),
            *(camera_entity(cam, overlay(o)) for o in CAMERA_OVERLAYS), LIDAR, *occ,
            *(points_path(r) for r in RAY_LAYERS),
            BOXES_PATH, BOX_VELOCITY_PATH, camera_entity(cam, BOXES), *(points_path(f) for f in FLOW_ARROWS), voxel_path(FLOW_ERROR),
            points_path(prefixed(FLOW_PRED, b)), voxel_path(prefixed(FLOW_ERROR, b)), bev("flow"),
            *(voxel_path(a) for a in audit_layers()),
            bev("pred"), bev("gt"), *(metric(m) for m in METRICS), class_metric("<name>"), level_recall(k),
            rayiou_metric(), *(rayiou_metric(t) for t in RAYIOU_THRESHOLDS), *(metric(m) for m in FLOW_METRICS),
            *second, SUMMARY)


# Every path a recording may hold: ``<cam>``, ``<k>``, ``<name>``, ``<B>`` stand for one component
# (a camera, a decoder level, a class, the second model's key), ``...`` for the rest of a path.
ENTITY_TEMPLATES = _templates()


def template_regex(template: str) -> re.Pattern:
    parts = re.split(r"(<[^>]+>|\.\.\.)", template)
    return re.compile("^" + "".join("[^/]+" if p.startswith("<") else ".+" if p == "..." else re.escape(p) for p in parts) + "$")


def entity_template(path: str) -> str | None:
    """The template of ``ENTITY_TEMPLATES`` a logged path is an instance of (None: none)."""
    return next((t for t in ENTITY_TEMPLATES if template_regex(t).match(path)), None)


# --- the rendered picture's panels (``occviz render``'s sidecar names them) ---------------------------
STRIP = "strip"  # the scores along the top


def panel_3d(layer: str) -> str:
    """The 3D view of a layer (``gt``, ``pred``, ``models/<B>/pred``) or group (``errors``, ``compare``)."""
    return f"3d/{layer}"


def camera_panel(channel: str) -> str:
    """``CAM_FRONT_LEFT`` -> ``cam/cam_front_left``."""
    return f"cam/{channel.lower()}"


def panels_3d(model_b: str | None = None) -> list[str]:
    """The 3D views left to right: GT | prediction | errors (with B: GT | A | B | A's errors | comparison)."""
    if model_b is None:
        return [panel_3d(GT), panel_3d(PRED), panel_3d(ERRORS)]
    return [panel_3d(GT), panel_3d(PRED), panel_3d(prefixed(PRED, model_b)), panel_3d(ERRORS), panel_3d(COMPARE)]


def bev_panels(model_b: str | None = None, flow: bool = False) -> list[str]:
    """The BEV panels left to right; each is named by the BEV image layer it shows."""
    return ([bev(GT), bev(PRED)] + ([prefixed(bev(PRED), model_b)] if model_b is not None else [])
            + ([bev("flow")] if flow else []))


# --- Viser nodes -----------------------------------------------------------------------------------
def camera_node(channel: str) -> str:
    """The ``LayerNodes`` key of one camera's frustum: the "camera" layer is CAM_FRONT's (its node
    ``/cam_front``), ``camera/<CHANNEL>`` each other camera's."""
    return "camera" if channel == "CAM_FRONT" else f"camera/{channel}"


def node_name(layer: str) -> str:
    """The Viser scene node of a layer: ``/lidar``, one frustum per camera (``/cam_front``, ...),
    ``/occ/<layer>`` for voxel layers."""
    if layer == "lidar":
        return "/lidar"
    if layer == BOXES:
        return "/boxes"
    if is_audit(layer):
        return "/" + layer
    if layer == "camera":
        return "/cam_front"
    if layer.startswith("camera/"):  # a nuScenes channel name (the reader knows only those six), not data
        return "/" + layer.split("/", 1)[1].lower()
    # Viser nodes form a tree: under /occ/errors/fn, the stage layers (errors/fn/<stage>) would vanish
    # whenever the fn layer is hidden or redrawn. They get their own branch.
    return "/occ/" + layer.replace(FN_PREFIX, "why_missed/")
