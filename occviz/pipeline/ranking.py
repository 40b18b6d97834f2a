"""Failure analysis: rank the frames of a split by how badly the model did, then record the worst
ones in rank order.

The ranking takes each frame's own metrics from the frame pipeline (``occmodel.pipeline.frames``,
inside the evaluation mask): the dataset figures sum one confusion matrix over frames, but to find
*where* the model fails a per-frame figure is the point. It keeps the results of the frames it will
record (a heap of the N worst), so recording them does not run the model again.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich import box
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.data.keyframes import split_scene_items
from occmodel.runtime.errors import DataError
from occmodel.eval.regions import DEFAULT_REGION
from occmodel.pipeline.frames import FrameResult, Scoring, frame_results
from occviz.layers.frame import source_list
from occmodel.pipeline.frames import check_coverage
from occviz.pipeline.run import Item, RecordStats, scene_items, write_recording

err = Console(stderr=True)


def _progress(label: str, enabled: bool = True) -> Progress:
    return Progress(TextColumn(f"[bold]{label}"), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=err, transient=True, disable=not enabled)


# --- ranking -----------------------------------------------------------------------------------
RAY_CRITERIA = ("rayiou", "mave", "occscore")


@dataclass(frozen=True)
class Criterion:
    """What a frame is ranked by: ``miou``, one class's IoU (``class:<name>``), the frame's own
    RayIoU (``rayiou``, the mean over the 1, 2 and 4 m thresholds), or on OpenOcc v2 ground truth its
    ``mave`` (higher = worse) or ``occscore``; lower = worse for all but mAVE."""

    text: str
    class_id: int | None = None

    @classmethod
    def parse(cls, by: str) -> "Criterion":
        if by in ("miou",) + RAY_CRITERIA:
            return cls(by)
        if by.startswith("class:"):
            name = by[len("class:"):]
            if name in CLASS_NAMES[:NUM_SEMANTIC]:
                return cls(by, CLASS_NAMES.index(name))
            raise DataError(f"--by {by}: unknown class {name!r}; classes are {', '.join(CLASS_NAMES[:NUM_SEMANTIC])}")
        raise DataError(f"--by {by}: expected miou, rayiou or class:<name> (e.g. class:car), or with OpenOcc v2 ground truth mave or occscore")

    @property
    def rayiou(self) -> bool:
        """Ranked by a score of the rays (RayIoU, mAVE, Occ Score): the pipeline casts them."""
        return self.text in RAY_CRITERIA

    @property
    def label(self) -> str:
        if self.text in RAY_CRITERIA:
            return {"rayiou": "RayIoU", "mave": "mAVE", "occscore": "Occ Score"}[self.text]
        return "mIoU" if self.class_id is None else f"IoU {CLASS_NAMES[self.class_id]}"

    @property
    def unit(self) -> str:
        return "m/s" if self.text == "mave" else "%"

    def shown(self, v: float) -> str:
        return ("—" if not np.isfinite(v) else f"{v:.3f}") if self.text == "mave" else _pct(v)

    def worse_first(self, score: float) -> float:
        """A sort key that puts the worst frame first (mAVE: the largest error)."""
        return -score if self.text == "mave" else score

    @property
    def scoring(self) -> Scoring:
        """What the ranking's pipeline scores per frame: the metrics, and the rays when ranked by them."""
        return Scoring(rayiou=self.rayiou)

    def score(self, m: dict) -> float:
        """NaN when the frame cannot be scored (the class is in neither prediction nor GT; no ray of
        the frame scored a class; no flow in the prediction or the ground truth)."""
        if self.text == "rayiou":
            ray = m.get("rayiou")
            return float("nan") if ray is None or ray["mean"] is None else float(ray["mean"])
        if self.text in ("mave", "occscore"):
            return float("nan") if m.get(self.text) is None else float(m[self.text])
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
    unscored: int = 0  # frames with GT where the criterion is undefined (class absent, no RayIoU)
    seconds: float = 0.0
    kept: dict[str, FrameResult] = field(default_factory=dict)  # the pipeline results of the worst frames, by sample token

    def worst(self, n: int) -> list[RankedFrame]:
        return self.frames[:n]


