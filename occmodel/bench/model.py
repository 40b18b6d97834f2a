"""Whole-model benchmark: per-frame latency and peak memory of the sparse network at batch 1 and 6,
against a dense twin (the same layer list with torch conv3d / conv_transpose3d on the full grid),
and latency against input size.

- latency: median of ``repeats`` runs after one warm-up; batch 1 includes fusion (``Predictor.predict``,
  split into its fusion / completion / semantic timings); batch 6 times the network on 6 fused frames
  and divides by 6;
- peak memory: CUDA ``torch.cuda.max_memory_allocated`` beyond the memory in use before; CPU: peak
  of the summed sizes of live tensors created during the call (``occmodel.bench.engine``'s method;
  operator-internal scratch buffers are not seen);
- dense twin: SubM3 -> conv3d(k3, pad 1), Conv3d k2 -> conv3d(kernel = stride), generative/non-
  generative transpose -> conv_transpose3d(kernel = stride), BN -> BatchNorm3d, SE on the whole grid,
  pruning -> multiply by (logit > 0). Same channels, random weights: only cost is compared.
  If a dense run does not fit in memory the error is reported instead of a figure (its memory wall).
"""

from __future__ import annotations

import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from occmodel import geometry
from occmodel.bench.engine import _median_ms, _peak_mb, _sync
from occmodel.classes import NUM_CLASSES
from occmodel.fusion import FusedInput, fuse
from occmodel.network import ModelConfig
from occmodel.predictor import Predictor, to_sparse


