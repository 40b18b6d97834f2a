"""Dispatch budgets and host syncs: what a forward pass costs in aten calls, counted with a
TorchDispatchMode, and that nothing outside coordinate / kernel-map building reads values back to the
host (on CUDA: torch.cuda.set_sync_debug_mode("error"))."""

from __future__ import annotations

import collections

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from occmodel.bench.engine import lidar_like_coords
from occmodel.sparse import SparseTensor
from occmodel.sparse import kmap as spk
from occmodel.sparse import nn as spnn

# ops that read a tensor's values back to the host (a device sync on CUDA)
# (under inference_mode `.item()` / `int(t)` arrive as aten.item, otherwise as aten._local_scalar_dense)
SYNC_OPS = {"aten._local_scalar_dense", "aten.item", "aten.nonzero", "aten._unique2", "aten.unique_dim", "aten.masked_select",
            "aten.equal", "aten.unique_consecutive"}


class Counter(TorchDispatchMode):
    """Counts aten calls, and separately the host-reading ones made outside kernel-map building."""

    def __init__(self):
        super().__init__()
        self.calls = collections.Counter()
        self.syncs_outside = collections.Counter()

    @property
    def total(self) -> int:
        return sum(self.calls.values())

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func.overloadpacket)
        self.calls[name] += 1
        if name in SYNC_OPS and not spk.is_building():
            self.syncs_outside[name] += 1
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("grad", [False, True], ids=["inference", "training"])
def test_one_subm_forward_with_a_cached_map_makes_at_most_8_aten_calls(grad):
    # a map of the bundled network's size (the real keyframe: 844 input voxels, <= 8,300 per map): its
    # gathered columns fit one GEMM chunk (CPU_SETTINGS.chunk_bytes; each further chunk costs 5 calls)
    coords = lidar_like_coords(2000)
    x = SparseTensor(coords, torch.randn(len(coords), 32, requires_grad=grad))
    m = spnn.SubMConv3d(32, 32, 3)
    with torch.set_grad_enabled(grad):
        m(x)  # builds and caches the kernel map and its plan
        with Counter() as c:
            y = m(x)
    assert c.total <= 8, c.calls
    assert y.feats.shape == (len(coords), 32)


def test_predict_on_the_real_keyframe_reads_nothing_back_outside_map_building(real_frame):
    # the CPU settings (the default here) split large maps into 2 MB GEMM chunks for speed: each chunk is a
    # few slice/view calls more (2,918 calls for the bundled 360-degree model, 981 for the front-only one);
    # the dispatch budget is what a GPU launches, counted with the CUDA settings below
    from occmodel.model.predictor import Predictor

    p = Predictor()
    p.predict(real_frame)
    with Counter() as c:
        pred = p.predict(real_frame)
    assert (pred.labels != 17).sum() > 100  # it predicted something
    assert not c.syncs_outside, c.syncs_outside


def test_predict_with_the_gpu_plan_makes_at_most_1000_aten_calls(real_frame):
    # what a GPU would launch: the CUDA settings (one GEMM per map, no chunks, no host read of the plan)
    # run here on CPU tensors; the CPU settings chunk large maps (5-7 calls per 2 MB chunk) for speed
    from occmodel.model.predictor import Predictor
    from occmodel.sparse.backend import CUDA_SETTINGS, TableBackend, use_backend

    p = Predictor()
    frame = real_frame
    with use_backend(TableBackend(cpu=CUDA_SETTINGS)):
        p.predict(frame)
        with Counter() as c:
            pred = p.predict(frame)
    assert (pred.labels != 17).sum() > 100
    assert c.total <= 1000, c.calls.most_common(15)  # 4,240 with the per-offset loop (5,278 for the 360-degree model)
    assert not c.syncs_outside, c.syncs_outside


def _synthetic_input(n=600, seed=0, device="cpu", channels=4):
    g = torch.Generator().manual_seed(seed)
    cells = torch.unique(torch.stack([torch.randint(60, 140, (n,), generator=g), torch.randint(60, 140, (n,), generator=g),
                                      torch.randint(0, 8, (n,), generator=g)], 1), dim=0)
    coords = torch.cat([torch.zeros(len(cells), 1, dtype=torch.long), cells], 1)
    feats = torch.randn(len(coords), channels, generator=g)
    return SparseTensor(coords.to(device), feats.to(device), batch_size=1)


def test_the_bundled_network_forward_reads_nothing_back_outside_map_building():
    from occmodel.model import checkpoint as ckpt

    model, _ = ckpt.load(None, "cpu")
    x = _synthetic_input(channels=model.cfg.input_channels)
    with torch.inference_mode(), Counter() as c:
        out = model(x)
    assert len(out.completed) > 0
    # map building does read back (sizes of new sets) ...
    assert c.calls["aten._local_scalar_dense"] + c.calls["aten.item"] + c.calls["aten.nonzero"] > 0
    assert not c.syncs_outside, c.syncs_outside  # ... and nothing else does


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (torch.cuda.set_sync_debug_mode)")
def test_cuda_forward_has_no_syncs_outside_map_building():
    from occmodel.model import checkpoint as ckpt

    model, _ = ckpt.load(None, "cuda")
    x = _synthetic_input(device="cuda", channels=model.cfg.input_channels)
    with torch.inference_mode():
        model(x)  # warm-up (lazy CUDA initialisation syncs)
        x = _synthetic_input(device="cuda", channels=model.cfg.input_channels)
        torch.cuda.synchronize()
        prev = torch.cuda.get_sync_debug_mode()
        torch.cuda.set_sync_debug_mode("error")
        try:
            out = model(x)  # kernel-map building suspends the mode; anything else that syncs raises
        finally:
            torch.cuda.set_sync_debug_mode(prev)
    assert np.isfinite(out.semantic_logits.float().cpu().numpy()).all()
