"""The speed/accuracy study's table and plot from its measurements (docs/speed-study.md).

    python -m occmodel.bench.speed_study STUDY.json --svg docs/speed-study.svg

STUDY.json: ``{"variants": [{"name", "flags", "eval": EVAL.json of `occmodel eval --json`, "latency":
{"360 fp32": ms, "360 bf16": ms, "front fp32": ms, "kept": [voxels kept per decoder level]} (or "lat": [LAT.json,
key]: one run's figures of several checkpoints, keyed by checkpoint, whose "bundled" entry gives that row's
ratios), "train_min": minutes, "reference": bool (today's model: marked in the plot)}, ...], "baseline": name}``.
Prints the markdown table (speed-up = the baseline's ms / the variant's, same run) and writes the plot:
speed-up of the 360 whole frame (fp32, against today's model in the same run) against mIoU, one point per
variant, drawn as a hand-made SVG (no plotting library is a dependency).
"""

from __future__ import annotations

import argparse
import json
import sys
from html import escape
from pathlib import Path


def _pct(x) -> str:
    return "" if x is None else f"{100 * x:.1f}"


def load_rows(spec: dict, root: Path) -> list[dict]:
    """The variants with their scores and latencies (speed-ups against the baseline timed in the same run)."""
    rows = []
    for v in spec["variants"]:
        if "lat" in v:  # [latency file, key]: that run's figures, with its own baseline's for the ratios
            run = json.loads((root / v["lat"][0]).read_text())
            v = {**v, "latency": run[v["lat"][1]], "run_base": run[spec.get("run_baseline_key", "bundled")]}
        ev = json.loads((root / v["eval"]).read_text()) if v.get("eval") else None
        bands = (ev or {}).get("bands", {})
        rows.append({**v, "iou": ev and ev["iou"], "miou": ev and ev["miou"],
                     "near": bands.get("0-20m"), "far": bands.get("20-40m")})
    return rows


def table(rows: list[dict], baseline: str) -> str:
    ref = next(r for r in rows if r["name"] == baseline)["latency"]
    out = ["| variant | flags | IoU | mIoU | 0-20 m IoU / mIoU | 20-40 m IoU / mIoU | 360 fp32 ms (speed-up) | "
           "360 bf16 ms (speed-up) | front fp32 ms (speed-up) | kept voxels per level | train min |",
           "|---|---|---:|---:|---|---|---:|---:|---:|---|---:|"]
    for r in rows:
        lat, base = r["latency"], r.get("run_base", ref)
        cells = []
        for key in ("360 fp32", "360 bf16", "front fp32"):
            cells.append(f"{lat[key]:.0f} ({base[key] / lat[key]:.2f}x)" if key in lat else "")
        band = lambda b: f"{_pct(b['iou'])} / {_pct(b['miou'])}" if b else ""  # noqa: E731
        out.append(f"| {r['name']}{' (today)' if r.get('reference') else ''} | `{r.get('flags', '')}` | {_pct(r['iou'])} | "
                   f"{_pct(r['miou'])} | {band(r['near'])} | {band(r['far'])} | {' | '.join(cells)} | "
                   f"{', '.join(str(k) for k in lat.get('kept', []))} | {r.get('train_min', '')} |")
    return "\n".join(out)


def svg(rows: list[dict], title: str) -> str:
    """Speed-up (x, against today's model in the same run) against mIoU (y, %): one labelled point per
    variant, today's model as a square; a dashed line at the 3x target."""
    pts = [(r["run_base"]["360 fp32"] / r["latency"]["360 fp32"] if "run_base" in r else 1.0, 100 * r["miou"], r)
           for r in rows if r.get("miou") is not None]
    W, H, L, R, T, B = 640, 420, 70, 30, 40, 60
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    x0, x1 = 0.0, max(max(xs) * 1.25, 3.2)
    y0, y1 = 0.0, max(max(ys) * 1.2, 10.0)
    sx = lambda x: L + (x - x0) / (x1 - x0) * (W - L - R)  # noqa: E731
    sy = lambda y: H - B - (y - y0) / (y1 - y0) * (H - T - B)  # noqa: E731
    el = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
          f'<rect width="{W}" height="{H}" fill="white"/>',
          f'<text x="{W / 2}" y="22" text-anchor="middle" font-size="14">{escape(title)}</text>',
          f'<line x1="{L}" y1="{H - B}" x2="{W - R}" y2="{H - B}" stroke="black"/>',
          f'<line x1="{L}" y1="{T}" x2="{L}" y2="{H - B}" stroke="black"/>',
          f'<text x="{(L + W - R) / 2}" y="{H - 18}" text-anchor="middle">speed-up of the 360 whole frame, fp32, '
          'against today\'s model in the same run (CPU time)</text>',
          f'<text x="18" y="{(T + H - B) / 2}" text-anchor="middle" transform="rotate(-90 18 {(T + H - B) / 2})">'
          'mIoU % (seed-1 val, whole grid)</text>']
    for i in range(6):
        xv, yv = x0 + i * (x1 - x0) / 5, y0 + i * (y1 - y0) / 5
        el.append(f'<line x1="{sx(xv):.1f}" y1="{H - B}" x2="{sx(xv):.1f}" y2="{H - B + 5}" stroke="black"/>'
                  f'<text x="{sx(xv):.1f}" y="{H - B + 18}" text-anchor="middle">{xv:.1f}x</text>')
        el.append(f'<line x1="{L - 5}" y1="{sy(yv):.1f}" x2="{L}" y2="{sy(yv):.1f}" stroke="black"/>'
                  f'<line x1="{L}" y1="{sy(yv):.1f}" x2="{W - R}" y2="{sy(yv):.1f}" stroke="#ddd"/>'
                  f'<text x="{L - 8}" y="{sy(yv) + 4:.1f}" text-anchor="end">{yv:.0f}</text>')
    el.append(f'<line x1="{sx(3.0):.1f}" y1="{T}" x2="{sx(3.0):.1f}" y2="{H - B}" stroke="#888" stroke-dasharray="5,4"/>'
              f'<text x="{sx(3.0) + 4:.1f}" y="{T + 12}" fill="#555">3x target</text>')
    for x, y, r in pts:
        cx, cy = sx(x), sy(y)
        if r.get("reference"):
            el.append(f'<rect x="{cx - 6:.1f}" y="{cy - 6:.1f}" width="12" height="12" fill="#d62728"/>')
        else:
            el.append(f'<circle cx="{cx:.1f}" cy="{cy:.1f}" r="5" fill="#1f77b4"/>')
        el.append(f'<text x="{cx + 9:.1f}" y="{cy - 7:.1f}">{escape(r["name"])}</text>')
    el.append("</svg>")
    return "\n".join(el) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m occmodel.bench.speed_study", description=__doc__.split("\n")[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("--svg", type=Path, default=None)
    ap.add_argument("--title", default="Speed/accuracy study: speed-up against mIoU (square: today's model)")
    a = ap.parse_args(argv)
    spec = json.loads(a.study.read_text())
    rows = load_rows(spec, a.study.parent)
    print(table(rows, spec["baseline"]))
    if a.svg:
        a.svg.write_text(svg(rows, a.title))
    return 0


if __name__ == "__main__":
    sys.exit(main())
