"""geometry.points_matmul: the point products of the fusion run on torch's threads (numpy's BLAS pool
kept spinning after them and slowed the network that followed); numpy's product where torch's pool cannot
be used (a forked child) and where bytes must not depend on the process (the synthetic data generator)."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest
import torch

from occmodel import geometry

RNG = np.random.default_rng(7)
X = RNG.normal(size=(84_000, 3)) * 40.0
M = RNG.normal(size=(3, 18))


def test_it_is_numpy_s_product_to_rounding():
    ours = geometry.points_matmul(X, M)
    np.testing.assert_allclose(ours, X @ M, rtol=1e-13, atol=1e-12)
    pts = np.frombuffer(X.tobytes(), dtype=np.float64).reshape(-1, 3)  # read-only, as a file read gives
    T = geometry.make_transform(np.array([1.0, -2.0, 0.5]), np.array([0.9238795, 0.0, 0.0, 0.3826834]))
    np.testing.assert_allclose(geometry.transform_points(T, pts), pts @ T[:3, :3].T + T[:3, 3], rtol=1e-13, atol=1e-12)


def test_inside_numpy_products_it_is_numpy_s_product_bit_for_bit():
    with geometry.numpy_products():
        assert np.array_equal(geometry.points_matmul(X, M), X @ M)


def _child(_):
    return geometry.points_matmul(X, M)


@pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="needs fork")
def test_a_forked_child_does_not_hang_on_torch_s_pool_and_gets_numpy_s_product():
    torch.set_num_threads(2)
    a = torch.randn(600, 600)
    (a @ a).sum()  # the parent's OpenMP threads exist now: a child using them would hang
    with mp.get_context("fork").Pool(2) as pool:
        res = pool.map_async(_child, range(2))
        out = res.get(timeout=60)
    for o in out:
        assert np.array_equal(o, X @ M)


def test_the_fused_input_does_not_depend_on_which_product_runs(small_dataset):
    from occmodel.data.nuscenes import NuScenes
    from occmodel.model.fusion import CHANNELS, fuse

    ds = NuScenes(small_dataset)
    token = ds.sample_tokens(ds.scenes[0].name)[1]
    frame = ds.frame(token, sweeps=2)
    ours = fuse(frame, cameras=CHANNELS, sweeps=3)
    with geometry.numpy_products():
        theirs = fuse(frame, cameras=CHANNELS, sweeps=3)
    assert np.array_equal(ours.coords, theirs.coords) and ours.n_points_in_image == theirs.n_points_in_image
    np.testing.assert_allclose(ours.feats, theirs.feats, atol=1e-5)


def test_the_after_fusion_bench_times_both_settings_and_rejects_bad_counts(small_dataset, capsys):
    from occmodel.bench import after_fusion

    res = after_fusion.run(small_dataset, n_frames=1, rounds=1)
    assert set(res) == {"torch", "numpy", "back to back"}
    assert all(res[s]["fusion"] > 0 and res[s]["after"] > 0 for s in ("torch", "numpy")) and res["back to back"] > 0
    assert after_fusion.main(["--frames", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--frames" in err[0]
