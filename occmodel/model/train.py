"""Training of the occupancy network (single process, or several under ``torchrun`` with DDP).

- Frames are preprocessed once (reading + fusion + GT + loss region) into memory, so epochs never re-decode
  JPEGs; frames without GT are skipped and counted. Under DDP every rank preprocesses and trains on
  its own shard (frames rank::world_size); class counts are summed over all ranks.
- Data path: ``torch.utils.data.DataLoader`` workers (``TrainConfig.workers``; default ``default_workers``)
  read and fuse the frames in the preprocessing pass, and augment and collate every batch while the
  device trains on the previous one; batches arrive in pinned memory on CUDA and are copied without a
  wait. Each item's augmentation draws from its own generator seeded by (seed, rank, epoch, position), so
  a run is the same for a seed whatever the worker count, and a resumed run continues the same sequence.
- Augmentation per use of a frame: N(0, 0.05) noise on the normalised features ("5 %"), one random
  translation of -4..4 voxels in x and y applied to input and GT together (cropped to the grid; z is
  not shifted, the ground would leave the 16-cell column), 10 % of the loss-region voxels dropped.
- A step reads nothing back to the host: losses and IoU counts are summed on the device and read once
  per ``LOG_EVERY`` steps and at the end of an epoch.
- Learning rate: ``--lr`` is the rate for a global batch of ``LR_BASE_BATCH`` frames; the rate used is
  scaled linearly with the global batch (batch size x processes; Goyal et al. 2017), see ``scaled_lr``.
- Adam + cosine annealing per step over all epochs; a checkpoint is written atomically after every
  epoch (weights + JSON), and ``NAME.state.pt`` (``--resume``) after every epoch and every
  ``save_every`` steps or ``STATE_EVERY_S`` seconds: weights, optimizer, scheduler, RNG, the epoch's
  step and running sums, so a killed run resumes at the step it had reached and ends with the weights
  an uninterrupted run would have. The state is written before the weights it goes with, and holds
  them itself: a kill between the two files costs nothing.
- CUDA: TF32 on for cuBLAS and cuDNN alike (``TrainConfig.tf32``; ``occmodel.runtime.precision``);
  under DDP the process group is ``cpu:gloo,cuda:nccl`` and every collective's tensor is on the
  training device.
"""

from __future__ import annotations

import copy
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
from occmodel.runtime.precision import set_fp32_precision
from occmodel.model.fusion import fuse
from occmodel.model.losses import OccupancyLoss, Targets, batch_iou_counts, class_balanced_weights
from occmodel.eval.metrics import evaluation_mask, native_region
from occmodel.model.network import ModelConfig, OccupancyNet
from occmodel.sparse import SparseTensor
from occmodel.sparse import nn as spnn

LOG_EVERY = 20  # steps between host reads of the running loss (progress info; log lines off a terminal)
LR_BASE_BATCH = 2  # --lr is the rate for this global batch (the default --batch-size on one process)
MIN_INPUT_VOXELS = 8  # fewer than this cannot fill BatchNorm statistics; such frames are skipped in training
STATE_EVERY_S = 300.0  # a killed run loses at most this much work (plus one step) by default
STATE_FORMAT = 2  # 2: the state holds the weights, RNG and the epoch's step; 1 (no "format"): epoch ends only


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
    version: str | None = None  # nuScenes version folder (None: the one the dataroot holds)
    occ_root: Path | None = None  # where the ground truth lives (None: the dataroot)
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
    workers: int | None = None  # DataLoader worker processes; None: default_workers(device, world)
    scale_lr: bool = True  # scale --lr with the global batch (scaled_lr)
    tf32: bool = True  # CUDA: TF32 matmuls and convolutions (occmodel.runtime.precision)
    save_every: int = 0  # also write the resume state every N steps (0: every STATE_EVERY_S seconds)


def scaled_lr(lr: float, batch_size: int, world: int, scale: bool = True) -> float:
    """The rate used: ``lr`` x global batch / ``LR_BASE_BATCH`` (the linear scaling rule: the same
    step per frame whatever the batch and process count), or ``lr`` itself with ``scale=False``."""
    return lr * batch_size * world / LR_BASE_BATCH if scale else lr


