"""Every sparse conv layer equals its dense torch counterpart (float64), read at the layer's output sites,
and produces exactly the coordinate set that the dense arithmetic implies, on every backend: the
reference per-offset loop, the table backend with its CPU settings, with every map split into GEMM
offsets + pairs in many small chunks, with offset-grouped transposed convs, and with
the CUDA settings (one GEMM over all offsets)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as TF

from occmodel.sparse import SparseTensor
from occmodel.sparse import functional as spf
from occmodel.sparse import nn as spnn
from occmodel.sparse.backend import CUDA_SETTINGS, ReferenceBackend, TableBackend, TableSettings, use_backend

# split_elems=0 and a tiny chunk: every map runs half-filled offsets as pairs, the rest in many GEMM chunks
SPLIT = TableSettings(fill=0.5, pair_macs=0, split_elems=0, chunk_bytes=256)
# ... and every transposed conv onto a target grouped by offset
GROUPED = TableSettings(fill=0.5, pair_macs=0, split_elems=0, chunk_bytes=256, up_waste=2.0)
BACKENDS = {
    "reference": ReferenceBackend(),
    "table-cpu": TableBackend(),
    "table-split": TableBackend(cpu=SPLIT),
    "table-grouped": TableBackend(cpu=GROUPED),
    "table-cuda-settings": TableBackend(cpu=CUDA_SETTINGS),
}


@pytest.fixture(params=list(BACKENDS), autouse=True)
def backend(request):
    with use_backend(BACKENDS[request.param]) as be:
        yield be

SHAPE = (16, 16, 8)  # finest grid; divisible by every stride used below


def random_sparse(batch, channels, stride, density, seed, shape=SHAPE):
    """A random SparseTensor at ``stride`` plus its dense (B,C,X/sx,Y/sy,Z/sz) twin (float64)."""
    g = torch.Generator().manual_seed(seed)
    cells = [n // s for n, s in zip(shape, stride)]
    mask = torch.rand((batch, *cells), generator=g) < density
    dense = torch.randn((batch, channels, *cells), generator=g, dtype=torch.float64) * mask[:, None]
    idx = mask.nonzero()
    coords = idx.clone()
    coords[:, 1:] *= torch.tensor(stride)
    feats = dense.permute(0, 2, 3, 4, 1)[mask]
    # shuffle rows: nothing may depend on the row order
    perm = torch.randperm(idx.shape[0], generator=g)
    return SparseTensor(coords[perm], feats[perm], stride, batch_size=batch), dense, mask


def read_at(dense, coords, stride):
    """Rows of a dense (B,C,...) grid at sparse coords (finest units) of tensor stride ``stride``."""
    c = coords[:, 1:] // torch.tensor(stride)
    return dense[coords[:, 0], :, c[:, 0], c[:, 1], c[:, 2]]


def rel_err(a, b):
    a, b = a.detach(), b.detach()
    return float((a - b).norm() / b.norm().clamp_min(1e-300))


def key_set(coords):
    return set(map(tuple, coords.tolist()))


CASES = [
    # (batch, density, input stride, conv stride)
    (1, 0.05, (1, 1, 1), (2, 2, 2)),
    (3, 0.3, (1, 1, 1), (2, 2, 1)),
    (1, 0.8, (2, 2, 1), (2, 2, 2)),
    (3, 0.15, (2, 2, 2), (2, 1, 2)),
]


@pytest.mark.parametrize("batch,density,stride,_", CASES)
@pytest.mark.parametrize("kernel", [3, 1])
def test_subm_matches_dense_conv3d(batch, density, stride, _, kernel):
    torch.manual_seed(0)
    x, dense, mask = random_sparse(batch, 4, stride, density, seed=batch * 100 + kernel)
    m = spnn.SubMConv3d(4, 5, kernel_size=kernel, bias=True).double()
    y = m(x)
    w, b = m.dense_weight()
    ref = TF.conv3d(dense, w, b, padding=kernel // 2)
    assert y.coords is x.coords and y.stride == stride
    assert rel_err(y.feats, read_at(ref, y.coords, stride)) < 1e-10


@pytest.mark.parametrize("batch,density,stride,st", CASES)
def test_conv3d_matches_dense_strided_conv(batch, density, stride, st):
    torch.manual_seed(1)
    x, dense, mask = random_sparse(batch, 3, stride, density, seed=7 + batch)
    m = spnn.Conv3d(3, 6, kernel_size=2, stride=st, bias=True).double()
    y = m(x)
    w, b = m.dense_weight()
    assert w.shape[2:] == tuple(2 if s > 1 else 1 for s in st)  # kernel (2,2,1) for stride (2,2,1)
    ref = TF.conv3d(dense, w, b, stride=st)
    out_stride = tuple(a * b for a, b in zip(stride, st))
    assert y.stride == out_stride
    # output sites = cells of the coarse grid covering at least one input site
    occupied = TF.max_pool3d(mask[:, None].double(), kernel_size=st, stride=st)[:, 0] > 0
    expect = occupied.nonzero()
    expect[:, 1:] *= torch.tensor(out_stride)
    assert key_set(y.coords) == key_set(expect) and len(y) == len(expect)
    assert rel_err(y.feats, read_at(ref, y.coords, out_stride)) < 1e-10


@pytest.mark.parametrize("batch,density,stride,st", [(1, 0.1, (2, 2, 2), (2, 2, 2)), (3, 0.4, (4, 4, 2), (2, 2, 1)),
                                                      (1, 0.9, (8, 8, 4), (2, 2, 2))])
def test_generative_transpose_creates_all_children(batch, density, stride, st):
    torch.manual_seed(2)
    x, dense, mask = random_sparse(batch, 4, stride, density, seed=11 + batch)
    m = spnn.GenerativeConvTranspose3d(4, 3, kernel_size=2, stride=st, bias=True).double()
    y = m(x)
    out_stride = tuple(a // b for a, b in zip(stride, st))
    assert y.stride == out_stride
    # exactly the children of the input sites: the finer cells whose parent cell is active
    up = mask.repeat_interleave(st[0], 1).repeat_interleave(st[1], 2).repeat_interleave(st[2], 3)
    expect = up.nonzero()
    expect[:, 1:] *= torch.tensor(out_stride)
    assert len(y) == len(x) * st[0] * st[1] * st[2]
    assert key_set(y.coords) == key_set(expect)
    w, b = m.dense_weight()
    ref = TF.conv_transpose3d(dense, w, b, stride=st)
    assert rel_err(y.feats, read_at(ref, y.coords, out_stride)) < 1e-10


@pytest.mark.parametrize("batch,density,st", [(1, 0.3, (2, 2, 2)), (3, 0.5, (2, 2, 1))])
def test_transpose_onto_target_matches_dense(batch, density, st):
    torch.manual_seed(3)
    fine, _, _ = random_sparse(batch, 2, (1, 1, 1), density, seed=21 + batch)
    down = spnn.Conv3d(2, 4, 2, stride=st).double()(fine)
    # drop some coarse sites so that some targets have no parent (they must get the bias only)
    coarse = spnn.Prune()(down, torch.arange(len(down)) % 3 != 0)
    m = spnn.ConvTranspose3d(4, 3, kernel_size=2, stride=st, bias=True).double()
    y = m(coarse, fine)
    assert y.coords is fine.coords and y.stride == (1, 1, 1)
    w, b = m.dense_weight()
    ref = TF.conv_transpose3d(coarse.to_dense(SHAPE), w, b, stride=st)
    assert rel_err(y.feats, read_at(ref, y.coords, (1, 1, 1))) < 1e-10
    # the same with plain (M,4) target coordinates
    y2 = m(coarse, fine.coords.clone())
    assert torch.equal(y2.feats, y.feats)


def test_from_dense_to_dense_round_trip():
    x, dense, mask = random_sparse(3, 2, (2, 2, 1), 0.3, seed=5)
    assert torch.equal(x.to_dense(SHAPE), dense)
    y = spf.from_dense(dense, stride=(2, 2, 1))
    assert key_set(y.coords) == key_set(x.coords) and y.batch_size == 3
    assert torch.equal(y.to_dense(SHAPE), dense)
