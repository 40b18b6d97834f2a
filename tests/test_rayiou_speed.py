"""RayIoU at scale: the compiled cast gives bit for bit what the torch cast gives on a real Occ3D frame
and on noisy predictions, a scene's origins are found once (not once per keyframe), and `occmodel eval`
scores the same to the last digit as the torch cast with per-keyframe origins (the baseline path)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import REAL_LABELS
from occmodel.classes import FREE
from occmodel.eval import ray_kernel
from occmodel.eval import rayiou as R

pytestmark = pytest.mark.skipif(not ray_kernel.AVAILABLE, reason="numba not installed")

# eight origins along a drive, as a keyframe of a scene sees its neighbours' LiDAR
DRIVE = np.array([[0.9858, 0.0, 1.84], [-6, 0.3, 1.84], [-12, 0.6, 1.85], [-18, 1.0, 1.86],
                  [6, -0.3, 1.84], [12.3, -0.5, 1.83], [18.7, -1, 1.84], [24.1, -1.2, 1.82]])


def real_frame() -> np.ndarray:
    """The real Occ3D frame with its ground moved to layer 2, where the released labels have it."""
    with np.load(REAL_LABELS) as z:
        sem = z["semantics"]
    out = np.full_like(sem, FREE)
    out[:, :, 2:] = sem[:, :, :14]
    out[:, :, :2] = 11
    return out


def relabelled(sem: np.ndarray, seed: int, fraction: float = 0.1) -> np.ndarray:
    """``sem`` with ``fraction`` of its voxels given a random label (free included): a noisy prediction."""
    rng = np.random.default_rng(seed)
    out = sem.copy()
    flip = rng.random(sem.shape) < fraction
    out[flip] = rng.integers(0, 18, int(flip.sum()), dtype=np.uint8)
    return out


def assert_identical(sem, origins, dirs, rays=None):
    a_lab, a_dep, a_idx = R.cast(sem, origins, dirs, rays=rays, engine="torch", index=True)
    b_lab, b_dep, b_idx = R.cast(sem, origins, dirs, rays=rays, engine="compiled", index=True)
    assert a_lab.dtype == b_lab.dtype == R.torch.uint8 and a_dep.dtype == b_dep.dtype == R.torch.float32
    bad = np.flatnonzero((a_lab != b_lab).numpy() | (a_dep != b_dep).numpy())
    assert len(bad) == 0, f"{len(bad)} of {len(a_lab)} rays differ, first {bad[:5]}"
    hit = ((a_lab != FREE) & (a_dep >= 0)).numpy()  # a surface hit (not a ray that never enters the grid)
    assert (a_idx.numpy()[hit] == b_idx.numpy()[hit]).all()  # the same voxel hit
    assert (sem.reshape(-1)[b_idx.numpy()[hit]] == b_lab.numpy()[hit]).all()  # and it holds the label returned
    return a_lab.numpy(), a_dep.numpy()


@pytest.mark.slow
def test_compiled_cast_equals_the_torch_cast_on_a_real_frame_every_ray():
    sem = real_frame()
    dirs = R.ray_directions()
    gl, _ = assert_identical(sem, DRIVE, dirs)
    assert 0.5 < (gl != FREE).mean() < 0.95  # most rays hit something, some leave the grid
    keep = np.flatnonzero(gl != FREE)
    assert_identical(relabelled(sem, 0), DRIVE, dirs, rays=keep)  # a prediction, cast where scoring keeps


@pytest.mark.parametrize("seed", [1, 2])
def test_compiled_cast_equals_the_torch_cast_on_noisy_volumes(seed):
    rng = np.random.default_rng(seed)
    sem = relabelled(real_frame(), seed, fraction=0.02)
    origins = DRIVE + rng.uniform(-0.5, 0.5, DRIVE.shape)
    dirs = R.ray_directions()[rng.choice(14040, 1500, replace=False)]
    assert_identical(sem, origins, dirs)
    # origins above, below and beside the grid: single steps until the ray enters, or never enters
    outside = np.array([[3.0, -2.0, 6.3], [1.0, 2.0, -1.2], [0.5, 0.5, -3.0], [45.0, 3.0, 2.0], [-41.0, -44.0, 1.0]])
    assert_identical(sem, outside, dirs)


def test_an_unknown_engine_is_refused():
    with pytest.raises(ValueError, match="cast engine 'fast'"):
        R.cast(real_frame(), DRIVE[:1], R.ray_directions()[:3], engine="fast")
    with pytest.raises(ValueError, match="cast engine"):
        R.set_engine("fast")


def test_a_scenes_origins_are_found_once_and_equal_the_per_keyframe_walk(small_dataset, monkeypatch):
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(small_dataset)
    calls = []
    real = ds.lidar_pose
    monkeypatch.setattr(ds, "lidar_pose", lambda tok: calls.append(tok) or real(tok))
    for scene in ds.scenes:
        tokens = ds.sample_tokens(scene.token)
        calls.clear()
        got = {t: R.dataset_origins(ds, t) for t in tokens for _ in range(2)}  # twice each, as a scored frame asks
        assert len(calls) == len(tokens)  # each keyframe's pose read once for the whole scene
        with R.reference_path():
            for t in tokens:
                np.testing.assert_array_equal(got[t], R.dataset_origins(ds, t))


def _eval_rayiou(small_dataset, pred, cache, monkeypatch):
    from occmodel.cli import app

    monkeypatch.setenv("XDG_CACHE_HOME", str(cache))
    js = cache / "e.json"
    r = CliRunner().invoke(app, ["eval", "--data", str(small_dataset), "--split", "train", "--pred", str(pred),
                                 "--json", str(js)])
    assert r.exit_code == 0, r.output
    return json.loads(js.read_text())["rayiou"]


def test_eval_scores_equal_the_baseline_path_to_the_last_digit(small_dataset, tmp_path, monkeypatch):
    """A noisy prediction folder scored twice, each with its own cold ground-truth ray cache: the torch
    cast with per-keyframe origins (the way RayIoU was computed before) and the default path."""
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(small_dataset)
    pred = tmp_path / "pred"
    pred.mkdir()
    for k, tok in enumerate(t for s in ds.split_scenes("train") for t in ds.sample_tokens(s)):
        scene, _ = ds.resolve(tok)
        with np.load(small_dataset / "gts" / scene.name / tok / "labels.npz") as z:
            np.savez_compressed(pred / f"{tok}.npz", semantics=relabelled(z["semantics"], k, 0.05))
    with R.reference_path():
        base = _eval_rayiou(small_dataset, pred, tmp_path / "c1", monkeypatch)
    new = _eval_rayiou(small_dataset, pred, tmp_path / "c2", monkeypatch)
    assert new == base and 0.02 < new["mean"] < 0.99  # noisy enough that many rays fail
