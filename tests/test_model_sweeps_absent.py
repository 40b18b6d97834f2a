"""A multi-sweep checkpoint on frames whose previous sweeps are not there (the real keyframe's table
ends at the keyframe; a copy of a dataset without sweeps/): it predicts from the sweeps there are and
says so once, instead of failing. Oracle: the fused input then equals the keyframe-only fusion."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from occmodel.model import checkpoint as ckpt
from occmodel.data.nuscenes import NuScenes
from occmodel.model.fusion import CHANNELS, fuse
from occmodel.model.network import ModelConfig, OccupancyNet
from occmodel.model.predictor import Predictor

TINY = dict(enc_channels=[4, 8, 8], sem_channels=[4, 8, 8])


@pytest.fixture(scope="module")
def three_sweep_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    net = OccupancyNet(ModelConfig.for_input(CHANNELS, 3, **TINY)).eval()
    return ckpt.save(tmp_path_factory.mktemp("m3") / "m.safetensors", net, np.ones(18))


@pytest.fixture(scope="module")
def without_sweeps(small_dataset, tmp_path_factory):
    """The small synthetic set as a keyframe-only download: its tables list the sweeps, sweeps/ is absent."""
    out = tmp_path_factory.mktemp("nosweeps") / "data"
    shutil.copytree(small_dataset, out, ignore=lambda d, names: ["sweeps"] if d == str(small_dataset) else [])
    assert (small_dataset / "sweeps").is_dir() and not (out / "sweeps").exists()
    return out


def _keyframe_only(frame, fused):
    ref = fuse(frame, cameras=CHANNELS, sweeps=1)
    np.testing.assert_array_equal(fused.coords, ref.coords)
    np.testing.assert_array_equal(fused.feats[:, :-1], ref.feats)  # the same points, colours, flag
    assert (fused.feats[:, -1] == 0).all()  # time lag 0: only the keyframe's sweep


def test_the_real_keyframe_without_previous_sweeps_is_predicted_and_said_once(real_nuscenes_root, three_sweep_checkpoint):
    said = []
    p = Predictor(three_sweep_checkpoint, notify=said.append)
    ds = NuScenes(real_nuscenes_root)
    tok = ds.sample_tokens("scene-0061")[0]
    for _ in range(2):
        frame = ds.frame(tok)
        pred = p.predict(frame)
        assert pred.labels.shape == (200, 200, 16) and len(pred.fused) > 0
        _keyframe_only(frame, pred.fused)
    assert len(said) == 1 and p.short_sweep_frames == 2
    assert "0 of the 2 previous LiDAR sweeps" in said[0] and "scene-0061" in said[0]


def test_sweep_files_absent_from_the_dataset_end_the_chain_instead_of_failing(small_dataset, without_sweeps,
                                                                            three_sweep_checkpoint):
    said = []
    p = Predictor(three_sweep_checkpoint, notify=said.append)
    ds = NuScenes(without_sweeps)
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].token)[1])
    assert len(NuScenes(small_dataset).sweeps(frame.sample_token, 2)) == 2  # the full copy has both sweeps
    pred = p.predict(frame)
    _keyframe_only(frame, pred.fused)
    assert len(said) == 1 and "0 of the 2" in said[0]


def test_eval_of_a_multi_sweep_checkpoint_without_sweeps_says_it_once(without_sweeps, three_sweep_checkpoint):
    from occmodel.cli import app

    r = CliRunner().invoke(app, ["eval", "--checkpoint", str(three_sweep_checkpoint), "--data", str(without_sweeps),
                                 "--split", "train", "--limit", "3"])
    assert r.exit_code == 0, r.output
    assert r.output.count("previous LiDAR sweeps this model takes") == 1, r.output
    assert "3 frames scored" in r.output
