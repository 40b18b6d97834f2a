"""``occviz bench tables``: nuScenes tables of v1.0-trainval's size, opened three ways.

The generator writes the six tables the reader uses with trainval's shape (scale 1.0): 850 scenes
of 20 s, a keyframe every 0.5 s (34k samples), LIDAR_TOP at 20 Hz, six cameras at 12 Hz and five
radars at 13 Hz in sample_data (2.67M rows, one ego_pose each), about 1.9 GB of JSON, a row per
line. No sensor files are written: only the tables are timed.

Each measurement runs in a fresh child process, so its wall time and peak RSS are its own:
- ``json.load``: the bare load of the six tables (what the devkit does before anything else);
- ``first open``: NuScenes with an empty index cache: index built and cached, then one scene opened
  (its keyframe tokens, and every keyframe's sample_data rows, poses and calibrations);
- ``second open``: the same with the cache in place.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
SENSORS = [(c, "camera", 12.0) for c in CAMERAS] + [("LIDAR_TOP", "lidar", 20.0)] + [(r, "radar", 13.0) for r in RADARS]
TRAINVAL_SCENES = 850
SCENE_SECONDS = 20.0
KEYFRAME_HZ = 2.0
VERSION = "v1.0-trainval"


def _tokens(rng: np.random.Generator, n: int) -> list[str]:
    h = rng.bytes(16 * n).hex()
    return [h[i : i + 32] for i in range(0, 32 * n, 32)]


def _dump(path: Path, rows: list[dict]) -> None:
    path.write_bytes(b"[" + _encode_items(rows) + b"\n]")


def generate_tables(out: Path, scale: float = 1.0, seed: int = 0, progress=print) -> dict:
    """Write trainval-size tables (scaled) to ``out/v1.0-trainval``; returns the row counts."""
    rng = np.random.default_rng(seed)
    n_scenes = max(1, round(TRAINVAL_SCENES * scale))
    d = out / VERSION
    d.mkdir(parents=True, exist_ok=True)
    sensor = [{"token": t, "channel": ch, "modality": mod} for t, (ch, mod, _) in zip(_tokens(rng, len(SENSORS)), SENSORS)]
    scenes, samples, calib, logs = [], [], [], []
    counts = {"sample_data": 0}
    f_sd = open(d / "sample_data.json", "wb")
    f_ep = open(d / "ego_pose.json", "wb")
    try:
        f_sd.write(b"[")
        f_ep.write(b"[")
        n_key = int(SCENE_SECONDS * KEYFRAME_HZ)
        for si in range(n_scenes):
            log_tok, scene_tok = _tokens(rng, 2)
            logfile = f"n015-2018-07-{10 + si % 20:02d}-11-22-45+0800"
            logs.append({"token": log_tok, "logfile": logfile, "vehicle": "n015", "date_captured": "2018-07-24", "location": "singapore-onenorth"})
            t0 = 1_532_402_927_000_000 + si * 40_000_000
            key_ts = t0 + (np.arange(n_key) * 1e6 / KEYFRAME_HZ).astype(np.int64)
            s_tok = _tokens(rng, n_key)
            for k in range(n_key):
                samples.append({"token": s_tok[k], "timestamp": int(key_ts[k]), "prev": s_tok[k - 1] if k else "",
                                "next": s_tok[k + 1] if k + 1 < n_key else "", "scene_token": scene_tok})
            scenes.append({"token": scene_tok, "log_token": log_tok, "nbr_samples": n_key, "first_sample_token": s_tok[0],
                           "last_sample_token": s_tok[-1], "name": f"scene-{si + 1:04d}", "description": "generated"})
            sd_rows, ep_rows = [], []
            for sens, (ch, mod, hz) in zip(sensor, SENSORS):
                cs_tok = _tokens(rng, 1)[0]
                calib.append({"token": cs_tok, "sensor_token": sens["token"], "translation": rng.normal(size=3).tolist(),
                              "rotation": [0.5, -0.5, 0.5, -0.5],
                              "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]] if mod == "camera" else []})
                n = int(SCENE_SECONDS * hz)
                ts = t0 + (np.arange(n) * 1e6 / hz).astype(np.int64) + int(rng.integers(0, 40_000))
                nearest = np.searchsorted(ts, key_ts).clip(0, n - 1)  # the sample nearest each keyframe is its keyframe
                key = np.zeros(n, bool)
                key[nearest] = True
                owner = np.searchsorted(key_ts, ts).clip(0, n_key - 1)
                owner[nearest] = np.arange(n_key)
                tok = _tokens(rng, n)
                ext = {"camera": "jpg", "lidar": "pcd.bin", "radar": "pcd"}[mod]
                xy = rng.normal(size=(n, 2)).cumsum(0) + 400.0
                for i in range(n):
                    folder = "samples" if key[i] else "sweeps"
                    sd_rows.append({
                        "token": tok[i], "sample_token": s_tok[owner[i]], "ego_pose_token": tok[i],
                        "calibrated_sensor_token": cs_tok, "timestamp": int(ts[i]), "fileformat": ext.split(".")[0],
                        "is_key_frame": bool(key[i]), "height": 900 if mod == "camera" else 0, "width": 1600 if mod == "camera" else 0,
                        "filename": f"{folder}/{ch}/{logfile}__{ch}__{int(ts[i])}.{ext}",
                        "prev": tok[i - 1] if i else "", "next": tok[i + 1] if i + 1 < n else "",
                    })
                    ep_rows.append({"token": tok[i], "timestamp": int(ts[i]),
                                    "rotation": [float(v) for v in rng.normal(size=4)],
                                    "translation": [float(xy[i, 0]), float(xy[i, 1]), 0.0]})
            for fh, rows in ((f_sd, sd_rows), (f_ep, ep_rows)):
                if si:
                    fh.write(b",")
                data = _encode_items(rows)
                fh.write(data)
            counts["sample_data"] += len(sd_rows)
            if progress and (si + 1) % max(1, n_scenes // 10) == 0:
                progress(f"  generated {si + 1}/{n_scenes} scenes")
        f_sd.write(b"\n]")
        f_ep.write(b"\n]")
    finally:
        f_sd.close()
        f_ep.close()
    for name, rows in (("scene", scenes), ("sample", samples), ("calibrated_sensor", calib), ("sensor", sensor), ("log", logs)):
        _dump(d / f"{name}.json", rows)
    counts.update(scene=len(scenes), sample=len(samples), ego_pose=counts["sample_data"], calibrated_sensor=len(calib))
    counts["bytes"] = sum((d / f"{t}.json").stat().st_size for t in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor"))
    return counts


def _encode_items(rows: list[dict]) -> bytes:
    """The items of a JSON list (no brackets), one row per line. Compact rows give 1.9 GB at scale
    1.0, a little over the 1.5 GB the issue measured for trainval (key-per-line would be 2.6 GB)."""
    import msgspec

    enc = msgspec.json.Encoder()
    return b"\n" + b",\n".join(enc.encode(r) for r in rows)


# --- measuring --------------------------------------------------------------------------------
CHILD = r"""
import json, resource, sys, time
mode, root, scene = sys.argv[1:4]
t0 = time.perf_counter()
if mode == "json":
    for t in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor"):
        with open(f"{root}/v1.0-trainval/{t}.json") as f:
            json.load(f)
