"""``occmodel bench scoring``: how long scoring a prediction folder takes at Occ3D-nuScenes val size.

The bench builds, in a temporary folder, a dataset of that many keyframes in the real on-disk layout
(nuScenes tables + Occ3D gts/ + annotations.json) from a small synthetic one: new samples and scenes
point at the source's camera, LiDAR and calibration, and each keyframe's labels.npz is a hard link to
one of the source's. Predictions are the ground truth with 10 % of its voxels relabelled, written once
per source frame and hard-linked per keyframe (each file is still opened and decompressed on every
read). Then, in the same run:

1. the baseline: reading every keyframe as ``occmodel eval`` does (tables, LiDAR, ground truth);
2. voxel scoring (``evaluate(pred=..., rayiou=False)``), wall time and thread time;
3. voxels + RayIoU with an empty ground-truth ray cache (cold: every ground-truth ray cast too);
4. the same again (warm: the ground truth's rays read from the cache);
5. RayIoU the way it was computed before (``rayiou.reference_path``: the torch cast, and every
   keyframe's origins found by walking its scene again) on the first ``--baseline-frames`` keyframes,
   cold and warm, beside the default path on the same keyframes: the same-run ratio, and whether the
   scores are identical;
6. the casts alone: the straightforward per-ray loop (``rayiou.cast_per_ray``) on a few hundred rays of
   a few frames, extrapolated to a keyframe's rays, beside the torch and the compiled casts of them.

Targets for 6,019 keyframes on 2 cores (scaled for other ``--frames``): voxel scoring beyond the
baseline <= 2 minutes; voxels + rays <= 10 minutes warm and <= 20 minutes cold.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from occmodel.data.nuscenes import CAMERA, LIDAR

TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "log")


def _token(*parts) -> str:
    return hashlib.md5("/".join(map(str, ("occmodel-bench",) + parts)).encode()).hexdigest()


def _read(root: Path, version: str, name: str) -> list[dict]:
    with open(root / version / f"{name}.json") as f:
        return json.load(f)


def _bar(label: str, console, total: int):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    prog = Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console,
                    disable=console is None, transient=True)
    return prog, prog.add_task(label, total=total)


def build_dataset(src, out: Path, frames: int, per_scene: int = 40, layout: str = "occ3d", console=None) -> tuple[Path, Path]:
    """Write the bench dataset under ``out`` from the NuScenes ``src``; returns (dataroot, prediction folder)."""
    from occmodel.data.keyframes import scene_items
    from occmodel.predictions.folders import prediction_path, write_prediction

    version = src.version
    tabs = {name: _read(src.dataroot, version, name) for name in TABLES}
    channel = {s["token"]: s["channel"] for s in tabs["sensor"]}
    cs_channel = {c["token"]: channel[c["sensor_token"]] for c in tabs["calibrated_sensor"]}
    keyframes = {}  # source sample token -> {channel: sample_data}
    for sd in tabs["sample_data"]:
        if sd.get("is_key_frame") and cs_channel.get(sd["calibrated_sensor_token"]) in (CAMERA, LIDAR):
            keyframes.setdefault(sd["sample_token"], {})[cs_channel[sd["calibrated_sensor_token"]]] = sd
    sources = [(s.name, it.sample_token) for s in src.scenes for it in scene_items(src, s.token) if src.has_gt(it.sample_token)]
    if not sources:
        raise ValueError(f"{src.shown_root}: no keyframe with ground truth to build the bench from")
    root, preds = out / "data", out / "pred"
    (root / version).mkdir(parents=True)
    os.symlink(Path(src.dataroot).resolve() / "samples", root / "samples")  # camera and LiDAR files, shared
    rng = np.random.default_rng(0)
    pred_files = []
    for k, (scene, tok) in enumerate(sources):  # one prediction per source frame: GT, 10 % relabelled
        sem = src.occ.load(scene, tok).semantics.copy()
        flip = rng.random(sem.shape) < 0.1
        sem[flip] = rng.integers(0, 18, int(flip.sum()), dtype=np.uint8)
        path = out / "pred-src" / f"{k}.npz"
        write_prediction(path, sem)
        pred_files.append(path)
    gt_files = {tok: src.occ.path(scene, tok) for scene, tok in sources}
    scenes, samples, sample_data = [], [], []
    log_token = tabs["log"][0]["token"]
    prog, task = _bar("build bench dataset", console, frames)
    with prog:
        for j in range(0, frames, per_scene):
            idx = list(range(j, min(frames, j + per_scene)))
            name, scene_tok = f"bench-{j // per_scene:04d}", _token("scene", j)
            toks = [_token("sample", i) for i in idx]
            scenes.append({"token": scene_tok, "name": name, "description": "", "nbr_samples": len(idx),
                           "first_sample_token": toks[0], "last_sample_token": toks[-1], "log_token": log_token})
            for n, (i, tok) in enumerate(zip(idx, toks)):
                src_tok = sources[i % len(sources)][1]
                samples.append({"token": tok, "timestamp": keyframes[src_tok][LIDAR]["timestamp"], "scene_token": scene_tok,
                                "prev": toks[n - 1] if n else "", "next": toks[n + 1] if n + 1 < len(toks) else ""})
                for ch in (CAMERA, LIDAR):
                    sample_data.append(dict(keyframes[src_tok][ch], token=_token("sd", i, ch), sample_token=tok, prev="", next=""))
                gt = root / "gts" / name / tok / "labels.npz"
                gt.parent.mkdir(parents=True)
                os.link(gt_files[src_tok], gt)
                target = prediction_path(preds, layout, name, tok)
                target.parent.mkdir(parents=True, exist_ok=True)
                os.link(pred_files[i % len(pred_files)], target)
            prog.update(task, completed=idx[-1] + 1)
    tabs.update(scene=scenes, sample=samples, sample_data=sample_data)
    for name, rows in tabs.items():
        with open(root / version / f"{name}.json", "w") as f:
            json.dump(rows, f)
    with open(root / "annotations.json", "w") as f:
        json.dump({"train_split": [], "val_split": [s["name"] for s in scenes], "scene_infos": {}}, f)
    return root, preds


def _ray_baseline(ds, items, rays_per_frame: int = 300) -> dict:
    """ms per keyframe of the per-ray loop (extrapolated from ``rays_per_frame`` rays) and of the
    vectorised cast of every ray, on the same frames, one after the other; and the compiled cast's."""
    from occmodel.eval import rayiou

    dirs = rayiou.ray_directions()
    loop_s, vec_s, comp_s, rays = 0.0, 0.0, 0.0, 0
    rng = np.random.default_rng(0)
    compiled = rayiou.default_engine() == "compiled"
    for it in items:
        labels = ds.occ.load(ds.resolve(it.sample_token)[0].name, it.sample_token).semantics
        origins = rayiou.dataset_origins(ds, it.sample_token)
        n = len(origins) * len(dirs)
        pick = rng.choice(len(dirs), rays_per_frame, replace=False)
        t0 = time.perf_counter()
        rayiou.cast_per_ray(labels, origins[:1], dirs[pick])
        loop_s += (time.perf_counter() - t0) * n / rays_per_frame
        t0 = time.perf_counter()
        rayiou.cast(labels, origins, dirs, engine="torch")
        vec_s += time.perf_counter() - t0
        if compiled:
            t0 = time.perf_counter()
            rayiou.cast(labels, origins, dirs, engine="compiled")
            comp_s += time.perf_counter() - t0
        rays += n
    k = max(len(items), 1)
    return {"frames": len(items), "rays_per_frame": rays / k, "loop_ms": 1000 * loop_s / k, "vectorised_ms": 1000 * vec_s / k,
            "compiled_ms": 1000 * comp_s / k if compiled else None}