def default_workers(device: torch.device, world: int = 1) -> int:
    """DataLoader workers per process: on CUDA the CPU cores this process's share leaves beside its
    main thread (at most 6; at least 1); on a CPU the cores compute the network, so workers only where
    there are more than 4 cores per process."""
    cores = max((os.cpu_count() or 1) // max(world, 1), 1)
    if torch.device(device).type == "cuda":
        return max(1, min(6, cores - 1))
    return 0 if cores <= 4 else 2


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


@dataclass
class HostBatch:
    """A collated batch on the host (pinned by the DataLoader on CUDA): what ``to_device`` copies."""

    coords: torch.Tensor  # (N,4) long
    feats: torch.Tensor  # (N,C) float32
    batch_size: int
    occupied: torch.Tensor  # (M,4) long
    region: torch.Tensor  # (R,4) long
    labels: torch.Tensor  # (B,X,Y,Z) uint8
    region_dense: torch.Tensor  # (B,X,Y,Z) bool

    def pin_memory(self) -> "HostBatch":  # the DataLoader's pin_memory calls this on custom batch types
        return HostBatch(self.coords.pin_memory(), self.feats.pin_memory(), self.batch_size, self.occupied.pin_memory(),
                         self.region.pin_memory(), self.labels.pin_memory(), self.region_dense.pin_memory())


def collate_host(samples: list[Sample]) -> HostBatch:
    def with_batch(arrs):
        rows = [np.concatenate([np.full((len(a), 1), b, np.int64), a], 1) for b, a in enumerate(arrs)]
        return torch.from_numpy(np.concatenate(rows, 0))

    return HostBatch(
        with_batch([s.coords for s in samples]),
        torch.from_numpy(np.concatenate([s.feats for s in samples], 0)),
        len(samples),
        with_batch([np.argwhere((s.labels != FREE) & s.region) for s in samples]),
        with_batch([np.argwhere(s.region) for s in samples]),
        torch.from_numpy(np.stack([s.labels for s in samples])),
        torch.from_numpy(np.stack([s.region for s in samples])),
    )


def to_device(h: HostBatch, device) -> tuple[SparseTensor, Targets]:
    """The batch on ``device``; from pinned memory the copies are queued without waiting (non_blocking),
    and the labels travel as uint8, widened on the device."""
    def mv(t):
        return t.to(device, non_blocking=True)

    x = SparseTensor(mv(h.coords), mv(h.feats), batch_size=h.batch_size)
    return x, Targets(occupied=mv(h.occupied), region=mv(h.region), labels=mv(h.labels).long(),
                      region_dense=mv(h.region_dense))


# --- the data path: DataLoader datasets (module level, so that spawned workers can unpickle them) ---
def open_training_data(cfg: TrainConfig):
    from occmodel.data.nuscenes import NuScenes

    return NuScenes(cfg.data, cfg.version, occ_root=cfg.occ_root)


def _as_list(items):
    return list(items)


class FrameDataset(torch.utils.data.Dataset):
    """Preprocessing: item i = (i, ``prepare`` of token i, or None without GT). The dataset is opened
    lazily in each worker; the image encoder (if any) runs where it is (a CPU copy in workers)."""

    def __init__(self, cfg: TrainConfig, tokens, image_encoder, cameras, sweeps: int):
        self.cfg, self.tokens, self.encoder, self.cameras, self.sweeps = cfg, list(tokens), image_encoder, cameras, sweeps
        self._ds = None

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, i: int):
        if self._ds is None:
            self._ds = open_training_data(self.cfg)
        frame = self._ds.frame(self.tokens[i], sweeps=self.sweeps - 1)
        return i, prepare(frame, self.encoder, self.cameras, self.sweeps)


class AugmentedDataset(torch.utils.data.Dataset):
    """Training: item (epoch, position, index) = ``augment`` of sample ``index`` with a generator of its
    own seeded by (seed, rank, epoch, position): independent of which worker makes it."""

    def __init__(self, samples: list[Sample], cfg: TrainConfig, rank: int):
        self.samples, self.cfg, self.rank = samples, cfg, rank

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, key):
        epoch, pos, index = key
        rng = np.random.default_rng([self.cfg.seed, self.rank, epoch, pos])
        return augment(self.samples[index], rng, self.cfg)


