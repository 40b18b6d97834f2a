"""Evaluation on a split: one confusion matrix over all frames (``occmodel.eval.metrics``), printed in the
shape of the paper's Table I (per-class IoU + mIoU) and Table III (IoU, precision, recall, F1)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from occmodel.runtime import atomic
from occmodel.eval.attribution_summary import AttributionSummary
from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.eval.metrics import DEFAULT_REGION, BandedMetrics, check_region, native_region
from occmodel.pipeline import frames
from occmodel.pipeline.frames import Scoring, split_items
from occmodel.predictions.folders import DirectorySource
from occmodel.runtime.console import count, pct

REGION_TITLES = {"all": "mask_camera, whole grid: Occ3D", "front": "mask_camera within CAM_FRONT: the paper's"}


def split_tokens(ds, split: str, limit: int | None = None) -> list[str]:
    return [it.sample_token for it in split_items(ds, split, limit)]


def _known_tokens(ds) -> set[str]:
    return {t for s in ds.scenes for t in ds.sample_tokens(s.token)}


def check_coverage(ds, source, tokens: list[str], split: str, allow_missing: bool) -> tuple[list[str], list[str]]:
    """(tokens of ``split`` with no prediction, tokens in the folder the dataset does not know).
    Missing predictions are an error unless ``allow_missing``: a score over part of a split is not
    the split's score."""
    missing = frames.check_coverage([source], tokens, f"{{n}} {split} keyframes", allow_missing=allow_missing,
                                    hint="write them, or pass --allow-missing to score the {present} present")
    known = _known_tokens(ds)
    unknown = sorted(t for t in source.dir.files if t not in known)
    return missing, unknown


