"""What a first CUDA / multi-GPU run would hit, checked on a CPU: collectives on the training device,
the image encoder fed on its device, no host reads in a training step, BN weights always in the graph
(DDP), the lr rule, the data path's determinism, device-indexed timers, the GPU verdicts and bench gpu's
failure on skipped tests."""

from __future__ import annotations


import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from occmodel.model import train as tr
from occmodel.model.losses import OccupancyLoss, Targets
from occmodel.model.network import ModelConfig, OccupancyNet
from occmodel.sparse import SparseTensor

from conftest import TINY  # noqa: E402


def focal_loss(logits: torch.Tensor, labels: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Lin et al.'s focal loss, mean over voxels: -(1 - p_t)^gamma log p_t."""
    logp = torch.nn.functional.log_softmax(logits, dim=1).gather(1, labels[:, None])[:, 0]
    return (-((1 - logp.exp()) ** gamma) * logp).mean()


# --- collectives ---------------------------------------------------------------------------------
def test_every_collective_gets_a_tensor_on_the_training_device(monkeypatch):
    seen = []
    monkeypatch.setattr(tr.dist, "all_reduce", lambda t, op=None: seen.append(t.device))
    d = tr.Dist(rank=0, world=2, device=torch.device("meta"))  # stands in for cuda:N: any non-CPU device
    for t in (torch.tensor([1, 2, 3]), torch.zeros(6, dtype=torch.float64), torch.tensor(1)):
        assert tr._all_reduce(t, d).device.type == "meta"
    assert seen == [torch.device("meta")] * 3


def test_a_cuda_process_group_carries_cpu_tensors_too(monkeypatch):
    calls = []
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setattr(tr, "check_device", lambda name: torch.device("cuda"))
    monkeypatch.setattr(torch.cuda, "set_device", lambda dev: calls.append(("set_device", dev)))
    monkeypatch.setattr(tr.dist, "is_initialized", lambda: False)
    monkeypatch.setattr(tr.dist, "init_process_group", lambda backend, **kw: calls.append(("init", backend)))
    d, dev = tr.init_distributed("cuda")
    assert dev == torch.device("cuda", 1) and d.device == dev and (d.rank, d.world) == (1, 2)
    assert ("init", "cpu:gloo,cuda:nccl") in calls and ("set_device", torch.device("cuda", 1)) in calls
    assert tr.process_group_backend(torch.device("cpu")) == "gloo"


# --- image encoder on its device -----------------------------------------------------------------
def test_the_image_encoder_gets_its_input_on_its_own_device(monkeypatch):
    from occmodel.model import fusion

    enc = fusion.TinyImageEncoder().to("meta")  # meta: a device other than the CPU that runs on a CPU
    seen = []
    enc.stem.register_forward_pre_hook(lambda m, args: seen.append(args[0].device))
    maps = enc(np.zeros((32, 48, 3), np.uint8))
    assert seen == [torch.device("meta")] and all(m.device.type == "meta" for m in maps)

    grids = []

    def fake_grid_sample(fm, grid, **kw):
        grids.append((fm.device, grid.device))
        return torch.zeros(1, fm.shape[1], 1, grid.shape[2])  # what a GPU's .cpu() gives back

    monkeypatch.setattr(fusion.F, "grid_sample", fake_grid_sample)
    out = fusion.sample_feature_maps(maps, np.zeros((5, 2)), (32, 48))
    assert out.shape == (5, sum(enc.out_channels)) and all(a == b for a, b in grids)


# --- no host reads in a step ---------------------------------------------------------------------
class HostReads(TorchDispatchMode):
    """Counts the operators that make a GPU wait for the host: a scalar read (.item(), int(), bool()),
    nonzero / masked_select, and indexing with a boolean mask (which runs nonzero)."""

    def __init__(self):
        super().__init__()
        self.reads, self.paused = [], False

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if not self.paused:
            bool_index = name == "index" and any(
                isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] if len(args) > 1 else []))
            if name in ("_local_scalar_dense", "nonzero", "masked_select", "item") or bool_index:
                self.reads.append(name)
        return func(*args, **(kwargs or {}))


