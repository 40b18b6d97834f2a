"""The embedded dataset: a default synthetic dataset generated on first use and kept in a cache.

Folder: ``$OCCVIZ_DATA_DIR`` if set, else ``$XDG_CACHE_HOME/occviz/synth-v<N>`` (``~/.cache`` when
XDG_CACHE_HOME is unset), N being the generator version, so a cache written by an incompatible
generator is never reused. Generation goes to a temporary sibling folder that is renamed into
place only when complete: an interrupted run never leaves a half dataset behind.

:func:`embedded_dataroot` makes the whole set before returning. :func:`embedded_for_scene` (what
``occviz scene`` uses) returns as soon as the one scene it needs is written: that scene's files are
hard-linked into a private one-scene dataset (same bytes, same tokens), the other scenes go on in
the worker processes, and the complete set is renamed into place when they are done. When the
process ends first, it waits for them (Ctrl-C abandons them); the workers never outlive it and the
temporary folders are removed either way. Temporaries left by a killed process are removed by the
next run (their names carry the owner's pid).
"""

from __future__ import annotations

import atexit
import os
import re
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

from occmodel.runtime.atomic import pid_alive
from occmodel.runtime.caches import cache_root
from occmodel.runtime.errors import OutputExistsError
from occmodel.data.synth import GENERATOR_VERSION, generate
from occmodel.data.synth.generate import Run, _Bar
from occmodel.data.synth.plan import plan_scenes

DEFAULT_SCENES = 10
DEFAULT_FRAMES = 20
DEFAULT_SEED = 0
_MARKER = "annotations.json"  # written last by the generator


def default_dataroot() -> Path:
    """Where the embedded dataset lives (whether or not it exists yet)."""
    env = os.environ.get("OCCVIZ_DATA_DIR")
    if env:
        return Path(env).expanduser()
    return cache_root() / f"synth-v{GENERATOR_VERSION}"


def is_complete(root: Path) -> bool:
    return (root / _MARKER).is_file() and (root / "v1.0-mini" / "sample_data.json").is_file()


def _check_target(root: Path) -> None:
    if root.exists() and any(root.iterdir()):
        raise OutputExistsError(
            f"{root} exists but does not hold a complete synthetic dataset; delete it (or point "
            "OCCVIZ_DATA_DIR elsewhere) to have it regenerated"
        )


def _temp(root: Path, kind: str) -> Path:
    root.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(root)
    return Path(tempfile.mkdtemp(prefix=f".{root.name}.{kind}-{os.getpid()}-", dir=root.parent))


def _remove_stale(root: Path) -> None:
    """Remove temporaries of ``root`` whose owning process is gone (killed before it could)."""
    pat = re.compile(rf"^\.{re.escape(root.name)}\.(partial|preview)-(\d+)-")
    for p in root.parent.iterdir() if root.parent.is_dir() else ():
        m = pat.match(p.name)
        if m and p.is_dir() and not pid_alive(int(m.group(2))):
            shutil.rmtree(p, ignore_errors=True)


def _install(tmp: Path, root: Path) -> Path:
    """Rename a complete dataset in ``tmp`` into place at ``root``."""
    if root.exists() and not any(root.iterdir()):
        root.rmdir()  # an empty folder (checked before generating) is in the way of the rename
    try:
        os.replace(tmp, root)
    except OSError:
        if is_complete(root):  # another process finished first: use theirs
            shutil.rmtree(tmp, ignore_errors=True)
            return root
        raise
    return root