def rank_split(ds, split: str, predictor, by: str = "miou", night_only: bool = False, region: str = DEFAULT_REGION,
               progress: bool = True, keep: int = 0) -> Ranking:
    """Score every keyframe of ``split`` (optionally only night scenes) with the (first) prediction
    source and rank the frames worst first by ``by``. Ties keep the split's order (scene, then keyframe).
    ``keep``: how many of the worst frames' pipeline results to keep (``Ranking.kept``) for recording."""
    crit = Criterion.parse(by)
    source = source_list(predictor)[0]
    by_scene = split_scene_items(ds, split)
    scenes = list(by_scene)
    if night_only:
        scenes = [s for s in scenes if ds.scene(s).is_night]
    if not scenes:
        raise DataError(f"split {split} of {ds.shown_root} has no {'night ' if night_only else ''}scenes to rank")
    night = {s: ds.scene(s).is_night for s in scenes}
    items = [it for s in scenes for it in by_scene[s]]
    scene_of = {it.sample_token: s for s in scenes for it in by_scene[s]}
    check_coverage(source, items, f"the {{n}} keyframes of the {split} split")
    rows, skipped, unscored = [], 0, 0
    worst: list = []  # max-heap by (score, order) of the ``keep`` worst: (-score, -order, result)
    t0 = time.perf_counter()
    with _progress(f"rank {split}", progress) as bar:
        task = bar.add_task("", total=len(items))
        for r in frame_results(ds, items, [source], region, scoring=crit.scoring, predict_without_gt=False, coverage=None):
            bar.update(task, advance=1, description=r.frame.scene_name)
            if not r.has_gt:
                skipped += 1
                continue
            m = r.scores[0].metrics
            s = crit.score(m)
            if not np.isfinite(s):
                unscored += 1
                continue
            order = len(rows)
            rows.append((s, order, r.frame.scene_name, r.frame.index, r.frame.sample_token, night[scene_of[r.frame.sample_token]], m))
            if keep:
                heapq.heappush(worst, (-crit.worse_first(s), -order, r))
                if len(worst) > keep:
                    heapq.heappop(worst)
    rows.sort(key=lambda r: (crit.worse_first(r[0]), r[1]))
    nan = float("nan")  # a label set scored by rays alone has no voxel figures
    ranked = [RankedFrame(k, sc, i, tok, night, s, float(m.get("miou", nan)), float(m.get("iou", nan)))
              for k, (s, _, sc, i, tok, night, m) in enumerate(rows, 1)]
    kept = {r.item.sample_token: r for _, _, r in worst}
    return Ranking(crit, split, ranked, skipped, unscored, time.perf_counter() - t0, kept)


def _pct(v: float) -> str:
    return "—" if not np.isfinite(v) else f"{100 * v:.1f}"


def ranking_listing(ranking: Ranking, top: int):
    """The ranking's worst ``top`` frames as a listing (a table and its JSON): rank, scene, frame, the whole
    sample token (what one copies into ``occviz scene``), the criterion and the frame's mIoU and IoU in percent.
    Night scenes are marked with * after the name in the table and by ``night`` in the JSON."""
    from occmodel.runtime.console import Column, Listing

    c = ranking.criterion
    rows = [{"rank": r.rank, "scene": r.scene, "night": r.night, "frame": r.index, "sample_token": r.sample_token,
             "score": r.score, "miou": r.miou, "iou": r.iou} for r in ranking.worst(top)]
    night = any(r["night"] for r in rows)
    voxels = any(np.isfinite(r["iou"]) for r in rows)  # OpenOcc v2 has no voxel figures
    cols = [Column("rank", right=True), Column("scene", cell=lambda r: r["scene"] + ("*" if r["night"] else "")),
            Column("frame", right=True), Column("sample_token", "sample token"),
            Column("score", f"{c.label} {c.unit}", c.shown, right=True),
            *([Column("miou", "mIoU %", _pct, right=True)] if c.text != "miou" and voxels else []),
            *([Column("iou", "IoU %", _pct, right=True)] if voxels else [])]
    return Listing(f"{len(rows)} worst of {len(ranking.frames)} {ranking.split} frames by {c.label}", cols, rows,
                   caption="* night scene" if night else None, box=box.SIMPLE_HEAD)