def _blob_batch():
    g = torch.Generator().manual_seed(0)
    pts = torch.unique(torch.randint(0, 12, (400, 3), generator=g) + torch.tensor([90, 90, 2]), dim=0)
    coords = torch.cat([torch.zeros(len(pts), 1, dtype=torch.long), pts], 1)
    x = SparseTensor(coords, torch.randn(len(coords), 4, generator=g))
    labels = torch.full((1, 200, 200, 16), 17, dtype=torch.long)
    labels[0, pts[:, 0], pts[:, 1], pts[:, 2]] = torch.randint(0, 17, (len(pts),), generator=g)
    region = torch.zeros(1, 200, 200, 16, dtype=torch.bool)
    region[0, 85:110, 85:110, :] = True
    occ = torch.nonzero((labels != 17) & region)
    return x, Targets(occupied=occ, region=torch.nonzero(region), labels=labels, region_dense=region)


@pytest.mark.parametrize("kind", ["cb", "ce", "focal"])
def test_loss_and_iou_counts_read_nothing_back_and_equal_the_masked_formulas(kind, monkeypatch):
    import torch.nn.functional as F

    from occmodel.model import losses

    torch.manual_seed(0)
    net = OccupancyNet(ModelConfig(**TINY))
    x, t = _blob_batch()
    out = net(x, t.occupied)
    w = np.linspace(0.5, 2.0, 18)
    fn = OccupancyLoss(kind, 0.5, w if kind == "cb" else None)
    mode = HostReads()
    real_lookup = losses.spf.target_lookup

    def lookup(*a):  # the engine's coordinate lookup is not this test's business
        mode.paused = True
        try:
            return real_lookup(*a)
        finally:
            mode.paused = False

    monkeypatch.setattr(losses.spf, "target_lookup", lookup)
    with mode:
        terms = fn(out, t)
        terms["total"].backward()
        counts = losses.batch_iou_counts(out, t)
    assert mode.reads == [] and isinstance(counts, torch.Tensor)
    # the same numbers as boolean indexing
    c = out.completed.coords
    sel = t.region_dense[c[:, 0], c[:, 1], c[:, 2], c[:, 3]]
    lg, lb = out.semantic_logits[sel], t.labels[c[:, 0], c[:, 1], c[:, 2], c[:, 3]][sel]
    if kind == "cb":
        ref = F.cross_entropy(lg, lb, weight=torch.tensor(w, dtype=torch.float32))
    elif kind == "ce":
        ref = F.cross_entropy(lg, lb)
    else:
        ref = focal_loss(lg, lb)
    torch.testing.assert_close(terms["sem"], ref, rtol=1e-5, atol=1e-6)
    lv = out.levels[-1]
    inr = real_lookup(lv.tensor, t.region)
    ref_bce = F.binary_cross_entropy_with_logits(lv.logits[inr], real_lookup(lv.tensor, t.occupied)[inr].float())
    torch.testing.assert_close(terms["bce_s1"], ref_bce)


def test_training_reads_back_once_per_logging_interval(small_dataset, tmp_path, monkeypatch):
    """The training loop's own host reads (.item(), .tolist(), int()/float()/bool() of a tensor, .cpu())
    are at most one per LOG_EVERY steps plus the epoch's end."""
    import sys

    monkeypatch.setattr(tr, "LOG_EVERY", 2)
    reads = []
    for name in ("item", "tolist", "cpu", "numpy", "__int__", "__float__", "__bool__"):
        real = getattr(torch.Tensor, name)

        def wrapped(self, *a, _real=real, _name=name, **kw):
            if sys._getframe(1).f_code.co_name in ("train", "train_step"):
                reads.append((sys._getframe(1).f_code.co_name, sys._getframe(1).f_lineno))
            return _real(self, *a, **kw)

        monkeypatch.setattr(torch.Tensor, name, wrapped)
    steps = {}
    real_step = tr.train_step

    def counting_step(*a, **kw):
        steps["n"] = steps.get("n", 0) + 1
        steps.setdefault("at", []).append(len(reads))
        return real_step(*a, **kw)

    monkeypatch.setattr(tr, "train_step", counting_step)
    s = tr.train(tr.TrainConfig(data=small_dataset, out=tmp_path / "m.safetensors", epochs=1, batch_size=1,
                                model=ModelConfig(**TINY), progress=False, lr=1e-3, workers=0))
    n = steps["n"]
    assert n == s["steps_per_epoch"] >= 3
    in_steps = [r for r in reads if r[0] == "train_step"]
    assert in_steps == []
    during = steps["at"][-1] - steps["at"][0]  # reads between the first and the last step
    assert during <= (n - 1) // 2 + 1, reads


