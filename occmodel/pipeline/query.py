"""Questions to a content index (``occmodel.pipeline.content``): which keyframes hold what.

A ``Query`` holds ``occviz find``'s options; the same options written out as text (``--has bus --within 20``)
are what a session's ``find`` and the Viser page's find box take (:func:`parse_query`).

- ``--has CLASS`` (repeatable): at least ``--min-voxels N`` (default 1) ground-truth voxels of each class in
  the region: inside ``mask_camera`` (``--outside-mask``: outside it), within ``--within 20`` or ``40`` metres
  (a distance band edge; default the whole grid), in some camera's view (``--in-view``) or one camera's
  (``--camera CAM_FRONT``; default anywhere);
- ``--box NAME`` (repeatable): at least one 3D box of that nuScenes category (``vehicle.car``), of the
  categories under a prefix (``vehicle``, ``human.pedestrian``) or of the categories an Occ3D class stands for
  (``car``, ``pedestrian``; ``others`` is every category Occ3D does not score), whose centre is in the same
  distance and view region (boxes have no mask);
- ``--scene-desc TEXT`` (a case-insensitive substring of the scene's description: night, rain),
  ``--scene NAME`` (name or token), ``--split train|val``;
- ``--where "FIELD OP NUMBER and ..."``: fields ``voxels.<class>`` and ``boxes.<name>`` (counts in the region,
  from the index), and with predictions (``--pred`` / ``--checkpoint``) the frame's scores ``miou``, ``iou``
  (completion), ``rayiou``, ``<class>_iou``, fractions 0..1; operators ``< <= > >= == !=``;
- ``--limit N``: the first N matches, in the dataset's order.
"""

from __future__ import annotations

import difflib
import re
import shlex
from dataclasses import dataclass, field, fields, replace

import numpy as np

from occmodel.classes import DETECTION_NAMES
from occmodel.data.frame import CAMERAS
from occmodel.runtime.errors import DataError

SCORE_FIELDS = ("miou", "iou", "rayiou")
OPS = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal, "==": np.equal, "!=": np.not_equal}
SPLITS = ("train", "val")


def _nearest(word: str, choices, what: str, option: str, listed: str | None = None) -> DataError:
    """The one line an unknown name gets: what it is not, the nearest valid name, and the valid names."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]}?" if close else ""
    return DataError(f"{option} {word}: unknown {what}{hint} (known: {listed or ', '.join(choices)})")


@dataclass(frozen=True)
class Condition:
    """``field op value`` of ``--where``."""

    field: str
    op: str
    value: float

    @property
    def needs_scores(self) -> bool:
        return not self.field.startswith(("voxels.", "boxes."))

    def holds(self, v) -> np.ndarray | bool:
        """Where the figure ``v`` satisfies the condition (an undefined figure, NaN, never does)."""
        with np.errstate(invalid="ignore"):
            return OPS[self.op](v, self.value) & ~np.isnan(np.asarray(v, np.float64))

    def __str__(self) -> str:
        return f"{self.field} {self.op} {self.value:g}"


_TERM = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*(<=|>=|==|!=|<|>|=)\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$")


def parse_where(text: str) -> tuple[Condition, ...]:
    """``"miou < 0.3 and voxels.bus >= 50"`` -> conditions; a term that is not ``field op number`` is a
    DataError naming it (field names are checked against the dataset by :func:`check`)."""
    terms = re.split(r"\s+and\s+", text.strip(), flags=re.IGNORECASE)
    out = []
    for t in terms:
        m = _TERM.match(t)
        if m is None:
            op = re.search(r"[<>=!]+", t)
            if op is not None and op.group(0) not in OPS:
                raise DataError(f"--where {text!r}: unknown operator {op.group(0)!r} in {t.strip()!r}; operators are {' '.join(OPS)}")
            raise DataError(f"--where {text!r}: {t.strip()!r} is not FIELD OP NUMBER (e.g. miou < 0.3, voxels.bus >= 50; "
                            "join terms with and)")
        name, op, value = m.groups()
        if op == "=":
            raise DataError(f"--where {text!r}: unknown operator '=' in {t.strip()!r}; did you mean ==? (operators are {' '.join(OPS)})")
        out.append(Condition(name, op, float(value)))
    return tuple(out)


@dataclass(frozen=True)
class Query:
    """``occviz find``'s options (module docstring)."""

    has: tuple[str, ...] = ()
    within: float | None = None
    in_view: bool = False
    camera: str | None = None
    min_voxels: int = 1
    outside_mask: bool = False
    box: tuple[str, ...] = ()
    scene_desc: str | None = None
    scene: str | None = None
    split: str | None = None
    where: tuple[Condition, ...] = field(default=())
    limit: int | None = None

    @property
    def needs_scores(self) -> bool:
        return any(c.needs_scores for c in self.where)

    def text(self) -> str:
        """The query as the options that make it (what :func:`parse_query` reads back)."""
        out = []
        for f in fields(self):
            v = getattr(self, f.name)
            opt = "--" + f.name.replace("_", "-")
            if f.name in ("has", "box"):
                out += [w for x in v for w in (opt, x)]
            elif f.name == "where":
                if v:
                    out += [opt, " and ".join(map(str, v))]
            elif f.name in ("in_view", "outside_mask"):
                out += [opt] if v else []
            elif f.name == "min_voxels":
                out += [opt, str(v)] if v != 1 else []
            elif v is not None:
                out += [opt, f"{v:g}" if isinstance(v, float) else str(v)]
        return " ".join(shlex.quote(w) for w in out)


