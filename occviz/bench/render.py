"""Benchmark of ``occviz render``: a scene with the model to a 1920x1080 H.264 video, the time split into
reading, the model, layers, drawing and encoding; the target is the whole scene (20 keyframes) in 60 s
on 2 CPU cores and at most 1 s of drawing per picture."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

BUDGET_S, BUDGET_FRAMES, DRAW_BUDGET_S = 60.0, 20, 1.0


def bench_render(ds, scene: str, sources, frames: int = 20, size=(1920, 1080), view: str = "chase") -> dict:
    from occviz.bench.scene import TimedPredictor
    from occviz.pipeline.render import render
    from occviz.pipeline.run import scene_items
    from occviz.sinks.render import camera_spec

    rec = ds.scene(scene)
    items = scene_items(ds, rec.token, 0, frames)
    timed = [TimedPredictor(s) for s in sources or []]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mp4"
        t0 = time.perf_counter()
        stats = render(ds, rec.name, items, out, timed or None, size=size, camera=camera_spec(view), progress=False)
        wall = time.perf_counter() - t0
        mb = out.stat().st_size / 1e6
    s = dict(stats.seconds)
    s["model"] = sum(t.seconds for t in timed)
    s["layers"] = s["infer"] - s["model"]
    return {"frames": stats.frames, "wall_s": wall, "seconds": s, "mb": mb, "size": list(size)}


def format_render_bench(r: dict, machine_line: str) -> str:
    n, s = max(r["frames"], 1), r["seconds"]
    scaled = r["wall_s"] * BUDGET_FRAMES / n
    draw = s["draw"] / n
    lines = [machine_line, "",
             f"| {r['frames']} keyframes -> {r['size'][0]}x{r['size'][1]} MP4 | seconds |", "|---|---:|",
             f"| wall time | {r['wall_s']:.1f} ({r['wall_s'] / n:.2f} per keyframe) |",
             f"| reading the frames | {s['load']:.1f} |", f"| the model | {s['model']:.1f} |",
             f"| layers (errors, overlays, BEV, metrics) | {s['layers']:.1f} |",
             f"| drawing the pictures | {s['draw']:.1f} ({draw:.2f} per picture) |",
             f"| encoding and writing | {s['write']:.1f} |", f"| video size | {r['mb']:.1f} MB |", "",
             f"Target: {BUDGET_FRAMES} keyframes in <= {BUDGET_S:.0f} s: {scaled:.1f} s "
             f"({'met' if scaled <= BUDGET_S else 'NOT met'}); drawing <= {DRAW_BUDGET_S:.0f} s per picture: "
             f"{draw:.2f} s ({'met' if draw <= DRAW_BUDGET_S else 'NOT met'})."]
    return "\n".join(lines)
