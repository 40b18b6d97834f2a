"""``occviz export``: one .rrd per scene, each the frame pipeline (``occviz.pipeline.run.record``) over
the scene's keyframes."""

from __future__ import annotations

from pathlib import Path

from occmodel.eval.regions import DEFAULT_REGION
from occmodel.runtime.errors import DataError
from occviz.pipeline.ranking import _progress
from occmodel.pipeline.frames import check_coverage
from occviz.pipeline.run import RecordStats, scene_items, summarise, write_recording
from occviz.system.outputs import ensure_dir
from occviz.system.safe_paths import output_file


def export_scenes(ds, scenes: list[str], out_dir: str | Path, predictor=None, frames: int | None = None, region: str = DEFAULT_REGION,
                  wrap=None, progress: bool = True, audit=None) -> list[tuple[str, Path, RecordStats]]:
    """One .rrd per scene (``<out_dir>/<scene name>.rrd``, each written atomically), at most ``frames``
    keyframes each. ``scenes``: names or tokens; empty = every scene. ``audit``: label-audit checks whose
    flagged voxels each recording holds as layers."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DataError(f"{out_dir}: is a file; --out takes a folder")
    records = [ds.scene(s) for s in scenes] if scenes else list(ds.scenes)
    if not records:
        raise DataError(f"{ds.shown_root}: no scenes to export")
    # scene names come from scene.json: never trusted as paths (all checked before the first is written)
    targets = {r.token: output_file(out_dir, r.name, source=f"{ds.version}/scene.json scene {r.token}") for r in records}
    plan = [(rec, scene_items(ds, rec.token, 0, frames)) for rec in records]
    for rec, items in plan:  # every folder covers every frame, or nothing is written
        check_coverage(predictor, items, f"the {{n}} keyframes of {rec.name}")
    ensure_dir(out_dir)  # a read-only parent or folder: one line now, before any work
    extra = {}
    if audit:
        from occviz.pipeline.audit import audit_options

        extra = audit_options(ds, [rec.token for rec in records], audit, wrap)
        wrap = extra.pop("wrap")
    written = []
    with _progress("export", progress) as bar:
        task = bar.add_task("", total=sum(len(items) for _, items in plan))
        done = 0
        for rec, items in plan:
            bar.update(task, description=rec.name)
            path = targets[rec.token]
            summary = (lambda st, name=rec.name: summarise(name, predictor, st)) if predictor else None
            stats = write_recording(ds, items, path, predictor, region, name=rec.name, summary=summary, wrap=wrap, **extra,
                                    on_frame=lambda i, n, base=done: bar.update(task, completed=base + i))
            done += len(items)
            written.append((rec.name, path, stats))
    return written
