"""The frame pipeline: the one loop over keyframes that every consumer uses.

    items (sample token, index in its scene, rank) -> Frame -> one Prediction per source
        -> evaluation mask -> per-source frame scores -> FrameResult

``occmodel eval`` sums the results, ``occmodel predict`` writes their predictions (scoring off), the
benchmarks read their frames, and the viewer (occviz) turns each into layers. Training keeps its own
loader (batches, augmentation, workers), which is a different job.

What lives here and nowhere else: reading each frame once (its camera images only when a source
needs them), the check that prediction folders cover the frames asked for, the evaluation mask and
the per-frame scores (``FrameScores``, filled by ``fill_scores``), the load / predict / score
timings, the optional two-thread prefetch for prediction folders, and the progress callback.
"""

from __future__ import annotations

import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

# which keyframes: decided once, below the pipeline (the ray cache and training ask the same question)
from occmodel.data.keyframes import Item, dataset_items, dataset_tokens, scene_items, split_items  # noqa: F401 (the pipeline's items)
from occmodel.eval.regions import DEFAULT_REGION
from occmodel.runtime.errors import DataError


# --- what is scored per frame ----------------------------------------------------------------------
@dataclass(frozen=True)
class Scoring:
    """Which per-frame scores to compute. ``None`` (no scoring at all) skips the mask too."""

    metrics: bool = True  # confusion per distance band and the frame metrics
    attribution: bool = False  # where the missed voxels were lost (occmodel.eval.attribution)
    rayiou: bool = False  # SparseOcc's ray counts (occmodel.eval.rayiou), against cached ground-truth rays


@dataclass
class FrameScores:
    """One source's scores of one frame, inside the evaluation mask. A score not asked for is None.
    A new per-frame score is one field here and one branch in ``fill_scores``.

    - ``bands``: (len(DISTANCE_BANDS) + 1, 18, 18) int64 confusion per distance band (their sum is the
      frame's confusion; ``occmodel.eval.metrics.banded_confusion``);
    - ``metrics``: ``frame_metrics`` of the frame (miou, class_iou, iou, precision, recall, f1,
      confusion), plus ``"attribution"`` (the summary below) once traced;
    - ``attribution``: an ``AttributionSummary`` of this frame (a prediction without decoder levels
      is counted as not traced), ``trace``: the ``Attribution`` itself (None without levels);
    - ``rays``: this frame's RayIoU counts ``(gt (17,), pred (17,), tp (3, 17), rays scored)`` for
      ``RayIoU.add_counts``; the frame's own RayIoU is ``metrics["rayiou"]`` (``RayIoU.result`` shape), the
      counts also ``metrics["ray_counts"]`` (what a consumer of the metrics alone sums over frames);
    - ``flow``: this frame's mAVE sums ``(error sum (C,), rays (C,))`` for ``FlowErrors.add_counts``
      (``occmodel.eval.occscore``), None where the prediction or the ground truth has no flow or the
      label set none; the frame's own mAVE and Occ Score are ``metrics["mave"]``, ``metrics["occscore"]``.

    A label set without voxel scores (OpenOcc v2: no visibility mask) leaves ``bands`` None and
    ``metrics`` holding only the ray scores.
    """

    bands: np.ndarray | None = None
    metrics: dict | None = None
    attribution: object | None = None
    trace: object | None = None
    rays: tuple | None = None
    flow: tuple | None = None


@dataclass(frozen=True)
class GroundTruthRays:
    """A keyframe's ground-truth rays (``occmodel.eval.ray_cache``) and the origins they were cast from."""

    origins: np.ndarray
    labels: np.ndarray
    depths: np.ndarray


def ground_truth_rays(ds, sample_token: str) -> GroundTruthRays:
    from occmodel.eval import ray_cache, rayiou

    labels, depths = ray_cache.gt_rays(ds, sample_token)
    return GroundTruthRays(rayiou.dataset_origins(ds, sample_token), labels, depths)


