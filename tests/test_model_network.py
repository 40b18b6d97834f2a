"""Network structure, teacher forcing, losses, checkpoints and the Predictor on tiny hand-made inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from occmodel.model import checkpoint as ckpt
from occmodel import geometry
from occmodel.classes import FREE
from occmodel.data.frame import Frame
from occmodel.model.losses import OccupancyLoss, Targets, class_balanced_weights
from occmodel.model.network import ModelConfig, OccupancyNet, dilate
from occmodel.model.predictor import Predictor
from occmodel.sparse import SparseTensor
from occmodel.sparse import nn as spnn

SMALL = dict(enc_channels=[8, 16, 16], sem_channels=[8, 16, 32])


def small_net(**kw) -> OccupancyNet:
    torch.manual_seed(0)
    return OccupancyNet(ModelConfig(**{**SMALL, **kw}))


def blob(n=300, seed=0, batch=1):
    """A car-sized slab of voxels plus ground: a tiny scan with features."""
    rng = np.random.default_rng(seed)
    rows = []
    for b in range(batch):
        ijk = np.unique(np.stack([rng.integers(120, 140, n), rng.integers(90, 110, n), rng.integers(2, 6, n)], 1), axis=0)
        rows.append(np.concatenate([np.full((len(ijk), 1), b), ijk], 1))
    c = torch.from_numpy(np.concatenate(rows)).long()
    return SparseTensor(c, torch.randn(len(c), 4, generator=torch.Generator().manual_seed(seed)), batch_size=batch)


def test_strides_halve_z_until_the_limit_then_go_anisotropic():
    cfg = ModelConfig(enc_channels=[16, 32, 64, 128, 128], sem_channels=[16, 32, 64, 128, 256])
    assert cfg.strides() == [(1, 1, 1), (2, 2, 2), (4, 4, 4), (8, 8, 8), (16, 16, 8)]
    assert ModelConfig().strides() == [(1, 1, 1), (2, 2, 2), (4, 4, 4), (8, 8, 8)]


def test_config_rejects_unknown_loss_and_mismatched_depths():
    with pytest.raises(ValueError, match="unknown loss"):
        ModelConfig(loss="dice")
    with pytest.raises(ValueError, match="same length"):
        ModelConfig(enc_channels=[8, 16], sem_channels=[8, 16, 32])


def test_teacher_forcing_keeps_every_target_voxel():
    net = small_net().train()
    x = blob(batch=2)
    target = x.coords.clone()  # every input voxel is a GT voxel: all are reachable from the bottleneck
    out = net(x, target)
    assert len(out.levels) == net.decoder_depth == 2
    assert [lv.stride for lv in out.levels] == [(2, 2, 2), (1, 1, 1)]  # coarse to fine
    done = {tuple(r) for r in out.completed.coords.tolist()}
    assert {tuple(r) for r in target.tolist()} <= done
    assert out.semantic_logits.shape == (len(out.completed), 18)


def test_eval_pruning_keeps_exactly_positive_logits():
    net = small_net().eval()
    with torch.no_grad():
        # bias the last classifier so that some voxels survive and some do not
        net.completion.cls[-1].bias.fill_(0.0)
        out = net(blob())
    for lv in out.levels:
        assert torch.equal(lv.kept, lv.logits > 0)
    last = out.levels[-1]
    assert torch.equal(out.completed.coords, last.tensor.coords[last.kept])


def test_generation_goes_beyond_the_input():
    # completion must be able to create voxels the scan never saw (children of coarse sites)
    net = small_net().eval()
    with torch.no_grad():
        for cls in net.completion.cls:
            cls.bias.fill_(5.0)  # keep everything: the generated set is then all children
        out = net(blob())
    gen = {tuple(r) for r in out.levels[-1].tensor.coords.tolist()}
    inp = {tuple(r) for r in blob().coords.tolist()}
    assert len(gen - inp) > 0


def test_bottleneck_dilation_adds_the_neighbour_cells():
    x = SparseTensor(torch.tensor([[0, 0, 0, 0], [0, 96, 96, 8]]), torch.ones(2, 3), stride=(8, 8, 8))
    d = dilate(x)
    got = {tuple(r) for r in d.coords.tolist()}
    # the corner site has 2x2x2 in-grid neighbourhood cells, the inner one 3x3x2 (z: 0 and 8 only)
    assert len(got) == 8 + 18
    assert (0, 8, 8, 8) in got and (0, 104, 88, 0) in got
    assert all(0 <= c < n for r in got for c, n in zip(r[1:], (200, 200, 16)))
    feats = {tuple(r): f for r, f in zip(d.coords.tolist(), d.feats.tolist())}
    assert feats[(0, 0, 0, 0)] == [1.0] * 3 and feats[(0, 8, 8, 8)] == [0.0] * 3


def test_no_se_switch_removes_squeeze_excite():
    def count(n):
        return sum(isinstance(m, spnn.SqueezeExcite) for m in n.modules())

    assert count(small_net()) > 0 and count(small_net(use_se=False)) == 0


def test_class_balanced_weights_formula():
    counts = np.zeros(18)
    counts[[4, 11, FREE]] = [10, 90, 900]
    w = class_balanced_weights(counts, beta=0.9)
    raw = {c: 0.1 / (1 - 0.9 ** (counts[c] / 1000)) for c in (4, 11, FREE)}
    mean = np.mean(list(raw.values()))
    for c, r in raw.items():
        assert w[c] == pytest.approx(r / mean)
    assert w[0] == 0 and w[4] > w[11] > w[FREE]  # rarer -> heavier; absent -> 0
    assert w[[4, 11, FREE]].mean() == pytest.approx(1.0)


def _targets(x: SparseTensor):
    labels = torch.full((x.batch_size, *geometry.GRID_SHAPE), FREE, dtype=torch.long)
    c = x.coords
    labels[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] = torch.where(c[:, 3] < 4, 11, 4)
    region = torch.zeros(labels.shape, dtype=torch.bool)
    region[:, 110:150, 80:120, :] = True
    reg = region.nonzero()
    occ = ((labels != FREE) & region).nonzero()
    return Targets(occupied=occ, region=reg, labels=labels, region_dense=region)


@pytest.mark.parametrize("kind", ["cb", "ce", "focal"])
def test_loss_falls_when_overfitting_one_scan(kind):
    net = small_net(loss=kind).train()
    x = blob()
    t = _targets(x)
    w = np.ones(18) if kind == "cb" else None
    loss_fn = OccupancyLoss(kind, 0.5, w)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(15):
        out = net(SparseTensor(x.coords, x.feats), t.occupied)
        terms = loss_fn(out, t)
        assert set(terms) >= {"total", "sem", "bce_s1", "bce_s2"}
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        losses.append(terms["total"].item())
    assert losses[-1] < 0.6 * losses[0]


def test_cb_loss_needs_weights():
    with pytest.raises(ValueError, match="class_weights"):
        OccupancyLoss("cb", 0.5, None)


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    net = small_net().eval()
    path = ckpt.save(tmp_path / "m.safetensors", net, np.ones(18), {"command": "occmodel train ..."})
    assert path.is_file() and (tmp_path / "m.json").is_file()
    loaded, meta = ckpt.load(tmp_path / "m.safetensors")
    assert meta["training"]["command"] == "occmodel train ..." and len(meta["class_weights"]) == 18
    x = blob()
    with torch.no_grad():
        a, b = net(x).semantic_logits, loaded(SparseTensor(x.coords, x.feats)).semantic_logits
    torch.testing.assert_close(a, b)
    other = OccupancyNet(ModelConfig(enc_channels=[16, 16, 16], sem_channels=[8, 16, 32]))
    with pytest.raises(ckpt.CheckpointError, match=r"checkpoint has enc_channels \[8, 16, 16\], config asks \[16, 16, 16\]"):
        ckpt.load_weights(other, tmp_path / "m.safetensors")
    # a tampered config that no longer fits the tensors is caught by shape
    meta_path = tmp_path / "m.json"
    m = json.loads(meta_path.read_text())
    m["model"]["enc_channels"] = [16, 16, 16]
    meta_path.write_text(json.dumps(m))
    with pytest.raises(ckpt.CheckpointError, match="shape mismatch"):
        ckpt.load(tmp_path / "m.safetensors")


def test_checkpoint_missing_files_are_named(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="nope.json not found"):
        ckpt.load(tmp_path / "nope.safetensors")


def _frame(points_ego: np.ndarray) -> Frame:
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    cam = geometry.make_transform([1.7, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5])
    pts = np.concatenate([points_ego, np.full((len(points_ego), 2), 50.0)], 1).astype(np.float32)
    img = np.random.default_rng(0).integers(0, 255, (900, 1600, 3), dtype=np.uint8)
    return Frame(sample_token="t", scene_token="s", scene_name="x", index=0, timestamp=0, image=img, intrinsics=K,
                 cam_to_ego=cam, lidar_to_ego=np.eye(4), ego_to_global_cam=np.eye(4), ego_to_global_lidar=np.eye(4),
                 points=pts)


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    net = small_net()
    with torch.no_grad():
        net.completion.cls[0].bias.fill_(5.0)  # keep coarse sites so that the fine level sees candidates
    ckpt.save(d / "m.safetensors", net.eval(), np.ones(18))
    return Predictor(d / "m.safetensors")


def test_predictor_outputs(predictor):
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(10, 30, 3000), rng.uniform(-8, 8, 3000), rng.uniform(-0.9, 2.0, 3000)], 1)
    p = predictor.predict(_frame(pts))
    assert p.labels.shape == geometry.GRID_SHAPE and p.labels.dtype == np.uint8
    assert set(p.timings) == {"fusion", "completion", "semantic", "total"}
    assert len(p.levels) == predictor.decoder_depth
    assert [lv.stride for lv in p.levels] == [(2, 2, 2), (1, 1, 1)]
    for lv in p.levels:
        assert lv.coords.shape == (len(lv.logits), 3) and lv.kept.dtype == bool
        np.testing.assert_array_equal(lv.kept, lv.logits > 0)
    fine = p.levels[-1]
    kept = fine.coords[fine.kept]
    # every voxel labelled non-free was kept by the last completion level
    occ = np.argwhere(p.labels != FREE)
    assert {tuple(r) for r in occ} <= {tuple(r) for r in kept}
    assert len(p.fused) > 0


@pytest.mark.parametrize("n", [0, 1])
def test_predictor_empty_or_tiny_scan(predictor, n):
    p = predictor.predict(_frame(np.tile([[20.0, 0.0, 0.5]], (n, 1))))
    assert p.labels.shape == geometry.GRID_SHAPE
    assert (p.labels != FREE).sum() <= 8 * 8  # at most the children of one voxel's coarse parents
    assert len(p.levels) == predictor.decoder_depth
