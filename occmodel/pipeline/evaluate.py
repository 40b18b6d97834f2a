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
from occmodel.runtime.errors import DataError
from occmodel.eval.attribution_summary import AttributionSummary
from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.eval.metrics import DEFAULT_REGION, BandedMetrics, native_region
from occmodel.pipeline import frames
from occmodel.pipeline.frames import Scoring, split_items
from occmodel.pipeline.ranks import gather_json, share
from occmodel.predictions.folders import DirectorySource
from occmodel.runtime.console import count, pct

REGION_TITLES = {"all": "mask_camera, whole grid: Occ3D", "front": "mask_camera within CAM_FRONT: the paper's"}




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
    labels: str | None = None,
    ranks=None,
) -> dict:
    """Score ``split`` of the dataset at ``data``: the predictions of a checkpoint (run here), or of a
    prediction folder ``pred`` (either layout, see ``occmodel.predictions.folders``). Returns the metrics dict
    of ``OccMetrics.compute()`` plus frames, skipped_no_gt, missing, unknown_tokens, split, region,
    source, timing figures and ``attribution`` (an ``AttributionSummary``: where the missed voxels
    were lost; predictions from a folder have no decoder levels and are counted as not traced).
    ``region``: ``all`` (Occ3D's protocol: ``mask_camera`` over the whole grid) or ``front`` (within
    CAM_FRONT too, the paper's setting), the same for a checkpoint and a folder. ``rayiou``: also
    SparseOcc's RayIoU (``res["rayiou"]``, ``RayIoU.result()``; ground-truth rays cached per dataset).
    ``labels``: the label set (``occmodel.data.labelsets``; default: the one the dataset holds). OpenOcc
    v2 is scored by rays alone: RayIoU over its 16 classes, ``res["mave"]`` (``FlowErrors.result()``,
    its "mave" None where the predictions carry no flow) and ``res["occscore"]``; no voxel tables.
    ``ranks``: under ``torchrun``, this process's ``Dist`` (``occmodel.pipeline.ranks.start``): it scores
    its share of the keyframes and every process returns the whole split's figures."""
    from occmodel.data.dataroot import reopen
    from occmodel.data.nuscenes import NuScenes

    ds = reopen(data, labels) if isinstance(data, NuScenes) else NuScenes(data, labels=labels)
    label_set = ds.occ.labels
    if labels is not None and not ds.occ.exists():
        raise DataError(f"{ds.occ.shown_root}: no {label_set.folder}/ folder: no {label_set.short} ground truth to score against "
                        f"(--labels {labels})")
    voxels = "miou" in label_set.scores
    if not voxels and not rayiou:
        raise ValueError(f"{label_set.title} is scored by rays alone (RayIoU, mAVE, Occ Score); drop --no-rayiou")
    if source is None:
        from occmodel.predictions.sources import load_model  # torch is imported only when a model runs

        source = DirectorySource(pred, labels=label_set) if pred is not None else load_model(checkpoint, device, precision=precision)
    if source.kind == "model" and label_set.key == "openocc-v2":
        from occmodel.predictions.sources import RelabelledSource

        source = RelabelledSource(source)
    items = split_items(ds, split, limit)
    if not items:  # nothing to score is not a score of 0 frames
        where = ("" if ds.occ.exists() and (ds.occ.root / "annotations.json").is_file() else
                 f"; {ds.occ.shown_root} holds no {label_set.folder}/ and annotations.json: pass --occ-root where the "
                 "ground truth lives")
        raise DataError(f"{ds.shown_root}: the {split} split has no keyframes{where}")
    missing, unknown = [], []
    if source.kind == "directory":
        # missing predictions are an error unless allow_missing: a score over part of a split is not the split's score
        missing = frames.check_coverage(source, items, f"{{n}} {split} keyframes", allow_missing=allow_missing,
                                        hint="write them, or pass --allow-missing to score the {present} present")
        unknown = frames.unknown_tokens(ds, source)
        absent = set(missing)
        items = [it for it in items if it.sample_token not in absent]
    acc, skipped, latency = BandedMetrics(), 0, []
    attribution = AttributionSummary()  # where the missed voxels were lost (occmodel.eval.attribution)
    rays = flows = None
    if rayiou:
        from occmodel.eval.occscore import FlowErrors
        from occmodel.eval.rayiou import RayIoU

        rays = RayIoU(label_set)
        flows = FlowErrors(label_set) if label_set.has_flow else None
    without_flow, flow_frames = 0, []  # each frame's flow counts, for a sum in frame order across processes
    seconds = {"read": 0.0, "predict": 0.0, "score": 0.0}  # summed over workers

    # the frame pipeline sums the same in any order: a folder is read on two threads, a model on one
    with Progress(TextColumn(f"[bold]eval {split}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, disable=not progress) as prog:
        mine = items if ranks is None or ranks.world <= 1 else share(items, ranks.rank, ranks.world)
        task = prog.add_task("eval", total=len(mine))
        for r in frames.frame_results(ds, mine, [source], region, scoring=Scoring(attribution=True, rayiou=rayiou),
                                      predict_without_gt=False, coverage=None, on_frame=lambda n, t: prog.advance(task)):
            for k, key in zip(seconds, ("load", "predict", "score")):
                seconds[k] += r.seconds[key]
            if not r.has_gt:
                skipped += 1
                continue
            scores = r.scores[0]
            latency.append(r.predictions[0].timings["total"])
            acc.frames += 1
            if voxels:
                acc.band_confusion += scores.bands
                attribution = attribution + scores.attribution
            if rays is not None:
                rays.add_counts(*scores.rays)
            if flows is not None:
                if scores.flow is None:
                    without_flow += 1
                else:
                    flows.add_counts(*scores.flow)
                    flow_frames.append(scores.flow)
    shares = None
    if ranks is not None and ranks.world > 1:
        shares = gather_json(len(mine), ranks)
        acc, skipped, latency, seconds, attribution, rays, flows, without_flow = _gathered(
            ranks, acc, skipped, latency, seconds, attribution, rays, flows, flow_frames, without_flow)
    res = acc.compute() if voxels else {}
    if shares is not None:
        res["processes"] = shares  # keyframes each torchrun process took
    res.update(
        labels=label_set.key,
        labels_title=label_set.title,
        labels_also=[s.key for s in getattr(ds.occ, "also", ())],
        labels_folder=label_set.folder,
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
    if flows is not None:
        from occmodel.eval.occscore import occ_score

        # a score over part of the frames is not the split's: mAVE needs flow in every prediction
        res["mave"] = flows.result() if without_flow == 0 else FlowErrors(label_set).result()
        res["mave"]["without_flow"] = without_flow
        res["occscore"] = occ_score(res["rayiou"]["mean"], res["mave"]["mave"])
    cameras = getattr(getattr(source, "predictor", None), "cameras", None)
    if cameras is not None:  # the region a model's own cameras cover (a front-only one: CAM_FRONT's)
        res["model_region"] = native_region(cameras)
    if unknown:
        res["unknown_examples"] = unknown[:5]
    return res


def _gathered(ranks, acc: BandedMetrics, skipped: int, latency: list, seconds: dict, attribution: AttributionSummary, rays,
              flows, flow_frames: list, without_flow: int):
    """Every rank's sums added up in rank order: integer counts, so the same as one process's; the flow
    errors (floats) frame by frame in the split's order (the shares are contiguous), so the same to the bit."""
    from occmodel.eval.occscore import FlowErrors
    from occmodel.eval.rayiou import RayIoU

    mine = {"confusion": acc.band_confusion.tolist(), "frames": acc.frames, "skipped": skipped, "latency": latency,
            "seconds": seconds, "attribution": attribution.state(),
            "rays": None if rays is None else [rays.gt.tolist(), rays.pred.tolist(), rays.tp.tolist(), rays.frames, rays.rays],
            "flow": [[np.asarray(e, np.float64).tolist(), np.asarray(c, np.int64).tolist()] for e, c in flow_frames],
            "without_flow": without_flow}
    total, skipped, latency, attribution = BandedMetrics(), 0, [], AttributionSummary()
    seconds = dict.fromkeys(seconds, 0.0)
    out_rays = None if rays is None else RayIoU(rays.labels)
    out_flows = None if flows is None else FlowErrors(flows.labels)
    without_flow = 0
    for part in gather_json(mine, ranks):
        total.band_confusion += np.asarray(part["confusion"], np.int64).reshape(total.band_confusion.shape)
        total.frames += part["frames"]
        skipped += part["skipped"]
        latency += part["latency"]
        seconds = {k: v + part["seconds"][k] for k, v in seconds.items()}
        attribution = attribution + AttributionSummary.from_state(part["attribution"])
        if out_rays is not None:
            gt, pred, tp, n_frames, n_rays = part["rays"]
            out_rays.gt += np.asarray(gt, np.int64)
            out_rays.pred += np.asarray(pred, np.int64)
            out_rays.tp += np.asarray(tp, np.int64)
            out_rays.frames += n_frames
            out_rays.rays += n_rays
        without_flow += part["without_flow"]
        if out_flows is not None:
            for e, c in part["flow"]:
                out_flows.add_counts(np.asarray(e, np.float64), np.asarray(c, np.int64))
    return total, skipped, latency, seconds, attribution, out_rays, out_flows, without_flow


def report_lines(res: dict) -> list[str]:
    """The lines printed under the tables: what was scored, what was missing or unknown."""
    also = "".join(f"; --labels {k} scores the other label set here" for k in res.get("labels_also", ()))
    lines = [f"ground truth: {res.get('labels_title', 'Occ3D-nuScenes')} ({res.get('labels_folder', 'gts')}/){also}"]
    if res["source"] == "directory":
        lines.append(f"{res['pred']}: {res['layout']} layout")
    lines.append(f"{count(res['frames'], 'frame')} scored, {res['skipped_no_gt']} skipped without GT, "
                 f"{res['missing']} without a prediction")
    if res.get("unknown_tokens"):
        lines.append(f"{res['pred']}: {res['unknown_tokens']} predictions for sample tokens the dataset does not know "
                     f"(ignored; e.g. {', '.join(res['unknown_examples'])})")
    if res.get("mave") is not None and res["mave"]["without_flow"]:
        n = res["mave"]["without_flow"]
        lines.append(f"{n} of {res['frames']} predictions hold no flow: mAVE and Occ Score are absent "
                     "(write flow=<float (200,200,16,2) m/s> beside semantics to score them)")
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
    """Rich tables: per-class IoU + mIoU (Table I shape) and completion figures (Table III shape), where
    the label set has voxel scores; RayIoU, and mAVE / Occ Score where it has flow."""
    out = _voxel_tables(res) if "miou" in res else []
    ray = res.get("rayiou")
    if ray is not None:
        note = "mask_camera not used" if "miou" in res else "no visibility mask"
        tr = Table(title=f"RayIoU (%) — SparseOcc's protocol, {ray['rays']:,} rays of {ray['frames']} frames ({note})")
        flow = res.get("mave")
        for col in ("class", "@1 m", "@2 m", "@4 m") + (("AVE (m/s)",) if flow is not None else ()):
            tr.add_column(col, justify="right" if col != "class" else "left")
        for name, c in ray["class"].items():
            ave = () if flow is None else (_fmt_ms(flow["class"].get(name)) if name in flow["class"] else "",)
            tr.add_row(name, *(_fmt(c[t]) if c else "-" for t in THRESHOLDS), *ave)
        mave = () if flow is None else (f"[bold]{_fmt_ms(flow['mave'])}[/bold]",)
        tr.add_row("[bold]RayIoU[/bold]" + (" / mAVE" if flow is not None else ""),
                   *(f"[bold]{_fmt(ray['at'][t])}[/bold]" for t in THRESHOLDS), *mave)
        tr.caption = f"RayIoU (mean of the three): {_fmt(ray['mean'])}"
        if flow is not None:
            tr.caption += (f"; mAVE over {flow['rays']:,} true-positive rays at 2 m: {_fmt_ms(flow['mave'])} m/s; "
                           f"Occ Score (0.9 RayIoU + 0.1 max(1 - mAVE, 0)): {_fmt(res.get('occscore'))}")
        out.append(tr)
    return out


def _fmt_ms(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _voxel_tables(res: dict) -> list[Table]:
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
    return out


THRESHOLDS = ("1", "2", "4")  # RayIoU's, in metres (the JSON's keys)


def markdown(res: dict) -> str:
    """The same two tables in Markdown (for BENCHMARKS.md); for a label set scored by rays alone, the
    track's row: RayIoU, its three thresholds, mAVE and Occ Score."""
    ray = res.get("rayiou")
    if "miou" not in res:
        mave = (res.get("mave") or {}).get("mave")
        return "\n".join(["| RayIoU | RayIoU@1 | RayIoU@2 | RayIoU@4 | mAVE | Occ Score |", "|---:|---:|---:|---:|---:|---:|",
                          f"| {_fmt(ray['mean'])} | {' | '.join(_fmt(ray['at'][t]) for t in THRESHOLDS)} | "
                          f"{_fmt_ms(mave)} | {_fmt(res.get('occscore'))} |"])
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
    from occmodel.data.labelsets import LABEL_SETS

    out = dict(res)
    if "confusion" in res:
        out["confusion"] = np.asarray(res["confusion"]).tolist()
    out["class_names"] = list(LABEL_SETS[res.get("labels", "occ3d")].names)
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