# option -> (field, kind): kind "multi" (repeatable), "flag", or a type
OPTIONS = {"--has": ("has", "multi"), "--within": ("within", float), "--in-view": ("in_view", "flag"),
           "--camera": ("camera", str), "--min-voxels": ("min_voxels", int), "--outside-mask": ("outside_mask", "flag"),
           "--box": ("box", "multi"), "--scene-desc": ("scene_desc", str), "--scene": ("scene", str),
           "--split": ("split", str), "--where": ("where", "where"), "--limit": ("limit", int)}


def parse_query(text: str, what: str = "find") -> Query:
    """Option words (``--has bus --within 20 --in-view``) -> a Query; ``what`` names the text in messages."""
    try:
        words = shlex.split(text)
    except ValueError as e:
        raise DataError(f"{what} {text!r}: {e}") from None
    kw: dict = {}
    i = 0
    while i < len(words):
        w = words[i]
        opt = w if w.startswith("--") else "--" + w  # the dashes may be left out
        if opt not in OPTIONS:
            raise _nearest(w, OPTIONS, "option", f"{what}:")
        name, kind = OPTIONS[opt]
        if kind == "flag":
            kw[name] = True
            i += 1
            continue
        if i + 1 >= len(words):
            raise DataError(f"{what}: {opt} needs a value")
        v = words[i + 1]
        i += 2
        if kind == "multi":
            kw[name] = kw.get(name, ()) + (v,)
        elif kind == "where":
            kw[name] = kw.get(name, ()) + parse_where(v)
        else:
            try:
                kw[name] = kind(v)
            except ValueError:
                raise DataError(f"{what}: {opt} {v}: expected {'a whole number' if kind is int else 'a number'}") from None
    return check_values(Query(**kw))


