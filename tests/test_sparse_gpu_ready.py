"""What a GPU run (or a CPU run on a GPU node) needs from the engine, checked on CPU: the autocast dtype
on torch 2.1-2.3, no CUDA context from CPU work, a per-sample mean that does not depend on row order,
a bounded constant cache, and functional reaching kernels and map builders only through the backend."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from occmodel.sparse import SparseTensor
from occmodel.sparse import functional as spf
from occmodel.sparse import kmap as spk
from occmodel.sparse import nn as spnn
from occmodel.sparse.backend import TableBackend, TableSettings, use_backend
from occmodel.sparse.backend.precision import autocast_dtype


def _scene(n=3000, c=8, batch=1, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    flat = torch.randperm(batch * 40 * 40 * 8, generator=g)[:n]
    b, r = flat // (40 * 40 * 8), flat % (40 * 40 * 8)
    coords = torch.stack([b, r // 320, (r // 8) % 40, r % 8], 1)
    return SparseTensor(coords, torch.randn(len(coords), c, generator=g, dtype=dtype), batch_size=batch)


# --- autocast on torch 2.1-2.3 --------------------------------------------------------------------
def _pre_24_torch(mp):
    """torch as it was before 2.4: no get_autocast_dtype, is_autocast_enabled() takes no device (CUDA).
    (torch.autocast itself needs the new functions on this torch: it gets them back while it runs.)"""
    new_enabled, new_dtype, real_autocast = torch.is_autocast_enabled, torch.get_autocast_dtype, torch.autocast

    def is_autocast_enabled():  # a device argument raises TypeError, as it did
        return new_enabled("cuda")

    class autocast:
        def __init__(self, *a, **k):
            self.args = a, k

        def _real(self, fn):
            old = torch.is_autocast_enabled
            torch.is_autocast_enabled, torch.get_autocast_dtype = new_enabled, new_dtype
            try:
                return fn()
            finally:
                torch.is_autocast_enabled = old
                del torch.get_autocast_dtype

        def __enter__(self):
            self.ctx = self._real(lambda: real_autocast(*self.args[0], **self.args[1]))
            return self._real(self.ctx.__enter__)

        def __exit__(self, *exc):
            return self._real(lambda: self.ctx.__exit__(*exc))

    mp.delattr(torch, "get_autocast_dtype")
    mp.setattr(torch, "is_autocast_enabled", is_autocast_enabled)
    mp.setattr(torch, "autocast", autocast)
    mp.setattr(torch, "is_autocast_cpu_enabled", lambda: new_enabled("cpu"), raising=False)
    mp.setattr(torch, "get_autocast_cpu_dtype", lambda: new_dtype("cpu"), raising=False)
    mp.setattr(torch, "get_autocast_gpu_dtype", lambda: new_dtype("cuda"), raising=False)


def test_sparse_convs_run_under_autocast_and_without_on_torch_before_2_4(monkeypatch):
    x = _scene(c=16)
    m = spnn.SubMConv3d(16, 16, 3)
    down = spnn.Conv3d(16, 8, 2, stride=2)
    with torch.no_grad():
        plain = m(x).feats
        with torch.autocast("cpu", dtype=torch.bfloat16):
            auto = m(x).feats
    assert auto.dtype == torch.float32 and not torch.equal(auto, plain)  # computed in bf16
    with monkeypatch.context() as mp:
        _pre_24_torch(mp)
        assert autocast_dtype("cpu") is None and autocast_dtype("cuda") is None
        with torch.no_grad():
            assert torch.equal(m(x).feats, plain)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with monkeypatch.context() as mp:
            _pre_24_torch(mp)
            assert autocast_dtype("cpu") == torch.bfloat16
            with torch.no_grad():
                assert torch.equal(m(x).feats, auto)  # computed in bf16, as on newer torch
            f = x.feats.clone().requires_grad_(True)
            y = down(m(x.replace(f)))
            y.feats.float().sum().backward()
    assert f.grad is not None and torch.isfinite(f.grad).all()


# --- no CUDA context from CPU work ------------------------------------------------------------------
@pytest.fixture
def gpu_node(monkeypatch):
    """torch.cuda says a GPU is there; every probe that would initialise a context records its call."""
    if torch.cuda.is_initialized():
        pytest.skip("CUDA is initialised in this process already")
    calls = []
    monkeypatch.setattr(spk, "_CUDA", None, raising=False)  # an engine that caches the answer asks again
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    for name in ("_lazy_init", "init", "get_sync_debug_mode", "set_sync_debug_mode", "synchronize", "current_device",
                 "set_device", "current_stream", "get_device_name", "mem_get_info"):
        def probe(*a, _name=name, **k):
            calls.append(_name)
            raise RuntimeError(f"torch.cuda.{_name} called by a CPU run")

        monkeypatch.setattr(torch.cuda, name, probe)
    yield calls
    assert not torch.cuda.is_initialized()


def test_a_cpu_network_on_a_gpu_node_touches_no_cuda_state(gpu_node):
    from occmodel.model.network import ModelConfig, OccupancyNet

    torch.manual_seed(0)
    net = OccupancyNet(ModelConfig(enc_channels=[8, 16, 16], sem_channels=[8, 16, 32]))
    x = _scene(n=600, c=4, batch=2)
    net.train()
    out = net(x, target_coords=x.coords)
    (out.semantic_logits.sum() + sum(lv.logits.sum() for lv in out.levels)).backward()
    with torch.inference_mode():
        net.eval().for_inference()(x)
    assert gpu_node == []


def test_a_cpu_predict_of_the_bundled_model_on_a_gpu_node_touches_no_cuda_state(gpu_node):
    from occmodel.model.fusion import FusedInput
    from occmodel.model.predictor import Predictor

    p = Predictor(device="cpu")
    rng = np.random.default_rng(0)
    ijk = np.unique(np.stack([rng.integers(80, 120, 4000), rng.integers(80, 120, 4000), rng.integers(0, 6, 4000)], 1),
                    axis=0)
    feats = rng.standard_normal((len(ijk), p.model.cfg.input_channels)).astype(np.float32)
    pred = p.predict_fused(FusedInput(ijk.astype(np.int64), feats, np.zeros((len(ijk), 3), np.uint8), len(ijk)))
    assert pred.labels.shape == (200, 200, 16)
    assert gpu_node == []


# --- per-sample mean ----------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_batched_global_avg_pool_is_the_per_sample_mean_and_ignores_row_order(dtype):
    x = _scene(n=20_000, c=16, batch=3, seed=1, dtype=dtype)
    x = x.replace(x.feats * 100 + 3)  # large values: an order-dependent float sum shows in the low bits
    keep = x.coords[:, 0] != 1  # sample 1 has no sites
    x = SparseTensor(x.coords[keep], x.feats[keep], batch_size=4)
    got = spf.global_avg_pool(x)
    want = torch.zeros(4, 16, dtype=torch.float64)
    for b in range(4):
        rows = x.feats[x.coords[:, 0] == b].double()
        if len(rows):
            want[b] = rows.mean(0)
    assert got.dtype == dtype and got.shape == (4, 16)
    tol = 1e-5 if dtype == torch.float32 else 1e-2
    torch.testing.assert_close(got.double(), want, rtol=tol, atol=tol)
    assert torch.equal(got[1], torch.zeros(16, dtype=dtype))
    for seed in range(3):
        perm = torch.randperm(len(x), generator=torch.Generator().manual_seed(seed))
        y = SparseTensor(x.coords[perm], x.feats[perm], batch_size=4)
        assert torch.equal(spf.global_avg_pool(y), got)


def test_global_avg_pool_of_an_empty_tensor_without_samples():
    x = SparseTensor(torch.zeros((0, 4), dtype=torch.long), torch.zeros((0, 5)))
    assert x.batch_size == 0 and spf.global_avg_pool(x).shape == (0, 5)


def test_batched_global_avg_pool_gradient():
    x = _scene(n=200, c=3, batch=2, seed=2, dtype=torch.float64)
    f = x.feats.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: spf.global_avg_pool(x.replace(t)), (f,))


# --- constant cache ---------------------------------------------------------------------------------
def test_the_constant_cache_stays_bounded_and_keeps_recent_entries(monkeypatch):
    monkeypatch.setattr(spk, "CONST_MAX", 64)
    for i in range(500):
        spk.const((i, i + 1, 7), "cpu")
    assert len(spk._CONST) <= 64
    t = spk.const((499, 500, 7), "cpu")
    assert spk.const((499, 500, 7), "cpu") is t and t.tolist() == [499, 500, 7]


# --- the seam -----------------------------------------------------------------------------------
class Recording(TableBackend):
    def __init__(self):
        super().__init__(cpu=TableSettings())
        self.calls = set()

    def __getattribute__(self, name):
        attr = object.__getattribute__(self, name)
        if callable(attr) and not name.startswith("_") and name not in ("settings",):
            object.__getattribute__(self, "calls").add(name)
        return attr


def test_functional_reaches_map_builders_and_kernels_only_through_the_backend():
    for name in ("CoordIndex", "union", "dilate_coords", "build_subm", "_rows_op"):
        assert not hasattr(spf, name), name
    be = Recording()
    with use_backend(be), torch.no_grad():
        x = _scene(n=800, c=8, batch=2, dtype=torch.bfloat16)
        h = spnn.SubMConv3d(8, 8, 3, bias=True).to(torch.bfloat16)(x)
        d = spnn.Conv3d(8, 8, 2, stride=2).to(torch.bfloat16)(h)
        spnn.ConvTranspose3d(8, 8, 2, stride=2).to(torch.bfloat16)(d, h)
        g = spnn.GenerativeConvTranspose3d(8, 8, 2, stride=2).to(torch.bfloat16)(d)
        spf.add(g, h)
        spf.dilate(d, bounds=(40, 40, 8))
        spf.target_lookup(d, x.coords)
        spnn.SqueezeExcite(8, reduction=4).to(torch.bfloat16)(h)
        one = SparseTensor(x.coords[x.coords[:, 0] == 0], x.feats[x.coords[:, 0] == 0])
        spf.broadcast_mul(one, torch.ones(1, 8, dtype=torch.bfloat16))
    assert {"coord_index", "subm_map", "down_map", "generative_map", "union", "dilate", "contains", "batch_segments",
            "subm_conv", "down_conv", "up_conv", "add_row_", "mul_row_", "segment_sums"} <= be.calls
