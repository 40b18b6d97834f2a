"""The documented Rerun entity paths are exactly the ones occviz.layers.names builds."""

from __future__ import annotations

import re
from pathlib import Path

from occviz.layers.names import ENTITY_TEMPLATES, entity_template

REPO = Path(__file__).resolve().parents[1]


def _table_rows() -> list[str]:
    """The first cells of the entity table (docs/entities.md once it exists, else the README's)."""
    doc = REPO / "docs" / "entities.md"
    text = (doc if doc.is_file() else REPO / "README.md").read_text(encoding="utf-8")
    if not doc.is_file():
        text = text.split("## Rerun entity paths", 1)[1]
    rows = []
    for line in text.splitlines():
        if line.startswith("| `"):
            rows.append(line.split("|")[1])
        elif rows and not line.startswith("|"):
            break  # the end of the table
    return rows


def _expand(path: str) -> list[str]:
    """``a/{b,c/<k>}`` -> ``a/b``, ``a/c/<k>`` (braces are the table's shorthand)."""
    m = re.search(r"\{([^{}]*)\}", path)
    if not m:
        return [path]
    return [q for alt in m.group(1).split(",") for q in _expand(path[:m.start()] + alt + path[m.end():])]


def documented() -> set[str]:
    out: list[str] = []
    for cell in _table_rows():
        for path in re.findall(r"`([^`]+)`", cell):
            for p in _expand(path):
                if p.startswith(".../"):  # the previous path with its last components replaced
                    tail = p[4:].split("/")
                    p = "/".join(out[-1].split("/")[: -len(tail)] + tail)
                out.append(p)
    return set(out)


def test_the_entity_table_lists_exactly_the_paths_names_defines():
    assert documented() == set(ENTITY_TEMPLATES)


def test_templates_match_the_paths_they_stand_for():
    assert entity_template("world/ego/cam_back_left/overlay/models/b/errors") == "world/ego/<cam>/overlay/models/<B>/errors"
    assert entity_template("world/ego/occ/errors/fn/pruned/2") == "world/ego/occ/errors/fn/pruned/<k>"
    assert entity_template("metrics/models/b/class/car") == "metrics/models/<B>/..."
    assert entity_template("world/ego/occ/nothing") is None
