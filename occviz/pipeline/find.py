"""``occviz find``: the keyframes of a dataset that match a query (``occmodel.pipeline.query``), answered from
the dataset's content index (``occmodel.pipeline.content``, built once and cached), and where the query asks
for scores (``--where "miou < 0.3"``) from the frame pipeline run over the keyframes that already passed the
index's conditions: only those are predicted and scored.

The matches become a table and JSON (``find_listing``), a recording in match order (the ``rank`` timeline,
through ``occviz.pipeline.ranking.write_ranked``), pictures (``occviz.pipeline.render``) or a session file
(``occviz.sessions.matches_session``).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from occmodel.data.keyframes import split_scene_names
from occmodel.eval.regions import DEFAULT_REGION
from occmodel.pipeline.content import open_content
from occmodel.pipeline.frames import Item, Scoring, frame_results
from occmodel.pipeline.query import Query, check_scene, select
from occmodel.runtime.errors import DataError
from occviz.layers.frame import source_list
from occviz.pipeline.ranking import RankedFrame, _progress


@dataclass(frozen=True)
class Match:
    """One keyframe that matched: where it is and the figures it matched on ({"voxels.bus": 312, "miou": 0.21})."""

    sample_token: str
    scene: str
    frame: int
    description: str
    timestamp: int
    figures: dict = field(default_factory=dict)


@dataclass
class Found:
    query: Query
    matches: list[Match]
    searched: int  # keyframes in the index
    candidates: int  # keyframes that passed the index's conditions (those scored, with --where scores)
    seconds: dict = field(default_factory=dict)  # index (open or build), query, scores


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def frame_figure(metrics: dict, name: str, classes: tuple[str, ...]) -> float:
    """A ``--where`` score of one frame from its pipeline metrics (NaN where the frame has none)."""
    nan = float("nan")
    if name == "rayiou":
        ray = metrics.get("rayiou")
        return nan if ray is None or ray.get("mean") is None else float(ray["mean"])
    if name in ("miou", "iou"):
        return float(metrics.get(name, nan))
    c = classes.index(name[: -len("_iou")])
    per = metrics.get("class_iou")
    return nan if per is None else float(per[c])


def find(ds, q: Query, sources=None, region: str = DEFAULT_REGION, progress: bool = True) -> Found:
    """The matches of ``q`` in ``ds``, in the dataset's order. ``sources``: what scores ``--where``'s score
    fields (the first source); they are needed only then."""
    t0 = time.perf_counter()
    check_scene(q, [rec.name for rec in ds.scenes], [rec.token for rec in ds.scenes])  # before indexing: a typo costs no work
    index = open_content(ds, progress=_stderr if progress else None)
    t1 = time.perf_counter()
    split_scenes = split_scene_names(ds, q.split)
    sel = select(index, q, split_scenes)
    t2 = time.perf_counter()
    rows = []
    for n, k in enumerate(sel.positions):
        figs = {name: int(v[n]) for name, v in sel.figures.items()}
        rows.append(Match(index.sample_tokens[k], index.scene_names[index.scene[k]], int(index.frame[k]),
                          index.scene_descriptions[index.scene[k]], int(index.timestamp[k]), figs))
    if q.needs_scores:
        rows = _scored(ds, q, rows, source_list(sources), index.classes, region, progress)
    return Found(q, rows, len(index), len(sel.positions),
                 {"index": t1 - t0, "query": t2 - t1, "scores": time.perf_counter() - t2})


def _scored(ds, q: Query, rows: list[Match], sources: list, classes, region: str, progress: bool) -> list[Match]:
    """The rows whose frame's scores meet ``q``'s score conditions, each with those scores added."""
    if not sources:
        raise DataError("--where " + ", ".join(c.field for c in q.where if c.needs_scores) +
                        ": these are scores of a prediction; give --pred DIR or --checkpoint FILE")
    conds = [c for c in q.where if c.needs_scores]
    scoring = Scoring(rayiou=any(c.field == "rayiou" for c in conds))
    items = [Item(m.sample_token, m.frame) for m in rows]
    out = []
    with _progress("score", progress) as bar:
        task = bar.add_task("", total=len(items))
        results = frame_results(ds, items, sources[:1], region, scoring=scoring, predict_without_gt=False,
                                coverage="the {n} keyframes the query's other conditions select")
        for m, r in zip(rows, results):
            bar.update(task, advance=1, description=m.scene)
            if not r.has_gt:
                continue
            metrics = r.scores[0].metrics or {}
            figs = {c.field: frame_figure(metrics, c.field, classes) for c in conds}
            if all(c.holds(figs[c.field]) for c in conds):
                out.append(Match(m.sample_token, m.scene, m.frame, m.description, m.timestamp, {**m.figures, **figs}))
                if q.limit is not None and len(out) >= q.limit:
                    break
    return out


# --- what it prints and writes ------------------------------------------------------------------------
def _figure_text(v) -> str:
    if isinstance(v, float):
        return "-" if not np.isfinite(v) else f"{v:.3f}"
    return f"{v:,}"


def find_listing(found: Found):
    """The matches as a listing (a table and its JSON rows): scene, frame, sample token, the figures matched."""
    from occmodel.runtime.console import Column, Listing

    names = list(found.matches[0].figures) if found.matches else []
    rows = [{"scene": m.scene, "frame": m.frame, "sample_token": m.sample_token, "description": m.description,
             "timestamp": m.timestamp, "figures": dict(m.figures)} for m in found.matches]
    cols = [Column("scene"), Column("frame", right=True), Column("sample_token", "sample token"),
            *[Column(n, n, cell=lambda r, n=n: _figure_text(r["figures"][n]), right=True) for n in names]]
    if found.query.scene_desc is not None:
        cols.append(Column("description"))
    title = f"{len(found.matches):,} of {found.searched:,} keyframes match"
    return Listing(title, cols, rows, caption=f"occviz find {found.query.text()}")


def find_json(found: Found) -> dict:
    """What ``occviz find --json`` writes: the query, counts, and per match its sample token, scene, frame index,
    the figures it matched on (counts; scores as fractions 0..1), its scene's description and timestamp."""
    doc = find_listing(found).to_json()
    for r in doc["rows"]:
        r["figures"] = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r["figures"].items()}
    return {"query": found.query.text(), "keyframes_searched": found.searched, "matched": len(found.matches),
            "title": doc["title"], "matches": doc["rows"]}