def embedded_dataroot(progress: bool = True) -> Path:
    """The embedded dataset folder, generating it (10 scenes x 20 keyframes, seed 0) on first use."""
    root = default_dataroot()
    if is_complete(root):
        return root
    _check_target(root)
    tmp = _temp(root, "partial")
    try:
        generate(tmp, scenes=DEFAULT_SCENES, frames=DEFAULT_FRAMES, seed=DEFAULT_SEED, progress=progress)
        return _install(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def scene_index(name: str | None) -> int:
    """Index of an embedded scene named ``scene-NNNN`` (0 for anything else: the default scene)."""
    m = re.fullmatch(r"scene-(\d{4})", name or "")
    i = int(m.group(1)) - 1 if m else 0
    return i if 0 <= i < DEFAULT_SCENES else 0


def embedded_for_scene(name: str | None = None, progress: bool = True) -> Path:
    """A dataroot holding at least embedded scene ``name`` (default: the first), as soon as it is
    written; the rest of the set is generated in the background (see the module docstring)."""
    root = default_dataroot()
    if is_complete(root):
        return root
    _check_target(root)
    want = scene_index(name)
    plans = plan_scenes(DEFAULT_SEED, DEFAULT_SCENES, DEFAULT_FRAMES)
    plans = [plans[want]] + [p for p in plans if p.index != want]  # the wanted scene's keyframes go first
    full = _temp(root, "partial")
    preview = _temp(root, "preview")
    job = _Background(Run(full, DEFAULT_SEED, plans, DEFAULT_FRAMES), root, full, preview, progress)
    try:
        job.start(want)
    except BaseException:
        job.abandon()
        raise
    _JOBS.append(job)
    # Registered now, after the workers: atexit runs last-in first-out, so this waits for them
    # before multiprocessing's own exit hook terminates them.
    atexit.register(finish_background)
    _note_termination()
    return preview


_TERMINATING = False


def _note_termination() -> None:
    """Chain a note onto the SIGTERM/SIGHUP handlers: a process asked to stop abandons the
    background scenes at exit instead of waiting for them (Ctrl-C is caught while waiting)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is None:
            continue
        prev = signal.getsignal(sig)
        if prev is signal.SIG_IGN or getattr(prev, "_occviz_noted", False):
            continue

        def handler(signum, frame, prev=prev):
            global _TERMINATING
            _TERMINATING = True
            if callable(prev):
                prev(signum, frame)
            else:  # the default action: end now (the workers end with us; the next run tidies up)
                signal.signal(signum, signal.SIG_DFL)
                os.kill(os.getpid(), signum)

        handler._occviz_noted = True
        signal.signal(sig, handler)


_JOBS: list["_Background"] = []


def finish_background() -> None:
    """Wait for the background generation this process started, then remove its temporaries
    (also run at exit)."""
    while _JOBS:
        _JOBS.pop().finish()


class _Background:
    def __init__(self, run: Run, root: Path, full: Path, preview: Path, progress: bool) -> None:
        self.run, self.root, self.full, self.preview, self.progress = run, root, full, preview, progress
        self.count = 0
        self.failed: BaseException | None = None
        self.thread: threading.Thread | None = None

    def start(self, want: int) -> None:
        t0 = time.perf_counter()
        self.run.start()
        self.results = self.run.results()
        name = self.run.plans[0].name
        with _Bar(self.progress, self.run.n_frames, f"synthesising {name} (first; the other scenes follow)") as bar:
            while not self.run.scene_done(want):
                next(self.results)
                self.count += 1
                bar.advance()
        for rel in self.run.scene_files(want):
            dst = self.preview / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(self.full / rel, dst)  # same bytes, no copy; survives the rename of `full`
            except OSError:
                shutil.copy2(self.full / rel, dst)
        self.run.write_tables(self.preview, [self.run.plans[0]])
        if self.progress:
            print(f"{name} ready after {time.perf_counter() - t0:.0f} s; the other {len(self.run.plans) - 1} scenes "
                  "are being generated in the background", flush=True)
        self.thread = threading.Thread(target=self._rest, name="occviz-synth", daemon=True)
        self.thread.start()

    def _rest(self) -> None:
        try:
            for _ in self.results:
                self.count += 1
            self.run.write_tables()
            _install(self.full, self.root)
        except BaseException as e:  # noqa: BLE001 - reported by finish()
            self.failed = e

    def finish(self) -> None:
        """At exit: wait for the background scenes (Ctrl-C abandons them), then clean up."""
        try:
            if self.thread is not None and self.thread.is_alive() and not _TERMINATING:
                left = self.run.total - self.count
                if self.progress:
                    print(f"finishing the embedded dataset ({left} keyframes left; Ctrl-C abandons it, "
                          "the next run starts again)", flush=True)
                with _Bar(self.progress, self.run.total, "synthesising the other scenes") as bar:
                    done = 0
                    while self.thread.is_alive() and self.run.alive():
                        self.thread.join(0.5)
                        while done < self.count:
                            bar.advance()
                            done += 1
        except KeyboardInterrupt:
            pass
        finally:
            self.abandon()

    def abandon(self) -> None:
        self.run.close(wait=2.0 if _TERMINATING else 10.0)  # asked to stop: promptly
        shutil.rmtree(self.preview, ignore_errors=True)
        if self.full.exists():
            shutil.rmtree(self.full, ignore_errors=True)
