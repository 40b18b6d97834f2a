"""The scene summary: per-class IoU from the confusion summed over the scene, and its worst frames."""

from __future__ import annotations

import numpy as np

from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.metrics import metrics_from_confusion


def _fmt(v: float) -> str:
    return "—" if not np.isfinite(v) else f"{100 * v:.1f}"


def dropped_note(dropped_points: int) -> str:
    """What to add to a log line when the reader dropped non-finite LiDAR points ("" when none)."""
    if not dropped_points:
        return ""
    return f"; {dropped_points} non-finite LiDAR point{'s' if dropped_points != 1 else ''} dropped"


def scene_summary(scene_name: str, per_frame: list[tuple[int, str, dict]], worst: int = 5) -> str:
    """Markdown: the scene's class IoU table and the ``worst`` frames by mIoU.

    ``per_frame``: (frame index, sample token, frame metrics incl. 'confusion')."""
    if not per_frame:
        return f"# {scene_name}\n\nNo frame with ground truth: nothing to score."
    conf = sum(m["confusion"] for _, _, m in per_frame)
    m = metrics_from_confusion(conf)
    lines = [f"# {scene_name}", "", f"{len(per_frame)} frames scored (confusion summed over the scene).", ""]
    lines += ["| metric | value |", "|---|---|"]
    lines += [f"| {k} | {_fmt(m[k])} |" for k in ("miou", "iou", "precision", "recall", "f1")]
    lines += ["", "| class | IoU (%) |", "|---|---|"]
    lines += [f"| {CLASS_NAMES[c]} | {_fmt(m['class_iou'][c])} |" for c in range(NUM_SEMANTIC)]
    ranked = sorted(per_frame, key=lambda t: (np.nan_to_num(t[2]["miou"], nan=-1.0), t[0]))[:worst]
    lines += ["", f"## Worst {len(ranked)} frames by mIoU", "", "| frame | sample token | mIoU | IoU |", "|---|---|---|---|"]
    lines += [f"| {i} | {tok} | {_fmt(fm['miou'])} | {_fmt(fm['iou'])} |" for i, tok, fm in ranked]
    attribution = scene_attribution(per_frame)
    if attribution is not None:
        lines += ["", attribution.markdown()]
    return "\n".join(lines)


def scene_attribution(per_frame: list[tuple[int, str, dict]]):
    """The scene's AttributionSummary (the sum of its frames'), or None where no frame has one."""
    parts = [fm["attribution"] for _, _, fm in per_frame if fm.get("attribution") is not None]
    return sum(parts[1:], parts[0]) if parts else None