class EpochBatches(torch.utils.data.Sampler):
    """``steps`` batches of ``batch_size`` keys (epoch, position, index) over a permutation of the
    samples drawn from (seed, rank, epoch); ``set_epoch`` before each epoch (``start``: the first
    step to yield, when a resumed run goes on mid-epoch: the order is the same, the steps before it
    are not drawn again)."""

    def __init__(self, n: int, batch_size: int, steps: int, seed: int, rank: int):
        self.n, self.batch_size, self.steps, self.seed, self.rank = n, batch_size, steps, seed, rank
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def __len__(self) -> int:
        return self.steps - self.start

    def __iter__(self):
        order = np.random.default_rng([self.seed, self.rank, self.epoch, 1 << 20]).permutation(self.n)
        for step in range(self.start, self.steps):
            lo = step * self.batch_size
            yield [(self.epoch, lo + j, int(order[lo + j])) for j in range(self.batch_size)]


def _collate_augmented(samples):
    return collate_host(list(samples))


def batch_loader(samples: list[Sample], cfg: TrainConfig, rank: int, steps: int, device: torch.device,
                 workers: int) -> tuple[torch.utils.data.DataLoader, EpochBatches]:
    """The training batches: augmentation and collation in ``workers`` processes (0: in this one)."""
    sampler = EpochBatches(len(samples), cfg.batch_size, steps, cfg.seed, rank)
    loader = torch.utils.data.DataLoader(
        AugmentedDataset(samples, cfg, rank), batch_sampler=sampler, collate_fn=_collate_augmented,
        num_workers=workers, pin_memory=torch.device(device).type == "cuda", persistent_workers=workers > 0,
        prefetch_factor=2 if workers > 0 else None,
    )
    return loader, sampler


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
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))  # where collectives' tensors live

    @property
    def main(self) -> bool:
        return self.rank == 0


def process_group_backend(dev: torch.device) -> str:
    """NCCL for the CUDA tensors (the gradients, the reductions), gloo beside it for any CPU tensor (a
    barrier, a user's CPU reduction): an NCCL-only group refuses CPU tensors outright."""
    return "cpu:gloo,cuda:nccl" if dev.type == "cuda" else "gloo"


def init_distributed(device: str) -> tuple[Dist, torch.device]:
    dev = check_device(device)  # before any work: "cuda" without CUDA is one line, not a late traceback
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist(device=dev), dev
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend=process_group_backend(dev))
    return Dist(rank, world, local_rank, dev), dev


def _all_reduce(t: torch.Tensor, d: Dist, op=None) -> torch.Tensor:
    """``t`` summed (or ``op``) over the ranks, returned on the training device ``d.device``: the
    collective always gets a tensor there, whatever device ``t`` was made on."""
    t = t.to(d.device)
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


def _state(cfg: TrainConfig, model, opt, sched, epoch: int, step: int, sums, rng: torch.Tensor, elapsed: float,
           steps_per_epoch: int, class_weights=None, summary: dict | None = None) -> dict:
    """What ``--resume`` needs, as tensors and plain data only (loadable weights-only): ``epoch``
    epochs done and ``step`` steps of the next; ``sums``: that epoch's running figures over all ranks."""
    return {
        "format": STATE_FORMAT, "epoch": epoch, "step": step, "steps_per_epoch": steps_per_epoch,
        "batch_size": cfg.batch_size, "seed": cfg.seed, "model_config": model.cfg.to_dict(),
        "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "rng": rng.clone(),
        "sums": None if sums is None else sums.detach().cpu().to(torch.float64),
        "elapsed_s": float(elapsed),
        "class_weights": None if class_weights is None else [float(w) for w in class_weights],
        "summary": summary,
    }


def save_state(out: Path, st: dict) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a Python file: a full disk raises OSError here, not torch's own error
            torch.save(st, f)

    path = state_path(out)
    atomic.ensure_dir(path.parent, f"--out {out}")  # the first state comes before the weights, which made the folder
    atomic.write_with(path, write, f"--out {out}")


def _state_due(cfg: TrainConfig, done: int, world: int, last_save: float) -> bool:
    """A mid-epoch state after ``done`` steps: every ``save_every`` steps, else every ``STATE_EVERY_S``
    seconds on one process (under DDP the ranks must agree on the step, so only ``save_every`` there)."""
    if cfg.save_every:
        return done % cfg.save_every == 0
    return world == 1 and time.perf_counter() - last_save > STATE_EVERY_S


_FIT_HINT = "pass the model switches of the run that wrote it (--cameras, --sweeps, --enc-channels, ...)"


