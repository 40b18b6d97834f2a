"""Training of the occupancy network (single process, or several under ``torchrun`` with DDP).

- Frames are preprocessed once (fusion + GT + loss region) into memory, so epochs never re-decode
  JPEGs; frames without GT are skipped and counted. Under DDP every rank preprocesses and trains on
  its own shard (frames rank::world_size); class counts are summed over all ranks.
- Augmentation per use of a frame: N(0, 0.05) noise on the normalised features ("5 %"), one random
  translation of -4..4 voxels in x and y applied to input and GT together (cropped to the grid; z is
  not shifted, the ground would leave the 16-cell column), 10 % of the loss-region voxels dropped.
- Adam + cosine annealing per step over all epochs; a checkpoint is written atomically after every
  epoch (weights + JSON, and ``NAME.state.pt`` with the optimizer/scheduler for ``--resume``).
"""

from __future__ import annotations

import math
import os
import time
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from occmodel.runtime import atomic
from occmodel.model import checkpoint as ckpt
from occmodel.classes import FREE, NUM_CLASSES
from occmodel.runtime.errors import DataError
from occmodel.runtime.device import check_device
from occmodel.model.fusion import fuse
from occmodel.model.losses import OccupancyLoss, Targets, batch_iou_counts, class_balanced_weights
from occmodel.eval.metrics import evaluation_mask, native_region
from occmodel.model.network import ModelConfig, OccupancyNet
from occmodel.sparse import SparseTensor

LOG_EVERY = 20  # steps between progress lines when the console is not a terminal
MIN_INPUT_VOXELS = 8  # fewer than this cannot fill BatchNorm statistics; such frames are skipped in training


@dataclass
class Sample:
    """A preprocessed training frame."""

    token: str
    coords: np.ndarray  # (N,3) int64
    feats: np.ndarray  # (N,C) float32
    labels: np.ndarray  # (200,200,16) uint8
    region: np.ndarray  # (200,200,16) bool loss region


@dataclass
class TrainConfig:
    data: Path
    out: Path
    epochs: int = 20
    batch_size: int = 2
    lr: float = 1e-4
    device: str = "cpu"
    seed: int = 0
    resume: bool = False
    split: str = "train"
    max_minutes: float | None = None
    feature_noise: float = 0.05
    max_shift: int = 4
    drop_fraction: float = 0.1
    limit_frames: int | None = None  # only the first N frames of the split (quick checks)
    model: ModelConfig = field(default_factory=ModelConfig)
    command: str = ""
    progress: bool = True


def prepare(frame, image_encoder=None, cameras=("CAM_FRONT",), sweeps: int = 1) -> Sample | None:
    """Fusion + GT + loss region of one frame; None when it has no GT."""
    if frame.gt is None:
        return None
    fused = fuse(frame, image_encoder, cameras, sweeps)
    return Sample(
        frame.sample_token,
        fused.coords,
        fused.feats,
        np.asarray(frame.gt.semantics, dtype=np.uint8),
        evaluation_mask(frame, native_region(cameras)),
    )


def shift_volume(vol: np.ndarray, dx: int, dy: int, fill) -> np.ndarray:
    """Translate a (X,Y,Z) volume by (dx,dy) cells, cropping at the border and filling with ``fill``."""
    out = np.full_like(vol, fill)
    X, Y = vol.shape[:2]
    xs, xd = (slice(0, X - dx), slice(dx, X)) if dx >= 0 else (slice(-dx, X), slice(0, X + dx))
    ys, yd = (slice(0, Y - dy), slice(dy, Y)) if dy >= 0 else (slice(-dy, Y), slice(0, Y + dy))
    out[xd, yd] = vol[xs, ys]
    return out


def augment(s: Sample, rng: np.random.Generator, cfg: TrainConfig) -> Sample:
    dx, dy = (int(v) for v in rng.integers(-cfg.max_shift, cfg.max_shift + 1, size=2))
    coords = s.coords + np.array([dx, dy, 0])
    X, Y, Z = s.labels.shape
    inside = (coords[:, 0] >= 0) & (coords[:, 0] < X) & (coords[:, 1] >= 0) & (coords[:, 1] < Y)
    feats = s.feats[inside]
    feats = feats + rng.normal(0.0, cfg.feature_noise, size=feats.shape).astype(np.float32)
    region = shift_volume(s.region, dx, dy, False)
    region &= rng.random(region.shape) >= cfg.drop_fraction
    return Sample(s.token, coords[inside], feats, shift_volume(s.labels, dx, dy, FREE), region)


