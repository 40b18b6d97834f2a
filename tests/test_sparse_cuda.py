"""The engine on CUDA (skipped without a GPU; `occmodel bench gpu` runs it): every layer and its
gradients against dense conv3d on the CPU (float64) on both backends, bf16 autocast, and the bundled
checkpoint against its own CPU predictions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as TF

from occmodel.sparse import functional as spf
from occmodel.sparse import nn as spnn
from occmodel.sparse.backend import ReferenceBackend, TableBackend, use_backend

from test_sparse_layers import SHAPE, random_sparse, read_at, rel_err  # noqa: E402  (tests/ is on sys.path)

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes-real"
BACKENDS = {"table": TableBackend(), "reference": ReferenceBackend()}


def _layers():
    torch.manual_seed(0)
    return [
        ("subm3", spnn.SubMConv3d(4, 5, 3, bias=True), (1, 1, 1), lambda w, b, d: TF.conv3d(d, w, b, padding=1)),
        ("down", spnn.Conv3d(4, 5, 2, stride=2, bias=True), (1, 1, 1), lambda w, b, d: TF.conv3d(d, w, b, stride=2)),
        ("generative", spnn.GenerativeConvTranspose3d(4, 5, 2, stride=2, bias=True), (2, 2, 2),
         lambda w, b, d: TF.conv_transpose3d(d, w, b, stride=2)),
    ]


@pytest.mark.parametrize("backend", list(BACKENDS))
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)], ids=["fp64", "fp32"])
def test_layers_on_cuda_match_dense_conv_and_their_cpu_gradients(backend, dtype, tol):
    for name, m, stride, dense_fn in _layers():
        x, dense, _ = random_sparse(2, 4, stride, 0.3, seed=5)
        m = m.double()
        w, b = m.dense_weight()
        ref = dense_fn(w, b, dense)
        # gradients on the CPU with the reference loop: the oracle for the GPU's
        fc = x.feats.clone().requires_grad_(True)
        with use_backend(ReferenceBackend()):
            yc = m(x.replace(fc))
        yc.feats.square().sum().backward()
        gw_cpu, gf_cpu = m.weight.grad.clone(), fc.grad.clone()
        m.zero_grad()
        mg = m.to("cuda", dtype)
        xg = x.to("cuda")
        fg = xg.feats.to(dtype).requires_grad_(True)
        with use_backend(BACKENDS[backend]):
            y = mg(xg.replace(fg))
            (y.feats.double().square().sum()).backward()
        out_stride = y.stride
        assert rel_err(y.feats.double().cpu(), read_at(ref, y.coords.cpu(), out_stride)) < tol, name
        assert rel_err(fg.grad.double().cpu(), gf_cpu) < tol * 10, name
        assert rel_err(mg.weight.grad.double().cpu(), gw_cpu) < tol * 10, name


def test_transpose_onto_target_on_cuda_reuses_the_downsampling_map():
    fine, _, _ = random_sparse(2, 3, (1, 1, 1), 0.4, seed=6)
    fine = fine.to("cuda")
    down = spnn.Conv3d(3, 4, 2, stride=2).double().cuda()(fine)
    tr = spnn.ConvTranspose3d(4, 3, 2, stride=2, bias=True).double().cuda()
    y = tr(down, fine)
    w, b = tr.dense_weight()
    ref = TF.conv_transpose3d(down.to("cpu").to_dense(SHAPE), w.cpu(), b.cpu(), stride=2)
    assert rel_err(y.feats.cpu(), read_at(ref, y.coords.cpu(), (1, 1, 1))) < 1e-10
    assert fine.cache.builds["transpose"] == 0


def test_bf16_autocast_on_cuda():
    x, dense, _ = random_sparse(1, 16, (1, 1, 1), 0.3, seed=7)
    m = spnn.SubMConv3d(16, 16, 3).double()
    w, _ = m.dense_weight()
    ref = read_at(TF.conv3d(dense, w, padding=1), x.coords, (1, 1, 1))
    m = m.float().cuda()
    with torch.autocast("cuda", dtype=torch.bfloat16), torch.no_grad():
        y = m(x.to("cuda").replace(x.feats.float().cuda()))
    assert y.feats.dtype == torch.float32
    assert 1e-5 < rel_err(y.feats.double().cpu(), ref) < 2e-2


def test_union_dilate_prune_on_cuda_equal_cpu():
    x, _, _ = random_sparse(2, 3, (2, 2, 2), 0.2, seed=8)
    a = spf.dilate(x, (16, 16, 8))
    g = spf.dilate(x.to("cuda"), (16, 16, 8))
    assert torch.equal(g.coords.cpu(), a.coords) and torch.equal(g.feats.cpu(), a.feats)
    keep = torch.arange(len(a)) % 3 != 0
    assert torch.equal(spf.prune(g, keep.cuda()).coords.cpu(), spf.prune(a, keep).coords)


def test_bundled_checkpoint_on_cuda_predicts_what_it_predicts_on_cpu():
    from occmodel.data.nuscenes import NuScenes
    from occmodel.model.predictor import Predictor

    if not REAL.is_dir():
        pytest.skip("the real nuScenes keyframe is not here (../shared/data/nuscenes-real)")
    ds = NuScenes(REAL)
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].token)[0])
    cpu, gpu = Predictor(device="cpu").predict(frame), Predictor(device="cuda").predict(frame)
    occ = (cpu.labels != 17) | (gpu.labels != 17)
    # float32 on two devices: a logit near 0 may prune differently, so nearly all, not all, voxels agree
    assert occ.sum() > 100 and (cpu.labels[occ] == gpu.labels[occ]).mean() > 0.99
    np.testing.assert_allclose(gpu.levels[0].logits, cpu.levels[0].logits, rtol=1e-3, atol=1e-3)


def test_bf16_on_cuda_predicts_what_fp32_predicts_on_cpu():
    # --precision bf16 on the GPU against the float32 model on the CPU, on the real keyframe: the same
    # occupied voxels and labels but for near-ties (the CPU's own bf16 agrees to the same bounds:
    # tests/test_model_bundled.py)
    from occmodel.data.nuscenes import NuScenes
    from occmodel.model.predictor import Predictor

    if not REAL.is_dir():
        pytest.skip("the real nuScenes keyframe is not here (../shared/data/nuscenes-real)")
    ds = NuScenes(REAL)
    frame = ds.frame(ds.sample_tokens(ds.scenes[0].token)[0])
    a, b = Predictor(device="cpu").predict(frame), Predictor(device="cuda", precision="bf16").predict(frame)
    occ_a, occ_b = a.labels != 17, b.labels != 17
    assert occ_a.sum() > 100 and (occ_a & occ_b).sum() / (occ_a | occ_b).sum() >= 0.95
    both = occ_a & occ_b
    assert (a.labels[both] == b.labels[both]).mean() >= 0.93
