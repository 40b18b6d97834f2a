"""``occmodel bench scoring``: how long scoring a prediction folder takes at Occ3D-nuScenes val size.

The target (issue 10): 6,019 keyframes from a prediction directory in 2 minutes or less on 2 cores,
plus what reading the ground truth costs. The bench builds, in a temporary folder, a dataset of that
many keyframes in the real on-disk layout (nuScenes tables + Occ3D gts/ + annotations.json) from a
small synthetic one: new samples and scenes point at the source's camera, LiDAR and calibration, and
each keyframe's labels.npz is a hard link to one of the source's. Predictions are the ground truth
with 10 % of its voxels relabelled, written once per source frame and hard-linked per keyframe
(each file is still opened and decompressed on every read). Then it measures, in the same run:

1. the baseline: reading every keyframe as ``occmodel eval`` does (tables, LiDAR, ground truth);
2. ``occmodel.pipeline.evaluate.evaluate(pred=...)``: the whole scoring, wall time (it scores on two threads),
   with the thread time spent reading frames, reading prediction files, and on mask + confusion.

The target is met when (2) minus (1) is at most 2 minutes (scaled for other ``--frames``).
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
    from occmodel.predictions.folders import prediction_path, write_prediction

    version = src.version
    tabs = {name: _read(src.dataroot, version, name) for name in TABLES}
    channel = {s["token"]: s["channel"] for s in tabs["sensor"]}
    cs_channel = {c["token"]: channel[c["sensor_token"]] for c in tabs["calibrated_sensor"]}
    keyframes = {}  # source sample token -> {channel: sample_data}
    for sd in tabs["sample_data"]:
        if sd.get("is_key_frame") and cs_channel.get(sd["calibrated_sensor_token"]) in (CAMERA, LIDAR):
            keyframes.setdefault(sd["sample_token"], {})[cs_channel[sd["calibrated_sensor_token"]]] = sd
    sources = [(s.name, t) for s in src.scenes for t in src.sample_tokens(s.token) if src.has_gt(t)]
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


def run_scoring_bench(src_root: Path | None = None, frames: int = 6019, layout: str = "occ3d", tmp_root: Path | None = None,
                      console=None) -> dict:
    from occmodel.data.nuscenes import NuScenes
    from occmodel.pipeline.evaluate import evaluate
    from occmodel.pipeline.frames import frame_results, split_items

    if src_root is None:
        from occmodel.data.cache import embedded_dataroot

        src_root = embedded_dataroot()
    src = NuScenes(src_root)
    with tempfile.TemporaryDirectory(dir=tmp_root) as tmp:
        t0 = time.perf_counter()
        root, preds = build_dataset(src, Path(tmp), frames, layout=layout, console=console)
        build_s = time.perf_counter() - t0
        ds = NuScenes(root)
        items = split_items(ds, "val")
        prog, task = _bar("baseline: read the frames", console, len(items))
        t0 = time.perf_counter()
        with prog:  # the baseline: reading what scoring reads, ground truth included, on one thread
            for _ in frame_results(ds, items, scoring=None, with_image=False, coverage=None,
                                   on_frame=lambda n, t: prog.advance(task)):
                pass
        read_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = evaluate(NuScenes(root), pred=preds, progress=console is not None, console=console)
        eval_s = time.perf_counter() - t0
    sec = res["seconds"]
    return {"frames": res["frames"], "layout": layout, "build_s": build_s, "gt_read_s": read_s, "eval_s": eval_s,
            "eval_read_s": sec["read"], "pred_read_s": sec["predict"], "mask_confusion_s": sec["score"],
            "scoring_s": eval_s - read_s, "miou": res["miou"], "cpus": os.cpu_count(),
            "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def format_report(r: dict) -> str:
    budget = 120.0 * r["frames"] / 6019
    lines = [
        f"scoring {r['frames']} keyframes from a prediction folder ({r['layout']} layout), {r['cpus']} CPUs, "
        f"load average {r['load_average']:.1f}" if r["load_average"] is not None else "",
        f"  baseline, reading the frames (tables, LiDAR, ground truth): {r['gt_read_s']:.1f} s "
        f"({1000 * r['gt_read_s'] / r['frames']:.1f} ms/frame)",
        f"  occmodel eval --pred, wall:                                {r['eval_s']:.1f} s (2 threads; thread time below)",
        f"    reading the frames:                                      {r['eval_read_s']:.1f} s",
        f"    reading + checking the prediction files:                 {r['pred_read_s']:.1f} s",
        f"    evaluation mask + confusion:                             {r['mask_confusion_s']:.1f} s",
        f"  eval wall minus the baseline:                              {r['scoring_s']:.1f} s "
        f"(target <= {budget:.0f} s: {'met' if r['scoring_s'] <= budget else 'NOT met'})",
        f"  (building the bench dataset took {r['build_s']:.1f} s; mIoU of the 10 %-relabelled predictions "
        f"{100 * r['miou']:.1f} %)",
    ]
    return "\n".join(x for x in lines if x)
