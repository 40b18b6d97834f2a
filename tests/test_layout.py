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
