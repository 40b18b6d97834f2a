"""Whole-model benchmark: per-frame latency and peak memory of the sparse network at batch 1 and 6,
front-only (the LiDAR points inside CAM_FRONT, what the bundled model is trained on) and 360-degree
(the same network fed every in-grid LiDAR point of the frame: a cost figure until the six-camera fusion
exists), against the engine's old per-offset loop (reference backend) and a dense twin (the same layer
list with torch conv3d / conv_transpose3d on the full grid) in the same run, and latency against input size.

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

import statistics
import time

import numpy as np
import torch
from torch import nn

from occmodel import geometry
from occmodel.bench.engine import _median_ms, _peak_mb, _sync
from occmodel.bench.machine import describe, machine
from occmodel.classes import NUM_CLASSES
from occmodel.fusion import BASE_CHANNELS, CHANNELS, FusedInput, fuse
from occmodel.network import ModelConfig
from occmodel.predictor import Predictor, to_sparse
from occmodel.sparse.backend import ReferenceBackend, use_backend

# targets of issue 11, batch 1 per frame
FRONT_CPU_MS = 50.0  # 2 CPU cores
ALL_CPU_MS = 150.0
ALL_CUDA_FPS = 100.0  # one H100
ALL_CUDA_PEAK_MB = 600.0


def fuse_all_points(frame, image_features=None) -> FusedInput:
    """The 360-degree input of the frame: every in-grid LiDAR point painted by the six cameras
    (:func:`occmodel.fusion.fuse` with all cameras the frame has), cut to the bundled network's 4 base
    channels (the painted flag dropped; image-feature channels 0) so the bundled weights, and their
    pruning, run on it. Its cost is the 360-degree model's, not a trained 360-degree fusion."""
    extra = sum(image_features.out_channels) if image_features is not None else 0
    fused = fuse(frame, cameras=[c for c in CHANNELS if c in frame.cameras])
    feats = fused.feats[:, :BASE_CHANNELS]
    if extra:
        feats = np.concatenate([feats, np.zeros((len(feats), extra), np.float32)], axis=1)
    return FusedInput(fused.coords, np.ascontiguousarray(feats), fused.rgb, fused.n_points_in_image)


def own_input_is_360(cfg: ModelConfig) -> bool:
    """Whether the checkpoint's own input is the six-camera fusion (then its "front" row is that too)."""
    return set(cfg.cameras) == set(CHANNELS)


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


def _cuda_peak_total_mb(fn, device) -> float | None:
    """CUDA only: the whole peak of allocated memory during ``fn`` (weights included), in MB."""
    if torch.device(device).type != "cuda":
        return None
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated() / 2**20


