"""The engine around the layers: gradients, determinism, edge cases, kernel-map caching, coordinate-set
algebra (union add, aligned cat, target lookup), pooling/SE/BN, and the sort-based index path."""

from __future__ import annotations

import pytest
import torch

from occmodel.sparse import SparseTensor
from occmodel.sparse import functional as spf
from occmodel.sparse import kmap as spk
from occmodel.sparse import nn as spnn
from occmodel.sparse.backend import ReferenceBackend, TableBackend, TableSettings, use_backend

GRAD_BACKENDS = {
    "reference": ReferenceBackend(),
    "table": TableBackend(),
    "table-split": TableBackend(cpu=TableSettings(fill=0.5, pair_macs=0, split_elems=0, chunk_bytes=64)),
    "table-grouped": TableBackend(cpu=TableSettings(fill=0.5, pair_macs=0, split_elems=0, chunk_bytes=64,
                                                    up_waste=2.0)),
}


def random_tensor(n_cells=60, channels=3, batch=2, shape=(8, 8, 4), stride=(1, 1, 1), seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    cells = [s // t for s, t in zip(shape, stride)]
    total = batch * cells[0] * cells[1] * cells[2]
    flat = torch.randperm(total, generator=g)[: min(n_cells, total)]
    b, r = flat // (total // batch), flat % (total // batch)
    x, y, z = r // (cells[1] * cells[2]), (r // cells[2]) % cells[1], r % cells[2]
    coords = torch.stack([b, x * stride[0], y * stride[1], z * stride[2]], 1)
    feats = torch.randn((coords.shape[0], channels), generator=g, dtype=dtype)
    return SparseTensor(coords, feats, stride, batch_size=batch)


def key_set(coords):
    return set(map(tuple, coords.tolist()))


# --- gradients ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "op,stride,k_vol",
    [
        (lambda x, w, b: spf.subm_conv3d(x, w, b, 3), (1, 1, 1), 27),
        (lambda x, w, b: spf.subm_conv3d(x, w, b, 1), (1, 1, 1), 1),
        (lambda x, w, b: spf.conv3d(x, w, b, (2, 2, 1)), (1, 1, 1), 4),
        (lambda x, w, b: spf.generative_conv_transpose3d(x, w, b, 2), (2, 2, 2), 8),
    ],
    ids=["subm3", "subm1", "down221", "generative"],
)
@pytest.mark.parametrize("backend", list(GRAD_BACKENDS))
def test_gradcheck_conv_functions(op, stride, k_vol, backend):
    x = random_tensor(40, 3, stride=stride, seed=3)
    f = x.feats.clone().requires_grad_(True)
    w = torch.randn(k_vol, 3, 2, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, dtype=torch.float64, requires_grad=True)
    with use_backend(GRAD_BACKENDS[backend]):
        assert torch.autograd.gradcheck(lambda f, w, b: op(x.replace(f), w, b).feats, (f, w, b))


@pytest.mark.parametrize("backend", list(GRAD_BACKENDS))
@pytest.mark.parametrize("onto_source", [False, True], ids=["pruned-coarse", "cached-down-map"])
def test_gradcheck_transpose_onto_target(backend, onto_source):
    fine = random_tensor(50, 3, seed=4)
    coarse = spnn.Conv3d(3, 3, 2, stride=2).double()(fine)
    if not onto_source:  # some fine sites lose their parent: a map of its own, built from the targets
        coarse = spf.prune(coarse, torch.arange(len(coarse)) % 2 == 0)
    w = torch.randn(8, 3, 2, dtype=torch.float64, requires_grad=True)
    f = coarse.feats.detach().clone().requires_grad_(True)
    with use_backend(GRAD_BACKENDS[backend]):
        assert torch.autograd.gradcheck(lambda f, w: spf.conv_transpose3d(coarse.replace(f), fine, w).feats, (f, w))
    assert fine.cache.builds["transpose"] == (0 if onto_source else 1)  # the downsampling's map is reused


def test_prune_and_union_add_gradients():
    a = random_tensor(30, 2, seed=5)
    b = random_tensor(30, 2, seed=6)
    fa = a.feats.clone().requires_grad_(True)
    fb = b.feats.clone().requires_grad_(True)
    keep = torch.arange(len(a)) % 3 != 0
    pa = spnn.Prune()(a.replace(fa), keep)
    s = spf.add(pa, b.replace(fb))
    weights = torch.randn_like(s.feats)
    (s.feats * weights).sum().backward()
    # each input row gets the weight of the output row holding its site; pruned rows get nothing
    row_of = {c: i for i, c in enumerate(map(tuple, s.coords.tolist()))}
    zero = torch.zeros(2, dtype=torch.float64)
    ga = torch.stack([weights[row_of[c]] if k else zero for c, k in zip(map(tuple, a.coords.tolist()), keep)])
    gb = torch.stack([weights[row_of[c]] for c in map(tuple, b.coords.tolist())])
    assert torch.equal(fa.grad, ga) and torch.equal(fb.grad, gb)


# --- determinism --------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["table", "table-split", "table-grouped"])
def test_results_do_not_depend_on_thread_count(backend):
    with use_backend(GRAD_BACKENDS[backend]):
        _thread_count_check()


def _thread_count_check():
    x = random_tensor(3000, 16, batch=2, shape=(32, 32, 8), seed=7, dtype=torch.float32)
    torch.manual_seed(0)
    layers = [spnn.SubMConv3d(16, 16, 3), spnn.Conv3d(16, 16, 2, 2), spnn.GenerativeConvTranspose3d(16, 16, 2, 2)]
    se = spnn.SqueezeExcite(16)

    def run():
        f = x.feats.clone().requires_grad_(True)
        h = layers[0](x.replace(f))
        skip = h
        h = layers[2](layers[1](h))
        h = se(spf.add(h, skip))
        h.feats.square().sum().backward()
        grads = [p.grad.clone() for m in layers for p in m.parameters()]
        for m in layers:
            m.zero_grad()
        se.zero_grad()
        return [h.feats.detach(), f.grad] + grads

    prev = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run()
        torch.set_num_threads(2)
        two = run()
    finally:
        torch.set_num_threads(prev)
    # features and feature gradients: bitwise equal. Weight gradients are one BLAS reduction over all
    # rows (gathered columns^T @ output gradient) whose split may follow the thread count, so they are
    # compared to fp32 rounding of such a sum only (relative to the gradient's scale).
    assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])
    for a, b in zip(one[2:], two[2:]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(a.abs().max()))


