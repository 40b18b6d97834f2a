"""The viewer on top of occmodel's frame pipeline (``occmodel.pipeline.frames``):

    items -> FrameResult (frame, predictions, mask, scores) -> FrameLayers -> sink

The pipeline reads, predicts and scores; this module only describes each result
(``occviz.layers.frame.describe_frame``) and hands it to a sink. ``record`` is the one recording
function: a scene to a file or to a viewer, an export, the worst frames and a session's samples all
go through it. Ranking (``occviz.pipeline.ranking``) consumes the same pipeline and hands the
results it kept to ``record``, so no frame is predicted twice.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Protocol

from occmodel.eval.regions import DEFAULT_REGION
from occmodel.pipeline import frames as pipeline
from occmodel.pipeline.frames import FrameResult, Item, Scoring, scene_items  # noqa: F401 (Item, scene_items: importable from here)
from occmodel.runtime.errors import DataError
from occviz.layers import attribution
from occviz.layers.frame import FrameLayers, describe_frame, source_list
from occviz.layers.summary import scene_summary


class Sink(Protocol):
    def log_frame(self, layers: FrameLayers, rank: int | None = None) -> None: ...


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


def scoring() -> Scoring:
    """What the viewer scores per frame: the metrics, RayIoU, and the attribution unless it is switched off."""
    return Scoring(metrics=True, attribution=attribution.wanted(), rayiou=True)


def results(ds, items: list[Item], sources=None, region: str = DEFAULT_REGION, on_frame=None) -> Iterator[FrameResult]:
    """The pipeline as the viewer runs it: camera images read, every frame predicted (with or
    without GT), scored as ``scoring()`` says. Coverage is the caller's to check (it names the frames)."""
    return pipeline.frame_results(ds, items, source_list(sources), region, scoring=scoring(), with_image=True,
                                  coverage=None, on_frame=on_frame)


def complete(ds, result: FrameResult, sources=None, region: str = DEFAULT_REGION, item: Item | None = None) -> FrameResult:
    """A result made for another use (ranking: the first source, metrics only, maybe without camera
    images) made whole for the viewer: images read, the other sources predicted, the attribution
    traced. What it holds already is kept; the model is not run again."""
    frame = result.frame if result.with_image else pipeline.read_frame(ds, result.item, with_image=True)
    out = pipeline.evaluate_frame(item or result.item, frame, source_list(sources), region, scoring(), done=result, ds=ds)
    out.with_image = True
    return out


def run(results: Iterable[FrameResult], sink: Sink, sources=None, on_frame: Callable[[int, int], None] | None = None,
        total: int | None = None) -> RecordStats:
    """Describe every result with ``sources`` and log it to ``sink``; returns timings and the per-frame
    metrics of every source."""
    sources = source_list(sources)
    stats = RecordStats(per_model=[[] for _ in sources])
    switch = attribution.current()
    for r in results:
        t0 = time.perf_counter()
        layers, _ = describe_frame(r, sources)
        for k, m in enumerate(layers.metrics):
            if m is not None:
                stats.per_model[k].append((r.frame.index, r.frame.sample_token, m))
        t1 = time.perf_counter()
        sink.log_frame(layers, rank=r.item.rank)
        stats.seconds["load"] += r.seconds["load"]
        stats.seconds["infer"] += r.seconds["predict"] + r.seconds["score"] + t1 - t0  # the model, the scores, the layers
        stats.seconds["log"] += time.perf_counter() - t1
        if switch is not None:
            switch.seconds += r.seconds.get("attribution", 0.0)
        stats.frames += 1
        stats.dropped_points += layers.dropped_points
        if on_frame:
            on_frame(stats.frames, total)
    stats.per_frame = stats.per_model[0] if stats.per_model else []
    return stats


def summarise(title: str, sources, stats: RecordStats) -> str:
    """The scene summary of a run: the first source's table, or the comparison of two."""
    sources = source_list(sources)
    return scene_summary(title, stats.per_frame, sources=sources, per_model=stats.per_model)


def comparison_text(title: str, sources, stats: RecordStats) -> str | None:
    """With two sources, the summary document a recording of the run holds (A, B and B − A), to print too;
    else None."""
    sources = source_list(sources)
    return summarise(title, sources, stats) if len(sources) == 2 else None


def blueprint_for(sources, timeline: str | None = None, audit: bool = False):
    from occviz.layers.frame import model_keys
    from occviz.sinks.rerun.blueprint import default_blueprint

    sources = source_list(sources)
    if not sources:
        return default_blueprint(with_model=False, timeline=timeline, audit=audit)
    first = sources[0]
    return default_blueprint(with_model=True, n_levels=first.decoder_depth, timeline=timeline,
                             has_input=first.kind == "model", compare=model_keys(sources)[1] if len(sources) > 1 else None,
                             audit=audit)


def record(ds, items: list[Item], sources=None, region: str = DEFAULT_REGION, *, name: str, save: str | Path | None = None,
           viewer: Callable[[], str] | None = None, summary: str | Callable[[RecordStats], str] | None = None,
           timeline: str | None = None, wrap=None, on_frame=None, done: dict[str, FrameResult] | None = None,
           audit: bool = False) -> RecordStats:
    """``items`` through the pipeline into one Rerun recording: a file at ``save`` (written atomically)
    or a viewer (``viewer()`` starts it and returns its URI, after the folders' coverage is checked).
    ``summary``: the document, or a function of the run's stats (None: no document). ``wrap`` puts a
    filter in front of the sink. ``done``: results already made, by sample token (a ranking's), used
    instead of predicting those frames again. ``audit``: the frames carry the label audit's layers (``wrap``
    adds them), so the blueprint shows them."""
    from occviz.sinks.rerun.sink import RecordingFile, RerunSink, open_recording
    from occviz.system.outputs import atomic_output

    if not items:
        raise DataError(f"{save or name}: no frames to record")
    pipeline.check_coverage(sources, items, f"the {{n}} keyframes of {name}")  # before anything is written

    def stream(sink) -> RecordStats:
        sink = wrap(sink) if wrap else sink
        if done:
            made = (complete(ds, done[it.sample_token], sources, region, it) if it.sample_token in done
                    else next(results(ds, [it], sources, region)) for it in items)
        else:
            made = results(ds, items, sources, region)
        stats = run(made, sink, sources, on_frame, len(items))
        text = summary(stats) if callable(summary) else summary
        if text is not None:
            sink.log_summary(text)
        sink.close()
        return stats

    blueprint = blueprint_for(sources, timeline, audit)
    if save is None:
        return stream(RerunSink(open_recording(name, viewer_uri=viewer(), blueprint=blueprint)))
    with atomic_output(Path(save)) as tmp:
        rec = open_recording(name)
        with RecordingFile(rec, tmp, blueprint) as file:
            return stream(RerunSink(rec, file))


def write_recording(ds, items: list[Item], path: str | Path, sources=None, region: str = DEFAULT_REGION, **kw) -> RecordStats:
    """``record`` into the .rrd at ``path``."""
    return record(ds, items, sources, region, save=path, **kw)

