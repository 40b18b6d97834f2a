"""Write a synthetic dataset in the nuScenes v1.0-mini + Occ3D-nuScenes layout.

Keyframes are independent (each is a pure function of the seed, its scene and its index), so they
are spread over worker processes, scene by scene (the first scene is complete first); every file's
bytes depend only on the seed, never on timing, order or the worker count.
"""

from __future__ import annotations

import io
import os
import threading
import zipfile
from pathlib import Path

import numpy as np

from occmodel.classes import OCC3D_TO_OPENOCC_V2
from occmodel.runtime.errors import OutputExistsError
from occmodel.geometry import numpy_products

from occmodel.data.synth import camera, frames, tables
from occmodel.data.synth.plan import ScenePlan, plan_scenes
from occmodel.data.synth.workers import Workers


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


def write_frame(out: Path, seed: int, plan: ScenePlan, k: int, f: frames.FrameSim,
                sweeps: list[frames.SweepSim]) -> None:
    tables.atomic_write(out / tables.lidar_filename(plan, f.lidar_ts), f.points.astype("<f4").tobytes())
    for sw in sweeps:
        tables.atomic_write(out / tables.lidar_filename(plan, sw.ts, key=False), sw.points.astype("<f4").tobytes())
    for ch, img in f.images.items():
        tables.atomic_write(out / tables.cam_filename(plan, f.cam_ts[ch], ch), camera.encode_jpeg(img))
    tables.atomic_write(
        out / tables.gt_path(seed, plan, k),
        npz_bytes(semantics=f.semantics, mask_lidar=f.mask_lidar, mask_camera=f.mask_camera),
    )
    tables.atomic_write(
        out / tables.openocc_path(seed, plan, k),
        npz_bytes(semantics=OCC3D_TO_OPENOCC_V2[f.semantics], flow=f.flow.astype(np.float32)),
    )


_SCENES: dict = {}  # per process: the scene being worked on (a world takes ~0.5 s to build)


def _scene(seed: int, plan: ScenePlan, n_frames: int) -> frames.SceneSim:
    key = (seed, plan.index, n_frames, plan.lidar_ts)  # a scene's plan depends on the set's size too
    if key not in _SCENES:
        _SCENES.clear()
        _SCENES[key] = frames.make_scene(seed, plan, n_frames)
    return _SCENES[key]


def _frame_job(args) -> tuple:
    """Simulate and write keyframe k of one scene (and the sweeps after it); every file depends
    only on (seed, scene, k), so frames can run in any process and any order."""
    out, seed, plan, n_frames, k = args
    with numpy_products():  # the same bytes inline and in a forked worker
        sc = _scene(seed, plan, n_frames)
        f = frames.simulate(sc, k)
        sw = frames.sweeps(sc, k)
        write_frame(Path(out), seed, plan, k, f, sw)
    poses = tables.FramePoses(f.lidar_ts, f.cam_ts, f.ego_to_world_lidar, f.ego_to_world_cam,
                              [(s.ts, s.ego_to_world) for s in sw], f.annotations)
    return plan.index, k, poses, sc.rig, sc.world.description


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
             *, workers: int | None = None, only: list[int] | None = None) -> Path:
    """Generate ``scenes`` x ``frames`` keyframes into ``out_dir`` (created; must be new or empty).

    Returns the dataset root. Same seed -> byte-identical files. Keyframes run in ``workers``
    processes (default: 2, or $OCCVIZ_SYNTH_WORKERS), scene by scene. ``only`` (scene indices)
    writes those scenes alone, as a dataset of its own whose files are byte for byte the ones
    the whole set holds for them.
    """
    out = _check_args(out_dir, scenes, frames, seed)
    plans = plan_scenes(seed, scenes, frames)
    if only is not None:
        if not only or any(not 0 <= int(i) < scenes for i in only):
            raise ValueError(f"only must list scene indices in 0..{scenes - 1}, got {only!r}")
        plans = [plans[int(i)] for i in only]
    out.mkdir(parents=True, exist_ok=True)
    run = Run(out, seed, plans, frames, workers).start()
    with _Bar(progress, run.total, f"synthesising {len(plans)} scenes x {frames} frames") as bar:
        for _ in run.results():
            bar.advance()
    run.write_tables()
    return out


