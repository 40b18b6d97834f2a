"""Shared fixtures: a small synthetic dataset generated once per test session, and the real Occ3D frame."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_LABELS = REPO.parent / "shared" / "data" / "occ3d-real" / "labels.npz"
REAL_TOKEN = "29796060110c4163b07f06eff4af0753"
REAL_NUSCENES = REPO.parent / "shared" / "data" / "nuscenes-real"
# The nuScenes devkit's map_pointcloud_to_image counts per camera on that keyframe (its SOURCE.md).
DEVKIT_COUNTS = {"CAM_FRONT": 3053, "CAM_FRONT_RIGHT": 3076, "CAM_FRONT_LEFT": 3696,
                 "CAM_BACK": 4820, "CAM_BACK_LEFT": 4089, "CAM_BACK_RIGHT": 3369}

# Child processes: one torch thread for the model (on a shared 2-core machine two intra-op threads run the
# sparse network ~100x slower whenever another process holds a core), one line per message, and this
# checkout's code whatever the working directory.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "200",
       "PYTHONFAULTHANDLER": "1",  # a hung server prints its threads' stacks on SIGABRT
       "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}


def run_cli(program: str, *args, cwd=None, timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    """``occviz ARGS`` or ``occmodel ARGS`` in a child process, as a user runs it (each argument str()-ed)."""
    return subprocess.run([sys.executable, "-m", f"{program}.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout, env=env or ENV)


def _default_sigint() -> None:
    # a suite started from a background shell (`pytest &`, nohup) has SIGINT ignored, and children inherit
    # that: a test's Ctrl-C would never arrive; a user's terminal starts occviz with the default
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_cli(program: str, *args, cwd=None, env: dict | None = None, stdout=subprocess.PIPE,
              stderr=subprocess.STDOUT) -> subprocess.Popen:
    """``occviz ARGS`` or ``occmodel ARGS`` started as a user starts it, for a test that talks to it or stops
    it while it runs (a server, a run to interrupt): ``run_cli``'s environment, Ctrl-C delivered, text output
    (stdout and stderr piped and merged unless given)."""
    return subprocess.Popen([sys.executable, "-m", f"{program}.cli", *map(str, args)], cwd=cwd, env=env or ENV, text=True,
                            stdout=stdout, stderr=stderr, preexec_fn=_default_sigint)


def refused_choice(r, option: str, value: str, *choices: str) -> None:
    """A value outside an option's choices is refused by the command line's parser before any work: exit 2,
    the option, the value and every choice named, no traceback (``r``: a ``run_cli`` or CliRunner result)."""
    code, text = (r.returncode, r.stderr) if hasattr(r, "returncode") else (r.exit_code, r.output)
    assert code == 2, text
    assert f"Invalid value for '{option}'" in text and repr(value) in text, text
    assert all(repr(c) in text for c in choices) and "Traceback" not in text, text


# Three levels -> decoder depth 2. Occupancy biases at 0 make each decoder level keep some generated
# voxels and prune others, so every levels/<k>/{generated,kept,pruned} set is non-empty.
TINY = dict(enc_channels=[8, 16, 16], sem_channels=[8, 16, 32])


def save_tiny_checkpoint(folder: Path) -> Path:
    import numpy as np
    import torch

    from occmodel.model import checkpoint as ckpt
    from occmodel.model.network import ModelConfig, OccupancyNet

    torch.manual_seed(0)
    net = OccupancyNet(ModelConfig(**TINY))
    with torch.no_grad():
        for head in net.completion.cls:
            head.bias.fill_(0.0)
    return ckpt.save(folder / "tiny.safetensors", net.eval(), np.ones(18))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("tiny-model"))


@pytest.fixture(scope="session")
def tiny_predictor(tiny_checkpoint):
    from occmodel.model.predictor import Predictor

    return Predictor(tiny_checkpoint)


# Strict: a bad Rerun logging call raises (the product logs nothing Rerun would reject).
os.environ["RERUN_STRICT"] = "1"  # a bad logging call fails the test instead of a warning


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true", help="also run the tests marked slow (README's test command and CI do)")


def pytest_collection_modifyitems(config, items):
    """Plain ``pytest`` is the quick loop: tests marked slow run only with --slow."""
    if config.getoption("--slow"):
        return
    slow = [it for it in items if it.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [it for it in items if not it.get_closest_marker("slow")]


@pytest.fixture(scope="session", autouse=True)
def _no_worker_outlives_the_tests():
    """After the last test: background generation finished, then no worker process may be left. A leaked
    worker (or a pool whose shutdown hangs) would otherwise keep the test process from exiting, which CI
    sees as a timeout instead of a failure naming what leaked."""
    yield
    import multiprocessing as mp

    from occmodel.data import cache

    cache.finish_background()
    left = mp.active_children()
    for p in left:
        p.kill()
        p.join(5)
    assert not left, f"worker processes left running after the tests: {[p.name for p in left]}"


@pytest.fixture(scope="session")
def real_labels_path() -> Path:
    if not REAL_LABELS.is_file():
        pytest.skip("the real Occ3D frame is not here (expected ../shared/data/occ3d-real/labels.npz beside the repository)")
    return REAL_LABELS


@pytest.fixture(scope="session")
def real_nuscenes_root() -> Path:
    if not (REAL_NUSCENES / "v1.0-mini").is_dir():
        pytest.skip("the real nuScenes keyframe is not here (expected ../shared/data/nuscenes-real beside the repository)")
    return REAL_NUSCENES


@pytest.fixture(scope="session")
def real_frame(real_nuscenes_root):
    """The real scene-0061 keyframe: six cameras and LIDAR_TOP, no ground truth."""
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(real_nuscenes_root)
    return ds.frame(ds.sample_tokens("scene-0061")[0])


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """2 scenes x 3 keyframes in the nuScenes + Occ3D layout (one of them a night scene)."""
    from occmodel.data.synth import generate

    out = tmp_path_factory.mktemp("synth") / "data"
    generate(out, scenes=2, frames=3, seed=7, progress=False)
    return out


@pytest.fixture(scope="session")
def small_eval(small_dataset, tmp_path_factory):
    """`occmodel eval --json` of the bundled model on 2 train frames of the small dataset, run once:
    (what it printed, the JSON it wrote)."""
    import json

    from typer.testing import CliRunner

    from occmodel.cli import app

    js = tmp_path_factory.mktemp("eval") / "eval.json"
    r = CliRunner().invoke(app, ["eval", "--data", str(small_dataset), "--split", "train", "--limit", "2", "--json", str(js)])
    assert r.exit_code == 0, r.output
    return r.output, json.loads(js.read_text())
