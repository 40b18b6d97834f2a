"""Folding BatchNorm into the convolution before it (occmodel.sparse.fold) changes no output: each
folded layer against the unfolded conv + BatchNorm it replaces (float64), and the bundled network's
inference copy against the trained network, level by level."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from occmodel.model import checkpoint as ckpt
from occmodel.sparse import SparseTensor
from occmodel.sparse import nn as spnn
from occmodel.sparse.fold import fold_sequential


def _trained_bn(c: int, seed: int) -> spnn.BatchNorm:
    """A BatchNorm with running statistics and an affine part far from the identity."""
    g = torch.Generator().manual_seed(seed)
    bn = spnn.BatchNorm(c).double()
    with torch.no_grad():
        bn.running_mean.copy_(torch.randn(c, generator=g, dtype=torch.float64))
        bn.running_var.copy_(torch.rand(c, generator=g, dtype=torch.float64) * 3 + 0.05)
        bn.weight.copy_(torch.randn(c, generator=g, dtype=torch.float64))
        bn.bias.copy_(torch.randn(c, generator=g, dtype=torch.float64))
    return bn.eval()


def _sites(n: int, stride=(1, 1, 1), seed=0) -> SparseTensor:
    rng = np.random.default_rng(seed)
    cells = np.unique(np.stack([rng.integers(0, 12, n), rng.integers(0, 12, n), rng.integers(0, 4, n)], 1), axis=0)
    coords = np.concatenate([np.zeros((len(cells), 1), np.int64), cells * np.array(stride)], 1)
    feats = torch.from_numpy(rng.normal(size=(len(cells), 6)))
    return SparseTensor(torch.from_numpy(coords), feats, stride=stride)


LAYERS = {
    "subm3": (lambda: spnn.SubMConv3d(6, 5, 3), (1, 1, 1)),
    "subm1+bias": (lambda: spnn.SubMConv3d(6, 5, 1, bias=True), (1, 1, 1)),
    "down": (lambda: spnn.Conv3d(6, 5, 2, stride=2), (1, 1, 1)),
    "generative": (lambda: spnn.GenerativeConvTranspose3d(6, 5, 2, stride=2), (2, 2, 2)),
}


@pytest.mark.parametrize("name", list(LAYERS))
def test_a_folded_layer_gives_what_conv_then_batchnorm_give(name):
    make, stride = LAYERS[name]
    torch.manual_seed(1)
    conv = make().double()
    seq = torch.nn.Sequential(conv, _trained_bn(5, 2), spnn.ReLU()).eval()
    x = _sites(150, stride)
    with torch.no_grad():
        want = seq(x)
        folded = copy.deepcopy(seq)
        assert fold_sequential(folded) == 1
        got = folded(x)
    assert not any(isinstance(m, spnn.BatchNorm) for m in folded.modules())
    assert torch.equal(got.coords, want.coords)
    assert (want.feats > 0).any() and (want.feats == 0).any()  # the ReLU clips some, passes others
    assert torch.allclose(got.feats, want.feats, rtol=1e-10, atol=1e-10)


def test_the_bundled_network_s_inference_copy_predicts_what_it_was_trained_to():
    model, _ = ckpt.load(None)
    model = model.double()
    net = model.for_inference()
    assert not any(isinstance(m, spnn.BatchNorm) for m in net.modules())  # every BatchNorm folded
    assert any(isinstance(m, spnn.BatchNorm) for m in model.modules())  # the trained one left as it was
    # a scan-like input: ground plus a few objects, with the checkpoint's input channels
    rng = np.random.default_rng(3)
    ground = np.stack(np.meshgrid(np.arange(60, 140), np.arange(60, 140), [3], indexing="ij"), -1).reshape(-1, 3)
    objects = rng.integers([80, 80, 4], [120, 120, 9], (600, 3))
    cells = np.unique(np.concatenate([ground, objects]), axis=0)
    coords = torch.from_numpy(np.concatenate([np.zeros((len(cells), 1), np.int64), cells], 1))
    feats = torch.from_numpy(rng.uniform(0, 1, (len(cells), model.cfg.input_channels)))
    x = SparseTensor(coords, feats)
    with torch.inference_mode():
        want = model(x)
        got = net(SparseTensor(coords, feats))
    assert len(want.completed) > len(cells) // 2  # the network completed something
    for a, b in zip(want.levels, got.levels):
        assert torch.equal(a.tensor.coords, b.tensor.coords) and torch.equal(a.kept, b.kept)
        assert torch.allclose(a.logits, b.logits, rtol=1e-9, atol=1e-9)
    assert torch.equal(want.completed.coords, got.completed.coords)
    assert torch.allclose(want.semantic_logits, got.semantic_logits, rtol=1e-9, atol=1e-9)



@pytest.mark.parametrize("rows", [1, 15, 16, 17, 1000])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_bias_and_channel_scaling_without_autograd_match_plain_broadcasts(rows, dtype):
    # functional's in-place row broadcasts (half precision: over wide views) against torch's own broadcast
    from occmodel.sparse import functional as spf

    g = torch.Generator().manual_seed(rows)
    feats = torch.randn(rows, 16, generator=g).to(dtype)
    bias, scale = torch.randn(16, generator=g).to(dtype), torch.randn(1, 16, generator=g).to(dtype)
    with torch.no_grad():
        got = spf._add_bias(feats.clone(), bias)
        x = SparseTensor(torch.stack([torch.zeros(rows, dtype=torch.long), torch.arange(rows),
                                      torch.zeros(rows, dtype=torch.long), torch.zeros(rows, dtype=torch.long)], 1), feats)
        scaled = spf.broadcast_mul(x, scale).feats
    assert torch.equal(got, feats + bias)  # the same elementwise sums, bit for bit
    assert torch.equal(scaled, feats * scale)
    assert torch.equal(x.feats, feats)  # the input's features are left as they were
