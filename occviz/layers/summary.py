"""The scene summary: per-class IoU from the confusion summed over the scene, RayIoU from the ray
counts summed over it, and its worst frames; with two prediction sources, the figures of each and
their difference."""

from __future__ import annotations

import numpy as np

from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.eval.metrics import metrics_from_confusion


def _fmt(v: float) -> str:
    return "—" if not np.isfinite(v) else f"{100 * v:.1f}"


def dropped_note(dropped_points: int) -> str:
    """What to add to a log line when the reader dropped non-finite LiDAR points ("" when none)."""
    if not dropped_points:
        return ""
    return f"; {dropped_points} non-finite LiDAR point{'s' if dropped_points != 1 else ''} dropped"


def _diff(a: float, b: float) -> str:
    return "—" if not (np.isfinite(a) and np.isfinite(b)) else f"{100 * (b - a):+.1f}"


def _scene_metrics(per_frame) -> dict:
    return metrics_from_confusion(sum(m["confusion"] for _, _, m in per_frame))


RAYIOU_ROWS = (("RayIoU", None), ("RayIoU@1", "1"), ("RayIoU@2", "2"), ("RayIoU@4", "4"))


def _labels(per_frame):
    from occmodel.data.labelsets import LABEL_SETS

    return LABEL_SETS[next((fm["labels"] for _, _, fm in per_frame if "labels" in fm), "occ3d")]


def scene_rayiou(per_frame) -> dict | None:
    """``RayIoU.result()`` of the scene: its frames' ray counts (``metrics["ray_counts"]``) summed, as
    the metric is defined (not a mean of per-frame values). None where no frame has counts."""
    from occmodel.eval.rayiou import RayIoU

    counts = [fm["ray_counts"] for _, _, fm in per_frame if fm.get("ray_counts") is not None]
    if not counts:
        return None
    acc = RayIoU(_labels(per_frame))
    for c in counts:
        acc.add_counts(*c)
    return acc.result()


def scene_flow(per_frame) -> tuple[float, float] | None:
    """(mAVE, Occ Score) of the scene from its frames' mAVE sums summed, NaN where a frame's prediction
    has no flow (absent, not 0); None where the label set has no flow."""
    from occmodel.eval.occscore import FlowErrors, occ_score

    labels = _labels(per_frame)
    if not labels.has_flow or not per_frame:
        return None
    counts = [fm.get("flow_counts") for _, _, fm in per_frame]
    if any(c is None for c in counts):
        return float("nan"), float("nan")
    acc = FlowErrors(labels)
    for c in counts:
        acc.add_counts(*c)
    mave = acc.result()["mave"]
    score = occ_score((scene_rayiou(per_frame) or {}).get("mean"), mave)
    return (float("nan") if mave is None else mave), (float("nan") if score is None else score)


def _flow_lines(a: tuple | None, b: tuple | None = None) -> list[str]:
    if a is None and b is None:
        return []
    a = a or (float("nan"),) * 2
    ms = lambda v: "—" if not np.isfinite(v) else f"{v:.3f}"  # noqa: E731
    if b is None:
        return [f"| mAVE (m/s) | {ms(a[0])} |", f"| Occ Score | {_fmt(a[1])} |"]
    b = b or (float("nan"),) * 2
    d = "—" if not (np.isfinite(a[0]) and np.isfinite(b[0])) else f"{b[0] - a[0]:+.3f}"
    return [f"| mAVE (m/s) | {ms(a[0])} | {ms(b[0])} | {d} |", f"| Occ Score | {_fmt(a[1])} | {_fmt(b[1])} | {_diff(a[1], b[1])} |"]


def rayiou_value(result: dict | None, threshold: str | None) -> float:
    """The mean (``threshold`` None) or RayIoU@threshold of a ``RayIoU.result()``; NaN when undefined."""
    v = None if result is None else result["mean"] if threshold is None else result["at"][threshold]
    return float("nan") if v is None else float(v)


def _rayiou_lines(a: dict | None, b: dict | None = None, names: tuple[str, str] | None = None) -> list[str]:
    if names is None:
        return ["", f"RayIoU over {a['rays']} rays of {a['frames']} frames (counts summed over the scene).", "",
                "| metric | value |", "|---|---|",
                *(f"| {label} | {_fmt(rayiou_value(a, t))} |" for label, t in RAYIOU_ROWS)]
    return ["", "RayIoU (ray counts summed over the scene).", "",
            f"| metric | A ({names[0]}) | B ({names[1]}) | B − A |", "|---|---|---|---|",
            *(f"| {label} | {_fmt(rayiou_value(a, t))} | {_fmt(rayiou_value(b, t))} | "
              f"{_diff(rayiou_value(a, t), rayiou_value(b, t))} |" for label, t in RAYIOU_ROWS)]


def source_lines(sources) -> list[str]:
    """What made the predictions, one line per source; a folder says it has no decoder levels."""
    lines = []
    for k, s in enumerate(sources or []):
        label = f"{'AB'[k]} = {s.name}: " if len(sources) > 1 else "Predictions: "
        levels = "" if s.decoder_depth else " It has no decoder levels (a folder holds labels only): no input or levels/ layers."
        lines.append(f"{label}{s.description}.{levels}")
    return lines