# --- edge cases ---------------------------------------------------------------------------------
def test_empty_tensor_flows_through_every_layer():
    x = SparseTensor(torch.zeros((0, 4), dtype=torch.long), torch.zeros((0, 4)), batch_size=1)
    h = spnn.SubMConv3d(4, 4, 3)(x)
    h = spnn.BatchNorm(4)(h)
    h = spnn.ELU()(spnn.ReLU()(spnn.SubMConv3d(4, 4, 1)(h)))
    d = spnn.Conv3d(4, 8, 2, stride=(2, 2, 1))(h)
    assert len(d) == 0 and d.stride == (2, 2, 1)
    d = spnn.SqueezeExcite(8)(d)
    u = spnn.GenerativeConvTranspose3d(8, 4, 2, stride=(2, 2, 1))(d)
    t = spnn.ConvTranspose3d(8, 4, 2, stride=(2, 2, 1))(d, h)
    s = spf.add(u, t)
    assert len(s) == 0 and s.feats.shape == (0, 4)
    assert spf.cat(s, s).feats.shape == (0, 8)
    assert spnn.GlobalAvgPool()(s).shape == (1, 4)
    assert spf.target_lookup(s, torch.zeros((0, 4), dtype=torch.long)).shape == (0,)
    assert spnn.Prune()(s, torch.zeros(0, dtype=torch.bool)).feats.shape == (0, 4)
    s.feats.sum().backward()  # no error on the way back either


