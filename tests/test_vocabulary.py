"""One vocabulary in fact: no layer id, entity path, Viser node or render panel is spelled outside
occviz/layers/names.py. The scan reads the source (string constants and the text of f-strings, not
docstrings or prose) of occviz/ and occmodel/; what counts as a name is derived from names.py itself,
so a layer added there is guarded at once."""

from __future__ import annotations

import ast
from pathlib import Path

from occmodel.data.frame import CAMERAS
from occviz.layers import names

REPO = Path(__file__).resolve().parents[1]
VOCABULARY = REPO / "occviz" / "layers" / "names.py"
# FrameLayers' dicts and a camera's: their keys are layer ids
LAYER_DICTS = {"voxels", "images", "scalars", "points", "arrows", "overlays", "lines"}


def _vocabulary() -> list[str]:
    """Every name names.py builds: entity paths, layer ids (both models'), Viser nodes, render panels."""
    layers = names.layer_names(3, compare=True) + list(names.CAMERA_IMAGES) + list(names.FLOW_ARROWS) + [names.bev("flow")]
    layers += [names.bev(names.GT), names.bev(names.PRED), names.metric("iou"), names.level_recall(0), names.rayiou_metric("1")]
    layers += [names.prefixed(x, "b") for x in layers]
    nodes = [names.node_name(x) for x in layers] + [names.node_name(names.camera_node(c)) for c in CAMERAS]
    nodes += [names.camera_node(c) for c in CAMERAS]
    panels = names.panels_3d("b") + names.bev_panels("b", flow=True) + [names.camera_panel(c) for c in CAMERAS]
    return [*names.ENTITY_TEMPLATES, *layers, *nodes, *panels]


def _heads() -> set[str]:
    """The first component of every multi-component name (``world``, ``bev``, ``errors``, ``occ``, ``3d`` ...)."""
    return {v.strip("/").split("/")[0] for v in _vocabulary() if "/" in v.strip("/")}


HEADS = _heads()
NAMES = set(_vocabulary()) | {names.IMAGE}


def _docstrings(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def _texts(tree: ast.AST):
    """(line, text) of every string constant and f-string (its values as ``{}``), docstrings left out."""
    docs = _docstrings(tree)
    inside_f = {id(v) for n in ast.walk(tree) if isinstance(n, ast.JoinedStr) for v in n.values}
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr):
            yield node.lineno, "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs | inside_f:
            yield node.lineno, node.value


def _is_path_literal(text: str) -> bool:
    """A text that spells a name: slash-separated, one component a vocabulary head. Prose (any
    whitespace) is left alone: help texts and messages may mention a layer."""
    if "/" not in text or any(c.isspace() for c in text):
        return False
    return any(part in HEADS for part in text.split("/"))


def _layer_keys(tree: ast.AST):
    """(line, key) where a layer id spelled as a constant indexes a layer dict: ``layers.voxels["gt"]``,
    ``.get("pred")`` (``images["CAM_FRONT"]`` of a reader's frame is no layer id)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Attribute) and node.value.attr in LAYER_DICTS:
            key = node.slice
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
              and isinstance(node.func.value, ast.Attribute) and node.func.value.attr in LAYER_DICTS and node.args):
            key = node.args[0]
        else:
            continue
        if isinstance(key, ast.Constant) and key.value in NAMES:
            yield node.lineno, key.value


def violations(source: str, where: str = "<snippet>") -> list[str]:
    tree = ast.parse(source)
    found = [f"{where}:{line}: {text!r} spells a name (build it with occviz.layers.names)"
             for line, text in _texts(tree) if _is_path_literal(text)]
    found += [f"{where}:{line}: layer key {key!r} spelled by hand (use occviz.layers.names)" for line, key in _layer_keys(tree)]
    return sorted(set(found))


def _sources():
    for top in ("occviz", "occmodel"):
        for f in sorted((REPO / top).rglob("*.py")):
            if f != VOCABULARY:
                yield f


def test_no_layer_id_or_entity_path_is_spelled_outside_names():
    found = [v for f in _sources() for v in violations(f.read_text(encoding="utf-8"), str(f.relative_to(REPO)))]
    assert found == []


def test_the_scan_derives_its_names_from_the_vocabulary():
    # the families a reader of docs/entities.md expects, each found by derivation, none listed by hand here
    assert {"world", "bev", "metrics", "errors", "levels", "compare", "rays", "flow", "overlay", "models", "occ",
            "camera", "3d", "cam"} <= HEADS
    assert not HEADS & {"image", "m", "http:", ""}  # a MIME type, a unit, a URL are not names


def test_the_scan_fails_on_a_new_hard_coded_name():
    snippet = '''
def log(rec, layers, cam, k, model):
    rec.log("world/ego/occ/pred", layers.voxels["pred"])
    rec.log(f"world/ego/{cam}/overlay/errors", 1)
    node = f"/occ/levels/{k}/kept"
    panel = "3d/gt"
    score = layers.scalars.get("metrics/miou")
    bev = layers.images.get(f"bev/models/{model}/pred")
    name = "metrics/models/" + model + "/iou"
'''
    found = violations(snippet)
    lines = sorted({int(v.split(":")[1]) for v in found})
    assert lines == [3, 4, 5, 6, 7, 8, 9]
    assert any("layer key 'pred'" in v for v in found)  # a bare id as a key, not only paths


def test_the_scan_leaves_legit_code_alone():
    snippet = '''
"""A docstring may say world/ego/occ/pred."""
from occviz.layers import names
MEDIA = "image/jpeg"
URL = f"http://{host}:{port}/proxy"
SPEED = "m/s"
HELP = "layers to show, e.g. errors/fp or levels/0/kept"
path = names.voxel_path(names.PRED)
value = layers.voxels.get(names.prefixed(names.PRED, key))
data = sample["data"]["LIDAR_TOP"]
image = frame.images["CAM_FRONT"]
'''
    assert violations(snippet) == []
