"""Markdown tables in the shape of Sze & Kunze's Tables I, III and V, from ``occmodel eval --json`` files.

    python -m occmodel.bench.paper_tables classes EVAL.json             # Table I: per-class IoU
    python -m occmodel.bench.paper_tables completion NAME=EVAL.json ... # Table III: IoU / P / R / F1 (+ bands)
    python -m occmodel.bench.paper_tables ablation NAME=EVAL.json ...   # Table V: one row per variant

The figures are read from the JSON as ``occmodel eval`` wrote them: nothing is recomputed here, so a table in
BENCHMARKS.md can be regenerated from the files its section names.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from occmodel.classes import CLASS_NAMES, FREE


def _pct(v) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}"


def _load(arg: str) -> tuple[str, dict]:
    name, _, path = arg.rpartition("=")
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable occmodel eval JSON ({e}); write one with occmodel eval --json FILE")
    return name or Path(path).stem, d


def classes_table(d: dict) -> list[str]:
    names = [n for i, n in enumerate(CLASS_NAMES) if i != FREE]
    head = "| " + " | ".join(names) + " | **mIoU** |"
    rule = "|" + "---:|" * (len(names) + 1)
    row = "| " + " | ".join(_pct(d["class_iou"][i]) for i in range(len(names))) + f" | **{_pct(d['miou'])}** |"
    return [head, rule, row]


def completion_table(items: list[tuple[str, dict]]) -> list[str]:
    out = ["| model / region | IoU | Precision | Recall | F1 | mIoU | IoU 0-20 m | IoU 20-40 m | mIoU 0-20 m | mIoU 20-40 m |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, d in items:
        bands = d.get("bands") or {}
        near, far = bands.get("0-20m", {}), bands.get("20-40m", {})
        out.append(f"| {name} ({d.get('region')}) | {_pct(d['iou'])} | {_pct(d['precision'])} | {_pct(d['recall'])} | "
                   f"{_pct(d['f1'])} | {_pct(d['miou'])} | {_pct(near.get('iou'))} | {_pct(far.get('iou'))} | "
                   f"{_pct(near.get('miou'))} | {_pct(far.get('miou'))} |")
    return out


def ablation_table(items: list[tuple[str, dict]]) -> list[str]:
    out = ["| variant | region | mIoU | IoU | Precision | Recall | F1 | pruned (share of misses) | wrong class |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, d in items:
        shares = (d.get("attribution") or {}).get("shares") or {}
        pruned = sum(v for k, v in shares.items() if k.startswith("pruned") and v is not None)
        wrong = shares.get("wrong_class")
        out.append(f"| {name} | {d.get('region')} | {_pct(d['miou'])} | {_pct(d['iou'])} | {_pct(d['precision'])} | "
                   f"{_pct(d['recall'])} | {_pct(d['f1'])} | {_pct(pruned) if shares else 'n/a'} | {_pct(wrong)} |")
    return out


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] not in ("classes", "completion", "ablation"):
        print("usage: python -m occmodel.bench.paper_tables classes|completion|ablation [NAME=]EVAL.json ...", file=sys.stderr)
        return 2
    try:
        items = [_load(a) for a in argv[1:]]
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    if argv[0] == "classes":
        lines = [ln for _, d in items for ln in classes_table(d)]
    elif argv[0] == "completion":
        lines = completion_table(items)
    else:
        lines = ablation_table(items)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
