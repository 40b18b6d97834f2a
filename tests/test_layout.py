"""The folders show the architecture (docs/architecture.md): each package imports only from those below
it in the map, occmodel never imports occviz, and occmodel's top level stays small."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# top to bottom, as docs/architecture.md draws them
ORDER = {
    "occmodel": ["cli", "bench", "pipeline", "predictions", "model", "eval", "sparse", "data", "runtime", "geometry", "classes"],
    "occviz": ["cli", "sessions", "bench", "pipeline", "sinks", "layers", "system"],
}


def _part(module: str) -> tuple[str, str | None]:
    bits = module.split(".")
    return bits[0], bits[1] if len(bits) > 1 else None


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module
            yield from (f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names)


def test_no_module_imports_from_a_package_above_its_own():
    upward = []
    for top, order in ORDER.items():
        for f in (REPO / top).rglob("*.py"):
            me = _part(".".join(f.relative_to(REPO).with_suffix("").parts))[1]
            if me not in order:
                continue  # the package's __init__
            for name in _imports(f):
                t, p = _part(name)
                if top == "occmodel" and t == "occviz":
                    upward.append((str(f.relative_to(REPO)), name))
                elif t == top and p in order and order.index(p) < order.index(me):
                    upward.append((str(f.relative_to(REPO)), name))
    assert upward == []


def test_every_package_is_on_the_map_and_occmodel_has_at_most_eight_top_level_modules():
    for top, order in ORDER.items():
        here = {p.stem for p in (REPO / top).glob("*.py") if p.stem != "__init__"}
        here |= {p.name for p in (REPO / top).iterdir() if (p / "__init__.py").is_file()}
        assert here == set(order), top
    assert len([p for p in (REPO / "occmodel").glob("*.py")]) <= 8


# --- one loop over keyframes ------------------------------------------------------------------------
# The readers answer which scenes a split has and which keyframes a scene has; occmodel/data/keyframes.py
# turns that into the one list of a split's (or a scene's) keyframes. Anything else that asks the reader
# itself builds a second list that can disagree (order, limit, scenes without keyframes).
KEYFRAME_QUESTIONS = ("split_scenes", "sample_tokens")
ASKS_THE_READER = REPO / "occmodel" / "data"


def keyframe_loops(source: str, where: str = "<snippet>") -> list[str]:
    return [f"{where}:{node.lineno}: .{node.func.attr}(...) outside occmodel/data: use occmodel.data.keyframes"
            for node in ast.walk(ast.parse(source))
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in KEYFRAME_QUESTIONS]


def test_only_the_data_layer_lists_keyframes():
    found = []
    for top in ("occmodel", "occviz"):
        for f in sorted((REPO / top).rglob("*.py")):
            if ASKS_THE_READER not in f.parents:
                found += keyframe_loops(f.read_text(encoding="utf-8"), str(f.relative_to(REPO)))
    assert found == []


def test_the_keyframe_scan_fails_on_a_loop_of_its_own():
    snippet = '''
tokens = [t for scene in ds.split_scenes("val") for t in ds.sample_tokens(scene)]
items = split_items(ds, "val")
'''
    assert [v.split(":")[1] for v in keyframe_loops(snippet)] == ["2", "2"]


# --- the engine's seam --------------------------------------------------------------------------------
# occmodel/sparse: nn over functional over backend/ (every kernel and kernel-map builder). A backend that
# reached up into the tensor or the layers could not be swapped for another device's in one file.
BACKEND = REPO / "occmodel" / "sparse" / "backend"


def upward_from_backend(source: str, package: str = "occmodel.sparse.backend", where: str = "<snippet>") -> list[str]:
    """Imports in ``source`` (a module of ``package``) that reach occmodel.sparse outside its backend."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            parts = package.split(".")
            base = parts[: len(parts) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            names = [a.name for a in node.names]
            targets = [f"{module}.{n}" for n in names] if module == "occmodel.sparse" else [module]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        bad += [f"{where}:{node.lineno}: {t}" for t in targets
                if t.startswith("occmodel.sparse") and not t.startswith("occmodel.sparse.backend")]
    return bad


def test_the_sparse_backend_imports_nothing_above_itself():
    found = []
    for f in sorted(BACKEND.rglob("*.py")):
        package = ".".join(f.relative_to(REPO).parts[:-1])
        found += upward_from_backend(f.read_text(encoding="utf-8"), package, f.name)
    assert found == []


def test_the_backend_rule_sees_relative_and_absolute_imports():
    source = "from .. import tensor\nfrom ..functional import add\nfrom . import kmap\nfrom .kernels import up\nimport occmodel.sparse.nn\n"
    assert [f.split(": ")[1] for f in upward_from_backend(source)] == [
        "occmodel.sparse.tensor", "occmodel.sparse.functional", "occmodel.sparse.nn"]