# --- DDP: every parameter gets a gradient --------------------------------------------------------
def test_every_trainable_parameter_gets_a_gradient_when_a_level_has_one_site():
    torch.manual_seed(0)
    model = OccupancyNet(ModelConfig(**TINY)).train()
    # 8 voxels in one 2x2x2 block, far from the grid's corner: the coarsest level has a single site
    cells = torch.tensor([[b0, b1, b2] for b0 in (100, 101) for b1 in (100, 101) for b2 in (4, 5)])
    x = SparseTensor(torch.cat([torch.zeros(8, 1, dtype=torch.long), cells], 1), torch.randn(8, 4))
    region = torch.zeros(1, 200, 200, 16, dtype=torch.bool)
    region[0, 96:106, 96:106, :] = True
    labels = torch.full((1, 200, 200, 16), 17, dtype=torch.long)
    labels[0, 100:102, 100:102, 4:6] = 3
    t = Targets(torch.nonzero(labels != 17), torch.nonzero(region), labels, region)
    out = model(x, t.occupied)
    fn = OccupancyLoss("ce", 0.5)
    (fn(out, t)["total"] + tr.bn_weight_touch(model)()).backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []
    # without the touch some BatchNorm weight would get none (what DDP stops on)
    model.zero_grad(set_to_none=True)
    fn(model(x, t.occupied), t)["total"].backward()
    assert any(p.grad is None for n, p in model.named_parameters() if n.endswith("weight") and p.dim() == 1)


def test_lr_scales_with_the_global_batch():
    assert tr.scaled_lr(1e-4, tr.LR_BASE_BATCH, 1) == pytest.approx(1e-4)
    assert tr.scaled_lr(1e-4, 8, 8) == pytest.approx(1e-4 * 64 / tr.LR_BASE_BATCH)
    assert tr.scaled_lr(1e-4, 8, 8, scale=False) == 1e-4


# --- the data path -------------------------------------------------------------------------------
def _toy_samples(n=5):
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        coords = np.unique(rng.integers(0, 40, (60, 3)) + [80, 80, 0], axis=0) % [200, 200, 16]
        labels = np.full((200, 200, 16), 17, np.uint8)
        labels[coords[:, 0], coords[:, 1], coords[:, 2]] = 3
        region = np.zeros((200, 200, 16), bool)
        region[70:130, 70:130] = True
        out.append(tr.Sample(str(i), coords.astype(np.int64), rng.normal(size=(len(coords), 4)).astype(np.float32),
                             labels, region))
    return out


def _epoch(samples, cfg, workers, epoch):
    loader, sampler = tr.batch_loader(samples, cfg, 0, 2, torch.device("cpu"), workers)
    sampler.set_epoch(epoch)
    return [(b.coords.clone(), b.feats.clone(), b.region_dense.clone()) for b in loader]


def test_batches_are_the_same_for_a_seed_whatever_the_workers():
    samples = _toy_samples()
    cfg = tr.TrainConfig(data=None, out=None, batch_size=2, seed=3)
    a, b = _epoch(samples, cfg, 0, 1), _epoch(samples, cfg, 2, 1)
    assert len(a) == 2
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            assert torch.equal(u, v)
    c = _epoch(samples, cfg, 0, 2)  # another epoch: another draw
    assert not all(torch.equal(x[1], y[1]) for x, y in zip(a, c) if x[1].shape == y[1].shape) or len(a) != len(c)


def test_host_batch_pins_and_default_workers():
    hb = tr.collate_host(_toy_samples(2))
    assert hasattr(hb, "pin_memory") and hb.labels.dtype == torch.uint8
    assert tr.default_workers(torch.device("cuda"), 8) >= 1 and tr.default_workers(torch.device("cuda"), 1) <= 6


