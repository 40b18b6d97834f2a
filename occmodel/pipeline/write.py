"""``occmodel predict``: run a model over a split and write one prediction file per keyframe, in the
Occ3D challenge layout or the per-scene layout (``occmodel.predictions.folders``).

Each file is written atomically (temporary name, renamed when complete), so a file that exists is
whole: a second run skips it and goes on where the first stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from occmodel.runtime.atomic import ensure_dir
from occmodel.runtime.errors import DataError
from occmodel.predictions.folders import detect_layout, prediction_path, write_prediction


@dataclass
class WriteStats:
    written: int = 0
    without_flow: int = 0
    skipped_existing: int = 0
    seconds: float = 0.0
    layout: str = ""


def check_out(out: Path, layout: str, shown: str | None = None) -> None:
    """``out`` can take predictions in ``layout``: new, empty, or already holding that layout (resume)."""
    shown = shown or str(out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{shown}: is a file; --out takes a folder")
    # hidden entries (a .partial left by a killed run) do not make a folder "not empty"
    if out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir()):
        try:
            found = detect_layout(out, shown)
        except DataError:
            raise DataError(f"{shown}: is not empty and holds no predictions; choose an empty or new folder") from None
        if found != layout:
            raise DataError(f"{shown}: already holds the {found} layout; pass --format {found} to resume, or choose another --out")
    if not out.exists():
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir():
            raise DataError(f"{shown}: folder {parent} does not exist; create it or choose another --out")


def write_split(ds, source, split: str, out: str | Path, layout: str, limit: int | None = None,
                progress: bool = True, console: Console | None = None, labels=None, ranks=None) -> WriteStats:
    """Predict every keyframe of ``split`` with ``source`` and write it under ``out`` in ``layout``.
    ``labels``: the label set written (``occmodel.data.labelsets``; default Occ3D's, the model's own);
    OpenOcc v2 maps the classes by name (Occ3D's ``others`` becomes free) and writes ``flow`` where the
    model predicts it; a model without a flow head gets that said once, and files without flow.
    ``ranks``: under ``torchrun``, this process's ``Dist`` (``occmodel.pipeline.ranks.start``): it
    writes its share of the keyframes (disjoint files), and every process returns the whole split's
    counts (seconds: the slowest process's)."""
    from occmodel.data.labelsets import OCC3D, OPENOCC_V2
    from occmodel.data.keyframes import split_scene_items
    from occmodel.pipeline.frames import frame_results
    from occmodel.pipeline.ranks import gather_json, share
    from occmodel.predictions.sources import RelabelledSource

    labels = labels or OCC3D
    if labels not in (OCC3D, OPENOCC_V2):
        raise DataError(f"--labels {labels.key}: the model's classes map onto occ3d and openocc-v2 only")
    if labels is OPENOCC_V2:
        source = RelabelledSource(source)

    out = Path(out)
    check_out(out, layout)
    by_scene = split_scene_items(ds, split)
    items = [it for scene in by_scene.values() for it in scene][:limit or None]
    if not items:
        raise DataError(f"split {split} of {ds.shown_root} has no keyframes")
    scene_of = {it.sample_token: scene for scene, its in by_scene.items() for it in its}
    stats = WriteStats(layout=layout)
    t0 = time.perf_counter()
    ensure_dir(out, f"--out {out}")  # a read-only folder: one line now, before the model runs
    paths = {it.sample_token: prediction_path(out, layout, scene_of[it.sample_token], it.sample_token) for it in items}
    many = ranks is not None and ranks.world > 1
    if many:  # every process has checked the folder before any writes into it
        import torch.distributed as dist

        dist.barrier()
        items = share(items, ranks.rank, ranks.world)
    todo = [it for it in items if not paths[it.sample_token].is_file()]  # a file that exists is whole: resume
    stats.skipped_existing = len(items) - len(todo)
    with Progress(TextColumn(f"[bold]predict {split}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, disable=not progress) as prog:
        task = prog.add_task("predict", total=len(items), completed=stats.skipped_existing)
        for r in frame_results(ds, todo, [source], scoring=None, coverage=None, on_frame=lambda n, t: prog.advance(task)):
            pred = r.predictions[0]
            sem, flow = pred.labels, None
            if labels is OPENOCC_V2:
                flow = getattr(pred, "flow", None)
                if flow is None and not stats.without_flow:
                    (console or Console(stderr=True)).print(
                        f"{source.description} has no flow head: the predictions hold semantics only, no flow "
                        "(mAVE and Occ Score will be absent)", soft_wrap=True, markup=False)
                stats.without_flow += flow is None
            write_prediction(paths[r.item.sample_token], sem, labels, flow)
            stats.written += 1
    stats.seconds = time.perf_counter() - t0
    if many:
        parts = gather_json([stats.written, stats.skipped_existing, stats.seconds], ranks)
        stats.written, stats.skipped_existing = sum(p[0] for p in parts), sum(p[1] for p in parts)
        stats.seconds = max(p[2] for p in parts)
    return stats
