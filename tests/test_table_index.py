"""The table index: chunked parsing equals json.load, and a cache that is corrupt or stale never
gives a wrong answer."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from occmodel.data import index as index_mod
from occmodel.data.nuscenes import NuScenes
from occmodel.data.rows import iter_rows


@pytest.fixture()
def tables(small_dataset, tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    dst = tmp_path / "data"
    shutil.copytree(small_dataset / "v1.0-mini", dst / "v1.0-mini")
    return dst


def cache_files(tmp_path: Path) -> list[Path]:
    d = tmp_path / "cache" / "occviz" / "index"
    return sorted(d.iterdir()) if d.is_dir() else []


def answers(root: Path, cache: bool) -> dict:
    """What a user sees: scene names, keyframe tokens and each keyframe's files and poses."""
    ds = NuScenes(root, cache=cache)
    out = {}
    for s in ds.scenes:
        for t in ds.sample_tokens(s.name):
            _, _, rows = ds._keyframe_rows(t)
            out[(s.name, t)] = [(ds.index.sd_filename[r], tuple(ds.index.sd_pose[r])) for r in rows if r >= 0]
    return out


def truth(root: Path) -> dict:
    """The same, straight from the tables with json.load (the oracle)."""
    tab = {t: json.loads((root / "v1.0-mini" / f"{t}.json").read_text()) for t in ("scene", "sample", "sample_data", "ego_pose")}
    samples = {s["token"]: s for s in tab["sample"]}
    poses = {p["token"]: p for p in tab["ego_pose"]}
    by_sample = {}
    for r in tab["sample_data"]:
        if r["is_key_frame"]:
            by_sample.setdefault(r["sample_token"], []).append(r)
    out = {}
    for s in tab["scene"]:
        t = s["first_sample_token"]
        while t:
            rows = sorted(by_sample[t], key=lambda r: r["filename"])
            out[(s["name"], t)] = sorted(
                (r["filename"], tuple(poses[r["ego_pose_token"]]["translation"] + poses[r["ego_pose_token"]]["rotation"])) for r in rows)
            t = samples[t]["next"]
    return out


def normalised(a: dict) -> dict:
    return {k: sorted(v) for k, v in a.items()}


def test_chunked_rows_equal_json_load_even_with_braces_in_strings(tmp_path):
    rows = [{"token": f"t{i}", "channel": ch, "extra": {"nested": [1, {"x": "}"}]}}
            for i, ch in enumerate(["a},{b", "plain", "}", "{\"q\"}", "ü"] * 40)]
    path = tmp_path / "sensor.json"
    path.write_text(json.dumps(rows, indent=1))
    for chunk in (7, 64, 1000, 1 << 20):
        got = [(r.token, r.channel) for c in iter_rows(path, "sensor.json", "sensor", chunk_bytes=chunk) for r in c]
        assert got == [(r["token"], r["channel"]) for r in rows], chunk


def test_index_matches_the_tables(tables):
    assert normalised(answers(tables, cache=False)) == truth(tables)


def test_second_open_reads_the_cache_and_gives_the_same_answers(tables, tmp_path, monkeypatch):
    first = answers(tables, cache=True)
    assert len(cache_files(tmp_path)) == 1

    def no_build(*a, **k):
        raise AssertionError("the cache was not used")

    monkeypatch.setattr(index_mod, "build_index", no_build)
    assert answers(tables, cache=True) == first
    assert normalised(first) == truth(tables)


def test_small_tables_leave_no_cache_by_default(tables, tmp_path):
    NuScenes(tables).scenes
    assert cache_files(tmp_path) == []


@pytest.mark.parametrize("damage", ["truncate", "garble_body", "garble_header", "empty"])
def test_a_corrupt_cache_is_rebuilt_not_read(tables, tmp_path, damage):
    good = answers(tables, cache=True)
    (path,) = cache_files(tmp_path)
    raw = bytearray(path.read_bytes())
    if damage == "truncate":
        raw = raw[: len(raw) // 2]
    elif damage == "garble_body":
        raw[-200:-100] = os.urandom(100)
    elif damage == "garble_header":
        raw[20:40] = b"\xff" * 20
    else:
        raw = bytearray()
    path.write_bytes(bytes(raw))
    assert answers(tables, cache=True) == good
    assert index_mod.load(path, index_mod.table_stats(tables / "v1.0-mini"), tables / "v1.0-mini") is not None  # rewritten whole


def test_a_changed_table_is_reindexed(tables, tmp_path):
    before = answers(tables, cache=True)
    path = tables / "v1.0-mini" / "scene.json"
    scenes = json.loads(path.read_text())
    old = scenes[0]["name"]
    new = old[:-1] + ("9" if old[-1] != "9" else "8")  # same length: the file keeps its size
    scenes[0]["name"] = new
    st = path.stat()
    path.write_text(json.dumps(scenes, indent=0))
    assert path.stat().st_size == st.st_size
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # a later mtime, as any edit gives
    ds = NuScenes(tables, cache=True)
    assert new in [s.name for s in ds.scenes] and old not in [s.name for s in ds.scenes]
    after = answers(tables, cache=True)
    assert sorted(k[1] for k in after) == sorted(k[1] for k in before)


def test_a_touched_table_is_reindexed(tables, tmp_path, monkeypatch):
    answers(tables, cache=True)
    built = []
    real = index_mod.build_index
    monkeypatch.setattr(index_mod, "build_index", lambda *a, **k: built.append(1) or real(*a, **k))
    path = tables / "v1.0-mini" / "ego_pose.json"
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000))
    answers(tables, cache=True)
    assert built == [1]
    answers(tables, cache=True)
    assert built == [1]  # and the new cache is used from then on


def test_a_failed_cache_write_leaves_nothing_behind(tables, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(index_mod.os, "replace", boom)
    good = answers(tables, cache=True)  # the reader still answers
    assert cache_files(tmp_path) == []
    assert normalised(good) == truth(tables)


def test_sweep_rows_survive_the_cache(tables):
    a = NuScenes(tables, cache=True).index
    b = NuScenes(tables, cache=True).index
    for k in index_mod.TableIndex.ARRAYS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert [a.sd_filename[i] for i in range(len(a.sd_filename))] == [b.sd_filename[i] for i in range(len(b.sd_filename))]
