"""Failure analysis: export scenes to recordings, and rank the frames of a split by how badly the model
did, then record the worst ones in rank order.

The ranking scores each frame on its own (``occmodel.eval.metrics.frame_metrics`` inside the evaluation
mask): the dataset figures sum one confusion matrix over frames, but to find *where* the model fails
a per-frame figure is the point.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich import box
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.runtime.errors import DataError
from occmodel.eval.metrics import evaluation_mask, frame_metrics
from occmodel.eval.regions import DEFAULT_REGION
from occviz.layers.frame import source_list
from occviz.system.outputs import ensure_dir
from occviz.pipeline.run import Item, RecordStats, check_coverage, frames as read_frames, needs_image, run, scene_items, summarise, write_recording
from occviz.system.safe_paths import output_file

err = Console(stderr=True)


def _progress(label: str, enabled: bool = True) -> Progress:
    return Progress(TextColumn(f"[bold]{label}"), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=err, transient=True, disable=not enabled)


# --- ranking -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Criterion:
    """What a frame is ranked by: ``miou`` or one class's IoU (``class:<name>``); lower = worse."""

    text: str
    class_id: int | None = None

    @classmethod
    def parse(cls, by: str) -> "Criterion":
        if by == "miou":
            return cls("miou")
        if by.startswith("class:"):
            name = by[len("class:"):]
            if name in CLASS_NAMES[:NUM_SEMANTIC]:
                return cls(by, CLASS_NAMES.index(name))
            raise DataError(f"--by {by}: unknown class {name!r}; classes are {', '.join(CLASS_NAMES[:NUM_SEMANTIC])}")
        raise DataError(f"--by {by}: expected miou or class:<name> (e.g. class:car)")

    @property
    def label(self) -> str:
        return "mIoU" if self.class_id is None else f"IoU {CLASS_NAMES[self.class_id]}"

    def score(self, m: dict) -> float:
        """NaN when the frame cannot be scored (the class is in neither prediction nor GT)."""
        return float(m["miou"] if self.class_id is None else m["class_iou"][self.class_id])


@dataclass(frozen=True)
class RankedFrame:
    rank: int  # 1 = worst
    scene: str
    index: int  # keyframe index in its scene
    sample_token: str
    night: bool
    score: float
    miou: float
    iou: float


@dataclass
class Ranking:
    criterion: Criterion
    split: str
    frames: list[RankedFrame]  # every scored frame, worst first
    skipped_no_gt: int = 0
    unscored: int = 0  # frames with GT where the criterion is undefined (class absent)
    seconds: float = 0.0

    def worst(self, n: int) -> list[RankedFrame]:
        return self.frames[:n]


def rank_split(ds, split: str, predictor, by: str = "miou", night_only: bool = False, region: str = DEFAULT_REGION,
               progress: bool = True) -> Ranking:
    """Score every keyframe of ``split`` (optionally only night scenes) with the (first) prediction
    source and rank the frames worst first by ``by``. Ties keep the split's order (scene, then keyframe)."""
    crit = Criterion.parse(by)
    source = source_list(predictor)[0]
    scenes = ds.split_scenes(split)
    if night_only:
        scenes = [s for s in scenes if ds.scene(s).is_night]
    if not scenes:
        raise DataError(f"split {split} of {ds.shown_root} has no {'night ' if night_only else ''}scenes to rank")
    items = {s: scene_items(ds, s) for s in scenes}
    check_coverage(source, [it for its in items.values() for it in its], f"the {split} split")
    total = sum(len(v) for v in items.values())
    rows, skipped, unscored = [], 0, 0
    t0 = time.perf_counter()
    with _progress(f"rank {split}", progress) as bar:
        task = bar.add_task("", total=total)
        for scene in scenes:
            bar.update(task, description=scene)
            night = ds.scene(scene).is_night
            for _, frame in read_frames(ds, items[scene], with_image=needs_image(source)):
                bar.advance(task)
                if frame.gt is None:
                    skipped += 1
                    continue
                m = frame_metrics(source.predict(frame).labels, frame.gt.semantics, evaluation_mask(frame, region))
                s = crit.score(m)
                if not np.isfinite(s):
                    unscored += 1
                    continue
                rows.append((s, len(rows), frame.scene_name, frame.index, frame.sample_token, night, m))
    rows.sort(key=lambda r: (r[0], r[1]))
    ranked = [RankedFrame(k, sc, i, tok, night, s, float(m["miou"]), float(m["iou"]))
              for k, (s, _, sc, i, tok, night, m) in enumerate(rows, 1)]
    return Ranking(crit, split, ranked, skipped, unscored, time.perf_counter() - t0)


def _pct(v: float) -> str:
    return "—" if not np.isfinite(v) else f"{100 * v:.1f}"


def ranking_table(ranking: Ranking, top: int) -> Table:
    """The ranking as a table that fits 80 columns with whole sample tokens (what one copies into
    ``occviz scene``): no vertical rules, night scenes marked with * after the name."""
    c = ranking.criterion
    night = any(r.night for r in ranking.worst(top))
    t = Table(title=f"{min(top, len(ranking.frames))} worst of {len(ranking.frames)} {ranking.split} frames by {c.label}",
              caption="* night scene" if night else None, box=box.SIMPLE_HEAD)
    cols = ["rank", "scene", "frame", "sample token", f"{c.label} %", *(["mIoU %"] if c.class_id is not None else []), "IoU %"]
    for col in cols:
        t.add_column(col, no_wrap=col in ("sample token", "scene"), min_width=32 if col == "sample token" else None)
    for r in ranking.worst(top):
        extra = [_pct(r.miou)] if c.class_id is not None else []
        t.add_row(str(r.rank), r.scene + ("*" if r.night else ""), str(r.index), r.sample_token, _pct(r.score), *extra, _pct(r.iou))
    return t