def check_values(q: Query) -> Query:
    """The rules that need no dataset: a band edge for --within, a camera name, counts >= 1, a split."""
    from occmodel.pipeline.content import BAND_EDGES

    if q.within is not None and q.within not in BAND_EDGES:
        edges = " or ".join(f"--within {e:g}" for e in BAND_EDGES)
        raise DataError(f"--within {q.within:g}: the content index counts by distance band (0-20 m, 20-40 m); use {edges}")
    if q.camera is not None and q.camera not in CAMERAS:
        raise _nearest(q.camera, CAMERAS, "camera", "--camera")
    if q.min_voxels < 1:
        raise DataError(f"--min-voxels {q.min_voxels}: expected at least 1")
    if q.limit is not None and q.limit < 1:
        raise DataError(f"--limit {q.limit}: expected at least 1")
    if q.split is not None and q.split not in SPLITS:
        raise DataError(f"--split {q.split}: expected train or val")
    _check_names(q)
    if q.camera is not None and not q.in_view:
        q = replace(q, in_view=True)
    return q


def _check_names(q: Query) -> None:
    """Class names and --where fields no label set knows, refused before the dataset is indexed (the
    index checks them again against the dataset's own label set)."""
    from occmodel.classes import CLASS_NAMES, FREE, OPENOCC_V2_FREE, OPENOCC_V2_NAMES

    names = list(CLASS_NAMES[:FREE]) + [n for i, n in enumerate(OPENOCC_V2_NAMES) if i != OPENOCC_V2_FREE and n not in CLASS_NAMES]
    for c in q.has:
        if c not in names:
            raise _nearest(c, names, "class", "--has")
    for cond in q.where:
        f = cond.field
        if f.startswith("voxels."):
            if f[len("voxels."):] not in names:
                raise _nearest(f[len("voxels."):], names, "class", "--where voxels.")
        elif not f.startswith("boxes.") and f not in SCORE_FIELDS and f not in {f"{c}_iou" for c in names}:
            known = list(SCORE_FIELDS) + [f"{c}_iou" for c in names] + [f"voxels.{c}" for c in names]
            raise _nearest(f, known, "field", "--where", "miou, iou, rayiou, <class>_iou, voxels.<class>, boxes.<category or class>; "
                                                         f"classes: {', '.join(names)}")


# --- against an index ---------------------------------------------------------------------------------
def box_columns(index, name: str, option: str = "--box") -> list[int]:
    """Columns of ``index.categories`` that ``name`` stands for: the category itself, the categories under a
    prefix (``vehicle``), or those of an Occ3D class (``car``; ``others``: the categories no class names)."""
    cats = index.categories
    if name in cats:
        return [cats.index(name)]
    under = [i for i, c in enumerate(cats) if c.startswith(name + ".")]
    if under:
        return under
    classes = set(DETECTION_NAMES.values()) | {"others"}
    if name in classes:
        return [i for i, c in enumerate(cats) if DETECTION_NAMES.get(c, "others") == name]
    if name in DETECTION_NAMES:  # a category of nuScenes' that this dataset's tables do not hold
        return []
    raise _nearest(name, sorted(classes) + list(cats), "box category or class", option)


def _class_pos(index, name: str, option: str) -> int:
    if name not in index.classes:
        raise _nearest(name, index.classes, "class", option)
    return index.classes.index(name)


def check(q: Query, index) -> None:
    """Every name in ``q`` against the dataset ``index`` describes; a DataError naming the first unknown one."""
    for c in q.has:
        _class_pos(index, c, "--has")
    if q.box and not index.categories and not index.boxes.size:
        raise DataError("--box: this dataset's tables hold no 3D boxes (no sample_annotation.json rows)")
    for b in q.box:
        box_columns(index, b)
    class_fields = [f"{c}_iou" for c in index.classes]
    for cond in q.where:
        f = cond.field
        if f.startswith("voxels."):
            _class_pos(index, f[len("voxels."):], "--where voxels.")
        elif f.startswith("boxes."):
            box_columns(index, f[len("boxes."):], "--where boxes.")
        elif f not in SCORE_FIELDS and f not in class_fields:
            known = list(SCORE_FIELDS) + class_fields + [f"voxels.{c}" for c in index.classes]
            raise _nearest(f, known, "field", "--where", "miou, iou, rayiou, <class>_iou, voxels.<class>, boxes.<category or class>; "
                                                         f"classes: {', '.join(index.classes)}")
    check_scene(q, index.scene_names, index.scene_tokens)