def fill_scores(scores: FrameScores, prediction, gt: np.ndarray, mask: np.ndarray, scoring: Scoring,
                rays: GroundTruthRays | None = None, labels=None, gt_flow: np.ndarray | None = None) -> FrameScores:
    """Compute the scores ``scoring`` asks for that ``scores`` does not hold yet (RayIoU needs the
    frame's ground-truth ``rays``) and ``labels`` (``occmodel.data.labelsets``; default Occ3D's)
    applies; mAVE where the prediction and ``gt_flow`` both carry flow."""
    from occmodel.data.labelsets import OCC3D

    labels = labels or OCC3D
    voxels = "miou" in labels.scores
    if not voxels and scores.metrics is None:
        scores.metrics = {}
    if scoring.metrics and voxels and scores.metrics is None:
        from occmodel.eval.metrics import banded_confusion, metrics_from_confusion

        scores.bands = banded_confusion(prediction.labels, gt, mask)
        scores.metrics = metrics_from_confusion(scores.bands.sum(0))
    if scoring.attribution and voxels and scores.attribution is None:
        from occmodel.eval.attribution import AttributionUnavailable, attribute
        from occmodel.eval.attribution_summary import AttributionSummary

        summary = AttributionSummary()
        try:
            scores.trace = attribute(prediction.labels, getattr(prediction, "levels", None), gt, mask)
            summary.add(scores.trace)
        except AttributionUnavailable:
            summary.frames_without_levels = 1
        scores.attribution = summary
        if scores.metrics is not None:
            scores.metrics["attribution"] = summary
    if scoring.rayiou and scores.rays is None and rays is not None:
        from occmodel.eval.occscore import frame_flow, occ_score
        from occmodel.eval.rayiou import RayIoU, score_frame

        got = score_frame(prediction.labels, rays.labels, rays.depths, rays.origins, labels=labels,
                          pred_flow=getattr(prediction, "flow", None), gt_volume=gt, gt_flow=gt_flow)
        scores.rays, scores.flow = got.counts, got.flow
        if scores.metrics is not None:
            one = RayIoU(labels)
            one.add_counts(*scores.rays)
            scores.metrics["rayiou"], scores.metrics["ray_counts"] = one.result(), scores.rays  # counts: scene sums
            scores.metrics["labels"] = labels.key
            if labels.has_flow:
                scores.metrics["flow_counts"] = scores.flow
                mave = frame_flow(scores.flow, labels)["mave"] if scores.flow is not None else None
                scores.metrics["mave"] = mave
                scores.metrics["occscore"] = occ_score(scores.metrics["rayiou"]["mean"], mave)
    return scores


@dataclass
class FrameResult:
    """One keyframe through the pipeline: the frame, one prediction per source (in source order), the
    evaluation mask (None without GT or without scoring) and each source's scores (None likewise);
    ``seconds``: load / predict / score (and attribution, inside score) of this frame."""

    item: Item
    frame: object  # occmodel.data.frame.Frame
    predictions: list = field(default_factory=list)
    mask: np.ndarray | None = None
    scores: list = field(default_factory=list)
    seconds: dict = field(default_factory=lambda: {"load": 0.0, "predict": 0.0, "score": 0.0})
    with_image: bool = True

    @property
    def has_gt(self) -> bool:
        return self.frame.gt is not None


# --- prediction folders must cover the frames ----------------------------------------------------
def directory_sources(sources) -> list:
    """The prediction folders among ``sources`` (None, one source or a list)."""
    if sources is None:
        return []
    if not isinstance(sources, (list, tuple)):
        sources = [sources]
    return [s for s in sources if getattr(s, "kind", None) == "directory"]