class Run:
    """One generation: keyframe jobs in scene order, over a pool of worker processes (or inline
    with one worker); results() yields as keyframes finish, scene_done() says when a scene's are in."""

    def __init__(self, out: Path, seed: int, plans: list[ScenePlan], n_frames: int, workers: int | None = None):
        self.out, self.seed, self.plans, self.n_frames = Path(out), seed, plans, n_frames
        self.total = len(plans) * n_frames
        self.n_workers = default_workers(self.total) if workers is None else max(1, min(int(workers), self.total))
        self.done: dict[int, dict] = {p.index: {} for p in plans}
        self.meta: dict[int, tuple] = {}
        self.pool = None
        self.complete = False  # every keyframe's result is in
        self._closing = threading.Lock()

    def _jobs(self):
        return [(str(self.out), self.seed, p, self.n_frames, k) for p in self.plans for k in range(self.n_frames)]

    def start(self) -> "Run":
        """Start the worker processes (before any thread is: a progress bar's would be forked too)."""
        if self.n_workers > 1 and self.pool is None:
            self.pool = Workers(self.n_workers, _frame_job, initializer=_init_worker)
        return self

    def results(self):
        jobs = self._jobs()
        self.start()
        it = map(_frame_job, jobs) if self.pool is None else self.pool.imap_unordered(jobs)
        try:
            for index, k, poses, rig, desc in it:
                self.done[index][k] = poses
                self.meta[index] = (rig, desc)
                yield index, k
            self.complete = True
        finally:
            self.close()

    def close(self, wait: float = 10.0) -> None:
        """Stop the workers: when every result is in, they are asked to end (``wait`` seconds, then
        killed); otherwise (abandoned, or called from another thread mid-run) they are killed at once.
        No worker is left alive or unreaped."""
        with self._closing:  # the background thread and the main one may both close
            pool, self.pool = self.pool, None
        if pool is None:
            return
        if self.complete:
            pool.close(wait)
        else:
            pool.kill()

    def alive(self) -> bool:
        """Whether work can still arrive (or has all arrived): inline, or workers still alive."""
        if self.n_workers == 1 or self.complete:
            return True
        pool = self.pool
        return pool is not None and pool.alive()

    def scene_done(self, index: int) -> bool:
        return len(self.done[index]) == self.n_frames

    def write_tables(self, out: Path | None = None, plans: list[ScenePlan] | None = None) -> None:
        """The tables (last: annotations.json marks a complete dataset) of ``plans`` (default all)."""
        plans = sorted(self.plans if plans is None else plans, key=lambda p: p.index)  # bytes: order-free
        rigs = [self.meta[p.index][0] for p in plans]
        descriptions = [self.meta[p.index][1] for p in plans]
        poses = [[self.done[p.index][k] for k in range(self.n_frames)] for p in plans]
        tab = tables.build(self.seed, plans, rigs, poses, descriptions)
        tables.write_tables(self.out if out is None else Path(out), tab, tables.annotations(self.seed, plans, rigs, poses))


    def scene_files(self, index: int) -> list[str]:
        """Paths (relative to the output) of every file scene ``index`` wrote."""
        plan = next(p for p in self.plans if p.index == index)
        out = []
        for k in range(self.n_frames):
            fp = self.done[index][k]
            out.append(tables.lidar_filename(plan, fp.lidar_ts))
            out += [tables.lidar_filename(plan, ts, key=False) for ts, _ in fp.sweeps]
            out += [tables.cam_filename(plan, ts, ch) for ch, ts in fp.cam_ts.items()]
            out.append(tables.gt_path(self.seed, plan, k))
            out.append(tables.openocc_path(self.seed, plan, k))
        return out


def _init_worker() -> None:
    # A worker must not outlive the process that started it (Linux: ask the kernel to end it then).
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    os.environ.setdefault("OMP_NUM_THREADS", "1")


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
