"""The caches (table index, ground-truth rays): two processes building one at once both finish with one whole
copy, byte for byte what one process builds; a run killed mid-write is followed by one that makes only what is
missing; a flipped byte is found and rebuilt, with the same scores; entries of data that is gone are pruned, the
total is bounded, and ``occviz cache`` lists and clears them."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys

from pathlib import Path

import numpy as np
import pytest

from conftest import ENV, run_cli
from faultutil import run_killed_at

# Each child writes its ready file, then waits until every other one's is there: they start building together.
_TOGETHER = r"""
import sys, time
from pathlib import Path
barrier, me, n, what, root = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4], Path(sys.argv[5])
(barrier / me).touch()
while len(list(barrier.iterdir())) < n:
    time.sleep(0.001)
if what == "dataset":  # the embedded dataset's own path, one scene of two keyframes instead of ten of twenty
    from occmodel.data import cache
    cache.DEFAULT_SCENES, cache.DEFAULT_FRAMES = 1, 2
    cache.embedded_dataroot(progress=False)
elif what == "index":
    from occmodel.data.index import open_index
    open_index(root / "v1.0-mini", "tables", cache=True)
else:
    from occmodel.data.nuscenes import NuScenes
    from occmodel.eval import ray_cache
    ray_cache.warm(NuScenes(root), "train", progress=False)