def test_single_voxel_and_grid_border():
    # corners of the 200x200x16 grid: a border site has no neighbours outside and must not wrap around
    coords = torch.tensor([[0, 0, 0, 0], [0, 199, 199, 15], [0, 199, 0, 0], [1, 0, 0, 15]])
    x = SparseTensor(coords, torch.ones(4, 1, dtype=torch.float64))
    m = spnn.SubMConv3d(1, 1, 3).double()
    torch.nn.init.ones_(m.weight)
    y = m(x)
    assert torch.equal(y.feats, torch.ones(4, 1, dtype=torch.float64))  # each sees only itself
    single = SparseTensor(coords[:1], torch.ones(1, 2))
    d = spnn.Conv3d(2, 2, 2, stride=2)(spnn.BatchNorm(2)(spnn.SubMConv3d(2, 2)(single)))
    assert d.coords.tolist() == [[0, 0, 0, 0]] and d.stride == (2, 2, 2)
    u = spnn.GenerativeConvTranspose3d(2, 2, 2, stride=2)(d)
    assert key_set(u.coords) == {(0, i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)}
    top = SparseTensor(torch.tensor([[0, 192, 192, 8]]), torch.ones(1, 1), stride=(64, 64, 8))
    assert top.to_dense((200, 200, 16)).shape == (1, 1, 4, 4, 2)  # 200/64 rounds up


def test_duplicate_coordinates_are_rejected():
    coords = torch.tensor([[0, 1, 2, 3], [0, 4, 4, 4], [0, 1, 2, 3]])
    with pytest.raises(ValueError, match="duplicate"):
        SparseTensor(coords, torch.zeros(3, 1))
    with pytest.raises(ValueError, match="multiples of the tensor stride"):
        SparseTensor(torch.tensor([[0, 1, 0, 0]]), torch.zeros(1, 1), stride=2)
    with pytest.raises(ValueError, match=r"\(N,4\)"):
        SparseTensor(torch.zeros((2, 3), dtype=torch.long), torch.zeros(2, 1))


def test_duplicates_rejected_on_the_sort_path_too(monkeypatch):
    monkeypatch.setattr(spk, "LUT_MAX_ENTRIES", 0)
    with pytest.raises(ValueError, match="duplicate"):
        SparseTensor(torch.tensor([[0, 5, 5, 5], [0, 5, 5, 5]]), torch.zeros(2, 1))


# --- caching ------------------------------------------------------------------------------------
def test_kernel_maps_are_built_once_and_reused():
    x = random_tensor(80, 4, seed=8, dtype=torch.float32)
    a, b = spnn.SubMConv3d(4, 4), spnn.SubMConv3d(4, 4)
    h = b(spnn.ReLU()(a(x)))
    assert x.cache.builds["subm"] == 1 and h.cache is x.cache
    d1 = spnn.Conv3d(4, 4, 2, 2)(h)
    d2 = spnn.Conv3d(4, 4, 2, 2)(x)
    assert x.cache.builds["down"] == 1 and d1.coords is d2.coords
    spnn.SubMConv3d(4, 4)(d1)
    spnn.SubMConv3d(4, 4)(d2)
    assert x.cache.builds["subm"] == 2  # one per coordinate set
    other = SparseTensor(x.coords.clone(), x.feats)  # new tensor, new cache: builds its own
    spnn.SubMConv3d(4, 4)(other)
    assert other.cache.builds["subm"] == 1 and x.cache.builds["subm"] == 2


# --- coordinate-set algebra ---------------------------------------------------------------------
def test_add_is_a_union_with_zeros_for_missing_sites():
    a = random_tensor(40, 2, seed=9)
    b = random_tensor(40, 2, seed=10).replace(torch.randn(40, 2, dtype=torch.float64))
    b = SparseTensor(b.coords, b.feats, cache=a.cache)
    s = spf.add(a, b)
    da, db = dict(zip(map(tuple, a.coords.tolist()), a.feats)), dict(zip(map(tuple, b.coords.tolist()), b.feats))
    assert key_set(s.coords) == set(da) | set(db) and len(s) == len(set(da) | set(db))
    zero = torch.zeros(2, dtype=torch.float64)
    for c, f in zip(map(tuple, s.coords.tolist()), s.feats):
        assert torch.equal(f, da.get(c, zero) + db.get(c, zero))
    # a subset keeps a's coordinates (and so a's cached kernel maps)
    sub = spf.prune(a, torch.arange(len(a)) < 10)
    assert spf.add(a, sub).coords is a.coords
    with pytest.raises(ValueError, match="strides differ"):
        spf.add(a, SparseTensor(a.coords * 2, a.feats, stride=2))