def bench_device(pred: Predictor, frames: list, device: str, repeats: int, dense: bool, dense_repeats: int = 3,
                 old_repeats: int | None = None) -> dict:
    model = pred.model
    old_repeats = old_repeats or max(3, repeats // 4)
    fused = [fuse(f, model.image_encoder, model.cfg.cameras, model.cfg.sweeps) for f in frames]  # its own input
    res: dict = {"device": device, "input_voxels": [len(f) for f in fused]}

    # batch 1, end to end (fusion included), front-only; then the same with the old per-offset loop
    def one():
        return pred.predict(frames[0])

    one()
    parts = [one().timings for _ in range(repeats)]
    res["batch1"] = {k: statistics.median(p[k] for p in parts) * 1e3 for k in parts[0]}
    with use_backend(ReferenceBackend()):
        one()
        res["batch1"]["old_total"] = statistics.median(one().timings["total"] for _ in range(old_repeats)) * 1e3

    # batch 1, 360 degrees: a six-camera checkpoint's own fusion of the frame; for a front-only one,
    # every in-grid LiDAR point of the same frame cut to its channels (a cost figure)
    own360 = own_input_is_360(model.cfg)
    t0 = time.perf_counter()
    if own360:
        f360 = fuse(frames[0], model.image_encoder, model.cfg.cameras, model.cfg.sweeps)
    else:
        f360 = fuse_all_points(frames[0], model.image_encoder)
    fusion_ms = (time.perf_counter() - t0) * 1e3
    res["own360"] = own360

    def all360():
        return pred.predict_fused(f360)

    all360()
    parts = [all360().timings for _ in range(repeats)]
    net = statistics.median(p["total"] for p in parts) * 1e3
    res["all360"] = {"voxels": len(f360), "fusion": fusion_ms, "network": net, "total": fusion_ms + net,
                     "fps": 1e3 / max(fusion_ms + net, 1e-9), "network_fps": 1e3 / max(net, 1e-9)}
    with use_backend(ReferenceBackend()):
        all360()
        res["all360"]["old_network"] = statistics.median(all360().timings["total"] for _ in range(old_repeats)) * 1e3

    @torch.inference_mode()
    def net_on(batch):
        x = to_sparse(batch, device)
        out = model(x)
        _sync(device)
        return out

    res["batch1"]["peak_mb"] = _peak_mb(lambda: net_on(fused[:1]), device)
    res["all360"]["peak_mb"] = _peak_mb(lambda: net_on([f360]), device)
    res["all360"]["peak_total_mb"] = _cuda_peak_total_mb(lambda: net_on([f360]), device)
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


def run_model_bench(data, checkpoint=None, devices=None, repeats: int = 20, dense: bool = True, frames: int = 6,
                    console=None) -> dict:
    """Benchmark the checkpoint on ``frames`` frames of ``data`` on each device (default cpu [+ cuda])."""
    devices = devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    for dev in devices:
        if torch.device(dev).type == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda requested but torch.cuda.is_available() is False (no GPU, or a CPU-only "
                             "torch build); use --device cpu")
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
    """Markdown tables of a ``run_model_bench`` result, the machine first and the targets last."""
    lines = [describe(res["machine"]), f"Checkpoint: {res['checkpoint']}. Old loop = the reference backend (the "
             "engine's original per-offset loop), same run.", ""]
    lines += ["| device | input | batch | voxels in | sparse ms/frame | old loop ms/frame | sparse peak MB | "
              "dense ms/frame | dense peak MB |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["results"]:
        d = r.get("dense", {})
        b1, b6, a = r["batch1"], r["batch6"], r["all360"]
        d1, d6 = d.get("batch1", {}), d.get("batch6", {})
        own = "360 (own input)" if r.get("own360") else "front"
        lines.append(f"| {r['device']} | {own} | 1 | {r['input_voxels'][0]} | {_v(b1['total'])} (fusion {_v(b1['fusion'])}, "
                     f"completion {_v(b1['completion'])}, semantic {_v(b1['semantic'])}) | {_v(b1['old_total'])} | "
                     f"{_v(b1['peak_mb'])} | {_v(d1.get('per_frame_ms', '-'))} | {_v(d1.get('peak_mb', '-'))} |")
        lines.append(f"| {r['device']} | 360 | 1 | {a['voxels']} | {_v(a['total'])} (fusion {_v(a['fusion'])}, network "
                     f"{_v(a['network'])}; {_v(a['fps'], '{:.1f}')} FPS) | {_v(a['old_network'])} (network) | "
                     f"{_v(a['peak_mb'])}" + (f" ({_v(a['peak_total_mb'])} with weights)" if a.get("peak_total_mb") else "")
                     + " | | |")
        lines.append(f"| {r['device']} | {own} | 6 | | {_v(b6['per_frame_ms'])} (network only) | | {_v(b6['peak_mb'])} | "
                     f"{_v(d6.get('per_frame_ms', '-'))} | {_v(d6.get('peak_mb', '-'))} |")
    lines += ["", "| device | input voxels (the batch-1 input, subsampled) | network ms |", "|---|---:|---:|"]
    for r in res["results"]:
        for s in r["sizes"]:
            lines.append(f"| {r['device']} | {s['voxels']} | {_v(s['ms'])} |")
    lines.append("")
    for r in res["results"]:
        b1, a = r["batch1"], r["all360"]
        if r["device"] == "cpu":
            front = ("front: not measured (the checkpoint's own input is 360 degrees)" if r.get("own360") else
                     f"front <= {FRONT_CPU_MS:.0f} ms: {b1['total']:.0f} ms, "
                     f"{'met' if b1['total'] <= FRONT_CPU_MS else 'NOT met'}")
            lines.append(f"Targets (cpu, batch 1, {res['machine']['threads']} threads): {front}; 360 <= "
                         f"{ALL_CPU_MS:.0f} ms: {a['total']:.0f} ms, {'met' if a['total'] <= ALL_CPU_MS else 'NOT met'} "
                         f"(network {a['network']:.0f} ms).")
        else:
            peak = a.get("peak_total_mb") or a["peak_mb"]
            lines.append(f"Targets ({r['device']}, batch 1, 360; set for an H100): >= {ALL_CUDA_FPS:.0f} FPS: "
                         f"{a['fps']:.0f} FPS, {'met' if a['fps'] >= ALL_CUDA_FPS else 'NOT met'}; peak <= "
                         f"{ALL_CUDA_PEAK_MB:.0f} MB: {peak:.0f} MB, {'met' if peak <= ALL_CUDA_PEAK_MB else 'NOT met'}.")
    return "\n".join(lines)
