"""Write a synthetic dataset in the nuScenes v1.0-mini + Occ3D-nuScenes layout.

Scenes are independent (each is a pure function of the seed and its index), so they are spread
over worker processes; every file's bytes depend only on the seed, never on timing or order.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import os
import queue
import zipfile
from pathlib import Path

import numpy as np

from occmodel.data.errors import OutputExistsError

from occmodel.data.synth import camera, frames, tables
from occmodel.data.synth.plan import ScenePlan, plan_scenes

_PROGRESS: "mp.Queue | None" = None


def npz_bytes(**arrays: np.ndarray) -> bytes:
    """np.savez_compressed, minus the wall-clock timestamps zipfile would store (determinism)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=3) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            npy = io.BytesIO()
            np.lib.format.write_array(npy, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(info, npy.getvalue(), compresslevel=3)
    return buf.getvalue()


def write_frame(out: Path, seed: int, plan: ScenePlan, k: int, f: frames.FrameSim) -> None:
    tables.atomic_write(out / tables.lidar_filename(plan, f.lidar_ts), f.points.astype("<f4").tobytes())
    tables.atomic_write(out / tables.cam_filename(plan, f.cam_ts), camera.encode_jpeg(f.image))
    tables.atomic_write(
        out / tables.gt_path(seed, plan, k),
        npz_bytes(semantics=f.semantics, mask_lidar=f.mask_lidar, mask_camera=f.mask_camera),
    )


def _scene_job(args) -> tuple:
    out, seed, plan, n_frames = args
    sc = frames.make_scene(seed, plan, n_frames)
    poses = []
    for k in range(n_frames):
        f = frames.simulate(sc, k)
        write_frame(Path(out), seed, plan, k, f)
        poses.append(tables.FramePoses(f.lidar_ts, f.cam_ts, f.ego_to_world_lidar, f.ego_to_world_cam))
        if _PROGRESS is not None:
            _PROGRESS.put(1)
    return sc.rig, poses, sc.world.description, dict(sc.world.tags)


def _init_worker(q) -> None:
    global _PROGRESS
    _PROGRESS = q


def _check_args(out_dir, scenes, frames_, seed) -> Path:
    for name, v, lo in (("scenes", scenes, 1), ("frames", frames_, 1), ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out_dir} exists and is not a folder; pass a new or empty folder")
    if out.is_dir() and any(out.iterdir()):
        raise OutputExistsError(f"{out_dir} is not empty; pass a new or empty folder (or delete this one)")
    return out


def default_workers(n_scenes: int) -> int:
    env = os.environ.get("OCCVIZ_SYNTH_WORKERS")
    n = int(env) if env and env.isdigit() and int(env) > 0 else min(2, os.cpu_count() or 1)
    return max(1, min(n, n_scenes))


def generate(out_dir, scenes: int = 10, frames: int = 20, seed: int = 0, progress: bool = True,
             *, workers: int | None = None) -> Path:
    """Generate ``scenes`` x ``frames`` keyframes into ``out_dir`` (created; must be new or empty).

    Returns the dataset root. Same seed -> byte-identical files. Scenes run in ``workers``
    processes (default: 2, or $OCCVIZ_SYNTH_WORKERS).
    """
    out = _check_args(out_dir, scenes, frames, seed)
    out.mkdir(parents=True, exist_ok=True)
    plans = plan_scenes(seed, scenes, frames)
    jobs = [(str(out), seed, p, frames) for p in plans]
    n_workers = default_workers(scenes) if workers is None else max(1, min(int(workers), scenes))
    total = scenes * frames
    text = f"synthesising {scenes} scenes x {frames} frames"
    if n_workers == 1:
        results = _run_local(jobs, _Bar(progress, total, text))
    else:
        # Fork the workers before the progress bar starts its refresh thread.
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context("spawn")
        q = ctx.Queue()
        with ctx.Pool(n_workers, initializer=_init_worker, initargs=(q,)) as pool:
            pending = pool.map_async(_scene_job, jobs, chunksize=1)
            with _Bar(progress, total, text) as bar:
                while not pending.ready():
                    try:
                        q.get(timeout=0.2)
                        bar.advance()
                    except queue.Empty:
                        pass
            results = pending.get()
    rigs = [r[0] for r in results]
    poses = [r[1] for r in results]
    descriptions = [r[2] for r in results]
    tab = tables.build(seed, plans, rigs, poses, descriptions)
    tables.write_tables(out, tab, tables.annotations(seed, plans, rigs, poses))
    return out


def _run_local(jobs, bar: "_Bar") -> list:
    global _PROGRESS
    results = []
    with bar:
        _PROGRESS = _LocalQueue(bar)
        try:
            for job in jobs:
                results.append(_scene_job(job))
        finally:
            _PROGRESS = None
    return results


class _LocalQueue:
    def __init__(self, bar: "_Bar") -> None:
        self.bar = bar

    def put(self, _item) -> None:
        self.bar.advance()


class _Bar:
    """A rich progress bar, or nothing when progress is off."""

    def __init__(self, enabled: bool, total: int, text: str) -> None:
        self.enabled, self.total, self.text = enabled, total, text
        self._p = None

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                               TimeElapsedColumn(), transient=False)
            self._p.start()
            self._task = self._p.add_task(self.text, total=self.total)
        return self

    def advance(self) -> None:
        if self._p is not None:
            self._p.advance(self._task)

    def __exit__(self, *exc) -> None:
        if self._p is not None:
            self._p.stop()