def check_coverage(sources, items: Sequence[Item], what: str = "the {n} keyframes",
                   hint: str = "choose frames the folder covers", allow_missing: bool = False) -> list[str]:
    """Every prediction folder among ``sources`` (None, one source or a list) holds every item, or a
    DataError names the first folder that does not: "<folder>: <n> of <what> have no prediction (first:
    <token>); <hint>". ``what`` holds ``{n}``, the number of items (e.g. "the {n} keyframes of
    scene-0001"), ``hint`` may hold ``{present}``, the number the folder has. With ``allow_missing``
    nothing is raised; returns the tokens some folder lacks, in order. The files the folders hold for
    ``items`` are checked too, by their headers (key, shape, dtype): one damaged file stops the run
    before any work."""
    tokens = [it.sample_token for it in items]
    absent: set[str] = set()
    for src in directory_sources(sources):
        missing = [t for t in tokens if t not in src.dir]
        if missing and len(missing) == len(tokens) and tokens:
            # nothing to score: not a case for --allow-missing, but a folder of another split, scene or dataset
            raise DataError(f"{src.dir.shown}: {len(missing)} of {what.format(n=len(tokens))} have no prediction "
                            f"(first: {missing[0]}); its {len(src.dir)} files are all for other keyframes: check that it "
                            "was written for this dataset and split (occviz list --split shows each scene's)")
        if missing and not allow_missing:
            raise DataError(f"{src.dir.shown}: {len(missing)} of {what.format(n=len(tokens))} have no prediction "
                            f"(first: {missing[0]}); {hint.format(present=len(tokens) - len(missing))}")
        absent.update(missing)
        # a damaged or wrong file stops the run now, before the first frame is scored, not when its own comes
        src.dir.check_headers(t for t in tokens if t in src.dir)
    return [t for t in tokens if t in absent]


def unknown_tokens(ds, source) -> list[str]:
    """Sample tokens a prediction folder holds that the dataset ``ds`` has no keyframe for (another
    split's or dataset's files), sorted."""
    known = dataset_tokens(ds)
    return sorted(t for t in source.dir.files if t not in known)


def needs_image(sources) -> bool:
    return any(s.needs_image for s in sources)


# --- one frame --------------------------------------------------------------------------------------
def evaluate_frame(item: Item, frame, sources, region: str = DEFAULT_REGION, scoring: Scoring | None = Scoring(),
                   predict_without_gt: bool = True, done: FrameResult | None = None, ds=None) -> FrameResult:
    """``frame`` through the sources and the scores. ``done``: a result of this frame already made
    (e.g. by a ranking that scored the first source only): its predictions and scores are kept, and
    only the sources and scores it lacks are computed. ``ds``: the dataset the frame is from (RayIoU's
    origins and cached ground-truth rays come from it)."""
    res = FrameResult(item, frame, with_image=done.with_image if done is not None and frame is done.frame else True)
    if done is not None:
        res.predictions, res.mask, res.scores = list(done.predictions), done.mask, list(done.scores)
        res.seconds = dict(done.seconds)
    if frame.gt is None and not predict_without_gt:
        return res
    t0 = time.perf_counter()
    for src in sources[len(res.predictions):]:
        res.predictions.append(src.predict(frame))
    t1 = time.perf_counter()
    res.seconds["predict"] += t1 - t0
    if scoring is not None and frame.gt is not None:
        from occmodel.eval.metrics import evaluation_mask

        if res.mask is None:
            res.mask = evaluation_mask(frame, region)
        gt = frame.gt.semantics
        res.scores += [FrameScores() for _ in res.predictions[len(res.scores):]]
        rays = None
        if scoring.rayiou and ds is not None and any(s.rays is None for s in res.scores):
            rays = ground_truth_rays(ds, item.sample_token)
        labels = ds.occ.labels if ds is not None else None
        for p, s in zip(res.predictions, res.scores):
            t = time.perf_counter()
            fill_scores(s, p, gt, res.mask, scoring, rays, labels, frame.gt.flow)
            if scoring.attribution:
                res.seconds["attribution"] = res.seconds.get("attribution", 0.0) + time.perf_counter() - t
        res.seconds["score"] += time.perf_counter() - t1
    else:
        res.scores = [None] * len(res.predictions)
    return res


def read_frame(ds, item: Item, with_image: bool = True):
    return ds.frame(item.sample_token, with_image=with_image, index=item.index)


