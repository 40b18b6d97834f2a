"""``occmodel submit``: a prediction folder to the track's submission file, and the check of one made
by any tool before it is uploaded (``occmodel.eval.submission`` holds the format)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occmodel.eval import rayiou, submission
from occmodel.eval.occscore import FlowErrors, occ_score
from occmodel.pipeline.frames import split_items
from occmodel.predictions.folders import PredictionDir
from occmodel.runtime.atomic import check_writable
from occmodel.runtime.errors import DataError


def split_rays(ds, split: str, limit: int | None = None) -> dict[str, int]:
    """sample token -> its number of rays (origins x 14,040), every keyframe of ``split`` in order."""
    n = len(rayiou.ray_directions())
    return {it.sample_token: len(rayiou.dataset_origins(ds, it.sample_token)) * n for it in split_items(ds, split, limit)}


def write_submission(ds, pred: str | Path, out: str | Path, header: dict, split: str = "val",
                     limit: int | None = None, say=print) -> dict:
    """Cast every ray of every keyframe of ``split`` through its prediction in ``pred`` and write ``out``.
    Returns {"frames": n, "rays": n, "without_flow": n}."""
    labels = ds.occ.labels
    if not str(out).endswith(".gz"):
        raise DataError(f"--out {out}: the track takes a gzip-compressed pickle; name it FILE.gz")
    check_writable(out, f"--out {out}", example="submission.gz")
    folder = PredictionDir.open(pred, labels=labels)
    tokens = [it.sample_token for it in split_items(ds, split, limit)]
    if not tokens:
        raise DataError(f"split {split} of {ds.shown_root} has no keyframes")
    absent = [t for t in tokens if t not in folder]
    if absent:
        raise DataError(f"{folder.shown}: {len(absent)} of the {len(tokens)} {split} keyframes have no prediction "
                        f"(first: {absent[0]}); the track needs every one")
    stats = {"frames": len(tokens), "rays": 0, "without_flow": 0}

    def entries():  # cast while the file is written: one keyframe's rays in memory at a time
        for token in tokens:
            sem, flow = folder.read(token)
            if flow is None and not stats["without_flow"]:
                say(f"{folder.shown}: predictions without flow (first: {token}); their pcd_flow is written as 0 (every voxel static)")
            stats["without_flow"] += flow is None
            entry = submission.frame_entry(sem, flow, rayiou.dataset_origins(ds, token), labels)
            stats["rays"] += len(entry["pcd_cls"])
            yield token, entry

    submission.write(out, header, entries())
    return stats


def check_submission(ds, path: str | Path, split: str = "val", limit: int | None = None) -> dict:
    """Load ``path`` without running code, check it against ``split``'s keyframes (tokens, ray counts,
    dtypes, ranges), and score it where ``ds`` has ground truth. Returns {"frames", "rays", "scored",
    "rayiou" (RayIoU.result() or None), "mave" (FlowErrors.result() or None), "occscore"}."""
    labels = ds.occ.labels
    obj = submission.load(path)
    expected = split_rays(ds, split, limit)
    if not expected:
        raise DataError(f"split {split} of {ds.shown_root} has no keyframes")
    submission.check(obj, str(path), expected, labels)
    out = {"frames": len(expected), "rays": sum(expected.values()), "scored": 0, "rayiou": None, "mave": None,
           "occscore": None, "extra": len(set(obj["results"]) - set(expected))}
    scored = [t for t in expected if ds.has_gt(t)]
    if not scored:
        return out
    from occmodel.eval import ray_cache
    from occmodel.eval.rayiou import RayIoU, gt_flow_lookup, score_rays

    acc, flows = RayIoU(labels), FlowErrors(labels) if labels.has_flow else None
    dirs = rayiou.ray_directions()
    for token in scored:
        entry = obj["results"][token]
        gl, gd = ray_cache.gt_rays(ds, token)
        keep = np.flatnonzero(gl != labels.free)
        pl, pd = entry["pcd_cls"].astype(np.uint8)[keep], entry["pcd_dist"].astype(np.float32)[keep]
        lookup = pf = None
        if flows is not None:
            scene, _ = ds.resolve(token)
            gt = ds.occ.load(scene.name, token)
            if gt.flow is not None:
                lookup = gt_flow_lookup(gt.semantics, gt.flow, rayiou.dataset_origins(ds, token), dirs, labels)
                pf = entry["pcd_flow"].astype(np.float32)[keep]
        got = score_rays(gl, gd, keep, pl, pd, labels, pf, lookup)
        acc.add_counts(*got.counts)
        if flows is not None and got.flow is not None:
            flows.add_counts(*got.flow)
    out["scored"] = len(scored)
    out["rayiou"] = acc.result()
    if flows is not None and flows.frames == len(scored):
        out["mave"] = flows.result()
        out["occscore"] = occ_score(out["rayiou"]["mean"], out["mave"]["mave"])
    return out
