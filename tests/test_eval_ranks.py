"""`occmodel eval` and `occmodel predict` under torchrun (two local processes, gloo): the keyframes split
between them, the figures equal one process's to the last digit, the prediction files the same set with
the same contents."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import ENV, run_cli
from occmodel.pipeline.ranks import share
from test_model_train import free_port

TIMINGS = ("seconds", "median_latency_s", "processes")  # wall-clock figures and the split: all that may differ


def test_shares_are_contiguous_disjoint_and_cover_the_list():
    items = list(range(7))
    parts = [share(items, r, 3) for r in range(3)]
    assert parts == [[0, 1], [2, 3], [4, 5, 6]]
    assert share(items, 0, 1) == items
    assert [share([1], r, 2) for r in range(2)] == [[], [1]]


def torchrun(*args, env) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(free_port()),
           "-m", "occmodel.cli", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)


@pytest.fixture(scope="module")
def noisy_folder(small_dataset, tmp_path_factory):
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(small_dataset)
    out = tmp_path_factory.mktemp("noisy")
    rng = np.random.default_rng(3)
    for scene in ds.split_scenes("train"):
        for tok in ds.sample_tokens(scene):
            with np.load(small_dataset / "gts" / ds.scene(scene).name / tok / "labels.npz") as z:
                sem = z["semantics"].copy()
            flip = rng.random(sem.shape) < 0.03
            sem[flip] = rng.integers(0, 18, int(flip.sum()), dtype=np.uint8)
            np.savez_compressed(out / f"{tok}.npz", semantics=sem)
    return out


@pytest.mark.slow
def test_eval_on_two_ranks_equals_one_process(small_dataset, noisy_folder, tmp_path):
    env = {**ENV, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    args = ["eval", "--data", small_dataset, "--split", "train", "--pred", noisy_folder]
    one = run_cli("occmodel", *args, "--json", tmp_path / "one.json", env=env)
    assert one.returncode == 0, one.stderr[-2000:]
    two = torchrun(*args, "--json", tmp_path / "two.json", env=env)
    assert two.returncode == 0, two.stdout[-2000:] + two.stderr[-2000:]
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("one", "two"))
    assert a["frames"] == b["frames"] == 3 and a["rayiou"]["rays"] > 0
    assert b["processes"] == [1, 2] and "processes" not in a  # each process scored its share, not the split
    assert {k: v for k, v in a.items() if k not in TIMINGS} == {k: v for k, v in b.items() if k not in TIMINGS}
    assert two.stdout.count("RayIoU (%)") == 1  # one process prints the tables


@pytest.mark.slow
def test_predict_on_two_ranks_writes_the_same_files(small_dataset, tiny_checkpoint, tmp_path):
    args = ["predict", "--data", small_dataset, "--split", "train", "--checkpoint", tiny_checkpoint]
    one = run_cli("occmodel", *args, "--out", tmp_path / "one")
    assert one.returncode == 0, one.stderr[-2000:]
    two = torchrun(*args, "--out", tmp_path / "two", env=ENV)
    assert two.returncode == 0, two.stdout[-2000:] + two.stderr[-2000:]
    files = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert len(files) == 3 and files == sorted(p.name for p in (tmp_path / "two").iterdir())
    for name in files:
        with np.load(tmp_path / "one" / name) as x, np.load(tmp_path / "two" / name) as y:
            assert set(x.files) == set(y.files)
            for k in x.files:
                np.testing.assert_array_equal(x[k], y[k])
    assert "wrote 3 predictions" in two.stdout and two.stdout.count("wrote") == 1