def ranked_matches(found: Found) -> list[RankedFrame]:
    """The matches as ranked frames (rank = match order) for the recording and the pictures."""
    nan = float("nan")
    return [RankedFrame(k, m.scene, m.frame, m.sample_token, "night" in m.description.lower(), nan, nan, nan)
            for k, m in enumerate(found.matches, 1)]


def find_markdown(found: Found) -> str:
    """The recording's summary document: the query and its matches, in the ``rank`` timeline's order."""
    names = list(found.matches[0].figures) if found.matches else []
    lines = [f"# find: {found.query.text()}", "", f"{len(found.matches)} of {found.searched} keyframes match. "
             "Use the `rank` timeline.", "", "| rank | scene | frame | sample token | " + " | ".join(names) + " |",
             "|---|---|---|---|" + "---|" * len(names)]
    lines += [f"| {k} | {m.scene} | {m.frame} | {m.sample_token} | " + " | ".join(_figure_text(m.figures[n]) for n in names) + " |"
              for k, m in enumerate(found.matches, 1)]
    return "\n".join(lines)


def write_found(ds, found: Found, path, sources=None, region: str = DEFAULT_REGION, progress: bool = True):
    """One .rrd of the matches in match order (the ``rank`` timeline), the match table as its document."""
    from occviz.pipeline.ranking import write_ranked

    return write_ranked(ds, ranked_matches(found), find_markdown(found), path, sources, region, progress=progress)


def render_found(ds, found: Found, folder, sources=None, region: str = DEFAULT_REGION, **kw):
    """A PNG per match in ``folder`` (``occviz render``'s pictures), in match order."""
    from occviz.pipeline.ranking import ranked_items
    from occviz.pipeline.render import render

    return render(ds, "find", ranked_items(ranked_matches(found)), folder, sources, region=region, **kw)
