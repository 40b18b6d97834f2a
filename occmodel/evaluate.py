"""Evaluation on a split: one confusion matrix over all frames (``occmodel.metrics``), printed in the
shape of the paper's Table I (per-class IoU + mIoU) and Table III (IoU, precision, recall, F1)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from occmodel import atomic
from occmodel.attribution_summary import AttributionSummary
from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.metrics import OccMetrics, evaluation_mask
from occmodel.predictor import Predictor


def evaluate(
    data: str | Path,
    checkpoint: str | Path | None = None,
    split: str = "val",
    region: str = "front",
    device: str = "cpu",
    limit: int | None = None,
    progress: bool = True,
    console: Console | None = None,
) -> dict:
    """Run the Predictor over ``split`` of the dataset at ``data`` and score it; returns the metrics
    dict of ``OccMetrics.compute()`` plus frames, skipped_no_gt, split, region, latency figures and
    ``attribution`` (an ``AttributionSummary``: where the missed voxels were lost)."""
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(data)
    predictor = Predictor(checkpoint, device)
    tokens = [t for scene in ds.split_scenes(split) for t in ds.sample_tokens(scene)]
    if limit:
        tokens = tokens[:limit]
    acc, skipped, latency = OccMetrics(), 0, []
    attribution = AttributionSummary()  # where the missed voxels were lost (occmodel.attribution)
    with Progress(TextColumn(f"[bold]eval {split}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, disable=not progress) as prog:
        task = prog.add_task("eval", total=len(tokens))
        for tok in tokens:
            frame = ds.frame(tok)
            prog.advance(task)
            if frame.gt is None:
                skipped += 1
                continue
            pred = predictor.predict(frame)
            latency.append(pred.timings["total"])
            mask = evaluation_mask(frame, region)
            acc.update(pred.labels, frame.gt.semantics, mask)
            attribution.add_prediction(pred, frame.gt.semantics, mask)
    res = acc.compute()
    res.update(
        frames=acc.frames,
        skipped_no_gt=skipped,
        split=split,
        region=region,
        checkpoint=str(checkpoint) if checkpoint else "bundled default",
        median_latency_s=float(np.median(latency)) if latency else float("nan"),
        attribution=attribution,
    )
    return res


def _fmt(v: float) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def tables(res: dict) -> list[Table]:
    """Rich tables: per-class IoU + mIoU (Table I shape) and completion figures (Table III shape)."""
    # one row per class: 17 columns do not fit a terminal (markdown() keeps the paper's wide layout)
    t1 = Table(title=f"Semantic IoU (%) — {res['split']}, region {res['region']}, {res['frames']} frames")
    t1.add_column("class")
    t1.add_column("IoU", justify="right")
    for name, v in zip(CLASS_NAMES[:NUM_SEMANTIC], res["class_iou"]):
        t1.add_row(name, _fmt(v))
    t1.add_row("[bold]mIoU[/bold]", f"[bold]{_fmt(res['miou'])}[/bold]")
    t3 = Table(title="Completion (%)")
    for col in ("IoU", "Precision", "Recall", "F1"):
        t3.add_column(col, justify="right")
    t3.add_row(_fmt(res["iou"]), _fmt(res["precision"]), _fmt(res["recall"]), _fmt(res["f1"]))
    return [t1, t3]


def markdown(res: dict) -> str:
    """The same two tables in Markdown (for BENCHMARKS.md)."""
    names = list(CLASS_NAMES[:NUM_SEMANTIC])
    lines = ["| " + " | ".join(names + ["**mIoU**"]) + " |", "|" + "---:|" * (len(names) + 1),
             "| " + " | ".join([_fmt(v) for v in res["class_iou"]] + [f"**{_fmt(res['miou'])}**"]) + " |", "",
             "| IoU | Precision | Recall | F1 |", "|---:|---:|---:|---:|",
             f"| {_fmt(res['iou'])} | {_fmt(res['precision'])} | {_fmt(res['recall'])} | {_fmt(res['f1'])} |"]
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
        return v

    return {k: clean(v) for k, v in out.items()}


def write_json(res: dict, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(path, json.dumps(to_json(res), indent=2))
