"""Inference on one Frame: fusion -> completion U-Net -> semantic U-Net -> a labelled 200x200x16 volume,
plus what each completion decoder level generated and kept (the viewer shows it)."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from occmodel.model import checkpoint as ckpt
from occmodel import geometry
from occmodel.classes import FREE
from occmodel.runtime.choices import Precision
from occmodel.runtime.device import check_device
from occmodel.model.fusion import FusedInput, fuse
from occmodel.sparse import SparseTensor


@dataclass
class LevelRecord:
    """One decoder level, coarse to fine."""

    stride: tuple[int, int, int]
    coords: np.ndarray  # (M,3) int64 finest-grid index of each generated voxel's lowest corner
    logits: np.ndarray  # (M,) float32 occupancy logits
    kept: np.ndarray  # (M,) bool, logit > 0 (what survived pruning)


@dataclass
class Prediction:
    labels: np.ndarray  # (200,200,16) uint8, 17 where nothing is predicted
    fused: FusedInput
    levels: list[LevelRecord]
    timings: dict[str, float]  # seconds: fusion, completion, semantic, total
    # (200,200,16,2) float32 velocity (m/s, ego x/y) per voxel where the source predicts flow, else None
    flow: np.ndarray | None = None


DTYPES = {Precision.fp32: torch.float32, Precision.bf16: torch.bfloat16}


def _host(t: torch.Tensor) -> np.ndarray:
    """A tensor as a numpy array: one device -> host copy (none on CPU); bf16 as float32 (numpy has none)."""
    if t.dtype == torch.bfloat16:
        t = t.float()
    return t.numpy() if t.device.type == "cpu" else t.cpu().numpy()


def to_sparse(fused: list[FusedInput], device: str | torch.device = "cpu",
              dtype: torch.dtype = torch.float32) -> SparseTensor:
    """Batch fused inputs into one SparseTensor (batch index = position in the list), features in ``dtype``."""
    coords = [np.concatenate([np.full((len(f), 1), b, np.int64), f.coords], 1) for b, f in enumerate(fused)]
    c = torch.from_numpy(np.concatenate(coords, 0) if coords else np.zeros((0, 4), np.int64)).to(device)
    x = torch.from_numpy(np.concatenate([f.feats for f in fused], 0)).to(device)
    if dtype != x.dtype:
        x = x.to(dtype)
    return SparseTensor(c, x, batch_size=len(fused))


def _stderr_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class Predictor:
    """``Predictor(checkpoint=None, device="cpu").predict(frame) -> Prediction`` (None = bundled weights).

    A multi-sweep model given a frame with fewer previous sweeps than it takes (the first keyframes
    of a scene, a dataset without ``sweeps/``) predicts from the sweeps there are, and says so once
    per Predictor through ``notify`` (default: one line on stderr)."""

    def __init__(self, checkpoint: str | Path | None = None, device: str = "cpu",
                 notify: Callable[[str], None] | None = None, precision: str = "fp32"):
        precision = Precision(precision)  # a member or its value
        self.device = check_device(device)  # "cuda" without CUDA: one line listing what the machine has
        self.model, self.meta = ckpt.load(checkpoint, self.device)
        # what runs (``model`` stays the trained network): the BatchNorms folded into the convolutions
        # (same outputs up to rounding, faster); bf16: that copy's weights and every feature in bfloat16
        # (GEMMs accumulate in float32; on CPUs with AMX several times faster than float32; what it
        # changes is measured in BENCHMARKS.md)
        self.precision, self.dtype = precision, DTYPES[precision]
        self.net = self.model.for_inference().to(self.dtype)
        self.decoder_depth: int = self.model.decoder_depth
        # what a frame must carry for this model: read frames with ``sweeps=predictor.sweeps_to_read``
        self.cameras: list[str] = list(self.model.cfg.cameras)
        self.sweeps_to_read: int = self.model.cfg.sweeps - 1
        self.strides = self.model.cfg.strides()[: self.decoder_depth][::-1]  # coarse to fine
        self.notify = notify or _stderr_line
        self.short_sweep_frames = 0  # frames predicted with fewer previous sweeps than the model takes

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _empty_levels(self) -> list[LevelRecord]:
        z = np.zeros
        return [LevelRecord(s, z((0, 3), np.int64), z(0, np.float32), z(0, bool)) for s in self.strides]

    def predict(self, frame) -> Prediction:
        t0 = time.perf_counter()
        cfg = self.model.cfg
        fused = fuse(frame, self.model.image_encoder, cfg.cameras, cfg.sweeps)
        if cfg.sweeps > 1 and len(frame.sweeps) < cfg.sweeps - 1:
            self._short_sweeps(frame, len(frame.sweeps))
        return self.predict_fused(fused, fusion_s=time.perf_counter() - t0)

    def _short_sweeps(self, frame, have: int) -> None:
        self.short_sweep_frames += 1
        if self.short_sweep_frames == 1:  # once: at every scene's first keyframe this is normal
            self.notify(f"note: {frame.scene_name} keyframe {frame.index} has {have} of the {self.sweeps_to_read} "
                        f"previous LiDAR sweeps this model takes (the sweep chain ends there, or its files are not in "
                        f"the dataset); predicting from the {have + 1} there are, here and wherever it happens again")

    @torch.inference_mode()
    def predict_fused(self, fused: FusedInput, fusion_s: float = 0.0) -> Prediction:
        """The network on an already fused input (``fusion_s``: the time its fusion took, for the timings)."""
        t1 = time.perf_counter()
        t0 = t1 - fusion_s
        labels = np.full(geometry.GRID_SHAPE, FREE, dtype=np.uint8)
        if len(fused) == 0:
            return Prediction(labels, fused, self._empty_levels(),
                              {"fusion": t1 - t0, "completion": 0.0, "semantic": 0.0, "total": t1 - t0})
        x = to_sparse([fused], self.device, self.dtype)
        stamps = {}

        def stage_done(name: str) -> None:
            self._sync()
            stamps[name] = time.perf_counter()

        out = self.net(x, on_stage=stage_done)
        t2 = stamps["completion"]
        completed, levels = out.completed, out.levels
        if len(completed):  # the semantic stage's time includes its labels' argmax and copy to the host
            c = _host(completed.coords)
            labels[c[:, 1], c[:, 2], c[:, 3]] = _host(out.semantic_logits.argmax(1))
        self._sync()
        t3 = time.perf_counter()
        # one device -> host copy per array; slicing and casting happen in numpy
        records = [
            LevelRecord(
                tuple(int(v) for v in lv.stride),
                _host(lv.tensor.coords)[:, 1:].astype(np.int64),
                _host(lv.logits).astype(np.float32, copy=False),
                _host(lv.kept).astype(bool, copy=False),
            )
            for lv in levels
        ]
        timings = {"fusion": t1 - t0, "completion": t2 - t1, "semantic": t3 - t2, "total": t3 - t0}
        return Prediction(labels, fused, records, timings)