def collate(samples: list[Sample], device) -> tuple[SparseTensor, Targets]:
    def with_batch(arrs):
        rows = [np.concatenate([np.full((len(a), 1), b, np.int64), a], 1) for b, a in enumerate(arrs)]
        return torch.from_numpy(np.concatenate(rows, 0)).to(device)

    x = SparseTensor(
        with_batch([s.coords for s in samples]),
        torch.from_numpy(np.concatenate([s.feats for s in samples], 0)).to(device),
        batch_size=len(samples),
    )
    labels = np.stack([s.labels for s in samples])
    region = np.stack([s.region for s in samples])
    occupied = with_batch([np.argwhere((s.labels != FREE) & s.region) for s in samples])
    t = Targets(
        occupied=occupied,
        region=with_batch([np.argwhere(s.region) for s in samples]),
        labels=torch.from_numpy(labels).to(device).long(),
        region_dense=torch.from_numpy(region).to(device),
    )
    return x, t


def class_counts(samples: list[Sample]) -> np.ndarray:
    """(18,) int64 GT voxels per class inside the loss regions."""
    out = np.zeros(NUM_CLASSES, np.int64)
    for s in samples:
        out += np.bincount(s.labels[s.region].astype(np.int64), minlength=NUM_CLASSES)
    return out


# --- distributed helpers ---------------------------------------------------------------------
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> tuple[Dist, torch.device]:
    dev = check_device(device)  # before any work: "cuda" without CUDA is one line, not a late traceback
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(), dev
    d = Dist(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if dev.type == "cuda":
        dev = torch.device("cuda", d.local_rank)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return d, dev


def _all_reduce(t: torch.Tensor, d: Dist, op=None) -> torch.Tensor:
    if d.world > 1:
        dist.all_reduce(t, op=op or dist.ReduceOp.SUM)
    return t


def state_path(out: Path) -> Path:
    w, _ = ckpt.paths(out)
    return w.with_name(w.name.removesuffix(".safetensors") + ".state.pt")


def check_outputs(out: Path) -> None:
    """Every file training writes (weights, JSON, state) can be written: checked before the first
    frame is read, not found out after the first epoch."""
    out = Path(out)
    if out.is_dir():
        raise DataError(f"--out {out}: is a folder; give a checkpoint file name such as {out / 'model.safetensors'}")
    for p in (*ckpt.paths(out), state_path(out)):
        if p.is_dir():
            raise DataError(f"--out {out}: {p} is a folder in the way of the checkpoint; choose another name")
        atomic.check_writable(p, f"--out {out}", create_parent=True)


STATE_KEYS = ("epoch", "optimizer", "scheduler")


def load_state(path: Path) -> dict:
    """The ``--resume`` state, loaded weights-only (a pickle that wants to run code is refused, never
    run); a corrupt, truncated or foreign file raises DataError naming it."""
    hint = "delete it to train from scratch, or resume from another checkpoint"
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is never unpickled
        raise DataError(f"--resume: training state {path} cannot be read (not a state file occmodel train writes: "
                        f"damaged, truncated, or a plain pickle, which is not loaded since it could run code); {hint}")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols on stderr: the one line below says it
            warnings.simplefilter("ignore")
            st = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError... depending on the damage
        text = str(e)
        if "Unsupported global" in text:
            why = "it refers to Python code, not only tensors and numbers; it is not loaded since that could run code"
        else:
            why = next((ln.strip() for ln in text.splitlines() if ln.strip()), type(e).__name__)[:200]
        raise DataError(f"--resume: training state {path} cannot be read ({why}); {hint}") from None
    if not isinstance(st, dict) or any(k not in st for k in STATE_KEYS):
        raise DataError(f"--resume: {path} is not an occmodel training state (expected keys {', '.join(STATE_KEYS)}); {hint}")
    return st


def load_samples(cfg: TrainConfig, d: Dist, image_encoder, console: Console) -> tuple[list[Sample], int, int]:
    """This rank's preprocessed frames, plus (frames skipped without GT, frames skipped as too sparse)."""
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(cfg.data)
    tokens = [t for scene in ds.split_scenes(cfg.split) for t in ds.sample_tokens(scene)]
    if cfg.limit_frames:
        tokens = tokens[: cfg.limit_frames]
    mine = tokens[d.rank :: d.world]
    samples, no_gt, sparse = [], 0, 0
    with _progress(cfg.progress and d.main, console) as prog:
        task = prog.add_task(f"preprocessing {cfg.split}", total=len(mine), info="")
        for tok in mine:
            s = prepare(ds.frame(tok, sweeps=cfg.model.sweeps - 1), image_encoder, cfg.model.cameras, cfg.model.sweeps)
            if s is None:
                no_gt += 1
            elif len(s.coords) < MIN_INPUT_VOXELS or not ((s.labels != FREE) & s.region).any():
                sparse += 1
            else:
                samples.append(s)
            prog.advance(task)
    return samples, no_gt, sparse


def _progress(enabled: bool, console: Console) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=not enabled, transient=False,
    )