# --- every frame ------------------------------------------------------------------------------------
def frame_results(ds, items: Sequence[Item], sources=(), region: str = DEFAULT_REGION, *,
                  scoring: Scoring | None = Scoring(), with_image: bool | None = None, predict_without_gt: bool = True,
                  coverage: str | None = "the {n} keyframes", prefetch: bool | None = None,
                  on_frame: Callable[[int, int], None] | None = None) -> Iterator[FrameResult]:
    """Every item through the pipeline, in order.

    ``sources``: prediction sources (``occmodel.predictions.sources``); ``scoring``: the scores to
    compute (None: none, and no mask); ``with_image``: decode camera images (default: when a source
    needs them); ``predict_without_gt``: run the sources on frames without ground truth too;
    ``coverage``: what the items are, for the folder coverage check (None: the caller checked);
    ``prefetch``: work on two threads (default: when every source is a prediction folder; reading
    and decompressing files, projecting and counting release the GIL, and integer confusions sum the
    same in any order; a model runs on one, torch has its own threads); ``on_frame(done, total)``
    after each frame."""
    import os

    sources = list(sources)
    items = list(items)
    if coverage is not None:
        check_coverage(sources, items, coverage)
    if with_image is None:
        with_image = needs_image(sources)
    if prefetch is None:
        prefetch = bool(sources) and all(s.kind == "directory" for s in sources)
    workers = min(2, os.cpu_count() or 1) if prefetch else 1

    def one(item: Item) -> FrameResult:
        t0 = time.perf_counter()
        frame = read_frame(ds, item, with_image)
        load = time.perf_counter() - t0
        res = evaluate_frame(item, frame, sources, region, scoring, predict_without_gt, ds=ds)
        res.seconds["load"] = load
        res.with_image = with_image
        return res

    total = len(items)
    if workers == 1 or total < 2:
        for n, item in enumerate(items, 1):
            res = one(item)
            if on_frame:
                on_frame(n, total)
            yield res
        return
    # the first frame alone (the reader's tables load once), then at most 2 x workers frames in flight
    # (results hold whole frames: a slow consumer must not let them pile up)
    with _one_torch_thread_each(scoring is not None and scoring.rayiou):
        yield from _prefetched(one, items, workers, on_frame)


class _one_torch_thread_each:
    """While frames are scored on several threads, torch runs each of their ray casts on one thread:
    the casts are many small element-wise passes, and two frames side by side use two cores better
    than one frame's passes split in two (an explicit --threads choice still wins)."""

    def __init__(self, active: bool):
        self.active, self.before = active, None

    def __enter__(self):
        if self.active:
            import torch

            from occmodel.runtime.threads import explicit

            if explicit() is None:
                self.before = torch.get_num_threads()
                torch.set_num_threads(1)
        return self

    def __exit__(self, *exc) -> None:
        if self.before is not None:
            import torch

            torch.set_num_threads(self.before)


def _prefetched(one, items: list, workers: int, on_frame) -> Iterator[FrameResult]:
    total = len(items)
    res = one(items[0])
    if on_frame:
        on_frame(1, total)
    yield res
    pool = ThreadPoolExecutor(workers)
    pending: deque = deque()
    rest = iter(items[1:])
    try:
        for item in rest:
            pending.append(pool.submit(one, item))
            if len(pending) >= 2 * workers:
                break
        n = 1
        while pending:
            res = pending.popleft().result()
            nxt = next(rest, None)
            if nxt is not None:
                pending.append(pool.submit(one, nxt))
            n += 1
            if on_frame:
                on_frame(n, total)
            yield res
    finally:  # a bad file (or a consumer that stops) ends the run now: queued frames are dropped
        pool.shutdown(wait=True, cancel_futures=True)


def frames_of(ds, items: Iterable[Item], with_image: bool = True) -> list:
    """The frames of ``items``, read through the pipeline (no source, no scoring): what the benchmarks
    time a model on."""
    return [r.frame for r in frame_results(ds, list(items), scoring=None, with_image=with_image, coverage=None)]