def ranking_markdown(ranking: Ranking, top: int) -> str:
    """The recording's summary document: what was ranked, how, and the ranked frames."""
    c = ranking.criterion.label
    lines = [f"# {min(top, len(ranking.frames))} worst {ranking.split} frames by {c}", "",
             f"{len(ranking.frames)} frames scored; {ranking.skipped_no_gt} without ground truth, "
             f"{ranking.unscored} where {c} is undefined. Use the `rank` timeline.", "",
             f"| rank | scene | frame | sample token | {c} % | mIoU % | IoU % |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r.rank} | {r.scene}{' (night)' if r.night else ''} | {r.index} | {r.sample_token} | {_pct(r.score)} | "
              f"{_pct(r.miou)} | {_pct(r.iou)} |" for r in ranking.worst(top)]
    return "\n".join(lines)


# --- recordings: the pipeline (occviz.pipeline.run) over ranked frames and over scenes ---------------
def ranked_items(frames: list[RankedFrame]) -> list[Item]:
    return [Item(r.sample_token, r.index, r.rank) for r in frames]


def record_ranked(ds, frames: list[RankedFrame], sink, predictor, region: str = DEFAULT_REGION, on_frame=None) -> RecordStats:
    """Log ``frames`` in rank order with all layers; each frame also on the ``rank`` timeline."""
    items = ranked_items(frames)
    check_coverage(predictor, items, "the ranked frames")
    return run(ds, items, sink, predictor, region, on_frame)


def write_ranked(ds, frames: list[RankedFrame], summary: str, path: str | Path, predictor, region: str = DEFAULT_REGION,
                 wrap=None, progress: bool = True) -> RecordStats:
    """One .rrd of ``frames`` in rank order (the ``rank`` timeline), ``summary`` as its document."""
    if not frames:
        raise DataError(f"{path}: no frames to record")
    path = Path(path)
    with _progress("record", progress) as bar:
        task = bar.add_task(path.name, total=len(frames))
        return write_recording(ds, ranked_items(frames), path, predictor, region, name=path.stem, summary=summary,
                               timeline="rank", wrap=wrap, on_frame=lambda i, n: bar.update(task, completed=i))


def write_worst(ds, ranking: Ranking, top: int, path: str | Path, predictor, region: str = DEFAULT_REGION, wrap=None,
                progress: bool = True) -> RecordStats:
    """One .rrd of the ``top`` worst frames of ``ranking``, its summary the ranking table."""
    if not ranking.frames:
        raise DataError(f"no {ranking.split} frame could be scored by {ranking.criterion.label}: nothing to record")
    from occviz.layers.summary import source_lines

    notes = source_lines(source_list(predictor))
    summary = ranking_markdown(ranking, top)
    if notes:  # what was ranked: which model or folder (a folder has no decoder levels)
        head, _, rest = summary.partition("\n\n")
        summary = "\n\n".join([head, "\n".join(notes), rest])
    return write_ranked(ds, ranking.worst(top), summary, path, predictor, region, wrap, progress)


def listed_frames(ds, sample_tokens: list[str]) -> list[RankedFrame]:
    """Keyframes named by sample token, ranked in the order given (scores unknown: NaN)."""
    out = []
    for k, tok in enumerate(sample_tokens, 1):
        scene, index = ds.resolve(tok)
        if ds.sample_tokens(scene.token)[index] != tok:
            raise DataError(f"{tok!r} is a scene, not a sample token; list sample tokens (occviz list shows scenes)")
        nan = float("nan")
        out.append(RankedFrame(k, scene.name, index, tok, scene.is_night, nan, nan, nan))
    return out


def export_scenes(ds, scenes: list[str], out_dir: str | Path, predictor=None, frames: int | None = None, region: str = DEFAULT_REGION,
                  wrap=None, progress: bool = True) -> list[tuple[str, Path, RecordStats]]:
    """One .rrd per scene (``<out_dir>/<scene name>.rrd``, each written atomically), at most ``frames``
    keyframes each. ``scenes``: names or tokens; empty = every scene."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DataError(f"{out_dir}: is a file; --out takes a folder")
    records = [ds.scene(s) for s in scenes] if scenes else list(ds.scenes)
    if not records:
        raise DataError(f"{ds.shown_root}: no scenes to export")
    # scene names come from scene.json: never trusted as paths (all checked before the first is written)
    targets = {r.token: output_file(out_dir, r.name, source=f"{ds.version}/scene.json scene {r.token}") for r in records}
    plan = [(rec, scene_items(ds, rec.token, 0, frames)) for rec in records]
    for rec, items in plan:  # every folder covers every frame, or nothing is written
        check_coverage(predictor, items, rec.name)
    ensure_dir(out_dir)  # a read-only parent or folder: one line now, before any work
    written = []
    with _progress("export", progress) as bar:
        task = bar.add_task("", total=sum(len(items) for _, items in plan))
        done = 0
        for rec, items in plan:
            bar.update(task, description=rec.name)
            path = targets[rec.token]
            summary = (lambda st, name=rec.name: summarise(name, predictor, st)) if predictor else None
            stats = write_recording(ds, items, path, predictor, region, name=rec.name, summary=summary, wrap=wrap,
                                    on_frame=lambda i, n, base=done: bar.update(task, completed=base + i))
            done += len(items)
            written.append((rec.name, path, stats))
    return written