def train(cfg: TrainConfig, console: Console | None = None) -> dict:
    """Train and write ``cfg.out`` (+ .json, .state.pt) after every epoch; returns a summary dict."""
    console = console or Console()
    d, device = init_distributed(cfg.device)
    if d.main:
        check_outputs(cfg.out)
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)  # same initial weights on every rank (DDP also broadcasts them)
    model = OccupancyNet(cfg.model).to(device)

    samples, no_gt, sparse = load_samples(cfg, d, model.image_encoder, console)
    totals = _all_reduce(torch.tensor([len(samples), no_gt, sparse], dtype=torch.long), d)
    n_frames, no_gt, sparse = (int(v) for v in totals)
    counts = _all_reduce(torch.from_numpy(class_counts(samples)), d).numpy()
    if n_frames == 0:
        raise ValueError(f"no usable training frames in split {cfg.split!r} of {cfg.data} "
                         f"({no_gt} without ground truth, {sparse} with too few LiDAR voxels in the camera)")
    weights = class_balanced_weights(counts, cfg.model.cb_beta)
    if d.main:
        console.print(f"{n_frames} training frames ({no_gt} skipped without GT, {sparse} too sparse); "
                      f"preprocessed in {time.perf_counter() - t_start:.0f} s")
    steps_per_epoch = max(len(samples) // cfg.batch_size, 1 if samples else 0)
    steps_per_epoch = int(_all_reduce(torch.tensor(steps_per_epoch), d, dist.ReduceOp.MIN if d.world > 1 else None))
    if steps_per_epoch == 0:
        raise ValueError(f"rank {d.rank} holds no training frame: use fewer processes than the {n_frames} frames")

    loss_fn = OccupancyLoss(cfg.model.loss, cfg.model.lam, weights, cfg.model.focal_gamma).to(device)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    total_steps = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / max(total_steps, 1)))
    )
    start_epoch, elapsed_before = 0, 0.0
    if cfg.resume:
        sp = state_path(cfg.out)
        if not sp.is_file():
            raise ValueError(f"--resume: no training state {sp} beside {cfg.out}; train without --resume first")
        try:
            ckpt.load_weights(model, cfg.out)
        except (ValueError, DataError) as e:  # e names the file and what differs
            raise DataError(f"--resume: {e}; pass the model switches of the run that wrote it "
                            "(--cameras, --sweeps, --enc-channels, ...)") from None
        st = load_state(sp)
        try:
            opt.load_state_dict(st["optimizer"])
            sched.load_state_dict(st["scheduler"])
            start_epoch, elapsed_before = int(st["epoch"]), float(st.get("elapsed_s", 0.0))
        except (ValueError, KeyError, TypeError, RuntimeError) as e:
            raise DataError(f"--resume: training state {sp} does not fit this model and optimizer ({e}); "
                            "delete it to train from scratch") from None
        if start_epoch >= cfg.epochs:
            raise ValueError(f"--resume: {cfg.out} is already trained for {start_epoch} epochs; pass --epochs > {start_epoch}")
        if d.main:
            console.print(f"resumed after epoch {start_epoch} of {cfg.epochs}")

    net = model
    if d.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    rng = np.random.default_rng(cfg.seed * 1000 + d.rank)
    for _ in range(start_epoch):  # resumed runs continue the same shuffling sequence
        rng.permutation(len(samples))
    history = []
    t_train = time.perf_counter()
    summary = {}
    stopped_early = False
    with _progress(cfg.progress and d.main, console) as prog:
        task = prog.add_task("training", total=(cfg.epochs - start_epoch) * steps_per_epoch, info="")
        for epoch in range(start_epoch, cfg.epochs):
            model.train()
            order = rng.permutation(len(samples))
            sums = np.zeros(3)  # total loss sum, semantic loss sum, steps
            tp = npred = ngt = 0
            for step in range(steps_per_epoch):
                batch = [augment(samples[i], rng, cfg) for i in order[step * cfg.batch_size:(step + 1) * cfg.batch_size]]
                x, t = collate(batch, device)
                out = net(x, t.occupied)
                terms = loss_fn(out, t)
                opt.zero_grad(set_to_none=True)
                terms["total"].backward()
                opt.step()
                sched.step()
                a, b, c = batch_iou_counts(out, t)
                tp, npred, ngt = tp + a, npred + b, ngt + c
                sums += [terms["total"].item(), terms["sem"].item(), 1]
                iou = tp / max(npred + ngt - tp, 1)
                info = f"ep {epoch + 1}/{cfg.epochs} loss {sums[0] / sums[2]:.3f} IoU {iou:.3f}"
                prog.update(task, advance=1, info=info)
                if d.main and not console.is_terminal and (step + 1) % LOG_EVERY == 0:
                    # a log file gets no live progress bar: print a line now and then instead
                    console.print(f"  step {step + 1}/{steps_per_epoch} {info} "
                                  f"({time.perf_counter() - t_train:.0f} s)")
            stats = _all_reduce(torch.tensor([sums[0], sums[1], sums[2], tp, npred, ngt], dtype=torch.float64), d)
            loss = float(stats[0] / stats[2])
            iou = float(stats[3] / max(stats[4] + stats[5] - stats[3], 1))
            elapsed = elapsed_before + time.perf_counter() - t_train
            history.append({"epoch": epoch + 1, "loss": loss, "sem_loss": float(stats[1] / stats[2]),
                            "train_iou": iou, "lr": sched.get_last_lr()[0], "elapsed_s": elapsed})
            summary = {
                "command": cfg.command,
                "data": {"dataroot": _shown_dataroot(cfg.data), "split": cfg.split, "frames": n_frames,
                         "skipped_no_gt": no_gt, "skipped_sparse": sparse, "class_counts": [int(v) for v in counts]},
                "epochs": cfg.epochs, "epochs_done": epoch + 1, "steps_per_epoch": steps_per_epoch,
                "batch_size": cfg.batch_size, "world_size": d.world, "lr": cfg.lr, "seed": cfg.seed,
                "augmentation": {"feature_noise": cfg.feature_noise, "max_shift": cfg.max_shift,
                                 "drop_fraction": cfg.drop_fraction},
                "duration_s": elapsed, "history": history[-5:] if len(history) > 5 else history,
                "final_loss": loss, "final_train_iou": iou,
            }
            # ranks measure slightly different times: stop all of them together when any one is over the limit
            stop = torch.tensor(int(cfg.max_minutes is not None and elapsed > cfg.max_minutes * 60
                                    and epoch + 1 < cfg.epochs))
            stopped_early = bool(_all_reduce(stop, d, dist.ReduceOp.MAX if d.world > 1 else None))
            summary["stopped_early"] = stopped_early
            if d.main:
                ckpt.save(cfg.out, model, weights, summary)
                st = {"epoch": epoch + 1, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                      "elapsed_s": elapsed}
                atomic.write_with(state_path(cfg.out), lambda tmp: torch.save(st, tmp))
                console.print(f"epoch {epoch + 1}/{cfg.epochs}: loss {loss:.4f} (semantic {history[-1]['sem_loss']:.4f}) "
                              f"train IoU {iou:.3f} lr {history[-1]['lr']:.2e} elapsed {elapsed / 60:.1f} min")
            if d.world > 1:
                dist.barrier()
            if stopped_early:
                if d.main:
                    console.print(f"stopping after epoch {epoch + 1}: --max-minutes {cfg.max_minutes} reached")
                break
    if d.world > 1 and dist.is_initialized():
        dist.destroy_process_group()
    return summary


def _shown_dataroot(data) -> str:
    """How the training data is named in the checkpoint: never a path of one machine's cache."""
    from occmodel.data.cache import default_dataroot

    try:
        if Path(data).resolve() == default_dataroot().resolve():
            return f"embedded:{default_dataroot().name}"
    except OSError:
        pass
    return str(data)