def ranking_json(ranking: Ranking, top: int) -> dict:
    """What ``occviz worst --json`` writes: the criterion, counts and the ranked frames (fractions, not percent)."""
    doc = ranking_listing(ranking, top).to_json()
    return {"split": ranking.split, "by": ranking.criterion.text, "label": ranking.criterion.label,
            "frames_scored": len(ranking.frames), "skipped_no_gt": ranking.skipped_no_gt, "unscored": ranking.unscored,
            **doc}


def ranking_table(ranking: Ranking, top: int) -> Table:
    """The ranking as a table (``ranking_listing``): no vertical rules, night scenes marked with *."""
    return ranking_listing(ranking, top).table()


def ranking_markdown(ranking: Ranking, top: int) -> str:
    """The recording's summary document: what was ranked, how, and the ranked frames."""
    crit = ranking.criterion
    c = crit.label
    lines = [f"# {min(top, len(ranking.frames))} worst {ranking.split} frames by {c}", "",
             f"{len(ranking.frames)} frames scored; {ranking.skipped_no_gt} without ground truth, "
             f"{ranking.unscored} where {c} is undefined. Use the `rank` timeline.", "",
             f"| rank | scene | frame | sample token | {c} {crit.unit} | mIoU % | IoU % |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r.rank} | {r.scene}{' (night)' if r.night else ''} | {r.index} | {r.sample_token} | {crit.shown(r.score)} | "
              f"{_pct(r.miou)} | {_pct(r.iou)} |" for r in ranking.worst(top)]
    return "\n".join(lines)


# --- recordings: the pipeline (occviz.pipeline.run) over ranked frames ------------------------------
def ranked_items(frames: list[RankedFrame]) -> list[Item]:
    return [Item(r.sample_token, r.index, r.rank) for r in frames]


def write_ranked(ds, frames: list[RankedFrame], summary: str, path: str | Path, predictor, region: str = DEFAULT_REGION,
                 wrap=None, progress: bool = True, done: dict[str, FrameResult] | None = None, audit: bool = False) -> RecordStats:
    """One .rrd of ``frames`` in rank order (the ``rank`` timeline), ``summary`` as its document.
    ``done``: pipeline results already made for some of them (a ranking's), not predicted again; ``audit``:
    ``wrap`` adds the label audit's layers (the blueprint gets their view)."""
    if not frames:
        raise DataError(f"{path}: no frames to record")
    path = Path(path)
    with _progress("record", progress) as bar:
        task = bar.add_task(path.name, total=len(frames))
        return write_recording(ds, ranked_items(frames), path, predictor, region, name=path.stem, summary=summary,
                               timeline="rank", wrap=wrap, on_frame=lambda i, n: bar.update(task, completed=i), done=done,
                               audit=audit)


def write_worst(ds, ranking: Ranking, top: int, path: str | Path, predictor, region: str = DEFAULT_REGION, wrap=None,
                progress: bool = True, audit: bool = False) -> RecordStats:
    """One .rrd of the ``top`` worst frames of ``ranking``, its summary the ranking table."""
    if not ranking.frames:
        raise DataError(f"no {ranking.split} frame could be scored by {ranking.criterion.label}: nothing to record")
    from occviz.layers.summary import source_lines

    notes = source_lines(source_list(predictor))
    summary = ranking_markdown(ranking, top)
    if notes:  # what was ranked: which model or folder (a folder has no decoder levels)
        head, _, rest = summary.partition("\n\n")
        summary = "\n\n".join([head, "\n".join(notes), rest])
    return write_ranked(ds, ranking.worst(top), summary, path, predictor, region, wrap, progress, done=ranking.kept, audit=audit)


def listed_frames(ds, sample_tokens: list[str]) -> list[RankedFrame]:
    """Keyframes named by sample token, ranked in the order given (scores unknown: NaN)."""
    out = []
    for k, tok in enumerate(sample_tokens, 1):
        scene, index = ds.resolve(tok)
        if scene_items(ds, scene.token, index, index + 1)[0].sample_token != tok:
            raise DataError(f"{tok!r} is a scene, not a sample token; list sample tokens (occviz list shows scenes)")
        nan = float("nan")
        out.append(RankedFrame(k, scene.name, index, tok, scene.is_night, nan, nan, nan))
    return out
