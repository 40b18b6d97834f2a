"""``occmodel bench train``: measured training steps per second (forward, loss, backward, Adam step) at
a given batch on one device, with the training data path of ``occmodel train`` (DataLoader workers,
pinned memory on CUDA). Frames are preprocessed first (not timed), then ``warmup`` steps, then ``steps``
timed steps; ``data_wait_s`` is the part of the timed span spent waiting for the next batch."""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from rich.console import Console

from occmodel.bench.engine import _sync
from occmodel.bench.machine import describe, machine
from occmodel.model.fusion import CHANNELS, SWEEPS_360
from occmodel.model.losses import OccupancyLoss, class_balanced_weights
from occmodel.model.network import ModelConfig, OccupancyNet
from occmodel.model.train import (Dist, TrainConfig, batch_loader, bn_weight_touch, class_counts, default_workers,
                                  load_samples, scaled_lr, to_device, train_step)
from occmodel.data.dataroot import as_dataset
from occmodel.runtime.device import check_device
from occmodel.runtime.precision import set_fp32_precision


def run_train_bench(data, device: str = "cpu", batch_size: int = 8, steps: int = 4, warmup: int = 1,
                    workers: int | None = None, limit_frames: int | None = 8, model: ModelConfig | None = None,
                    tf32: bool = True, console: Console | None = None) -> dict:
    dev = check_device(device)
    if dev.type == "cuda":
        set_fp32_precision("tf32" if tf32 else "fp32")
    model_cfg = model or ModelConfig.for_input(list(CHANNELS), SWEEPS_360)  # occmodel train's default input
    ds = as_dataset(data)
    cfg = TrainConfig(data=ds.dataroot, version=ds.version, occ_root=ds.occ.root, out=Path("unused.safetensors"), batch_size=batch_size, device=str(dev),
                      limit_frames=limit_frames, model=model_cfg, progress=False, workers=workers)
    d = Dist(device=dev)
    n_workers = default_workers(dev) if workers is None else workers
    torch.manual_seed(0)
    net = OccupancyNet(model_cfg).to(dev)
    t0 = time.perf_counter()
    samples, _, _ = load_samples(cfg, d, net.image_encoder, console or Console(quiet=True), n_workers)
    prep_s = time.perf_counter() - t0
    if not samples:
        raise ValueError(f"no usable training frames in {ds.shown_root}")
    bs = min(batch_size, len(samples))
    loss_fn = OccupancyLoss(model_cfg.loss, model_cfg.lam, class_balanced_weights(class_counts(samples)),
                            model_cfg.focal_gamma).to(dev)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=scaled_lr(cfg.lr, bs, 1))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    per_epoch = max(len(samples) // bs, 1)
    loader, batches = batch_loader(samples, cfg if bs == batch_size else _bs(cfg, bs), 0, per_epoch, dev, n_workers)
    touch = bn_weight_touch(net)
    net.train()

    def batches_forever():
        for epoch in range(math.ceil((warmup + steps) / per_epoch) + 1):
            batches.set_epoch(epoch)
            yield from loader

    it = batches_forever()
    for _ in range(warmup):
        train_step(net, loss_fn, opt, sched, *to_device(next(it), dev), touch)
    _sync(dev)
    wait = 0.0
    t0 = time.perf_counter()
    acc = None
    for _ in range(steps):
        tw = time.perf_counter()
        hb = next(it)
        wait += time.perf_counter() - tw
        r = train_step(net, loss_fn, opt, sched, *to_device(hb, dev), touch)
        acc = r if acc is None else acc + r
    _sync(dev)
    span = time.perf_counter() - t0
    loss = float(acc[0] / steps)
    del loader, it
    return {"machine": machine(probe=False), "device": str(dev), "batch_size": bs, "steps": steps,
            "warmup": warmup, "workers": n_workers, "frames": len(samples), "preprocess_s": prep_s,
            "steps_per_s": steps / span, "frames_per_s": steps * bs / span, "step_ms": span / steps * 1e3,
            "data_wait_s": wait, "span_s": span, "mean_loss": loss,
            "fp32_precision": ("tf32" if tf32 else "fp32") if dev.type == "cuda" else "fp32",
            "model": {"cameras": len(model_cfg.cameras), "sweeps": model_cfg.sweeps,
                      "enc_channels": list(model_cfg.enc_channels), "sem_channels": list(model_cfg.sem_channels)}}


def _bs(cfg: TrainConfig, bs: int) -> TrainConfig:
    from dataclasses import replace

    return replace(cfg, batch_size=bs)


def format_report(res: dict) -> str:
    m = res["model"]
    return "\n".join([
        describe(res["machine"]),
        f"Training on {res['device']} ({res['fp32_precision']}): batch {res['batch_size']}, {res['workers']} DataLoader "
        f"workers, {res['frames']} frames preprocessed in {res['preprocess_s']:.1f} s (not timed); model: "
        f"{m['cameras']} cameras, {m['sweeps']} sweeps, channels {m['enc_channels']} / {m['sem_channels']}.",
        f"{res['steps_per_s']:.3f} steps/s ({res['frames_per_s']:.2f} frames/s, {res['step_ms']:.0f} ms/step) over "
        f"{res['steps']} steps after {res['warmup']} warm-up; waiting for data {res['data_wait_s']:.2f} s of "
        f"{res['span_s']:.2f} s; mean loss {res['mean_loss']:.3f}.",
    ])