def resume_state(cfg: TrainConfig, model: OccupancyNet) -> dict:
    """The ``--resume`` state of ``cfg.out``, checked against ``model``'s configuration; the weights it
    holds (or, from an older state, the checkpoint's) are loaded into ``model``."""
    sp = state_path(cfg.out)
    if not sp.is_file():
        raise ValueError(f"--resume: no training state {sp} beside {cfg.out}; train without --resume first")
    if all(p.is_file() for p in ckpt.paths(cfg.out)):  # a kill between the two files leaves one: the state has it
        try:
            ckpt.load_weights(model, cfg.out)
        except (ValueError, DataError) as e:  # e names the file and what differs
            raise DataError(f"--resume: {e}; {_FIT_HINT}") from None
    st = load_state(sp)
    if "model" in st:
        hard = ckpt.config_differences(*(
            {k: c.get(k) for k in ckpt.SHAPE_KEYS} for c in (st.get("model_config") or {}, model.cfg.to_dict())))
        try:
            if hard:
                raise ValueError("; ".join(hard))
            model.load_state_dict(st["model"])
        except (ValueError, RuntimeError, TypeError) as e:
            raise DataError(f"--resume: training state {sp} does not fit this model ({str(e).splitlines()[0]}); "
                            f"{_FIT_HINT}") from None
    elif not ckpt.paths(cfg.out)[0].is_file():
        raise DataError(f"--resume: {sp} is an older training state and its weights {ckpt.paths(cfg.out)[0]} are gone; "
                        "train without --resume")
    done = int(st["epoch"])
    if done > cfg.epochs or (done == cfg.epochs and int(st.get("step", 0))):
        raise ValueError(f"--resume: {cfg.out} is already trained for {done} epochs; pass --epochs >= {done}")
    return st


def _apply_state(st: dict, cfg: TrainConfig, model, opt, sched, steps_per_epoch: int):
    """Optimizer, scheduler and RNG from the state; (epoch, step, elapsed seconds, that epoch's sums)."""
    sp = state_path(cfg.out)
    step = int(st.get("step", 0))
    if step and (st.get("steps_per_epoch") != steps_per_epoch or st.get("batch_size") != cfg.batch_size
                 or st.get("seed") != cfg.seed):
        raise DataError(f"--resume: training state {sp} stopped mid-epoch with {st.get('steps_per_epoch')} steps per "
                        f"epoch, batch size {st.get('batch_size')} and seed {st.get('seed')}; this run has "
                        f"{steps_per_epoch}, {cfg.batch_size} and {cfg.seed}: resume with the same data, --batch-size, "
                        "--limit-frames and --seed")
    try:
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        if st.get("rng") is not None:
            torch.set_rng_state(st["rng"])
        sums = st.get("sums")
        return int(st["epoch"]), step, float(st.get("elapsed_s", 0.0)), sums if step else None
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise DataError(f"--resume: training state {sp} does not fit this model and optimizer ({e}); "
                        "delete it to train from scratch") from None


def finished(cfg: TrainConfig, st: dict, model: OccupancyNet, console: Console | None) -> dict:
    """A run that already did its ``cfg.epochs``: the checkpoint is made to match the state (a kill
    may have come between the two files), nothing else is done; the summary says so."""
    summary = dict(st.get("summary") or {})
    if console is not None:
        if "model" in st and not _checkpoint_matches(cfg.out, st):
            ckpt.save(cfg.out, model, st.get("class_weights"), summary)
            console.print(f"{cfg.out}: the checkpoint is rewritten from its training state (the last run ended "
                          "between the two)")
        console.print(f"{cfg.out} is already trained for {st['epoch']} of {cfg.epochs} epochs: nothing to do "
                      f"(pass --epochs > {st['epoch']} to train on)")
    if not summary:
        try:
            summary = dict(ckpt.read_config(cfg.out).get("training") or {})
        except ValueError:
            summary = {}
    summary.setdefault("epochs_done", int(st["epoch"]))
    summary.setdefault("duration_s", float(st.get("elapsed_s", 0.0)))
    return {**summary, "already_done": True}


