"""The speed study's switches: the defaults are the paper's network (old checkpoints load unchanged), the
named architectures build and run, the colour sample of the fusion stays within rounding of the exact
bilinear one, and ``bench model`` compares a checkpoint with a baseline in one run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from occmodel import BUNDLED_CHECKPOINT
from occmodel.model import checkpoint as ckpt
from occmodel.model.fusion import CHANNELS, bilinear_sample, sample_colours
from occmodel.model.network import ARCHS, ModelConfig, OccupancyNet
from occmodel.sparse import SparseTensor
from occmodel.sparse import nn as spnn


def _scan(n=400, channels=6, seed=0):
    rng = np.random.default_rng(seed)
    ijk = np.unique(np.stack([rng.integers(100, 130, n), rng.integers(90, 120, n), rng.integers(1, 7, n)], 1), axis=0)
    c = torch.from_numpy(np.concatenate([np.zeros((len(ijk), 1), np.int64), ijk], 1))
    return SparseTensor(c, torch.randn(len(c), channels, generator=torch.Generator().manual_seed(seed)), batch_size=1)


def test_the_defaults_are_the_paper_network_so_the_bundled_config_reads_unchanged():
    meta = json.loads(BUNDLED_CHECKPOINT.with_suffix(".json").read_text())
    old = {k: v for k, v in meta["model"].items() if k not in ("dec_fine_kernel", "sem_fine_kernel", "fine_se")}
    cfg = ModelConfig.from_dict(old)  # a checkpoint written before the switches existed
    assert (cfg.dec_fine_kernel, cfg.sem_fine_kernel, cfg.fine_se) == (3, 3, True)
    paper = ModelConfig.for_input(CHANNELS, 3, **ARCHS["paper"])
    net = OccupancyNet(paper)
    assert net.completion.dec[-1][0].kernel_size == (3, 3, 3) and net.semantic.stem[0].kernel_size == (3, 3, 3)
    assert sum(isinstance(m, spnn.SqueezeExcite) for m in net.completion.up[-1].modules()) == 1


@pytest.mark.parametrize("name", sorted(ARCHS))
def test_every_named_architecture_builds_runs_and_folds(name):
    torch.manual_seed(0)
    net = OccupancyNet(ModelConfig.for_input(CHANNELS, 3, **ARCHS[name])).eval()
    x = _scan()
    with torch.inference_mode():
        out = net(x)
        folded = net.for_inference()(x)
    assert out.semantic_logits.shape[1] == 18 and len(out.levels) == 3
    assert torch.equal(out.completed.coords, folded.completed.coords)
    torch.testing.assert_close(out.semantic_logits, folded.semantic_logits, atol=1e-3, rtol=1e-3)


def test_fine_switches_change_only_the_stride_1_layers():
    cfg = ModelConfig.for_input(CHANNELS, 3, dec_fine_kernel=1, sem_fine_kernel=1, fine_se=False)
    net = OccupancyNet(cfg)
    assert net.completion.dec[-1][0].kernel_size == (1, 1, 1) and net.completion.dec[0][0].kernel_size == (3, 3, 3)
    assert net.semantic.stem[0].kernel_size == (1, 1, 1) and net.semantic.dec[-1][0].kernel_size == (1, 1, 1)
    assert net.semantic.dec[0][0].kernel_size == (3, 3, 3)
    assert not any(isinstance(m, spnn.SqueezeExcite) for m in net.completion.up[-1].modules())
    assert any(isinstance(m, spnn.SqueezeExcite) for m in net.completion.up[0].modules())
    with pytest.raises(ValueError, match="dec_fine_kernel"):
        ModelConfig.for_input(CHANNELS, 3, dec_fine_kernel=5)


def test_a_checkpoint_of_another_fine_kernel_is_refused_with_the_tensor_named(tmp_path):
    net = OccupancyNet(ModelConfig.for_input(CHANNELS, 3, **ARCHS["fast"]))
    path = ckpt.save(tmp_path / "m.safetensors", net, np.ones(18))
    other = OccupancyNet(ModelConfig.for_input(CHANNELS, 3, **{**ARCHS["fast"], "sem_fine_kernel": 3}))
    with pytest.raises(ckpt.CheckpointError, match="shape mismatch"):
        ckpt.load_weights(other, path)
    model, _ = ckpt.load(path)  # its own config comes from its JSON
    assert model.cfg.sem_fine_kernel == ARCHS["fast"]["sem_fine_kernel"]


def test_remap_colour_sample_is_the_bilinear_sample_within_rounding():
    # a smooth image (a photo at half size is smooth on the scale of a pixel): the 1/32-pixel position
    # step and the integer output of cv2.remap stay within 0.5 + gradient/32 of the exact value
    yy, xx = np.mgrid[0:90, 0:160]
    image = np.stack([xx * 1.5, yy * 2.5, 128 + 60 * np.sin(xx / 9.0) * np.cos(yy / 7.0)], -1).clip(0, 255).astype(np.uint8)
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(-2, 162, 2000), rng.uniform(-2, 92, 2000)], 1)  # some outside: clamped alike
    exact, got = bilinear_sample(image, uv), sample_colours(image, uv)
    assert got.shape == exact.shape == (2000, 3) and got.dtype == np.float32
    assert np.abs(got - exact).max() <= 0.5 + 3.0 / 32 + 1e-3
    assert np.abs(got - exact).mean() < 0.3
    assert sample_colours(image, np.zeros((0, 2))).shape == (0, 3)


def test_model_bench_compares_with_a_baseline_in_the_same_run(small_dataset, tmp_path):
    from occmodel.bench.model import format_report, run_model_bench

    tiny = dict(enc_channels=[4, 8, 8], sem_channels=[4, 8, 8])
    torch.manual_seed(0)
    a = ckpt.save(tmp_path / "a.safetensors", OccupancyNet(ModelConfig.for_input(CHANNELS, 3, **tiny)).eval(), np.ones(18))
    b = ckpt.save(tmp_path / "b.safetensors", OccupancyNet(ModelConfig.for_input(
        CHANNELS, 3, **tiny, dec_fine_kernel=1, sem_fine_kernel=1)).eval(), np.ones(18))
    res = run_model_bench(small_dataset, b, devices=["cpu"], repeats=1, dense=False, frames=1, bf16=True, baseline=a)
    base = res["results"][0]["baseline"]
    assert set(base) == {"fp32", "bf16"} and set(base["fp32"]) == {"batch1", "all360"}
    assert base["fp32"]["all360"]["total"] > 0 and base["fp32"]["all360"]["peak_mb"] >= 0
    text = format_report(res)
    assert f"Against the baseline {a}" in text and "| cpu | 360 | fp32 |" in text and "| cpu | 360 | bf16 |" in text
    assert "| cpu | 360 | peak MB |" in text and text.startswith("Machine: ")