"""


def cache_env(folder: Path) -> dict:
    return {**ENV, "XDG_CACHE_HOME": str(folder)}


def build(what: str, data: Path, cache: Path, n: int = 1) -> None:
    barrier = cache.parent / f"{cache.name}-barrier"
    barrier.mkdir(parents=True)
    procs = [subprocess.Popen([sys.executable, "-c", _TOGETHER, barrier, str(i), str(n), what, data],
                              env=cache_env(cache), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(n)]
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err


def files(cache: Path, kind: str) -> dict[str, bytes]:
    folder = cache / "occviz" / kind
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())} if folder.is_dir() else {}


@pytest.mark.parametrize("what, kind", [("index", "index"), pytest.param("rays", "rays", marks=pytest.mark.slow)])
def test_two_processes_building_one_cache_leave_one_whole_copy(small_dataset, tmp_path, what, kind):
    build(what, small_dataset, tmp_path / "alone")
    build(what, small_dataset, tmp_path / "together", n=2)
    alone, together = files(tmp_path / "alone", kind), files(tmp_path / "together", kind)
    assert alone and together == alone  # same names, byte for byte; no temporary left beside them


@pytest.mark.slow
def test_two_processes_generating_the_embedded_dataset_leave_one_whole_copy(tmp_path):
    def tree(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    for name, n in (("alone", 1), ("together", 2)):
        env = {**cache_env(tmp_path / name), "OCCVIZ_DATA_DIR": str(tmp_path / name / "ds")}
        barrier = tmp_path / f"{name}-barrier"
        barrier.mkdir()
        procs = [subprocess.Popen([sys.executable, "-c", _TOGETHER, barrier, str(i), str(n), "dataset", "-"], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(n)]
        for proc in procs:
            assert proc.wait(timeout=600) == 0, proc.stderr.read()
    alone, together = tree(tmp_path / "alone" / "ds"), tree(tmp_path / "together" / "ds")
    assert alone and together == alone
    assert sorted(p.name for p in (tmp_path / "together").iterdir()) == ["ds"], "a temporary folder is left"


@pytest.mark.slow
def test_a_run_killed_mid_write_is_followed_by_one_that_casts_only_the_rest(small_dataset, tiny_checkpoint, tmp_path):
    build("rays", small_dataset, tmp_path / "clean")
    clean = files(tmp_path / "clean", "rays")
    assert len(clean) >= 3
    cache = tmp_path / "killed"
    args = ("eval", "--data", small_dataset, "--checkpoint", tiny_checkpoint, "--split", "train")
    r = run_killed_at(".rays", 3, "occmodel", *args, env=cache_env(cache))
    assert r.returncode == -signal.SIGKILL, r.stderr
    folder = cache / "occviz" / "rays"
    first = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in folder.iterdir() if p.name.endswith(".rays")}
    assert len(first) == 2
    build("rays", small_dataset, cache)
    assert files(cache, "rays") == clean
    assert {n: (folder / n).stat().st_ino for n in first} == {n: v[0] for n, v in first.items()}, "a whole file was redone"


def flip_a_byte(path: Path, at: float = 0.5) -> None:
    raw = bytearray(path.read_bytes())
    raw[int(len(raw) * at)] ^= 0x10
    path.write_bytes(bytes(raw))


def scores(data: Path, checkpoint: Path, cache: Path, js: Path) -> dict:
    r = run_cli("occmodel", "eval", "--data", data, "--checkpoint", checkpoint, "--split", "train", "--limit", 2,
                "--json", js, env=cache_env(cache))
    assert r.returncode == 0, r.stderr
    doc = json.loads(js.read_text())
    return {k: doc[k] for k in ("rayiou", "confusion")}


def test_a_flipped_byte_in_the_ray_cache_is_rebuilt_with_the_same_scores(small_dataset, tiny_checkpoint, tmp_path):
    cache = tmp_path / "cache"
    clean = scores(small_dataset, tiny_checkpoint, cache, tmp_path / "clean.json")
    good = files(cache, "rays")
    damaged = sorted(good)[0]
    flip_a_byte(cache / "occviz" / "rays" / damaged)
    assert scores(small_dataset, tiny_checkpoint, cache, tmp_path / "again.json") == clean
    assert files(cache, "rays") == good  # the damaged file was found and cast again, byte for byte


def test_a_flipped_byte_in_the_table_index_is_rebuilt(small_dataset, tmp_path, monkeypatch):
    from occmodel.data.index import build_index, open_index

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    tables = small_dataset / "v1.0-mini"
    open_index(tables, "tables", cache=True)
    good = files(tmp_path, "index")
    (name,) = good
    flip_a_byte(tmp_path / "occviz" / "index" / name, 0.9)  # inside the arrays, past the header
    got = open_index(tables, "tables", cache=True)
    want = build_index(tables, "tables")
    assert got.meta == want.meta
    for k, v in want.parts().items():
        np.testing.assert_array_equal(got.parts()[k], v, err_msg=k)  # NaN where a calibration has none, on both sides
    assert files(tmp_path, "index") == good


def test_entries_of_vanished_data_are_pruned_and_the_total_is_bounded(small_dataset, tmp_path, monkeypatch):
    from occmodel.data.nuscenes import NuScenes
    from occmodel.eval import ray_cache
    from occmodel.runtime import caches

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    gone = tmp_path / "gone"
    shutil.copytree(small_dataset, gone)
    ray_cache.warm(NuScenes(gone), "train", progress=False)
    ray_cache.warm(NuScenes(small_dataset), "train", progress=False)
    folder = tmp_path / "cache" / "occviz" / "rays"
    every = sorted(p.name for p in folder.iterdir())
    kept = {ray_cache.cache_path(ray_cache._labels_path(NuScenes(small_dataset), t)).name
            for t in ray_cache.split_tokens(NuScenes(small_dataset), "train")}
    assert len(every) == 2 * len(kept)
    shutil.rmtree(gone)
    assert caches.prune()["removed"] == len(kept)  # the copy's entries: their labels are gone
    assert sorted(p.name for p in folder.iterdir()) == sorted(kept)

    # the bound: the least recently used go first until the rest fit
    by_age = sorted(folder.iterdir(), key=lambda p: p.name)
    for i, p in enumerate(by_age):
        os.utime(p, (1_000_000 + i, 1_000_000 + i))
    sizes = [p.stat().st_size for p in by_age]  # files differ in size: the bound is what stays once the oldest goes
    monkeypatch.setenv("OCCVIZ_CACHE_MAX_GB", str((sum(sizes) - sizes[0] + min(sizes) / 2) / 1e9))
    assert caches.prune()["removed"] == 1
    assert sorted(p.name for p in folder.iterdir()) == sorted(p.name for p in by_age[1:])


def test_occviz_cache_lists_and_clears(small_dataset, tmp_path):
    env = cache_env(tmp_path / "cache")
    build("rays", small_dataset, tmp_path / "cache")
    n = len(files(tmp_path / "cache", "rays"))
    r = run_cli("occviz", "cache", "--json", "-", env=env)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["rows"]
    (row,) = [x for x in rows if x["kind"] == "rays"]
    assert row["files"] == n and row["dataset"] == str(small_dataset.resolve()) and not row["stale"]
    assert row["bytes"] == sum(len(b) for b in files(tmp_path / "cache", "rays").values())
    r = run_cli("occviz", "cache", "--clear", "--stale", env=env)
    assert r.returncode == 0 and len(files(tmp_path / "cache", "rays")) == n  # nothing of it is stale
    r = run_cli("occviz", "cache", "--clear", env=env)
    assert r.returncode == 0 and files(tmp_path / "cache", "rays") == {}
    assert f"removed {n} entries" in r.stdout
    r = run_cli("occviz", "cache", "--stale", env=env)
    assert r.returncode == 2 and "add --clear" in r.stderr