def check_scene(q: Query, names, tokens) -> None:
    """``--scene`` names one of the scenes ``names`` / ``tokens``, or a DataError names the nearest."""
    if q.scene is not None and q.scene not in names and q.scene not in tokens:
        raise _nearest(q.scene, list(names), "scene", "--scene")


def _region(q: Query):
    from occmodel.pipeline.content import BAND_EDGES, VIEW_ALL, VIEW_ANY, VIEWS

    view = VIEWS.index(q.camera) if q.camera else VIEW_ANY if q.in_view else VIEW_ALL
    bands = list(range(len(BAND_EDGES) + 1)) if q.within is None else list(range(BAND_EDGES.index(q.within) + 1))
    return view, bands, 1 if q.outside_mask else 0


def voxel_counts(index, q: Query) -> np.ndarray:
    """(K, classes) int64 voxels of each class in ``q``'s region."""
    view, bands, mask = _region(q)
    return index.voxels[:, view, bands, mask, :].sum(1, dtype=np.int64)


def box_counts(index, q: Query, name: str) -> np.ndarray:
    """(K,) int64 boxes that ``name`` stands for whose centre is in ``q``'s region."""
    view, bands, _ = _region(q)
    cols = box_columns(index, name)
    if not cols:
        return np.zeros(len(index.sample_tokens), np.int64)
    return index.boxes[:, view][:, bands][:, :, cols].sum((1, 2), dtype=np.int64)


@dataclass
class Selection:
    """The keyframes (positions in the index, in its order) that pass a query's conditions on the index, and
    the figures they were matched on: {"voxels.bus": (len(positions),) counts, ...}."""

    positions: np.ndarray
    figures: dict[str, np.ndarray]


def select(index, q: Query, split_scenes: set[str] | None = None) -> Selection:
    """Every condition of ``q`` that the index answers (all but the ``--where`` scores), vectorised over the
    keyframes; ``split_scenes``: the scene names of ``q.split`` (the dataset says which they are)."""
    check(q, index)
    K = len(index.sample_tokens)
    keep = np.ones(K, bool)
    figures: dict[str, np.ndarray] = {}
    if q.scene is not None:
        names = np.array(index.scene_names, dtype=object)
        want = q.scene if q.scene in index.scene_names else names[list(index.scene_tokens).index(q.scene)]
        keep &= names[index.scene] == want
    if q.split is not None:
        inside = np.array([n in (split_scenes or set()) for n in index.scene_names], bool)
        keep &= inside[index.scene] if len(inside) else False
    if q.scene_desc is not None:
        hit = np.array([q.scene_desc.lower() in d.lower() for d in index.scene_descriptions], bool)
        keep &= hit[index.scene] if len(hit) else False
    needs_voxels = q.has or any(c.field.startswith("voxels.") for c in q.where)
    counts = voxel_counts(index, q) if needs_voxels else None
    if q.has:
        keep &= index.has_gt
    for c in q.has:
        v = counts[:, index.classes.index(c)]
        figures[f"voxels.{c}"] = v
        keep &= v >= q.min_voxels
    for b in q.box:
        v = box_counts(index, q, b)
        figures[f"boxes.{b}"] = v
        keep &= v >= 1
    for cond in q.where:
        if cond.needs_scores:
            continue
        f = cond.field
        if f.startswith("voxels."):
            v = counts[:, index.classes.index(f[len("voxels."):])]
            keep &= index.has_gt
        else:
            v = box_counts(index, q, f[len("boxes."):])
        figures[f] = v
        keep &= cond.holds(v)
    pos = np.flatnonzero(keep)
    if q.limit is not None and not q.needs_scores:
        pos = pos[: q.limit]
    return Selection(pos, {k: v[pos] for k, v in figures.items()})
