"""occmodel.eval.ray_cache: ground-truth rays cast once, reused, and never trusted when stale or damaged."""

from __future__ import annotations

import os
import pathlib

import numpy as np
import pytest

from occmodel.eval import ray_cache, rayiou


@pytest.fixture
def ds(small_dataset, monkeypatch, tmp_path):
    """A private copy of the small dataset (a test rewrites a labels.npz) and a private cache."""
    import shutil

    from occmodel.data.nuscenes import NuScenes

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    shutil.copytree(small_dataset, tmp_path / "data", ignore=shutil.ignore_patterns("*.jpg", "sweeps"))
    return NuScenes(tmp_path / "data")


@pytest.fixture
def casts(monkeypatch):
    calls = []
    real = rayiou.cast

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(rayiou, "cast", counted)
    return calls


def first_token(ds):
    return ds.sample_tokens(ds.scenes[0].token)[1]


def cache_files(tmp_path):
    folder = tmp_path / "cache" / "occviz" / "rays"
    return sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []


def test_second_call_reads_the_cache(ds, casts, tmp_path):
    tok = first_token(ds)
    lab, dep = ray_cache.gt_rays(ds, tok)
    assert len(casts) == 1
    n = len(rayiou.dataset_origins(ds, tok)) * 14040
    assert lab.shape == dep.shape == (n,) and lab.dtype == np.uint8 and dep.dtype == np.float32
    path = ray_cache.cache_path(ds.occ.path(ds.scenes[0].name, tok))
    assert path.parent == tmp_path / "cache" / "occviz" / "rays" and path.is_file()
    lab2, dep2 = ray_cache.gt_rays(ds, tok)
    assert len(casts) == 1
    assert (lab2 == lab).all() and (dep2 == dep).all()
    # what was cached is what a fresh cast gives
    gt = ds.occ.load(ds.scenes[0].name, tok)
    fl, fd = rayiou.cast(gt.semantics, rayiou.dataset_origins(ds, tok), rayiou.ray_directions())
    assert (fl.numpy() == lab).all() and (fd.numpy() == dep).all()


def test_changed_labels_are_recast(ds, casts, tmp_path):
    tok = first_token(ds)
    ray_cache.gt_rays(ds, tok)
    p = ds.occ.path(ds.scenes[0].name, tok)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["semantics"] = arrays["semantics"].copy()
    arrays["semantics"][:, :, :6] = 11  # a raised road: every downward ray changes
    np.savez_compressed(p, **arrays)
    st = os.stat(p)
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    lab, dep = ray_cache.gt_rays(ds, tok)
    assert len(casts) == 2
    fl, fd = rayiou.cast(arrays["semantics"], rayiou.dataset_origins(ds, tok), rayiou.ray_directions())
    assert (fl.numpy() == lab).all() and (fd.numpy() == dep).all()
    ray_cache.gt_rays(ds, tok)
    assert len(casts) == 3  # only the check's own cast above: the rewritten cache was read
    assert len(cache_files(tmp_path)) == 1


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty"])
def test_damaged_cache_is_recast(ds, casts, damage):
    tok = first_token(ds)
    lab, dep = ray_cache.gt_rays(ds, tok)
    path = ray_cache.cache_path(ds.occ.path(ds.scenes[0].name, tok))
    raw = bytearray(path.read_bytes())
    if damage == "truncate":
        raw = raw[: len(raw) - 1000]
    elif damage == "flip":
        raw[-5] ^= 0xFF
    elif damage == "garbage":
        raw[8:40] = b"x" * 32
    else:
        raw = bytearray()
    path.write_bytes(bytes(raw))
    lab2, dep2 = ray_cache.gt_rays(ds, tok)
    assert len(casts) == 2
    assert (lab2 == lab).all() and (dep2 == dep).all()
    assert ray_cache.load(path, ray_cache._header_key(ds.occ.path(ds.scenes[0].name, tok), rayiou.dataset_origins(ds, tok))) is not None


def test_an_interrupted_write_leaves_no_file(ds, casts, monkeypatch, tmp_path):
    tok = first_token(ds)
    real = pathlib.Path.write_bytes

    def dies(self, data):
        real(self, data[: len(data) // 2])
        raise KeyboardInterrupt

    monkeypatch.setattr(pathlib.Path, "write_bytes", dies)
    with pytest.raises(KeyboardInterrupt):
        ray_cache.gt_rays(ds, tok)
    assert cache_files(tmp_path) == []
    monkeypatch.setattr(pathlib.Path, "write_bytes", real)
    ray_cache.gt_rays(ds, tok)
    ray_cache.gt_rays(ds, tok)
    assert len(casts) == 2 and len(cache_files(tmp_path)) == 1


def test_warm_casts_each_keyframe_once(ds, casts, capsys):
    tokens = [t for s in ds.scenes for t in ds.sample_tokens(s.token)][:3]
    got = ray_cache.warm(ds, tokens=tokens)
    assert got["frames"] == 3 and got["cast"] == 3 and len(casts) == 3
    assert "ground-truth rays: 3/3 keyframes" in capsys.readouterr().err
    got = ray_cache.warm(ds, tokens=tokens, progress=False)
    assert got["cached"] == 3 and len(casts) == 3


def test_sample_without_ground_truth_is_one_clear_error(ds, monkeypatch):
    from occmodel.runtime.errors import DataError

    tok = first_token(ds)
    monkeypatch.setattr(ds.occ, "path", lambda scene, token: None)
    with pytest.raises(DataError, match="no Occ3D ground truth"):
        ray_cache.gt_rays(ds, tok)
