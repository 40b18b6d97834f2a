"""occmodel.data.cache.embedded_for_scene: the scene a viewer needs first, the rest in the background.

The embedded set is shrunk to 2 scenes x 1 keyframe so this runs in seconds; the logic is the one
`occviz scene` uses on a fresh install.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal

import pytest

from occmodel.data import cache
from occmodel.data.synth import generate
from occmodel.data.synth.workers import WorkerDied


@pytest.fixture
def small(monkeypatch, tmp_path):
    monkeypatch.setattr(cache, "DEFAULT_SCENES", 2)
    monkeypatch.setattr(cache, "DEFAULT_FRAMES", 1)
    monkeypatch.setenv("OCCVIZ_DATA_DIR", str(tmp_path / "cache" / "synth"))
    return tmp_path / "cache" / "synth"


def _files(root, scene_dirs=("samples", "sweeps", "gts")):
    return {str(p.relative_to(root)): p.read_bytes() for d in scene_dirs if (root / d).is_dir()
            for p in sorted((root / d).rglob("*")) if p.is_file()}


def test_the_wanted_scene_comes_first_then_the_whole_set_lands_in_place(small, tmp_path):
    preview = cache.embedded_for_scene("scene-0002", progress=False)
    assert not cache.is_complete(small) or preview == small
    scenes = json.loads((preview / "v1.0-mini" / "scene.json").read_text())
    assert [s["name"] for s in scenes] == ["scene-0002"]  # a valid dataroot holding that scene
    first = _files(preview)
    assert first and all("gts/scene-0002/" in k or "__" in k for k in first)
    cache.finish_background()
    assert cache.is_complete(small)
    assert not preview.exists()  # the temporary one-scene dataset is gone
    assert [p.name for p in small.parent.iterdir()] == ["synth"]  # no temporaries left
    assert mp.active_children() == []  # no worker outlives the job
    whole = _files(small)
    assert {k: whole[k] for k in first} == first  # byte for byte what the whole set holds
    alone = generate(tmp_path / "alone", scenes=2, frames=1, seed=cache.DEFAULT_SEED, progress=False, only=[1])
    assert _files(alone) == first  # and what generating that scene alone writes
    assert cache.embedded_for_scene(None, progress=False) == small  # complete: used as it is


def test_a_killed_run_s_temporaries_are_removed_by_the_next(small):
    small.parent.mkdir(parents=True)
    dead = small.parent / ".synth.partial-999999999-abc"
    (dead / "v1.0-mini").mkdir(parents=True)
    cache._remove_stale(small)
    assert not dead.exists()


def test_a_foreign_folder_is_left_alone(small):
    small.mkdir(parents=True)
    (small / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="complete synthetic dataset"):
        cache.embedded_for_scene(None, progress=False)
    assert (small / "notes.txt").read_text() == "mine" and [p.name for p in small.parent.iterdir()] == ["synth"]


_SCRIPT = """
import sys
from occmodel.data import cache
cache.DEFAULT_SCENES, cache.DEFAULT_FRAMES = 3, 1
root = cache.embedded_for_scene(None, progress=False)
print(root.name)
"""


def test_a_process_that_ends_first_finishes_the_set_at_exit_and_leaves_no_temporaries(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    target = tmp_path / "c" / "synth"
    env = dict(os.environ, OCCVIZ_DATA_DIR=str(target), PYTHONPATH=str(repo), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(".synth.preview-")  # it returned before the set was complete
    assert cache.is_complete(target)
    assert [p.name for p in target.parent.iterdir()] == ["synth"]
    scenes = json.loads((target / "v1.0-mini" / "scene.json").read_text())
    assert [s["name"] for s in scenes] == ["scene-0001", "scene-0002", "scene-0003"]


_SCRIPT_TERM = """
import faulthandler, signal, time
faulthandler.register(signal.SIGUSR1, all_threads=True)  # the test asks for the stacks if it hangs
from occmodel.runtime.terminate import install
from occmodel.data import cache
install()  # as occviz's main() does
cache.DEFAULT_SCENES, cache.DEFAULT_FRAMES = 6, 2
cache.embedded_for_scene(None, progress=False)
print("ready", flush=True)
time.sleep(120)
"""


def test_sigterm_abandons_the_background_at_once_and_leaves_nothing(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    target = tmp_path / "c" / "synth"
    env = dict(os.environ, OCCVIZ_DATA_DIR=str(target), PYTHONPATH=str(repo), OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-c", _SCRIPT_TERM], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env)
    try:
        assert p.stdout.readline().strip() == "ready"
        workers = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()
        assert workers  # the background workers are running
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=HANG_S)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGUSR1)
            time.sleep(1)
            p.kill()
            pytest.fail(f"SIGTERM did not end the process within {HANG_S} s; its threads:\n" + p.communicate()[1][-6000:])
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 128 + signal.SIGTERM
    assert not any(Path(f"/proc/{w}").exists() for w in workers)  # no orphan
    # no temporary, no half set, and not the whole set either: it did not wait for the keyframes left
    assert not target.parent.exists() or list(target.parent.iterdir()) == []


# Waits that only keep a broken build from hanging the suite: a correct one never comes near them.
HANG_S = 120


def _slow_square(x):
    """Job (value, seconds[, marker file]): value squared after ``seconds``; the marker is written when the job
    is done, so a test can tell a job that was stopped from one that ran to its end."""
    import time

    value, seconds, *marker = x
    time.sleep(seconds)
    if value < 0:
        raise ValueError(f"negative job {value}")
    for path in marker:
        open(path, "w").close()
    return value * value, os.getpid()


def _gone(pid) -> bool:
    return not os.path.exists(f"/proc/{pid}")


def test_workers_stopped_mid_job_are_killed_and_reaped_and_none_is_replaced(tmp_path):
    # multiprocessing.Pool could deadlock in terminate (cpython#73945, #96995) and replaced killed
    # workers with fresh ones; a stopped run must leave no process behind, at once.
    from occmodel.data.synth.workers import Workers

    w = Workers(2, _slow_square)
    it = w.imap_unordered([(2, 0.0), (3, 30.0, tmp_path / "3"), (4, 30.0, tmp_path / "4")])
    assert next(it)[0] == 4  # the other worker is now 30 s into its job, and the first starts on another
    w.kill()
    assert not (tmp_path / "3").exists() and not (tmp_path / "4").exists()  # killed mid-job, not waited for
    assert all(p.exitcode == -signal.SIGKILL for p in w.procs) and all(_gone(p.pid) for p in w.procs)
    assert mp.active_children() == []  # nothing was started in their place
    with pytest.raises(WorkerDied, match="ended before its job was done"):
        next(it)  # the caller learns the work is gone instead of waiting for it forever


def test_a_worker_killed_from_outside_is_an_error_not_a_hang():
    from occmodel.data.synth.workers import Workers

    w = Workers(2, _slow_square)
    it = w.imap_unordered([(1, 0.0), (2, 30.0)])
    _, idle = next(it)
    busy = next(p for p in w.procs if p.pid != idle)  # 30 s into its job
    os.kill(busy.pid, signal.SIGKILL)  # e.g. the kernel's OOM killer
    with pytest.raises(WorkerDied, match=f"worker {busy.name} ended before its job was done"):
        next(it)  # the dead worker's pipe closes: the parent learns at once, with no timeout of its own
    w.kill()
    assert all(_gone(p.pid) for p in w.procs) and mp.active_children() == []


def test_a_failing_job_raises_its_own_error_and_close_reaps_everyone():
    from occmodel.data.synth.workers import Workers

    w = Workers(2, _slow_square)
    with pytest.raises(ValueError, match="negative job -5"):
        list(w.imap_unordered([(1, 0.0), (-5, 0.0), (2, 0.0)]))
    w.close(wait=5)
    assert all(p.exitcode == 0 for p in w.procs)  # asked to stop, they ended on their own
    assert mp.active_children() == []


@pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="the workers tell the test they started through a forked semaphore")
def test_a_run_closed_from_another_thread_mid_scene_stops_its_workers(tmp_path, monkeypatch):
    # cache.abandon() does this while the background thread is inside results().
    import importlib
    import threading

    from occmodel.data.synth.plan import plan_scenes

    G = importlib.import_module("occmodel.data.synth.generate")  # the module (the package exports a function of its name)

    started = mp.get_context("fork").Semaphore(0)  # released by each keyframe job as it begins
    job = G._frame_job

    def announced(*a, **kw):
        started.release()
        return job(*a, **kw)

    monkeypatch.setattr(G, "_frame_job", announced)  # the forked workers run it
    run = G.Run(tmp_path / "out", 0, plan_scenes(0, 2, 3), 3, workers=2).start()
    procs = list(run.pool.procs)
    failed = []

    def consume():
        try:
            for _ in run.results():
                pass
        except WorkerDied as e:
            failed.append(e)

    t = threading.Thread(target=consume)
    t.start()
    assert started.acquire(timeout=HANG_S) and started.acquire(timeout=HANG_S)  # both workers inside a keyframe
    run.close(wait=2)
    t.join(HANG_S)
    assert not t.is_alive()
    assert failed and not run.complete
    assert all(_gone(p.pid) for p in procs) and mp.active_children() == []
