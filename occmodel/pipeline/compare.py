"""Two prediction sources scored on the same keyframes: A, B and B − A of every figure ``occmodel eval`` prints.

Each side is an ordinary ``evaluate`` result, so A and B equal two single evaluations; the difference is
taken of every score both hold (fractions; B − A > 0: B better), which covers figures added to the results
later without a change here."""

from __future__ import annotations

import math

from rich.table import Table

from occmodel.data.labelsets import OCC3D, label_set
from occmodel.runtime.console import pct

# not scores: what was run, how long it took, counts (integers are counts and are skipped anyway)
NOT_SCORES = frozenset({"seconds", "median_latency_s", "confusion", "attribution", "unknown_examples", "model_region",
                        "checkpoint", "pred", "layout", "source", "split", "region", "class_names"})
THRESHOLDS = ("1", "2", "4")  # RayIoU's, in metres (the results' keys)


_SKIP = object()  # not a score: left out of the difference


def _diff(a, b):
    """B − A of two JSON values: floats are scores (None: undefined on a side), integers counts (skipped)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = {k: _diff(a[k], b[k]) for k in a if k in b and k not in NOT_SCORES}
        out = {k: v for k, v in out.items() if v is not _SKIP}
        return out if out else _SKIP
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        out = [_diff(x, y) for x, y in zip(a, b)]
        return _SKIP if all(v is _SKIP for v in out) else [None if v is _SKIP else v for v in out]
    if isinstance(a, float) or isinstance(b, float):
        return None if a is None or b is None else float(b) - float(a)
    if a is None or b is None:  # a score undefined on one side or both (e.g. a class RayIoU never scored)
        return None
    return _SKIP


def difference(a: dict, b: dict) -> dict:
    """B − A of every score of two results as ``evaluate.to_json`` writes them (NaN already None)."""
    out = _diff(a, b)
    return {} if out is _SKIP else out


def _ray_class(ray: dict | None, name: str) -> float | None:
    """A class's RayIoU: the mean over the three thresholds, as the overall figure is."""
    c = None if ray is None else ray["class"].get(name)
    return None if c is None else sum(c[t] for t in THRESHOLDS) / len(THRESHOLDS)


def _points(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:+.1f}"


def _sub(a, b):
    return None if a is None or b is None or math.isnan(a) or math.isnan(b) else b - a


def _three(t: Table, label: str, names: tuple[str, str]) -> None:
    """The A, B and B − A columns of one figure (``label``; "" for a table of figures)."""
    head = f"{label} " if label else ""
    for side in (f"{head}A ({names[0]})", f"{head}B ({names[1]})", f"{head}B − A"):
        t.add_column(side, justify="right")


def tables(a: dict, b: dict, names: tuple[str, str]) -> list[Table]:
    """The comparison in percent (differences in points): the headline figures, each class's IoU and RayIoU,
    and the distance bands."""
    ray_a, ray_b = a.get("rayiou"), b.get("rayiou")
    head = Table(title=f"A = {names[0]}, B = {names[1]}: {a['split']}, region {a['region']}, {a['frames']} frames (%, B − A in points)")
    head.add_column("figure")
    _three(head, "", names)
    # voxel figures where the label set has them (OpenOcc v2 is scored by rays alone)
    rows = [(k, a[k], b[k]) for k in ("miou", "iou", "precision", "recall", "f1") if k in a and k in b]
    if ray_a is not None and ray_b is not None:
        rows += [("RayIoU", ray_a["mean"], ray_b["mean"])]
        rows += [(f"RayIoU@{t}", ray_a["at"][t], ray_b["at"][t]) for t in THRESHOLDS]
    if "occscore" in a and "occscore" in b:
        rows += [("occscore", a["occscore"], b["occscore"])]
    labels = {"miou": "mIoU", "iou": "IoU (completion)", "precision": "Precision", "recall": "Recall", "f1": "F1",
              "occscore": "Occ Score"}
    for key, va, vb in rows:
        head.add_row(labels.get(key, key), pct(va), pct(vb), _points(_sub(va, vb)))
    if a.get("mave") is not None and b.get("mave") is not None:  # m/s, lower is better: not a percent
        ma, mb = a["mave"]["mave"], b["mave"]["mave"]
        shown = [("-" if v is None else f"{v:.3f} m/s") for v in (ma, mb)]
        head.add_row("mAVE", *shown, "-" if ma is None or mb is None else f"{mb - ma:+.3f} m/s")

    voxels = "class_iou" in a and "class_iou" in b
    rays = ray_a is not None and ray_b is not None
    per = Table(title="Per class (%, B − A in points)" + ("; RayIoU: the mean of @1, @2, @4 m" if rays else ""))
    per.add_column("class")
    if voxels:
        _three(per, "IoU", names)
    if rays:
        _three(per, "RayIoU", names)
    classes = label_set(a.get("labels")) or OCC3D
    for c, name in enumerate(classes.names[:classes.num_semantic]):
        cells = []
        if voxels:
            ia, ib = a["class_iou"][c], b["class_iou"][c]
            cells += [pct(ia), pct(ib), _points(_sub(ia, ib))]
        if rays:
            ra, rb = _ray_class(ray_a, name), _ray_class(ray_b, name)
            cells += [pct(ra), pct(rb), _points(_sub(ra, rb))]
        per.add_row(name, *cells)
    out = [head, per]
    if a.get("bands") and b.get("bands"):
        bands = Table(title="By distance from the ego (%, B − A in points)")
        bands.add_column("band")
        _three(bands, "IoU", names)
        _three(bands, "mIoU", names)
        for band in a["bands"]:
            ba, bb = a["bands"][band], b["bands"].get(band)
            if bb is None:
                continue
            bands.add_row(band, pct(ba["iou"]), pct(bb["iou"]), _points(_sub(ba["iou"], bb["iou"])),
                          pct(ba["miou"]), pct(bb["miou"]), _points(_sub(ba["miou"], bb["miou"])))
        out.append(bands)
    return out


def to_json(a: dict, b: dict, names: tuple[str, str]) -> dict:
    """What ``occmodel eval --pred A --pred B --json`` writes: each side as a single eval writes it, and B − A."""
    from occmodel.pipeline.evaluate import to_json as one

    ja, jb = one(a), one(b)
    return {"names": list(names), "a": ja, "b": jb, "difference": difference(ja, jb)}
