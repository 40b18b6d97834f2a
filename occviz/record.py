"""Walk a scene's keyframes, describe each one as FrameLayers, and hand them to a sink."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Protocol

from occmodel.data.frame import Frame
from occmodel.data.nuscenes import NuScenes
from occviz.layers import FrameLayers, describe_frame
from occviz.summary import scene_summary


class Sink(Protocol):
    def log_frame(self, layers: FrameLayers, rank: int | None = None) -> None: ...


@dataclass
class RecordStats:
    frames: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: {"load": 0.0, "infer": 0.0, "log": 0.0})
    per_frame: list = field(default_factory=list)  # (index, sample token, metrics) of frames with GT
    dropped_points: int = 0  # non-finite LiDAR points the reader dropped, over all frames

    @property
    def note(self) -> str:
        from occviz.summary import dropped_note

        return dropped_note(self.dropped_points)


def timed_frames(frames: Iterable[Frame], stats: RecordStats):
    """Yield frames, adding the time spent reading each to ``stats.seconds['load']``."""
    it = iter(frames)
    while True:
        t0 = time.perf_counter()
        try:
            frame = next(it)
        except StopIteration:
            return
        stats.seconds["load"] += time.perf_counter() - t0
        yield frame


def record_scene(
    ds: NuScenes,
    scene: str,
    sink: Sink,
    start: int = 0,
    stop: int | None = None,
    predictor=None,
    region: str = "front",
    on_frame: Callable[[int, int], None] | None = None,
) -> RecordStats:
    """Log every keyframe of ``scene`` from index ``start`` (to ``stop``). With a predictor, each
    frame also gets the model's layers and metrics, and the scene a summary document."""
    stats = RecordStats()
    total = len(ds.sample_tokens(scene)) - start
    for frame in timed_frames(ds.iter_frames(scene, start=start, stop=stop), stats):
        t0 = time.perf_counter()
        layers, metrics = describe_frame(frame, predictor, region)
        if metrics is not None:
            stats.per_frame.append((frame.index, frame.sample_token, metrics))
        t1 = time.perf_counter()
        sink.log_frame(layers)
        t2 = time.perf_counter()
        stats.seconds["infer"] += t1 - t0
        stats.seconds["log"] += t2 - t1
        stats.frames += 1
        stats.dropped_points += layers.dropped_points
        if on_frame:
            on_frame(stats.frames, total)
    if predictor is not None and hasattr(sink, "log_summary"):
        sink.log_summary(scene_summary(ds.scene(scene).name, stats.per_frame))
    return stats