def _checkpoint_matches(out: Path, st: dict) -> bool:
    """The weights and config beside ``out`` are the ones the state was written with."""
    from safetensors.torch import load_file

    try:
        meta = ckpt.read_config(out)
        have = load_file(str(ckpt.paths(out)[0]))
    except Exception:  # noqa: BLE001 - any damage: rewrite
        return False
    want = st["model"]
    return ((meta.get("training") or {}).get("epochs_done") == (st.get("summary") or {}).get("epochs_done")
            and set(have) == set(want) and all(torch.equal(have[k], want[k]) for k in want))


def load_samples(cfg: TrainConfig, d: Dist, image_encoder, console: Console,
                 workers: int = 0) -> tuple[list[Sample], int, int]:
    """This rank's preprocessed frames, plus (frames skipped without GT, frames skipped as too sparse);
    read and fused by ``workers`` DataLoader processes (0: in this one), kept in token order."""
    from occmodel.data.keyframes import split_tokens

    ds = open_training_data(cfg)
    tokens = split_tokens(ds, cfg.split)
    if cfg.limit_frames:
        tokens = tokens[: cfg.limit_frames]
    mine = tokens[d.rank :: d.world]
    if workers > 0 and image_encoder is not None:
        # workers are CPU processes: they run a CPU copy of the fixed encoder, never the GPU's
        image_encoder = copy.deepcopy(image_encoder).cpu()
    loader = torch.utils.data.DataLoader(
        FrameDataset(cfg, mine, image_encoder, cfg.model.cameras, cfg.model.sweeps), batch_size=1,
        collate_fn=_as_list, num_workers=min(workers, len(mine)),
    )
    found: dict[int, Sample | None] = {}
    with _progress(cfg.progress and d.main, console) as prog:
        task = prog.add_task(f"preprocessing {cfg.split}", total=len(mine), info="")
        for batch in loader:
            for i, s in batch:
                found[i] = s
                prog.advance(task)
    samples, no_gt, sparse = [], 0, 0
    for i in range(len(mine)):
        s = found[i]
        if s is None:
            no_gt += 1
        elif len(s.coords) < MIN_INPUT_VOXELS or not ((s.labels != FREE) & s.region).any():
            sparse += 1
        else:
            samples.append(s)
    return samples, no_gt, sparse


def _progress(enabled: bool, console: Console) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=not enabled, transient=False,
    )


def bn_weight_touch(model: torch.nn.Module):
    """``() -> 0-valued tensor`` depending on every BatchNorm weight. A sparse BatchNorm of a level with
    at most one site uses only its bias (its normalised value is 0), so its weight would get no gradient
    and DDP (find_unused_parameters=False) would stop with "Expected to have finished reduction". Added
    to the loss, this gives such a weight its true gradient, 0, at the cost of a few tiny kernels,
    instead of find_unused_parameters' walk over the autograd graph every step."""
    ws = [m.weight for m in model.modules() if isinstance(m, spnn.BatchNorm) and m.affine and m.weight.requires_grad]

    def touch():
        return torch.stack([w.sum() for w in ws]).sum() * 0.0 if ws else torch.zeros(())
    return touch


def train_step(net, loss_fn, opt, sched, x: SparseTensor, t: Targets, touch) -> torch.Tensor:
    """One optimisation step; returns (5,) float64 on the device: total loss, semantic loss, IoU counts
    (tp, predicted, GT). Nothing is read back to the host here."""
    out = net(x, t.occupied)
    terms = loss_fn(out, t)
    opt.zero_grad(set_to_none=True)
    (terms["total"] + touch()).backward()
    opt.step()
    sched.step()
    with torch.no_grad():
        dt = _acc_dtype(terms["total"].device)  # float64: voxel counts stay exact past 2**24
        return torch.cat([torch.stack([terms["total"].detach(), terms["sem"].detach()]).to(dt),
                          batch_iou_counts(out, t).to(dt)])


def _acc_dtype(device: torch.device) -> torch.dtype:
    return torch.float32 if device.type == "mps" else torch.float64  # MPS has no float64


