"""Record one scene's keyframes to a sink: the scene form of ``occviz.pipeline.run``."""

from __future__ import annotations

from typing import Callable

from occmodel.data.nuscenes import NuScenes
from occmodel.regions import DEFAULT_REGION
from occviz.pipeline import RecordStats, Sink, check_coverage, run, scene_items, summarise

__all__ = ["RecordStats", "Sink", "record_scene"]


def record_scene(
    ds: NuScenes,
    scene: str,
    sink: Sink,
    start: int = 0,
    stop: int | None = None,
    predictor=None,
    region: str = DEFAULT_REGION,
    on_frame: Callable[[int, int], None] | None = None,
) -> RecordStats:
    """Log every keyframe of ``scene`` from index ``start`` (to ``stop``). With prediction sources
    (``predictor``: one, or a list), each frame also gets their layers and metrics, and the scene a
    summary document."""
    items = scene_items(ds, scene, start, stop)
    check_coverage(predictor, items, ds.scene(scene).name)
    stats = run(ds, items, sink, predictor, region, on_frame)
    if predictor is not None and hasattr(sink, "log_summary"):
        sink.log_summary(summarise(ds.scene(scene).name, predictor, stats))
    return stats
