"""The "why was it missed" layers of one frame: each false negative drawn under the stage of the
completion decoder that lost it (``occmodel.eval.attribution``), and per-level recall scalars.

Layer names (``occviz.layers.names``; suffixes of ``world/ego/occ/``), all at the finest voxel size, each in its own colour:
``errors/fn/not_generated``, ``errors/fn/pruned/<k>`` (k = decoder level, coarse to fine) and
``errors/fn/head_free``; together they are exactly ``errors/fn``. The wrong-class stage is the
existing ``errors/wrong_class``. Scalars: ``metrics/levels/<k>/recall``.

``occviz.layers.frame`` turns them into Voxels (this module sits below it and knows only occmodel).
Only a model run has decoder levels; a prediction read from files gets no stage layers, and its
summary says why (``AttributionSummary.frames_without_levels``).
"""

from __future__ import annotations

import contextlib
import contextvars
import time
from dataclasses import dataclass

import numpy as np

from occmodel.eval.attribution import stage_names
from occmodel.eval.attribution_summary import AttributionSummary

from occviz.layers.names import FN_PREFIX, fn_stage, level_recall, stage_label  # noqa: F401 (FN_PREFIX, stage_label: importable from here)

# Apart from the error colours (tp green, fp red, fn blue, wrong_class amber) and from each other.
NOT_GENERATED_COLOR = (175, 60, 230)  # purple: no parent site
HEAD_FREE_COLOR = (255, 90, 180)  # pink: survived the decoder, the head said free
PRUNED_COARSE, PRUNED_FINE = np.array([0, 110, 100]), np.array([140, 255, 225])  # dark teal -> pale aqua


def pruned_color(k: int, n_levels: int) -> tuple[int, int, int]:
    """Level k's pruned colour: darker for coarser levels, so the ramp reads coarse -> fine."""
    t = k / max(n_levels - 1, 1)
    return tuple(int(v) for v in np.round(PRUNED_COARSE + t * (PRUNED_FINE - PRUNED_COARSE)))


def stage_color(stage: str, n_levels: int) -> tuple[int, int, int]:
    if stage == "not_generated":
        return NOT_GENERATED_COLOR
    if stage == "head_free":
        return HEAD_FREE_COLOR
    return pruned_color(int(stage.split("/")[1]), n_levels)


# The attribution is on by default. The scene benchmark switches it off to measure its cost in the
# same run (``occviz bench scene --attribution-cost``), and times it; nothing else needs to.
@dataclass
class Switch:
    on: bool
    seconds: float = 0.0  # spent in stage_layers while this switch was set
    calls: int = 0


_SWITCH: contextvars.ContextVar[Switch | None] = contextvars.ContextVar("occviz_attribution", default=None)


@contextlib.contextmanager
def attribution_enabled(on: bool):
    """``with attribution_enabled(False): ...`` records without the attribution; yields a Switch whose
    ``seconds`` add up the time the attribution took inside the block (the pipeline's trace, which
    ``occviz.pipeline.run`` charges, and the layers made from it)."""
    switch = Switch(on)
    token = _SWITCH.set(switch)
    try:
        yield switch
    finally:
        _SWITCH.reset(token)


@dataclass
class StageLayers:
    """One frame's attribution, ready to become layers: ``voxels`` maps a layer name to (finest-grid
    indices (N,3) int32, colour (3,) uint8); ``scalars`` the level recalls; ``summary`` the counts."""

    voxels: dict[str, tuple[np.ndarray, np.ndarray]]
    scalars: dict[str, float]
    summary: AttributionSummary


def current() -> Switch | None:
    return _SWITCH.get()


def wanted() -> bool:
    """Whether the frames described now should be traced (the pipeline then computes the trace)."""
    switch = _SWITCH.get()
    return switch is None or switch.on


def stage_layers(scores) -> StageLayers | None:
    """The stage layers and level-recall scalars of one frame from its pipeline scores
    (``occmodel.pipeline.frames.FrameScores``; None when it was not traced, i.e. switched off). A
    prediction without decoder levels gets no layers, and a summary that counts it as not traced."""
    if scores is None or scores.attribution is None:
        return None
    switch = _SWITCH.get()
    t0 = time.perf_counter()
    try:
        return _stage_layers(scores.trace, scores.attribution)
    finally:
        if switch is not None:
            switch.seconds += time.perf_counter() - t0
            switch.calls += 1


def _stage_layers(att, summary: AttributionSummary) -> StageLayers:
    if att is None:
        return StageLayers({}, {}, summary)
    voxels = {}
    for stage in stage_names(att.n_levels):
        if stage != "wrong_class":
            voxels[fn_stage(stage)] = (att.ijk[att.select(stage)], np.asarray(stage_color(stage, att.n_levels), np.uint8))
    scalars = {level_recall(k): float(r) for k, r in enumerate(att.recall) if np.isfinite(r)}
    return StageLayers(voxels, scalars, summary)