else:
    from occmodel.data.nuscenes import NuScenes, CHANNELS
    ds = NuScenes(root, cache=True)
    rec, _ = ds.resolve(scene)
    from occmodel.data.keyframes import scene_items
    for tok in (it.sample_token for it in scene_items(ds, rec.token)):
        _, _, rows = ds._keyframe_rows(tok)
        for r in rows:
            if r >= 0:
                ds._pose(int(r)); ds._extrinsic(int(r)); ds.index.sd_filename[int(r)]
wall = time.perf_counter() - t0
u = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"wall_s": wall, "cpu_s": u.ru_utime + u.ru_stime, "peak_rss_mb": u.ru_maxrss / 1024}))
"""


def measure(mode: str, root: Path, scene: str, cache_home: Path) -> dict:
    env = {**os.environ, "XDG_CACHE_HOME": str(cache_home)}
    repo = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    p = subprocess.run([sys.executable, "-c", CHILD, mode, str(root), scene], capture_output=True, text=True, env=env)
    if p.returncode:
        raise RuntimeError(f"{mode} failed: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else p.returncode}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def bench_tables(scale: float = 1.0, out: Path | None = None, keep: bool = False, progress=print) -> dict:
    work = Path(out) if out else Path(tempfile.mkdtemp(prefix="occviz-bench-tables-"))
    cache_home = Path(tempfile.mkdtemp(prefix="occviz-bench-cache-"))
    try:
        t0 = time.perf_counter()
        if not (work / VERSION / "sample_data.json").is_file():
            progress(f"writing tables at scale {scale} to {work} ...")
            counts = generate_tables(work, scale, progress=progress)
        else:
            counts = {"reused": True}
        gen_s = time.perf_counter() - t0
        scenes = json.loads((work / VERSION / "scene.json").read_bytes())
        scene = scenes[len(scenes) // 2]["name"]  # a scene from the middle: no luck from file order
        size = sum((work / VERSION / f"{t}.json").stat().st_size for t in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor"))
        results = {}
        for mode, label in (("json", "json.load (baseline)"), ("open", "first open"), ("open", "second open")):
            progress(f"measuring {label} ...")
            results[label] = measure(mode, work, scene, cache_home)
        return {"scale": scale, "scene": scene, "table_bytes": size, "counts": counts, "generate_s": gen_s, "results": results}
    finally:
        shutil.rmtree(cache_home, ignore_errors=True)
        if not keep and out is None:
            shutil.rmtree(work, ignore_errors=True)


def format_tables_bench(r: dict) -> str:
    lines = [f"tables: scale {r['scale']}, {r['table_bytes'] / 1e9:.2f} GB of JSON; scene {r['scene']}",
             f"{'':24s} {'wall (s)':>9s} {'CPU (s)':>8s} {'peak RSS (MB)':>14s}"]
    for label, m in r["results"].items():
        lines.append(f"{label:24s} {m['wall_s']:9.2f} {m['cpu_s']:8.2f} {m['peak_rss_mb']:14.0f}")
    lines.append("CPU: user + system seconds of that process; on a busy machine wall time grows, CPU time much less")
    return "\n".join(lines)
