"""Training end to end on a tiny synthetic dataset: checkpoints, resume, DDP (gloo, 2 processes), eval, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from occmodel.model import checkpoint as ckpt
from occmodel.cli import app
from occmodel.model.network import ModelConfig
from occmodel.model.train import TrainConfig, state_path, train

from conftest import TINY  # noqa: E402


def _cfg(data, out, **kw):
    return TrainConfig(data=data, out=out, model=ModelConfig(**TINY), progress=False, lr=1e-3, **kw)


def test_train_writes_checkpoint_and_resumes(small_dataset, tmp_path):
    out = tmp_path / "m.safetensors"
    s = train(_cfg(small_dataset, out, epochs=1, batch_size=1, command="occmodel train test"))
    assert s["epochs_done"] == 1 and s["data"]["frames"] >= 1
    meta = ckpt.read_config(out)
    assert meta["training"]["command"] == "occmodel train test"
    w = np.array(meta["class_weights"])
    assert w.shape == (18,) and w[w > 0].mean() == pytest.approx(1.0)
    assert state_path(out).is_file()
    s2 = train(_cfg(small_dataset, out, epochs=2, batch_size=1, resume=True))
    assert s2["epochs_done"] == 2 and len(s2["history"]) == 1  # only the remaining epoch ran
    assert ckpt.read_config(out)["training"]["epochs_done"] == 2


def test_resume_without_state_is_a_clear_error(small_dataset, tmp_path):
    with pytest.raises(ValueError, match="no training state"):
        train(_cfg(small_dataset, tmp_path / "none.safetensors", epochs=1, resume=True))


def test_ddp_two_processes_gloo(small_dataset, tmp_path):
    out = tmp_path / "ddp.safetensors"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(free_port()),
           "-m", "occmodel.cli", "train", "--data", str(small_dataset), "--out", str(out), "--epochs", "1",
           "--batch-size", "1", "--lr", "1e-3", "--enc-channels", "8,16,16", "--sem-channels", "8,16,32"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["training"]["world_size"] == 2 and meta["training"]["epochs_done"] == 1
    # the two ranks' shards together are the whole split
    n_split = train_frames(small_dataset)
    assert meta["training"]["data"]["frames"] + meta["training"]["data"]["skipped_sparse"] == n_split


def free_port() -> int:
    """A TCP port free on this machine now: a fixed one collides with a parallel run or a leftover rendezvous."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def train_frames(data) -> int:
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(data)
    return sum(len(ds.sample_tokens(s)) for s in ds.split_scenes("train"))


def test_eval_cli_prints_tables_and_json(small_dataset, tmp_path):
    out = tmp_path / "m.safetensors"
    train(_cfg(small_dataset, out, epochs=1, batch_size=1))
    js = tmp_path / "eval.json"
    r = CliRunner().invoke(app, ["eval", "--data", str(small_dataset), "--checkpoint", str(out), "--split", "train",
                                 "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "mIoU" in r.output and "Precision" in r.output
    res = json.loads(js.read_text())
    assert len(res["class_iou"]) == 17 and np.array(res["confusion"]).shape == (18, 18)
    assert res["frames"] >= 1 and res["region"] == "all"  # Occ3D's protocol unless --region front


def test_cli_errors_are_one_line(tmp_path):
    r = CliRunner().invoke(app, ["eval", "--data", str(tmp_path / "missing"), "--checkpoint", str(tmp_path / "x")])
    assert r.exit_code == 2
    assert "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_a_six_camera_multi_sweep_model_trains_records_its_input_and_predicts_all_round(small_dataset, tmp_path):
    from occmodel.data.nuscenes import NuScenes
    from occmodel.model.fusion import CHANNELS
    from occmodel.model.predictor import Predictor

    out = tmp_path / "360.safetensors"
    model = ModelConfig.for_input(CHANNELS, 2, **TINY)
    train(TrainConfig(data=small_dataset, out=out, model=model, progress=False, lr=1e-3, epochs=1, batch_size=1))
    meta = ckpt.read_config(out)
    assert meta["model"]["cameras"] == list(CHANNELS) and meta["model"]["sweeps"] == 2
    assert meta["model"]["in_channels"] == 6  # RGB, intensity, painted flag, time lag
    pred = Predictor(out)
    assert pred.sweeps_to_read == 1
    ds = NuScenes(small_dataset)
    tok = ds.sample_tokens(ds.scenes[0].token)[1]
    fused = pred.predict(ds.frame(tok)).fused  # read without sweeps, as the viewer does: fetched on demand
    np.testing.assert_array_equal(fused.feats, pred.predict(ds.frame(tok, sweeps=pred.sweeps_to_read)).fused.feats)
    # the input covers all round the ego, not only the front wedge: points behind it (x < 0) are in
    assert (fused.coords[:, 0] < 100).sum() > 0.2 * len(fused)
    # a previous sweep's points carry a time lag of about 50 ms (channel 5)
    assert 0.02 < fused.feats[:, 5].max() < 0.1