def train(cfg: TrainConfig, console: Console | None = None) -> dict:
    """Train and write ``cfg.out`` (+ .json, .state.pt) after every epoch; returns a summary dict."""
    console = console or Console()
    d, device = init_distributed(cfg.device)
    if device.type == "cuda":
        set_fp32_precision("tf32" if cfg.tf32 else "fp32")
    workers = default_workers(device, d.world) if cfg.workers is None else int(cfg.workers)
    if d.main:
        check_outputs(cfg.out)
        for p in (*ckpt.paths(cfg.out), state_path(cfg.out)):
            atomic.remove_stale(p)  # what a killed run was writing
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)  # same initial weights on every rank (DDP also broadcasts them)
    model = OccupancyNet(cfg.model).to(device)
    st = resume_state(cfg, model) if cfg.resume else None
    if st is not None and int(st["epoch"]) >= cfg.epochs:  # finished: running the same command again is safe
        summary = finished(cfg, st, model, console if d.main else None)
        if d.world > 1 and dist.is_initialized():
            dist.destroy_process_group()
        return summary

    samples, no_gt, sparse = load_samples(cfg, d, model.image_encoder, console, workers)
    totals = _all_reduce(torch.tensor([len(samples), no_gt, sparse], dtype=torch.long), d)
    n_frames, no_gt, sparse = totals.tolist()
    counts = _all_reduce(torch.from_numpy(class_counts(samples)), d).cpu().numpy()
    if n_frames == 0:
        raise ValueError(f"no usable training frames in split {cfg.split!r} of {cfg.data} "
                         f"({no_gt} without ground truth, {sparse} with too few LiDAR voxels in the camera)")
    weights = class_balanced_weights(counts, cfg.model.cb_beta)
    if d.main:
        console.print(f"{n_frames} training frames ({no_gt} skipped without GT, {sparse} too sparse); "
                      f"preprocessed in {time.perf_counter() - t_start:.0f} s")
    steps_per_epoch = max(len(samples) // cfg.batch_size, 1 if samples else 0)
    steps_per_epoch = int(_all_reduce(torch.tensor(steps_per_epoch), d, dist.ReduceOp.MIN if d.world > 1 else None).item())
    if steps_per_epoch == 0:
        raise ValueError(f"rank {d.rank} holds no training frame: use fewer processes than the {n_frames} frames")
    # a batch larger than this rank's frames repeats none of them: the batch is what the shard holds
    batch_size = min(cfg.batch_size, len(samples))

    loss_fn = OccupancyLoss(cfg.model.loss, cfg.model.lam, weights, cfg.model.focal_gamma).to(device)
    lr = scaled_lr(cfg.lr, cfg.batch_size, d.world, cfg.scale_lr)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    total_steps = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / max(total_steps, 1)))
    )
    start_epoch, start_step, elapsed_before, acc_before = 0, 0, 0.0, None
    if st is not None:
        start_epoch, start_step, elapsed_before, acc_before = _apply_state(st, cfg, model, opt, sched, steps_per_epoch)
        if d.main:
            where = f" at step {start_step} of {steps_per_epoch}" if start_step else ""
            console.print(f"resumed after epoch {start_epoch} of {cfg.epochs}{where}")

    net = model
    if d.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    touch = bn_weight_touch(model)
    loader, batches = batch_loader(samples, cfg if batch_size == cfg.batch_size else
                                   _with(cfg, batch_size=batch_size), d.rank, steps_per_epoch, device, workers)
    history = []
    t_train = time.perf_counter()
    summary = {}
    stopped_early = False
    with _progress(cfg.progress and d.main, console) as prog:
        task = prog.add_task("training", total=(cfg.epochs - start_epoch) * steps_per_epoch, info="")
        prog.advance(task, start_step)
        last_save = time.perf_counter()
        for epoch in range(start_epoch, cfg.epochs):
            model.train()
            first = start_step if epoch == start_epoch else 0
            batches.set_epoch(epoch, first)
            acc = torch.zeros(6, dtype=_acc_dtype(device), device=device)  # 5 step figures + steps
            if first and acc_before is not None and d.main:  # the sums of all ranks so far, held once
                acc += acc_before.to(device=device, dtype=acc.dtype)
            one = torch.ones(1, dtype=acc.dtype, device=device)
            rng_at_start = torch.get_rng_state()  # before the loader draws its seed: a resumed epoch draws the same
            for step, hb in enumerate(loader, first):
                x, t = to_device(hb, device)
                acc += torch.cat([train_step(net, loss_fn, opt, sched, x, t, touch).to(acc.dtype), one])
                prog.advance(task)
                if step + 1 < steps_per_epoch and _state_due(cfg, step + 1, d.world, last_save):
                    sums = _all_reduce(acc.clone(), d)  # a collective: due on every rank at the same step
                    if d.main:
                        save_state(cfg.out, _state(cfg, model, opt, sched, epoch, step + 1, sums, rng_at_start,
                                                   elapsed_before + time.perf_counter() - t_train, steps_per_epoch))
                    last_save = time.perf_counter()
                if (step + 1) % LOG_EVERY == 0 or step + 1 == steps_per_epoch:
                    tot, _, tp, npred, ngt, n = acc.tolist()  # the one host read of the interval
                    info = (f"ep {epoch + 1}/{cfg.epochs} loss {tot / max(n, 1):.3f} "
                            f"IoU {tp / max(npred + ngt - tp, 1):.3f}")
                    prog.update(task, info=info)
                    if d.main and not console.is_terminal and (step + 1) % LOG_EVERY == 0:
                        # a log file gets no live progress bar: print a line now and then instead
                        console.print(f"  step {step + 1}/{steps_per_epoch} {info} "
                                      f"({time.perf_counter() - t_train:.0f} s)")
            tot, sem, tp, npred, ngt, n = _all_reduce(acc, d).tolist()
            loss = tot / n
            iou = tp / max(npred + ngt - tp, 1)
            elapsed = elapsed_before + time.perf_counter() - t_train
            history.append({"epoch": epoch + 1, "loss": loss, "sem_loss": sem / n,
                            "train_iou": iou, "lr": sched.get_last_lr()[0], "elapsed_s": elapsed})
            summary = {
                "command": cfg.command,
                "data": {"dataroot": _shown_dataroot(cfg.data), "split": cfg.split, "frames": n_frames,
                         "skipped_no_gt": no_gt, "skipped_sparse": sparse, "class_counts": [int(v) for v in counts]},
                "epochs": cfg.epochs, "epochs_done": epoch + 1, "steps_per_epoch": steps_per_epoch,
                "batch_size": cfg.batch_size, "world_size": d.world, "lr": cfg.lr, "lr_scaled": lr,
                "lr_rule": (f"lr x batch_size x world_size / {LR_BASE_BATCH}" if cfg.scale_lr else "as given"),
                "seed": cfg.seed, "workers": workers,
                "fp32_precision": ("tf32" if cfg.tf32 else "fp32") if device.type == "cuda" else "fp32",
                "augmentation": {"feature_noise": cfg.feature_noise, "max_shift": cfg.max_shift,
                                 "drop_fraction": cfg.drop_fraction},
                "duration_s": elapsed, "history": history[-5:] if len(history) > 5 else history,
                "final_loss": loss, "final_train_iou": iou,
            }
            # ranks measure slightly different times: stop all of them together when any one is over the limit
            stop = torch.tensor(int(cfg.max_minutes is not None and elapsed > cfg.max_minutes * 60
                                    and epoch + 1 < cfg.epochs))
            stopped_early = bool(_all_reduce(stop, d, dist.ReduceOp.MAX if d.world > 1 else None).item())
            summary["stopped_early"] = stopped_early
            if d.main:
                # the state first: it holds the weights too, so a kill before the checkpoint is written costs nothing
                save_state(cfg.out, _state(cfg, model, opt, sched, epoch + 1, 0, None, torch.get_rng_state(),
                                           elapsed, steps_per_epoch, weights, summary))
                ckpt.save(cfg.out, model, weights, summary)
                last_save = time.perf_counter()
                console.print(f"epoch {epoch + 1}/{cfg.epochs}: loss {loss:.4f} (semantic {history[-1]['sem_loss']:.4f}) "
                              f"train IoU {iou:.3f} lr {history[-1]['lr']:.2e} elapsed {elapsed / 60:.1f} min")
            if d.world > 1:
                dist.barrier()
            if stopped_early:
                if d.main:
                    console.print(f"stopping after epoch {epoch + 1}: --max-minutes {cfg.max_minutes} reached")
                break
    del loader  # its persistent workers end here, not at interpreter exit
    if d.world > 1 and dist.is_initialized():
        dist.destroy_process_group()
    return summary


def _with(cfg: TrainConfig, **kw) -> TrainConfig:
    from dataclasses import replace

    return replace(cfg, **kw)


def _shown_dataroot(data) -> str:
    """How the training data is named in the checkpoint: never a path of one machine's cache."""
    from occmodel.data.cache import default_dataroot

    try:
        if Path(data).resolve() == default_dataroot().resolve():
            return f"embedded:{default_dataroot().name}"
    except OSError:
        pass
    return str(data)
