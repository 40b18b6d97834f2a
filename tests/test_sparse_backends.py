"""The table backend against the reference per-offset loop on a LiDAR-like scene large enough to split
its maps into GEMM offsets + pairs in many chunks; bf16 against dense conv3d; the backend seam; and the
bundled checkpoint predicting the same on both backends."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as TF

from occmodel.bench.engine import lidar_like_coords
from occmodel.sparse import SparseTensor
from occmodel.sparse import nn as spnn
from occmodel.sparse.backend import (
    CPU_SETTINGS,
    ReferenceBackend,
    TableBackend,
    TableSettings,
    get_backend,
    use_backend,
)

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes-real"


def _run_all_layers(coords, feats):
    """Forward + backward through every conv kind; returns outputs and all gradients (float64)."""
    torch.manual_seed(0)
    c = feats.shape[1]
    subm, down = spnn.SubMConv3d(c, c, 3).double(), spnn.Conv3d(c, c, 2, stride=2).double()
    gen, tr = spnn.GenerativeConvTranspose3d(c, c, 2, stride=2).double(), spnn.ConvTranspose3d(c, c, 2, stride=2).double()
    f = feats.clone().requires_grad_(True)
    x = SparseTensor(coords, f)
    h = subm(x)
    d = down(h)
    t = tr(d, h)  # back onto h's sites through the cached downsampling map
    g = gen(d)
    loss = (h.feats.square().sum() + d.feats.sin().sum() + (t.feats * h.feats).sum() + g.feats.square().sum())
    loss.backward()
    outs = [h.feats, d.feats, t.feats, g.feats]
    grads = [f.grad] + [p.grad for m in (subm, down, gen, tr) for p in m.parameters()]
    return [o.detach() for o in outs], grads


def test_table_backend_equals_reference_loop_on_a_lidar_scene():
    coords = lidar_like_coords(40_000)  # big enough to split: sparsely filled offsets run as pairs, GEMM in chunks
    assert len(coords) * 32 >= CPU_SETTINGS.split_elems and len(coords) * 32 * 32 > 2 * CPU_SETTINGS.pair_macs
    feats = torch.randn(len(coords), 32, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    with use_backend(ReferenceBackend()):
        ref_out, ref_grad = _run_all_layers(coords, feats)
    small_chunks = TableBackend(cpu=TableSettings(chunk_bytes=1 << 16))
    for be in (TableBackend(), small_chunks):
        with use_backend(be):
            out, grad = _run_all_layers(coords, feats)
        for a, b in zip(out + grad, ref_out + ref_grad):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_the_split_plan_really_uses_pairs_and_chunks():
    coords = lidar_like_coords(50_000)  # the benchmark's scene: a dense ground surface
    x = SparseTensor(coords, torch.randn(len(coords), 32))
    spnn.SubMConv3d(32, 32, 3)(x)
    kmap = next(v for k, v in x.cache._entries.items() if k[0] == "subm")
    plan = next(v for k, v in kmap.plans.items() if k != "counts")
    assert 1 < plan.kd < 27 and plan.pairs  # both halves in use
    assert len(plan.chunks(32 * 4)) > 1
    # the scene is a ground height field: the 9 offsets in the plane (dz = 0, k % 3 == 1) are 75-100 % filled,
    # the 18 above and below 3-5 %: the plane goes into the GEMM, the rest runs as pairs
    plane = {k for k in range(27) if k % 3 == 1}
    dense = set(range(27)) if plan.dense_ks is None else set(plan.dense_ks.tolist())
    assert plan.identity == 13 and 13 not in dense  # the centre is one plain matmul, not a gathered column
    assert dense | {13} == plane
    paired = [k for pr in plan.pairs for k in pr.ks.tolist()]
    assert sorted(paired) == sorted(set(range(27)) - plane)


def test_transposed_conv_onto_a_lidar_scene_runs_grouped_by_offset_and_equals_the_loop():
    from occmodel.sparse.backend.plans import ByOffset

    coords = lidar_like_coords(50_000)
    x = SparseTensor(coords, torch.randn(len(coords), 16, dtype=torch.float64))
    torch.manual_seed(0)
    down, tr = spnn.Conv3d(16, 16, 2, stride=2).double(), spnn.ConvTranspose3d(16, 16, 2, stride=2).double()
    with torch.no_grad():
        d = down(x)
        y = tr(d, x).feats
        with use_backend(ReferenceBackend()):
            ref = tr(d, x).feats
    kmap = next(v for k, v in x.cache._entries.items() if k[0] == "transpose")
    grouped = [v[1] for v in kmap.plans.values() if isinstance(v, tuple)]
    assert grouped and isinstance(grouped[0], ByOffset)  # not the all-children pick
    assert grouped[0].src.numel() < 0.8 * 8 * len(d)  # it multiplies fewer rows than the pick would
    torch.testing.assert_close(y, ref, rtol=1e-12, atol=1e-12)


def test_reused_buffers_serve_inference_mode_and_autograd_alike():
    # split plans gather into per-thread buffers; one made under inference_mode cannot be written outside it
    coords = lidar_like_coords(20_000)
    feats = torch.randn(len(coords), 32)
    m = spnn.SubMConv3d(32, 32, 3)
    with torch.inference_mode():
        a = m(SparseTensor(coords, feats)).feats.clone()
    f = feats.clone().requires_grad_(True)
    b = m(SparseTensor(coords, f)).feats
    b.sum().backward()
    with torch.inference_mode():
        c = m(SparseTensor(coords, feats)).feats.clone()
    assert torch.equal(a, b.detach()) and torch.equal(a, c)
    with use_backend(ReferenceBackend()):
        torch.testing.assert_close(m(SparseTensor(coords, feats)).feats.detach(), a, rtol=1e-5, atol=1e-5)
    assert f.grad is not None and torch.isfinite(f.grad).all()


@pytest.mark.parametrize("how", ["settings", "autocast"])
def test_bf16_matches_dense_conv_to_bf16_precision(how):
    g = torch.Generator().manual_seed(2)
    mask = torch.rand((1, 16, 16, 8), generator=g) < 0.3
    dense = torch.randn((1, 16, 16, 16, 8), generator=g, dtype=torch.float64) * mask[:, None]
    idx = mask.nonzero()
    x = SparseTensor(idx, dense.permute(0, 2, 3, 4, 1)[mask].float())
    m = spnn.SubMConv3d(16, 16, 3)
    w, _ = m.dense_weight()
    ref = TF.conv3d(dense, w.double(), padding=1)[idx[:, 0], :, idx[:, 1], idx[:, 2], idx[:, 3]]
    if how == "settings":
        with use_backend(TableBackend(cpu=TableSettings(dtype=torch.bfloat16))):
            y = m(x).feats.detach()
    else:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = m(x).feats.detach()
    assert y.dtype == torch.float32  # bf16 inside, the caller's dtype outside
    rel = float((y.double() - ref).norm() / ref.norm())
    assert 1e-5 < rel < 2e-2  # bf16 really was used (fp32 would be ~1e-7), and to bf16 precision


def test_use_backend_restores_the_previous_backend_on_error():
    before = get_backend()
    with pytest.raises(RuntimeError):
        with use_backend(ReferenceBackend()) as be:
            assert get_backend() is be
            raise RuntimeError("boom")
    assert get_backend() is before


@pytest.fixture(scope="module")
def frame(small_dataset_module):
    from occmodel.data.nuscenes import NuScenes

    root = REAL if REAL.is_dir() else small_dataset_module
    ds = NuScenes(root)
    return ds.frame(ds.sample_tokens(ds.scenes[0].token)[0])


@pytest.fixture(scope="module")
def small_dataset_module(tmp_path_factory):
    if REAL.is_dir():
        return None
    from occmodel.data.synth import generate

    return generate(tmp_path_factory.mktemp("synth") / "d", scenes=1, frames=1, seed=3, progress=False)


def test_bundled_checkpoint_predicts_the_same_on_both_backends(frame):
    from occmodel.model.predictor import Predictor

    p = Predictor()
    with use_backend(ReferenceBackend()):
        ref = p.predict(frame)
    new = p.predict(frame)
    assert (ref.labels != 17).sum() > 100  # a real prediction, not an empty grid
    assert np.array_equal(new.labels, ref.labels)
    assert len(new.levels) == len(ref.levels)
    for a, b in zip(new.levels, ref.levels):
        assert np.array_equal(a.coords, b.coords) and np.array_equal(a.kept, b.kept)
        np.testing.assert_allclose(a.logits, b.logits, rtol=1e-4, atol=1e-4)