# --- dense twin ---------------------------------------------------------------------------------
class _DenseSE(nn.Module):
    def __init__(self, c: int, r: int = 4):
        super().__init__()
        self.fc = nn.Sequential(nn.Linear(c, max(c // r, 1)), nn.ReLU(), nn.Linear(max(c // r, 1), c), nn.Sigmoid())

    def forward(self, x):
        return x * self.fc(x.mean((2, 3, 4)))[:, :, None, None, None]


def _cbr(cin, cout, k=3, stride=1, transpose=False):
    if transpose:
        conv = nn.ConvTranspose3d(cin, cout, stride, stride=stride, bias=False)
    elif stride == 1:
        conv = nn.Conv3d(cin, cout, k, padding=k // 2, bias=False)
    else:
        conv = nn.Conv3d(cin, cout, stride, stride=stride, bias=False)
    return [conv, nn.BatchNorm3d(cout), nn.ReLU()]


class DenseTwin(nn.Module):
    """The network of ``occmodel.network`` with every sparse layer replaced by its dense equivalent."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, k, steps = cfg.enc_channels, cfg.sem_channels, cfg.steps()
        se = (lambda ch: [_DenseSE(ch)]) if cfg.use_se else (lambda ch: [])
        self.stem = nn.Sequential(*_cbr(cfg.input_channels, c[0]))
        self.down = nn.ModuleList(nn.Sequential(*_cbr(c[l - 1], c[l], stride=steps[l - 1])) for l in range(1, len(c)))
        self.enc = nn.ModuleList(nn.Sequential(*_cbr(ch, ch), *_cbr(ch, ch), *se(ch)) for ch in c)
        # on a dense grid every neighbour cell exists already: the dilation is just its conv
        self.dilation = nn.Sequential(*_cbr(c[-1], c[-1])) if cfg.bottleneck_dilation else nn.Identity()
        self.up = nn.ModuleList(nn.Sequential(*_cbr(c[l], c[l - 1], stride=steps[l - 1], transpose=True), *se(c[l - 1]))
                                for l in range(len(c) - 1, 0, -1))
        self.dec = nn.ModuleList(nn.Sequential(*_cbr(c[l - 1], c[l - 1])) for l in range(len(c) - 1, 0, -1))
        self.cls = nn.ModuleList(nn.Conv3d(c[l - 1], 1, 1) for l in range(len(c) - 1, 0, -1))
        self.s_stem = nn.Sequential(*_cbr(c[0], k[0]))
        self.s_enc = nn.ModuleList(nn.Sequential(*_cbr(k[l - 1], k[l], stride=steps[l - 1]), *_cbr(k[l], k[l]))
                                   for l in range(1, len(k)))
        self.s_up = nn.ModuleList(nn.Sequential(*_cbr(k[l], k[l - 1], stride=steps[l - 1], transpose=True))
                                  for l in range(len(k) - 1, 0, -1))
        self.s_dec = nn.ModuleList(nn.Sequential(*_cbr(k[l - 1], k[l - 1])) for l in range(len(k) - 1, 0, -1))
        self.head = nn.Conv3d(k[0], NUM_CLASSES, 1)

    def forward(self, x):
        x = self.enc[0](self.stem(x))
        skips = [x]
        for down, enc in zip(self.down, self.enc[1:]):
            x = enc(down(x))
            skips.append(x)
        y = self.dilation(skips[-1])
        for i, (up, dec, cls) in enumerate(zip(self.up, self.dec, self.cls)):
            y = dec(up(y) + skips[len(skips) - 2 - i])
            y = y * (cls(y) > 0)
        y = self.s_stem(y)
        skips = [y]
        for enc in self.s_enc:
            y = enc(y)
            skips.append(y)
        for i, (up, dec) in enumerate(zip(self.s_up, self.s_dec)):
            y = dec(up(y) + skips[len(skips) - 2 - i])
        return self.head(y)


# --- measurements -------------------------------------------------------------------------------
def _frames(data, n: int) -> list:
    from occmodel.data.nuscenes import NuScenes

    ds = NuScenes(data)
    split = "val" if ds.split_scenes("val") else "train"
    tokens = [t for s in ds.split_scenes(split) for t in ds.sample_tokens(s)]
    if not tokens:
        raise ValueError(f"no frames in {data} to benchmark on")
    return [ds.frame(tokens[i * len(tokens) // n]) for i in range(min(n, len(tokens)))]


def _subset(f: FusedInput, frac: float, seed: int = 0) -> FusedInput:
    keep = np.sort(np.random.default_rng(seed).permutation(len(f))[: max(1, int(round(frac * len(f))))])
    return FusedInput(f.coords[keep], f.feats[keep], f.rgb[keep], f.n_points_in_image)


def _safe(fn):
    try:
        return fn()
    except (RuntimeError, MemoryError) as e:  # the dense twin's memory wall
        return f"failed: {str(e).splitlines()[0][:80]}"


def bench_device(pred: Predictor, frames: list, device: str, repeats: int, dense: bool, dense_repeats: int = 3) -> dict:
    model = pred.model
    fused = [fuse(f, model.image_encoder) for f in frames]
    res: dict = {"device": device, "input_voxels": [len(f) for f in fused]}

    # batch 1, end to end (fusion included)
    def one():
        return pred.predict(frames[0])

    one()
    parts = [one().timings for _ in range(repeats)]
    res["batch1"] = {k: statistics.median(p[k] for p in parts) * 1e3 for k in parts[0]}

    @torch.inference_mode()
    def net_on(batch):
        x = to_sparse(batch, device)
        out = model(x)
        _sync(device)
        return out

    res["batch1"]["peak_mb"] = _peak_mb(lambda: net_on(fused[:1]), device)
    six = (fused * 6)[:6]
    res["batch6"] = {"per_frame_ms": _median_ms(lambda: net_on(six), device, repeats) / 6,
                     "peak_mb": _peak_mb(lambda: net_on(six), device)}
    res["sizes"] = []
    for frac in (0.1, 0.25, 0.5, 0.75, 1.0):
        sub = [_subset(fused[0], frac)]
        res["sizes"].append({"voxels": len(sub[0]), "ms": _median_ms(lambda: net_on(sub), device, repeats)})
    if dense:
        twin = DenseTwin(model.cfg).to(device).eval()
        res["dense"] = {}
        for b in (1, 6):
            def dense_fwd(b=b):
                x = torch.zeros((b, model.cfg.input_channels, *geometry.GRID_SHAPE), device=device)
                with torch.inference_mode():
                    twin(x)
                _sync(device)

            res["dense"][f"batch{b}"] = {
                "per_frame_ms": _safe(lambda: _median_ms(dense_fwd, device, dense_repeats) / b),
                "peak_mb": _safe(lambda: _peak_mb(dense_fwd, device)),
            }
    return res


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "threads": torch.get_num_threads(), "torch": torch.__version__, "python": platform.python_version()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def run_model_bench(data, checkpoint=None, devices=None, repeats: int = 20, dense: bool = True, frames: int = 6,
                    console=None) -> dict:
    """Benchmark the checkpoint on ``frames`` frames of ``data`` on each device (default cpu [+ cuda])."""
    devices = devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    fr = _frames(data, frames)
    out = {"machine": machine(), "checkpoint": str(checkpoint) if checkpoint else "bundled default", "results": []}
    for dev in devices:
        if console is not None:
            console.print(f"benchmarking on {dev} ...")
        t0 = time.perf_counter()
        out["results"].append(bench_device(Predictor(checkpoint, dev), fr, dev, repeats, dense))
        out["results"][-1]["bench_s"] = time.perf_counter() - t0
    return out


def _v(x, fmt="{:.0f}"):
    return fmt.format(x) if isinstance(x, (int, float)) else str(x)


def format_report(res: dict) -> str:
    """Markdown tables of a ``run_model_bench`` result."""
    m = res["machine"]
    lines = [f"Machine: {m['cpu']}, {m['threads']} torch threads, torch {m['torch']}" + (f", {m['gpu']}" if "gpu" in m else ""), ""]
    lines += ["| device | batch | sparse ms/frame | sparse peak MB | dense ms/frame | dense peak MB |",
              "|---|---:|---:|---:|---:|---:|"]
    for r in res["results"]:
        d = r.get("dense", {})
        b1, b6 = r["batch1"], r["batch6"]
        d1, d6 = d.get("batch1", {}), d.get("batch6", {})
        lines.append(f"| {r['device']} | 1 | {_v(b1['total'])} (fusion {_v(b1['fusion'])}, completion {_v(b1['completion'])}, "
                     f"semantic {_v(b1['semantic'])}) | {_v(b1['peak_mb'])} | {_v(d1.get('per_frame_ms', '-'))} | {_v(d1.get('peak_mb', '-'))} |")
        lines.append(f"| {r['device']} | 6 | {_v(b6['per_frame_ms'])} (network only) | {_v(b6['peak_mb'])} | "
                     f"{_v(d6.get('per_frame_ms', '-'))} | {_v(d6.get('peak_mb', '-'))} |")
    lines += ["", "| device | input voxels | network ms |", "|---|---:|---:|"]
    for r in res["results"]:
        for s in r["sizes"]:
            lines.append(f"| {r['device']} | {s['voxels']} | {_v(s['ms'])} |")
    return "\n".join(lines)