def _cold_warm(timed, cache: Path, **kw) -> tuple[dict, float, float]:
    """``timed(rayiou=True)`` twice with the ground-truth ray cache in ``cache`` (empty at first):
    (the second's result, cold seconds, warm seconds)."""
    before = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(cache)
    try:
        _, cold = timed(rayiou=True, **kw)
        res, warm = timed(rayiou=True, **kw)
    finally:
        if before is None:
            os.environ.pop("XDG_CACHE_HOME", None)
        else:
            os.environ["XDG_CACHE_HOME"] = before
    return res, cold, warm


def run_scoring_bench(src_root: Path | None = None, frames: int = 6019, layout: str = "occ3d", tmp_root: Path | None = None,
                      console=None, rays: bool = True, baseline_frames: int = 300) -> dict:
    """The figures of the module's docstring; ``baseline_frames``: the first that many keyframes are
    also scored the way RayIoU was computed before (``rayiou.reference_path``) and by the default path,
    cold and warm each, for the same-run ratio (0: not)."""
    from occmodel.data.nuscenes import NuScenes
    from occmodel.pipeline.evaluate import evaluate
    from occmodel.pipeline.frames import frame_results, split_items

    from occmodel.data.dataroot import as_dataset, open_dataset

    src = open_dataset() if src_root is None else as_dataset(src_root)
    out: dict = {"layout": layout, "cpus": os.cpu_count(),
                 "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}
    with tempfile.TemporaryDirectory(dir=tmp_root) as tmp:
        t0 = time.perf_counter()
        root, preds = build_dataset(src, Path(tmp), frames, layout=layout, console=console)
        out["build_s"] = time.perf_counter() - t0
        ds = NuScenes(root)
        items = split_items(ds, "val")
        prog, task = _bar("baseline: read the frames", console, len(items))
        t0 = time.perf_counter()
        with prog:  # the baseline: reading what scoring reads, ground truth included, on one thread
            for _ in frame_results(ds, items, scoring=None, with_image=False, coverage=None,
                                   on_frame=lambda n, t: prog.advance(task)):
                pass
        out["gt_read_s"] = time.perf_counter() - t0

        def timed(**kw):
            t = time.perf_counter()
            res = evaluate(NuScenes(root), pred=preds, progress=console is not None, console=console, **kw)
            return res, time.perf_counter() - t

        res, out["eval_s"] = timed(rayiou=False)
        sec = res["seconds"]
        out.update(frames=res["frames"], eval_read_s=sec["read"], pred_read_s=sec["predict"], mask_confusion_s=sec["score"],
                   scoring_s=out["eval_s"] - out["gt_read_s"], miou=res["miou"])
        if rays:  # each path its own ground-truth ray cache in the bench's folder: cold, then warm
            from occmodel.eval import rayiou

            rayiou.cast(np.zeros((200, 200, 16), np.uint8), np.zeros((1, 3)), rayiou.ray_directions()[:1])  # compiled once, outside the timings
            res, out["rays_cold_s"], out["rays_warm_s"] = _cold_warm(timed, Path(tmp) / "cache")
            out["rayiou"] = res["rayiou"]["mean"]
            if baseline_frames:
                nb = min(baseline_frames, res["frames"])
                with rayiou.reference_path():
                    ref, ref_cold, ref_warm = _cold_warm(timed, Path(tmp) / "cache-baseline", limit=nb)
                same = (res, out["rays_cold_s"], out["rays_warm_s"]) if nb == res["frames"] else \
                    _cold_warm(timed, Path(tmp) / "cache-same", limit=nb)
                out["baseline"] = {"frames": nb, "cold_s": ref_cold, "warm_s": ref_warm, "new_cold_s": same[1],
                                   "new_warm_s": same[2], "identical": same[0]["rayiou"] == ref["rayiou"],
                                   "rayiou": ref["rayiou"]["mean"]}
            out["ray_baseline"] = _ray_baseline(ds, items[:3])
    return out


def format_report(r: dict) -> str:
    n = r["frames"]
    scale = n / 6019
    budget, warm_budget, cold_budget = 120.0 * scale, 600.0 * scale, 1200.0 * scale

    def verdict(v, b):
        return f"target <= {b:.0f} s: {'met' if v <= b else 'NOT met'}"

    lines = [
        f"scoring {n} keyframes from a prediction folder ({r['layout']} layout), {r['cpus']} CPUs"
        + (f", load average {r['load_average']:.1f}" if r["load_average"] is not None else ""),
        f"  baseline, reading the frames (tables, LiDAR, ground truth): {r['gt_read_s']:.1f} s "
        f"({1000 * r['gt_read_s'] / n:.1f} ms/frame)",
        f"  occmodel eval --pred --no-rayiou, wall:                    {r['eval_s']:.1f} s (2 threads; thread time below)",
        f"    reading the frames:                                      {r['eval_read_s']:.1f} s",
        f"    reading + checking the prediction files:                 {r['pred_read_s']:.1f} s",
        f"    evaluation mask + confusion:                             {r['mask_confusion_s']:.1f} s",
        f"  voxel scoring beyond the baseline:                         {r['scoring_s']:.1f} s ({verdict(r['scoring_s'], budget)})",
    ]
    if "rays_cold_s" in r:
        b = r["ray_baseline"]
        lines += [
            f"  voxels + RayIoU, cold ray cache (every ray cast):          {r['rays_cold_s']:.1f} s "
            f"({1000 * r['rays_cold_s'] / n:.0f} ms/frame; {verdict(r['rays_cold_s'], cold_budget)})",
            f"  voxels + RayIoU, warm ray cache:                           {r['rays_warm_s']:.1f} s "
            f"({1000 * r['rays_warm_s'] / n:.0f} ms/frame; {verdict(r['rays_warm_s'], warm_budget)})",
        ]
        ref = r.get("baseline")
        if ref:
            k = ref["frames"]
            for what in ("cold", "warm"):
                old, new = ref[f"{what}_s"], ref[f"new_{what}_s"]
                lines.append(f"  {what}, first {k} keyframes: before (torch cast, origins per keyframe) {1000 * old / k:.0f} ms/frame, "
                             f"now {1000 * new / k:.0f} ms/frame: {old / max(new, 1e-9):.1f}x (target >= 2x: "
                             f"{'met' if old >= 2 * new else 'NOT met'})")
            lines.append(f"  scores before and now on those keyframes: {'identical' if ref['identical'] else 'DIFFERENT'}")
        comp = f", compiled cast {b['compiled_ms']:.0f} ms" if b.get("compiled_ms") is not None else ""
        lines.append(f"  one keyframe's {b['rays_per_frame']:,.0f} rays: per-ray Python loop {b['loop_ms'] / 1000:.1f} s "
                     f"(extrapolated), torch cast {b['vectorised_ms']:.0f} ms{comp}; same run, {b['frames']} frames")
    lines.append(f"  (building the bench dataset took {r['build_s']:.1f} s; mIoU of the 10 %-relabelled predictions "
                 f"{100 * r['miou']:.1f} %" + (f", RayIoU {100 * r['rayiou']:.1f} %)" if "rayiou" in r else ")"))
    return "\n".join(lines)
