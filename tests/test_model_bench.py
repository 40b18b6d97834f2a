"""The model benchmark runs end to end and its dense twin mirrors the sparse layer list."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from occmodel import checkpoint as ckpt
from occmodel.bench.model import DenseTwin, format_report, run_model_bench
from occmodel.network import ModelConfig, OccupancyNet

TINY = dict(enc_channels=[4, 8, 8], sem_channels=[4, 8, 8])


def test_dense_twin_has_the_same_layers_and_output_grid():
    cfg = ModelConfig(**TINY)
    twin, net = DenseTwin(cfg).eval(), OccupancyNet(cfg)
    conv_sparse = sum(1 for n, p in net.named_parameters() if p.dim() == 3)  # sparse conv weights (K, Cin, Cout)
    conv_dense = sum(1 for m in twin.modules() if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d)))
    assert conv_dense == conv_sparse
    with torch.inference_mode():
        y = twin(torch.zeros(1, 4, 200, 200, 16))
    assert y.shape == (1, 18, 200, 200, 16)


@pytest.fixture()
def tiny_data(small_dataset):
    """The suite's shared small synthetic dataset (tests/conftest.py), generated once per session."""
    return small_dataset


def test_model_bench_reports_every_figure(tiny_data, tmp_path):
    torch.manual_seed(0)
    net = OccupancyNet(ModelConfig(**TINY)).eval()
    path = ckpt.save(tmp_path / "m.safetensors", net, np.ones(18))
    res = run_model_bench(tiny_data, path, devices=["cpu"], repeats=2, dense=False, frames=2)
    r = res["results"][0]
    assert r["batch1"]["total"] > 0 and r["batch1"]["peak_mb"] >= 0 and r["batch6"]["per_frame_ms"] > 0
    assert len(r["sizes"]) == 5 and r["sizes"][0]["voxels"] < r["sizes"][-1]["voxels"]
    text = format_report(res)
    assert "| cpu | 1 |" in text and "| cpu | 6 |" in text
