"""One pipeline from keyframes to a sink: the only loop over keyframes in the viewer.

    items (sample token, index, rank) -> Frame -> prediction sources -> FrameLayers -> sink

A scene, a ranked list of worst frames and a session's samples are all lists of ``Item``; the loop
reads each frame once (``frames``), describes it with every source (``occviz.layers.frame.describe_frame``),
hands it to the sink and keeps each source's per-frame metrics for the summary. ``write_recording``
puts that loop behind an atomically written .rrd. Ranking uses the same ``frames`` iterator.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Protocol

from occmodel.runtime.errors import DataError
from occmodel.data.frame import Frame
from occmodel.eval.regions import DEFAULT_REGION
from occviz.layers.frame import FrameLayers, describe_frame, source_list
from occviz.layers.summary import scene_summary


class Sink(Protocol):
    def log_frame(self, layers: FrameLayers, rank: int | None = None) -> None: ...


@dataclass(frozen=True)
class Item:
    """A keyframe to show: its sample token, its index in its scene, and its rank (ranked recordings)."""

    sample_token: str
    index: int
    rank: int | None = None


@dataclass
class RecordStats:
    frames: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: {"load": 0.0, "infer": 0.0, "log": 0.0})
    per_frame: list = field(default_factory=list)  # (index, sample token, metrics) of frames with GT, first source
    per_model: list = field(default_factory=list)  # the same per source, in source order
    dropped_points: int = 0  # non-finite LiDAR points the reader dropped, over all frames

    @property
    def note(self) -> str:
        from occviz.layers.summary import dropped_note

        return dropped_note(self.dropped_points)


def scene_items(ds, scene: str, start: int = 0, stop: int | None = None) -> list[Item]:
    tokens = ds.sample_tokens(scene)
    stop = len(tokens) if stop is None else min(stop, len(tokens))
    return [Item(tokens[i], i) for i in range(start, stop)]


def check_coverage(sources, items: list[Item], what: str) -> None:
    """A prediction folder must hold every frame to show: say so before anything is written."""
    for src in source_list(sources):
        if src.kind != "directory":
            continue
        missing = [it.sample_token for it in items if it.sample_token not in src.dir]
        if missing:
            raise DataError(f"{src.dir.shown}: {len(missing)} of the {len(items)} keyframes of {what} have no prediction "
                            f"(first: {missing[0]}); choose frames the folder covers")


def needs_image(sources) -> bool:
    return any(s.needs_image for s in source_list(sources))


def frames(ds, items: Iterable[Item], stats: RecordStats | None = None, with_image: bool = True) -> Iterator[tuple[Item, Frame]]:
    """Read each item's frame, adding the reading time to ``stats.seconds['load']``."""
    for it in items:
        t0 = time.perf_counter()
        frame = ds.frame(it.sample_token, with_image=with_image, index=it.index)
        if stats is not None:
            stats.seconds["load"] += time.perf_counter() - t0
        yield it, frame


def run(ds, items: list[Item], sink: Sink, sources=None, region: str = DEFAULT_REGION,
        on_frame: Callable[[int, int], None] | None = None) -> RecordStats:
    """Describe every item's frame with ``sources`` and log it to ``sink``; returns timings and the
    per-frame metrics of every source."""
    sources = source_list(sources)
    stats = RecordStats(per_model=[[] for _ in sources])
    for it, frame in frames(ds, items, stats):
        t0 = time.perf_counter()
        layers, _ = describe_frame(frame, sources, region)
        for k, m in enumerate(layers.metrics):
            if m is not None:
                stats.per_model[k].append((frame.index, frame.sample_token, m))
        t1 = time.perf_counter()
        sink.log_frame(layers, rank=it.rank)
        stats.seconds["infer"] += t1 - t0
        stats.seconds["log"] += time.perf_counter() - t1
        stats.frames += 1
        stats.dropped_points += layers.dropped_points
        if on_frame:
            on_frame(stats.frames, len(items))
    stats.per_frame = stats.per_model[0] if stats.per_model else []
    return stats


def summarise(title: str, sources, stats: RecordStats) -> str:
    """The scene summary of a run: the first source's table, or the comparison of two."""
    sources = source_list(sources)
    return scene_summary(title, stats.per_frame, sources=sources, per_model=stats.per_model)


def blueprint_for(sources, timeline: str | None = None):
    from occviz.sinks.rerun.blueprint import default_blueprint

    sources = source_list(sources)
    if not sources:
        return default_blueprint(with_model=False, timeline=timeline)
    from occviz.layers.frame import model_keys

    first = sources[0]
    return default_blueprint(with_model=True, n_levels=first.decoder_depth, timeline=timeline,
                             has_input=first.kind == "model", compare=model_keys(sources)[1] if len(sources) > 1 else None)


def write_recording(ds, items: list[Item], path: str | Path, sources=None, region: str = DEFAULT_REGION, *, name: str,
                    summary: str | Callable[[RecordStats], str] | None = None, timeline: str | None = None,
                    wrap=None, on_frame=None) -> RecordStats:
    """The pipeline into one .rrd at ``path``, written atomically. ``summary``: the document, or a
    function of the run's stats (None: no document). ``wrap`` puts a filter in front of the sink."""
    from occviz.system.outputs import atomic_output
    from occviz.sinks.rerun.sink import RerunSink, open_recording

    if not items:
        raise DataError(f"{path}: no frames to record")
    check_coverage(sources, items, name)
    path = Path(path)
    with atomic_output(path) as tmp:
        sink = RerunSink(open_recording(name, save=tmp, blueprint=blueprint_for(sources, timeline)))
        sink = wrap(sink) if wrap else sink
        stats = run(ds, items, sink, sources, region, on_frame)
        text = summary(stats) if callable(summary) else summary
        if text is not None:
            sink.log_summary(text)
        sink.close()
    return stats