def evaluate(
    data: str | Path,
    checkpoint: str | Path | None = None,
    split: str = "val",
    region: str = DEFAULT_REGION,
    device: str = "cpu",
    limit: int | None = None,
    progress: bool = True,
    console: Console | None = None,
    pred: str | Path | None = None,
    allow_missing: bool = False,
    source=None,
    precision: str = "fp32",
    rayiou: bool = True,
) -> dict:
    """Score ``split`` of the dataset at ``data``: the predictions of a checkpoint (run here), or of a
    prediction folder ``pred`` (either layout, see ``occmodel.predictions.folders``). Returns the metrics dict
    of ``OccMetrics.compute()`` plus frames, skipped_no_gt, missing, unknown_tokens, split, region,
    source, timing figures and ``attribution`` (an ``AttributionSummary``: where the missed voxels
    were lost; predictions from a folder have no decoder levels and are counted as not traced).
    ``region``: ``all`` (Occ3D's protocol: ``mask_camera`` over the whole grid) or ``front`` (within
    CAM_FRONT too, the paper's setting), the same for a checkpoint and a folder. ``rayiou``: also
    SparseOcc's RayIoU (``res["rayiou"]``, ``RayIoU.result()``; ground-truth rays cached per dataset)."""
    from occmodel.data.nuscenes import NuScenes

    check_region(region)  # before a model is loaded or a frame read

    ds = data if isinstance(data, NuScenes) else NuScenes(data)
    if source is None:
        from occmodel.predictions.sources import load_model  # torch is imported only when a model runs

        source = DirectorySource(pred) if pred is not None else load_model(checkpoint, device, precision=precision)
    items = split_items(ds, split, limit)
    missing, unknown = [], []
    if source.kind == "directory":
        missing, unknown = check_coverage(ds, source, [it.sample_token for it in items], split, allow_missing)
        absent = set(missing)
        items = [it for it in items if it.sample_token not in absent]
    acc, skipped, latency = BandedMetrics(), 0, []
    attribution = AttributionSummary()  # where the missed voxels were lost (occmodel.eval.attribution)
    rays = None
    if rayiou:
        from occmodel.eval.rayiou import RayIoU

        rays = RayIoU()
    seconds = {"read": 0.0, "predict": 0.0, "score": 0.0}  # summed over workers

    # the frame pipeline sums the same in any order: a folder is read on two threads, a model on one
    with Progress(TextColumn(f"[bold]eval {split}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, disable=not progress) as prog:
        task = prog.add_task("eval", total=len(items))
        for r in frames.frame_results(ds, items, [source], region, scoring=Scoring(attribution=True, rayiou=rayiou),
                                      predict_without_gt=False, coverage=None, on_frame=lambda n, t: prog.advance(task)):
            for k, key in zip(seconds, ("load", "predict", "score")):
                seconds[k] += r.seconds[key]
            if not r.has_gt:
                skipped += 1
                continue
            scores = r.scores[0]
            latency.append(r.predictions[0].timings["total"])
            acc.band_confusion += scores.bands
            acc.frames += 1
            attribution = attribution + scores.attribution
            if rays is not None:
                rays.add_counts(*scores.rays)
    res = acc.compute()
    res.update(
        frames=acc.frames,
        skipped_no_gt=skipped,
        missing=len(missing),
        unknown_tokens=len(unknown),
        split=split,
        region=region,
        source=source.kind,
        checkpoint=(str(checkpoint) if checkpoint else "bundled default") if source.kind == "model" else None,
        pred=source.dir.shown if source.kind == "directory" else None,
        layout=source.dir.layout if source.kind == "directory" else None,
        median_latency_s=float(np.median(latency)) if latency else float("nan"),
        seconds=seconds,
        attribution=attribution,
    )
    if rays is not None:
        res["rayiou"] = rays.result()
    cameras = getattr(getattr(source, "predictor", None), "cameras", None)
    if cameras is not None:  # the region a model's own cameras cover (a front-only one: CAM_FRONT's)
        res["model_region"] = native_region(cameras)
    if unknown:
        res["unknown_examples"] = unknown[:5]
    return res


def report_lines(res: dict) -> list[str]:
    """The lines printed under the tables: what was scored, what was missing or unknown."""
    lines = []
    if res["source"] == "directory":
        lines.append(f"{res['pred']}: {res['layout']} layout")
    lines.append(f"{count(res['frames'], 'frame')} scored, {res['skipped_no_gt']} skipped without GT, "
                 f"{res['missing']} without a prediction")
    if res.get("unknown_tokens"):
        lines.append(f"{res['pred']}: {res['unknown_tokens']} predictions for sample tokens the dataset does not know "
                     f"(ignored; e.g. {', '.join(res['unknown_examples'])})")
    if res["source"] == "model":
        lines.append(f"median latency {res['median_latency_s'] * 1000:.0f} ms/frame")
    if res.get("model_region") == "front" and res["region"] == "all":
        lines.append("this checkpoint sees CAM_FRONT only, so the whole grid counts what it cannot see as missed; "
                     "--region front scores it in the paper's setting")
    return lines


_fmt = pct  # every table in percent, '-' where undefined


def top_confusions(confusion, c: int, n: int = 2, floor: float = 0.01) -> list[tuple[str, float]]:
    """What class ``c``'s ground-truth voxels were predicted as, other than ``c``: the ``n`` largest shares
    of them (at least ``floor``), largest first; "free" is a miss."""
    row = np.asarray(confusion, dtype=np.float64)[c]
    total = row.sum()
    if total == 0:
        return []
    order = [k for k in np.argsort(-row, kind="stable") if k != c and row[k] / total >= floor]
    return [(CLASS_NAMES[k], float(row[k] / total)) for k in order[:n]]


def _confusions(confusion, c: int) -> str:
    return ", ".join(f"{name} {100 * share:.0f} %" for name, share in top_confusions(confusion, c))


def tables(res: dict) -> list[Table]:
    """Rich tables: per-class IoU + mIoU (Table I shape) and completion figures (Table III shape)."""
    # one row per class: 17 columns do not fit a terminal (markdown() keeps the paper's wide layout)
    where = REGION_TITLES.get(res["region"], res["region"])
    t1 = Table(title=f"Semantic IoU (%) — {res['split']}, region {res['region']} ({where}), {res['frames']} frames")
    t1.add_column("class")
    t1.add_column("IoU", justify="right")
    t1.add_column("predicted instead (% of the class's voxels)")
    for c, (name, v) in enumerate(zip(CLASS_NAMES[:NUM_SEMANTIC], res["class_iou"])):
        t1.add_row(name, _fmt(v), _confusions(res["confusion"], c))
    t1.add_row("[bold]mIoU[/bold]", f"[bold]{_fmt(res['miou'])}[/bold]", "")
    t3 = Table(title="Completion (%)")
    for col in ("IoU", "Precision", "Recall", "F1"):
        t3.add_column(col, justify="right")
    t3.add_row(_fmt(res["iou"]), _fmt(res["precision"]), _fmt(res["recall"]), _fmt(res["f1"]))
    out = [t1, t3]
    if res.get("bands"):
        tb = Table(title="By distance from the ego (%, xy distance of the voxel centre)")
        for col in ("band", "IoU", "mIoU", "Precision", "Recall"):
            tb.add_column(col, justify="right")
        for name, b in res["bands"].items():
            tb.add_row(name, _fmt(b["iou"]), _fmt(b["miou"]), _fmt(b["precision"]), _fmt(b["recall"]))
        out.append(tb)
    ray = res.get("rayiou")
    if ray is not None:
        tr = Table(title=f"RayIoU (%) — SparseOcc's protocol, {ray['rays']:,} rays of {ray['frames']} frames (mask_camera not used)")
        for col in ("class", "@1 m", "@2 m", "@4 m"):
            tr.add_column(col, justify="right" if col != "class" else "left")
        for name in CLASS_NAMES[:NUM_SEMANTIC]:
            c = ray["class"].get(name)
            tr.add_row(name, *(_fmt(c[t]) if c else "-" for t in THRESHOLDS))
        tr.add_row("[bold]RayIoU[/bold]", *(f"[bold]{_fmt(ray['at'][t])}[/bold]" for t in THRESHOLDS))
        tr.caption = f"RayIoU (mean of the three): {_fmt(ray['mean'])}"
        out.append(tr)
    return out


THRESHOLDS = ("1", "2", "4")  # RayIoU's, in metres (the JSON's keys)


def markdown(res: dict) -> str:
    """The same two tables in Markdown (for BENCHMARKS.md)."""
    names = list(CLASS_NAMES[:NUM_SEMANTIC])
    lines = ["| " + " | ".join(names + ["**mIoU**"]) + " |", "|" + "---:|" * (len(names) + 1),
             "| " + " | ".join([_fmt(v) for v in res["class_iou"]] + [f"**{_fmt(res['miou'])}**"]) + " |", "",
             "| IoU | Precision | Recall | F1 |", "|---:|---:|---:|---:|",
             f"| {_fmt(res['iou'])} | {_fmt(res['precision'])} | {_fmt(res['recall'])} | {_fmt(res['f1'])} |"]
    if res.get("bands"):
        lines += ["", "| band | IoU | mIoU | Precision | Recall |", "|---|---:|---:|---:|---:|"]
        lines += [f"| {n} | {_fmt(b['iou'])} | {_fmt(b['miou'])} | {_fmt(b['precision'])} | {_fmt(b['recall'])} |"
                  for n, b in res["bands"].items()]
    ray = res.get("rayiou")
    if ray is not None:  # the shape of SparseOcc's Table 1 row
        lines += ["", "| RayIoU | RayIoU@1 | RayIoU@2 | RayIoU@4 | mIoU |", "|---:|---:|---:|---:|---:|",
                  f"| {_fmt(ray['mean'])} | {' | '.join(_fmt(ray['at'][t]) for t in THRESHOLDS)} | {_fmt(res['miou'])} |"]
    return "\n".join(lines)


def to_json(res: dict) -> dict:
    out = dict(res)
    out["confusion"] = np.asarray(res["confusion"]).tolist()
    out["class_names"] = list(CLASS_NAMES)
    if res.get("attribution") is not None:
        out["attribution"] = res["attribution"].to_dict()

    def clean(v):
        if isinstance(v, float) and math.isnan(v):
            return None
        if isinstance(v, list):
            return [clean(x) for x in v]
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        return v

    return {k: clean(v) for k, v in out.items()}


def write_json(res: dict, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(path, json.dumps(to_json(res), indent=2))