def test_cat_aligns_rows_and_rejects_different_sets():
    a = random_tensor(30, 2, seed=11)
    perm = torch.randperm(len(a))
    b = SparseTensor(a.coords[perm], a.feats[perm] * 10)
    c = spf.cat(a, b)
    assert c.coords is a.coords and torch.equal(c.feats[:, 2:], a.feats * 10)
    other = SparseTensor(a.coords[:-1], a.feats[:-1])
    with pytest.raises(ValueError, match="coordinate sets differ"):
        spf.cat(a, other)
    shifted = a.coords.clone()
    shifted[0, 1] += 100
    with pytest.raises(ValueError, match="coordinate sets differ"):
        spf.cat(a, SparseTensor(shifted, a.feats))


def test_target_lookup_coarsens_targets_per_axis():
    x = SparseTensor(torch.tensor([[0, 0, 0, 0], [0, 4, 4, 2], [1, 4, 4, 2], [0, 8, 0, 0]]), torch.zeros(4, 1),
                     stride=(4, 4, 2))
    target = torch.tensor([[0, 5, 7, 3], [0, 1, 2, 1], [1, 0, 0, 0]])
    # (0,5,7,3) -> (0,4,4,2); (0,1,2,1) -> (0,0,0,0); (1,0,0,0) -> (1,0,0,0) which x lacks
    assert spf.target_lookup(x, target).tolist() == [True, True, False, False]


# --- pooling, SE, BN ----------------------------------------------------------------------------
def test_global_pool_and_squeeze_excite_are_per_sample():
    x = random_tensor(50, 4, batch=3, seed=12)
    pooled = spnn.GlobalAvgPool()(x)
    for bi in range(3):
        assert torch.allclose(pooled[bi], x.feats[x.coords[:, 0] == bi].mean(0))
    # an explicit batch size covers trailing samples without sites: their mean is 0
    x5 = x.replace(x.feats)
    x5.batch_size = 5
    assert torch.equal(spnn.GlobalAvgPool()(x5)[3:], torch.zeros(2, 4, dtype=torch.float64))
    se = spnn.SqueezeExcite(4, reduction=2).double()
    y = se(x)
    scale = se.fc(pooled)
    assert torch.allclose(y.feats, x.feats * scale[x.coords[:, 0]])


def test_batchnorm_normalises_over_all_sites():
    x = random_tensor(200, 3, seed=13)
    y = spnn.BatchNorm(3).double()(x.replace(x.feats * 5 + 2))
    assert torch.allclose(y.feats.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(y.feats.std(0, unbiased=False), torch.ones(3, dtype=torch.float64), atol=1e-3)


# --- sort-based index (unbounded coordinates) ---------------------------------------------------
def test_sort_path_equals_lookup_table_and_handles_negative_coordinates():
    x = random_tensor(120, 3, batch=2, shape=(16, 16, 8), seed=14)
    torch.manual_seed(0)
    subm, down = spnn.SubMConv3d(3, 2).double(), spnn.Conv3d(3, 2, 2, 2).double()
    lut_subm, lut_down = subm(x).feats, down(x)
    # moving sample 1 far away (negative coordinates included) makes the bounding box too large for a
    # table: the sort path must give the same results (even shifts keep the stride-2 blocks intact)
    def shift(c):
        return c + torch.tensor([0, -(1 << 20), 1 << 19, -(1 << 18)]) * (c[:, :1] == 1)

    far = SparseTensor(shift(x.coords), x.feats)
    assert far.cache.index(far.coords, far.stride).lut is None
    assert torch.equal(subm(far).feats, lut_subm)
    d = down(far)
    assert key_set(d.coords) == key_set(shift(lut_down.coords))
    order = {c: i for i, c in enumerate(map(tuple, shift(lut_down.coords).tolist()))}
    assert torch.equal(d.feats, lut_down.feats[[order[c] for c in map(tuple, d.coords.tolist())]])