# --- benches -------------------------------------------------------------------------------------
def test_timers_and_memory_counters_read_the_named_gpu(monkeypatch):
    from occmodel.bench import engine

    calls = []
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "synchronize", lambda dev=None: calls.append(("sync", dev)))
    monkeypatch.setattr(torch.cuda, "memory_allocated", lambda dev=None: calls.append(("alloc", dev)) or 0)
    monkeypatch.setattr(torch.cuda, "reset_peak_memory_stats", lambda dev=None: calls.append(("reset", dev)))
    monkeypatch.setattr(torch.cuda, "max_memory_allocated", lambda dev=None: calls.append(("max", dev)) or 2**20)
    assert engine.cuda_device("cuda:1") == torch.device("cuda", 1)
    assert engine.cuda_device("cuda") == torch.device("cuda", 0) and engine.cuda_device("cpu") is None
    engine._median_ms(lambda: None, "cuda:1", 2)
    assert engine._peak_mb(lambda: None, "cuda:1") == 1.0
    assert calls and all(dev == torch.device("cuda", 1) for _, dev in calls)
    from occmodel.bench.model import _cuda_peak_total_mb

    calls.clear()
    _cuda_peak_total_mb(lambda: None, "cuda:1")
    assert calls and all(dev == torch.device("cuda", 1) for _, dev in calls)


def _fig(total, network):
    return {"total": total, "network": network, "fusion": total - network, "completion": network / 2,
            "semantic": network / 2, "fps": 1e3 / total, "network_fps": 1e3 / network, "voxels": 1, "cameras": 6,
            "sweeps": 3, "own": True, "peak_mb": 100.0, "peak_total_mb": 300.0}


def test_gpu_verdicts_read_the_network_alone():
    from occmodel.bench.model import cuda_target_line, cuda_targets

    # a whole frame of 40 ms (25 FPS, the CPU fusion) around a 5 ms network (200 FPS): the target is met
    r = {"device": "cuda", "all360": _fig(40.0, 5.0), "tf32": {"all360": _fig(38.0, 4.0)},
         "bf16": {"all360": _fig(36.0, 20.0)}, "fp32_precision": "fp32 rows: TF32 off"}
    t = cuda_targets(r)
    assert t["fp32"]["met"] and t["tf32"]["met"] and not t["bf16"]["met"]
    assert t["fp32"]["frame_fps"] == pytest.approx(25.0) and t["peak_mb"] == 300.0 and t["peak_met"]
    line = cuda_target_line(r)
    assert "fp32 200 FPS network only (met), 25 FPS whole frame" in line and "TF32 off" in line


JUNIT = """<?xml version="1.0" encoding="utf-8"?><testsuites><testsuite name="pytest" tests="4">
<testcase classname="tests.test_sparse_cuda" name="test_a"/>
<testcase classname="tests.test_sparse_cuda" name="test_b"><skipped type="pytest.skip" message="needs ../shared"/></testcase>
<testcase classname="tests.test_sparse_cuda" name="test_c"/>
<testcase classname="tests.test_model_cuda" name="test_d"><skipped type="pytest.xfail" message="known"/></testcase>
</testsuite></testsuites>"""


def test_bench_gpu_fails_on_a_skipped_test(tmp_path):
    from occmodel.bench.gpu import junit_outcome

    p = tmp_path / "j.xml"
    p.write_text(JUNIT)
    o = junit_outcome(p)
    assert (o.passed, o.skipped, o.failed) == (3, 1, 0) and not o.ok and "needs ../shared" in o.summary()
    p.write_text(JUNIT.replace('<skipped type="pytest.skip" message="needs ../shared"/>', ""))
    assert junit_outcome(p).ok
    p.write_text(JUNIT.replace('<skipped type="pytest.skip" message="needs ../shared"/>', '<failure message="x"/>'))
    o = junit_outcome(p)
    assert o.failed == 1 and not o.ok and "test_b" in o.summary()
    assert not junit_outcome(tmp_path / "absent.xml").ok  # pytest died before writing it


def test_bench_gpu_report_holds_every_section():
    from occmodel.bench.gpu import assemble_report

    text = assemble_report([("CUDA tests", "PASSED: 3 passed"), ("bench model", "| table |")], "PASSED in 1 s")
    assert text.startswith("# occmodel bench gpu") and "## CUDA tests" in text and "| table |" in text


def test_bench_train_reports_steps_per_second(small_dataset):
    from occmodel.bench.train import format_report, run_train_bench

    res = run_train_bench(small_dataset, "cpu", batch_size=2, steps=2, warmup=1, workers=0, limit_frames=4,
                          model=ModelConfig(**TINY))
    assert res["steps_per_s"] > 0 and res["batch_size"] == 2 and res["mean_loss"] == res["mean_loss"]
    assert "steps/s" in format_report(res)