def scene_summary(scene_name: str, per_frame: list[tuple[int, str, dict]], worst: int = 5, sources=None,
                  per_model: list | None = None) -> str:
    """Markdown: the scene's class IoU table, its RayIoU (where the frames carry ray counts) and the
    ``worst`` frames by mIoU.

    ``per_frame``: (frame index, sample token, frame metrics incl. 'confusion') of the first source;
    ``per_model``: the same for each source (two: a comparison table A, B, B − A)."""
    head = [f"# {scene_name}", "", *source_lines(sources)]
    if not per_frame:
        return "\n".join(head + ["", "No frame with ground truth: nothing to score."])
    if "confusion" not in per_frame[0][2]:
        return _ray_summary(head, per_frame, worst, sources, per_model)
    m = _scene_metrics(per_frame)
    lines = head + ["", f"{len(per_frame)} frames scored (confusion summed over the scene).", ""]
    if per_model is not None and len(per_model) == 2 and sources is not None and len(sources) == 2:
        b = _scene_metrics(per_model[1]) if per_model[1] else metrics_from_confusion(np.zeros_like(m["confusion"]))
        na, nb = sources[0].name, sources[1].name
        lines += [f"| metric | A ({na}) | B ({nb}) | B − A |", "|---|---|---|---|"]
        lines += [f"| {k} | {_fmt(m[k])} | {_fmt(b[k])} | {_diff(m[k], b[k])} |" for k in ("miou", "iou", "precision", "recall", "f1")]
        lines += ["", f"| class | IoU A (%) | IoU B (%) | B − A (points) |", "|---|---|---|---|"]
        lines += [f"| {CLASS_NAMES[c]} | {_fmt(m['class_iou'][c])} | {_fmt(b['class_iou'][c])} | "
                  f"{_diff(m['class_iou'][c], b['class_iou'][c])} |" for c in range(NUM_SEMANTIC)]
        ray_a, ray_b = scene_rayiou(per_frame), scene_rayiou(per_model[1])
        if ray_a is not None or ray_b is not None:
            lines += _rayiou_lines(ray_a, ray_b, (na, nb))
    else:
        lines += ["| metric | value |", "|---|---|"]
        lines += [f"| {k} | {_fmt(m[k])} |" for k in ("miou", "iou", "precision", "recall", "f1")]
        lines += ["", "| class | IoU (%) |", "|---|---|"]
        lines += [f"| {CLASS_NAMES[c]} | {_fmt(m['class_iou'][c])} |" for c in range(NUM_SEMANTIC)]
        ray = scene_rayiou(per_frame)
        if ray is not None:
            lines += _rayiou_lines(ray)
    ranked = sorted(per_frame, key=lambda t: (np.nan_to_num(t[2]["miou"], nan=-1.0), t[0]))[:worst]
    lines += ["", f"## Worst {len(ranked)} frames by mIoU{' of A' if per_model and len(per_model) == 2 else ''}", "",
              "| frame | sample token | mIoU | IoU |", "|---|---|---|---|"]
    lines += [f"| {i} | {tok} | {_fmt(fm['miou'])} | {_fmt(fm['iou'])} |" for i, tok, fm in ranked]
    attribution = scene_attribution(per_frame)
    if attribution is not None:
        lines += ["", attribution.markdown()]
    return "\n".join(lines)


def _ray_summary(head, per_frame, worst, sources, per_model) -> str:
    """A label set scored by rays alone (OpenOcc v2): RayIoU, mAVE and Occ Score, worst frames by RayIoU."""
    two = per_model is not None and len(per_model) == 2 and sources is not None and len(sources) == 2
    ray_a = scene_rayiou(per_frame)
    if two:
        ray_b = scene_rayiou(per_model[1])
        lines = head + _rayiou_lines(ray_a, ray_b, (sources[0].name, sources[1].name))
        lines += _flow_lines(scene_flow(per_frame), scene_flow(per_model[1]))
    else:
        lines = head + (_rayiou_lines(ray_a) if ray_a is not None else []) + _flow_lines(scene_flow(per_frame))
    value = lambda fm: rayiou_value(fm.get("rayiou"), None)  # noqa: E731
    ranked = sorted(per_frame, key=lambda t: (np.nan_to_num(value(t[2]), nan=-1.0), t[0]))[:worst]
    lines += ["", f"## Worst {len(ranked)} frames by RayIoU{' of A' if two else ''}", "",
              "| frame | sample token | RayIoU | mAVE (m/s) |", "|---|---|---|---|"]
    lines += [f"| {i} | {tok} | {_fmt(value(fm))} | {'—' if fm.get('mave') is None else format(fm['mave'], '.3f')} |"
              for i, tok, fm in ranked]
    return "\n".join(lines)


def scene_attribution(per_frame: list[tuple[int, str, dict]]):
    """The scene's AttributionSummary (the sum of its frames'), or None where no frame has one."""
    parts = [fm["attribution"] for _, _, fm in per_frame if fm.get("attribution") is not None]
    return sum(parts[1:], parts[0]) if parts else None
