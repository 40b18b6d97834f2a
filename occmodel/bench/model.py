"""Whole-model benchmark: per-frame latency and peak memory of a checkpoint at batch 1 and 6 on its own
input and on the other input setting, against the engine's old per-offset loop (reference backend) and a
dense twin (the same layer list with torch conv3d / conv_transpose3d on the full grid) in the same run,
and latency against input size.

- inputs: ``front`` (the paper's: LiDAR points inside CAM_FRONT, one sweep) and ``360`` (six cameras
  painting every in-grid point, plus ``SWEEPS_360`` sweeps, the bundled 360-degree model's shape).
  The checkpoint's own input runs as ``Predictor.predict`` does; the other is fused the same way and
  laid out in the checkpoint's channels (``fuse_for``: a painted flag of 1 for the front input's
  points, a time lag of 0 for one sweep; channels it lacks dropped), so its trained weights, and their
  pruning, run on it: a cost figure, not a model trained on that input;
- latency: median of ``repeats`` runs after one warm-up. Batch 1 is the whole frame: each run starts
  from a frame as the reader gives it to this model (LiDAR, its sweeps, CAM_FRONT decoded, the other
  cameras not), so the fusion time includes decoding the images it paints from; split into fusion /
  completion / semantic. Batch 6 times the network on 6 fused frames and divides by 6;
- peak memory: CUDA ``torch.cuda.max_memory_allocated`` beyond the memory in use before; CPU: peak
  of the summed sizes of live tensors created during the call (``occmodel.bench.engine``'s method;
  operator-internal scratch buffers are not seen);
- dense twin: SubM3 -> conv3d(k3, pad 1), Conv3d k2 -> conv3d(kernel = stride), generative/non-
  generative transpose -> conv_transpose3d(kernel = stride), BN -> BatchNorm3d, SE on the whole grid,
  pruning -> multiply by (logit > 0). Same channels as the checkpoint, random weights: only cost is
  compared. It computes every cell of the grid, so its cost is the same for either input.
  If a dense run does not fit in memory the error is reported instead of a figure (its memory wall).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from occmodel import geometry
from occmodel.bench.engine import _median_ms, _peak_mb, _sync, cuda_device
from occmodel.bench.machine import describe, machine
from occmodel.classes import NUM_CLASSES
from occmodel.model.fusion import BASE_CHANNELS, CHANNELS, FRONT_ONLY, SWEEPS_360, FusedInput, fuse
from occmodel.model.network import ModelConfig
from occmodel.model.predictor import Predictor, to_sparse
from occmodel.runtime.precision import fp32_precision_as
from occmodel.sparse.backend import ReferenceBackend, use_backend

# the real-time targets, batch 1 per frame
FRONT_CPU_MS = 50.0  # 2 CPU cores
ALL_CPU_MS = 150.0
ALL_CUDA_FPS = 100.0  # one H100, the network alone (the fusion runs on the CPU whatever the GPU does)
ALL_CUDA_PEAK_MB = 600.0  # one predictor loaded, weights included
# the 360-degree model (six-camera fusion + sweeps): its whole frame at batch 1 on 2 CPU cores
MODEL360_CPU_MS = 250.0
# the earlier bundled checkpoint (the paper-shaped 360-degree network), kept as the default baseline
BASELINE_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "baseline-360.safetensors"


def input_of(cfg: ModelConfig) -> str:
    """``front`` for the paper's input (CAM_FRONT, one sweep), ``360`` for anything else."""
    return "front" if tuple(cfg.cameras) == FRONT_ONLY and cfg.sweeps == 1 else "360"


def setting(kind: str, cfg: ModelConfig) -> tuple[tuple[str, ...], int]:
    """(cameras, sweeps) of input ``kind`` for this checkpoint: its own, or the other one."""
    if kind == input_of(cfg):
        return tuple(cfg.cameras), cfg.sweeps
    return (FRONT_ONLY, 1) if kind == "front" else (CHANNELS, SWEEPS_360)


def fuse_for(frame, cfg: ModelConfig, cameras=FRONT_ONLY, sweeps: int = 1, image_features=None) -> FusedInput:
    """``frame`` fused with ``cameras`` and ``sweeps``, laid out in the channels the network of ``cfg``
    takes: R, G, B, intensity, [painted flag], [time lag], [image features]. A flag the input lacks is
    1 (the front input keeps only painted points), a lag it lacks 0 (one sweep), image features 0."""
    cameras = tuple(c for c in cameras if c in frame.cameras)
    if (cameras, sweeps) == (tuple(cfg.cameras), cfg.sweeps):
        return fuse(frame, image_features, cameras, sweeps)
    fused = fuse(frame, cameras=cameras, sweeps=sweeps)
    f, n = fused.feats, len(fused)
    col, parts = BASE_CHANNELS, [f[:, :BASE_CHANNELS]]
    has_flag, has_lag = cameras != FRONT_ONLY, sweeps > 1
    if tuple(cfg.cameras) != FRONT_ONLY:
        parts.append(f[:, col:col + 1] if has_flag else np.ones((n, 1), np.float32))
    col += has_flag
    if cfg.sweeps > 1:
        parts.append(f[:, col:col + 1] if has_lag else np.zeros((n, 1), np.float32))
    extra = cfg.input_channels - cfg.in_channels
    if extra:
        parts.append(np.zeros((n, extra), np.float32))
    return FusedInput(fused.coords, np.ascontiguousarray(np.concatenate(parts, 1)), fused.rgb, fused.n_points_in_image)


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
    """The network of ``occmodel.model.network`` with every sparse layer replaced by its dense equivalent."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, k, steps = cfg.enc_channels, cfg.sem_channels, cfg.steps()
        se = (lambda ch: [_DenseSE(ch)]) if cfg.use_se else (lambda ch: [])
        self.stem = nn.Sequential(*_cbr(cfg.input_channels, c[0]))
        self.down = nn.ModuleList(nn.Sequential(*_cbr(c[l - 1], c[l], stride=steps[l - 1])) for l in range(1, len(c)))
        self.enc = nn.ModuleList(nn.Sequential(*_cbr(ch, ch), *_cbr(ch, ch), *se(ch)) for ch in c)
        # on a dense grid every neighbour cell exists already: the dilation is just its conv
        self.dilation = nn.Sequential(*_cbr(c[-1], c[-1])) if cfg.bottleneck_dilation else nn.Identity()
        fine_se = lambda l, ch: se(ch) if l > 1 or cfg.fine_se else []  # noqa: E731
        self.up = nn.ModuleList(nn.Sequential(*_cbr(c[l], c[l - 1], stride=steps[l - 1], transpose=True), *fine_se(l, c[l - 1]))
                                for l in range(len(c) - 1, 0, -1))
        self.dec = nn.ModuleList(nn.Sequential(*_cbr(c[l - 1], c[l - 1], k=cfg.dec_fine_kernel if l == 1 else 3))
                                 for l in range(len(c) - 1, 0, -1))
        self.cls = nn.ModuleList(nn.Conv3d(c[l - 1], 1, 1) for l in range(len(c) - 1, 0, -1))
        self.s_stem = nn.Sequential(*_cbr(c[0], k[0], k=cfg.sem_fine_kernel))
        self.s_enc = nn.ModuleList(nn.Sequential(*_cbr(k[l - 1], k[l], stride=steps[l - 1]), *_cbr(k[l], k[l]))
                                   for l in range(1, len(k)))
        self.s_up = nn.ModuleList(nn.Sequential(*_cbr(k[l], k[l - 1], stride=steps[l - 1], transpose=True))
                                  for l in range(len(k) - 1, 0, -1))
        self.s_dec = nn.ModuleList(nn.Sequential(*_cbr(k[l - 1], k[l - 1], k=cfg.sem_fine_kernel if l == 1 else 3))
                                   for l in range(len(k) - 1, 0, -1))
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
def _items(data, n: int) -> tuple[object, list]:
    from occmodel.data.dataroot import as_dataset
    from occmodel.pipeline.frames import split_items

    ds = as_dataset(data)
    split = "val" if split_items(ds, "val") else "train"
    # a scene's first keyframe has no previous sweeps: the 360-degree input is timed with all of them
    items = split_items(ds, split)
    items = [it for it in items if it.index > 0] or items
    if not items:
        raise ValueError(f"no frames in {ds.shown_root} to benchmark on")
    return ds, [items[i * len(items) // n] for i in range(min(n, len(items)))]


def bench_tokens(data, n: int) -> tuple[object, list[str]]:
    """(the dataset, the sample tokens of ``n`` keyframes spread over its val split, else train): the frames
    the one-off studies time (tools/), chosen as the benches choose theirs."""
    ds, items = _items(data, n)
    return ds, [it.sample_token for it in items]


def _subset(f: FusedInput, frac: float, seed: int = 0) -> FusedInput:
    keep = np.sort(np.random.default_rng(seed).permutation(len(f))[: max(1, int(round(frac * len(f))))])
    return FusedInput(f.coords[keep], f.feats[keep], f.rgb[keep], f.n_points_in_image)


def _safe(fn):
    try:
        return fn()
    except (RuntimeError, MemoryError) as e:  # the dense twin's memory wall
        return f"failed: {str(e).splitlines()[0][:80]}"


def _cuda_peak_total_mb(fn, device) -> float | None:
    """CUDA only: the whole peak of allocated memory on ``device`` during ``fn`` (weights included), in MB."""
    dev = cuda_device(device)
    if dev is None:
        return None
    torch.cuda.synchronize(dev)
    torch.cuda.reset_peak_memory_stats(dev)
    fn()
    torch.cuda.synchronize(dev)
    return torch.cuda.max_memory_allocated(dev) / 2**20


class AtPrecision:
    """A predictor whose runs use float32 precision ``mode`` (``fp32`` / ``tf32``, set for each call), so
    that fp32 and TF32 whole frames of the same predictor can alternate in one run."""

    def __init__(self, pred: Predictor, mode: str):
        self.pred, self.mode, self.model = pred, mode, pred.model

    def predict_fused(self, *a, **kw):
        with fp32_precision_as(self.mode):
            return self.pred.predict_fused(*a, **kw)


def _whole_frame(pred: Predictor, read, kind: str, repeats: int) -> dict:
    """Median timings (ms) of ``repeats`` whole frames of input ``kind``, each from a fresh ``read()``
    (outside the timer), after one warm-up."""
    return _whole_frames([pred], read, kind, repeats)[0]


def _whole_frames(preds: list, read, kind: str, repeats: int) -> list:
    """:func:`_whole_frame` of several predictors (fp32 and bf16, this checkpoint and the baseline), their
    runs alternating, so that each figure comes from the same minutes of a machine whose speed drifts.
    Each predictor's frames are fused in its own checkpoint's channels."""
    used = []

    def once(pred):
        cameras, sweeps = setting(kind, pred.model.cfg)
        frame = read(sweeps - 1)
        t0 = time.perf_counter()
        fused = fuse_for(frame, pred.model.cfg, cameras, sweeps, pred.model.image_encoder)
        used.append(1 + min(len(frame.sweeps), sweeps - 1))
        return pred.predict_fused(fused, fusion_s=time.perf_counter() - t0)

    for pred in preds:
        once(pred)
    runs = [[] for _ in preds]
    for i in range(repeats):
        order = range(len(preds)) if i % 2 == 0 else reversed(range(len(preds)))
        for j in order:
            runs[j].append(once(preds[j]))
    outs = []
    for pred, rs in zip(preds, runs):
        model = pred.model
        cameras, sweeps = setting(kind, model.cfg)
        out = {k: statistics.median(r.timings[k] for r in rs) * 1e3 for k in rs[0].timings}
        out["network"] = statistics.median(r.timings["completion"] + r.timings["semantic"] for r in rs) * 1e3
        out.update(voxels=len(rs[0].fused), cameras=len(cameras), sweeps=sweeps, sweeps_used=min(used),
                   own=kind == input_of(model.cfg),
                   fps=1e3 / max(out["total"], 1e-9), network_fps=1e3 / max(out["network"], 1e-9))
        outs.append(out)
    return outs


def bench_device(pred: Predictor, frames: list, device: str, repeats: int, dense: bool, dense_repeats: int = 3,
                 old_repeats: int | None = None, read=None, dense_batches=(1, 6), bf16=None, baseline=None) -> dict:
    """Both inputs on one device. ``read(n_sweeps)``: a fresh read of ``frames[0]`` with that many
    previous sweeps (``ds_reader``), so every timed run decodes its images; without it ``frames[0]``
    itself is reused, and its images are decoded only in the warm-up. ``bf16``: the same checkpoint at
    bf16 precision (a Predictor, or a callable making one: then it is loaded only after the peak memory
    of ``pred`` alone was measured), whose whole frames alternate with ``pred``'s (``res["bf16"]``).
    On CUDA everything runs with TF32 off (cuBLAS and cuDNN alike, the dense twin too), and TF32 whole
    frames alternate with them (``res["tf32"]``). ``baseline``: another checkpoint's predictors ([fp32] or
    [fp32, bf16], or a callable making them, called after the peaks), whose whole frames alternate with
    these (``res["baseline"][precision][input]``, with its network's peak memory)."""
    cuda = torch.device(device).type == "cuda"
    if cuda:
        with fp32_precision_as("fp32"):
            res = _bench_device(pred, frames, device, repeats, dense, dense_repeats, old_repeats, read,
                                dense_batches, bf16, baseline)
        res["fp32_precision"] = "fp32 rows: TF32 off for cuBLAS and cuDNN; TF32 rows: on for both"
        return res
    return _bench_device(pred, frames, device, repeats, dense, dense_repeats, old_repeats, read, dense_batches, bf16,
                         baseline)


def _bench_device(pred, frames, device, repeats, dense, dense_repeats, old_repeats, read, dense_batches, bf16,
                  baseline=None) -> dict:
    model = pred.model
    old_repeats = old_repeats or max(3, repeats // 4)
    read = read or (lambda n: frames[0])
    cuda = torch.device(device).type == "cuda"
    res: dict = {"device": device, "own": input_of(model.cfg)}

    @torch.inference_mode()
    def net_on(batch):
        x = to_sparse(batch, device)
        out = pred.net(x)  # what predict runs: the BatchNorms folded
        _sync(device)
        return out

    kinds = (("front", "batch1"), ("360", "all360"))
    fused_of, peaks = {}, {}
    for kind, key in kinds:  # the peaks first, with this one predictor loaded
        cameras, sweeps = setting(kind, model.cfg)
        fused_of[key] = [fuse_for(f, model.cfg, cameras, sweeps, model.image_encoder) for f in frames]
        peaks[key] = (_peak_mb(lambda: net_on(fused_of[key][:1]), device),
                      _cuda_peak_total_mb(lambda: net_on(fused_of[key][:1]), device))
    if callable(bf16) and not isinstance(bf16, Predictor):
        bf16 = bf16()
    extra = ([("tf32", AtPrecision(pred, "tf32"))] if cuda else []) + ([("bf16", bf16)] if bf16 is not None else [])
    runner = AtPrecision(pred, "fp32") if cuda else pred
    for name, _ in extra:
        res[name] = {}
    baseline = list((baseline() if callable(baseline) else baseline) or [])
    if baseline:
        res["baseline"] = {p.precision: {} for p in baseline}
    for kind, key in kinds:
        group = [runner, *(p for _, p in extra), *baseline]
        figures = _whole_frames(group, read, kind, repeats)
        r = figures[0]
        for (name, _), f in zip(extra, figures[1:]):
            res[name][key] = f
        for p, f in zip(baseline, figures[1 + len(extra):]):
            res["baseline"][p.precision][key] = f
        if baseline:
            b = baseline[0]
            bc, bs = setting(kind, b.model.cfg)
            bfused = [fuse_for(frames[0], b.model.cfg, bc, bs, b.model.image_encoder)]

            @torch.inference_mode()
            def base_on(batch=bfused, b=b):
                out = b.net(to_sparse(batch, device))
                _sync(device)
                return out

            res["baseline"]["fp32"][key]["peak_mb"] = _peak_mb(base_on, device)
        fused = fused_of[key]
        with use_backend(ReferenceBackend()):  # the old per-offset loop, same input, same run
            pred.predict_fused(fused[0])
            r["old_network"] = statistics.median(pred.predict_fused(fused[0]).timings["total"]
                                                 for _ in range(old_repeats)) * 1e3
        r["old_total"] = r["fusion"] + r["old_network"]
        r["peak_mb"], r["peak_total_mb"] = peaks[key]
        six = (fused * 6)[:6]
        r["batch6"] = {"per_frame_ms": _median_ms(lambda: net_on(six), device, repeats) / 6,
                       "peak_mb": _peak_mb(lambda: net_on(six), device)}
        r["input_voxels"] = [len(f) for f in fused]
        res[key] = r
        if kind == res["own"]:
            res["sizes"] = []
            for frac in (0.1, 0.25, 0.5, 0.75, 1.0):
                sub = [_subset(fused[0], frac)]
                res["sizes"].append({"voxels": len(sub[0]), "ms": _median_ms(lambda: net_on(sub), device, repeats)})
    # figures kept under the names earlier reports used (the front input's)
    res["input_voxels"] = res["batch1"]["input_voxels"]
    res["batch6"] = res["batch1"]["batch6"]
    if dense:
        twin = DenseTwin(model.cfg).to(device).eval()
        res["dense"] = {}
        for b in dense_batches:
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


def ds_reader(ds, frame):
    """``n -> frame`` re-read from ``ds`` with ``n`` previous sweeps: camera images not yet decoded."""
    return lambda n: ds.frame(frame.sample_token, index=frame.index, sweeps=max(n, 0))


def default_baseline() -> Path:
    """The checkpoint ``bench model`` compares against by default: the copy of the earlier bundled model
    kept for it (``BASELINE_CHECKPOINT``), or the bundled one itself while there is no copy."""
    from occmodel import BUNDLED_CHECKPOINT

    return BASELINE_CHECKPOINT if BASELINE_CHECKPOINT.is_file() else Path(BUNDLED_CHECKPOINT)


def run_model_bench(data, checkpoint=None, devices=None, repeats: int = 20, dense: bool = True, frames: int = 6,
                    console=None, dense_batches=(1, 6), bf16: bool = False, baseline=None) -> dict:
    """Benchmark the checkpoint on ``frames`` frames of ``data`` on each device (default cpu [+ cuda]);
    ``bf16``: also at bf16 precision, whole frames alternating with fp32's; ``baseline``: a checkpoint
    whose whole frames (and bf16's) alternate with these, for the ratios (None: no baseline)."""
    devices = devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    for dev in devices:
        if torch.device(dev).type == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda requested but torch.cuda.is_available() is False (no GPU, or a CPU-only "
                             "torch build); use --device cpu")
    from occmodel.pipeline.frames import frames_of

    ds, items = _items(data, frames)
    fr = frames_of(ds, items)
    out = {"machine": machine(), "checkpoint": str(checkpoint) if checkpoint else "bundled default", "results": []}
    if baseline is not None:
        out["baseline"] = str(baseline)
    for dev in devices:
        if console is not None:
            console.print(f"benchmarking on {dev} ...")
        t0 = time.perf_counter()
        pred = Predictor(checkpoint, dev)
        # made after the peak memory of the fp32 predictor alone is measured
        half = (lambda: Predictor(checkpoint, dev, precision="bf16")) if bf16 else None
        base = None
        if baseline is not None:
            base = lambda: [Predictor(baseline, dev)] + ([Predictor(baseline, dev, precision="bf16")] if bf16 else [])  # noqa: E731
        out["model"] = {"cameras": list(pred.model.cfg.cameras), "sweeps": pred.model.cfg.sweeps}
        out["results"].append(bench_device(pred, fr, dev, repeats, dense, read=ds_reader(ds, fr[0]),
                                           dense_batches=dense_batches, bf16=half, baseline=base))
        out["results"][-1]["bench_s"] = time.perf_counter() - t0
    return out


def _v(x, fmt="{:.0f}"):
    return fmt.format(x) if isinstance(x, (int, float)) else str(x)


def _input_label(r: dict) -> str:
    n = r.get("sweeps_used", r["sweeps"])
    short = f" (of {r['sweeps']}: the frame has no more)" if n < r["sweeps"] else ""
    return f"{r['cameras']} cam{'s' if r['cameras'] > 1 else ''}, {n} sweep{'s' if n > 1 else ''}{short}" + (
        ", own" if r["own"] else ", cost figure")


def _frame_cell(a: dict) -> str:
    """A whole frame's figure: total ms (its split; FPS)."""
    return (f"{_v(a['total'])} (fusion {_v(a['fusion'])}, completion {_v(a['completion'])}, semantic "
            f"{_v(a['semantic'])}; {_v(a['fps'], '{:.1f}')} FPS, network alone {_v(a['network_fps'], '{:.1f}')} FPS)")


def _bf16_targets(r: dict) -> str:
    h = r.get("bf16")
    if not h:
        return ""
    f, a = h["batch1"]["total"], h["all360"]["total"]
    return (f" At bf16 (--precision bf16, runs alternating with fp32's): front {f:.0f} ms "
            f"({'met' if f <= FRONT_CPU_MS else 'NOT met'}), 360 {a:.0f} ms ({'met' if a <= ALL_CPU_MS else 'NOT met'} "
            f"at {ALL_CPU_MS:.0f}; {'met' if a <= MODEL360_CPU_MS else 'NOT met'} at {MODEL360_CPU_MS:.0f}).")


def _baseline_lines(res: dict) -> list[str]:
    """The table against the baseline checkpoint: both whole frames of each row from the same run."""
    if "baseline" not in res:
        return []
    lines = ["", f"Against the baseline {res['baseline']} (whole frames alternating with this checkpoint's, same run; "
             "speed-up = baseline ms / this ms, peak = the network's, batch 1):", "",
             "| device | input | precision | this ms/frame | baseline ms/frame | speed-up | this fusion ms | baseline fusion ms |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for r in res["results"]:
        base = r.get("baseline", {})
        for prec in ("fp32", "bf16"):
            for kind, key in (("360", "all360"), ("front", "batch1")):
                b = base.get(prec, {}).get(key)
                a = r[key] if prec == "fp32" else r.get("bf16", {}).get(key)
                if not a or not b:
                    continue
                lines.append(f"| {r['device']} | {kind} | {prec} | {_v(a['total'])} | {_v(b['total'])} | "
                             f"{b['total'] / max(a['total'], 1e-9):.2f}x | {_v(a['fusion'])} | {_v(b['fusion'])} |")
        for kind, key in (("360", "all360"), ("front", "batch1")):
            b = base.get("fp32", {}).get(key, {})
            if "peak_mb" in b:
                lines.append(f"| {r['device']} | {kind} | peak MB | {_v(r[key]['peak_mb'])} | {_v(b['peak_mb'])} | "
                             f"{b['peak_mb'] / max(r[key]['peak_mb'], 1e-9):.2f}x lower | | |")
    return lines


def format_report(res: dict) -> str:
    """Markdown tables of a ``run_model_bench`` result, the machine first and the targets last."""
    m = res.get("model", {})
    lines = [describe(res["machine"]), f"Checkpoint: {res['checkpoint']}"
             + (f" (cameras {len(m['cameras'])}, sweeps {m['sweeps']})" if m else "") + ". Batch 1 = the whole frame "
             "(fusion, images decoded, + network) from a frame as the reader gives it; 'own' = the checkpoint's input, "
             "'cost figure' = the other input in its channels. Old loop = the reference backend (the engine's original "
             "per-offset loop), same run. The dense twin computes every cell: one figure for either input.", ""]
    lines += ["| device | input | batch | what | voxels in | sparse ms/frame | old loop ms/frame | sparse peak MB | "
              "dense ms/frame | dense peak MB |", "|---|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in res["results"]:
        d = r.get("dense", {})
        d1, d6 = d.get("batch1", {}), d.get("batch6", {})
        for kind, key in (("front", "batch1"), ("360", "all360")):
            a = r[key]
            peak = _v(a["peak_mb"]) + (f" ({_v(a['peak_total_mb'])} with weights)" if a.get("peak_total_mb") else "")
            lines.append(f"| {r['device']} | {kind} | 1 | {_input_label(a)} | {a['voxels']} | {_frame_cell(a)} | "
                         f"{_v(a['old_total'])} (network {_v(a['old_network'])}) | {peak} | "
                         f"{_v(d1.get('per_frame_ms', '-'))} | {_v(d1.get('peak_mb', '-'))} |")
        for name in ("tf32", "bf16"):
            for kind, key in (("front", "batch1"), ("360", "all360")):
                if key in r.get(name, {}):
                    a = r[name][key]
                    lines.append(f"| {r['device']} | {kind} | 1 | {_input_label(a)}, **{name}** | {a['voxels']} | "
                                 f"{_frame_cell(a)} | | | | |")
        for kind, key in (("front", "batch1"), ("360", "all360")):
            b6 = r[key]["batch6"]
            lines.append(f"| {r['device']} | {kind} | 6 | {_input_label(r[key])} | | {_v(b6['per_frame_ms'])} (network only) | | "
                         f"{_v(b6['peak_mb'])} | {_v(d6.get('per_frame_ms', '-'))} | {_v(d6.get('peak_mb', '-'))} |")
    lines += _baseline_lines(res)
    own = res["results"][0]["own"] if res["results"] else "front"
    lines += ["", f"| device | input voxels ({own}, subsampled) | network ms |", "|---|---:|---:|"]
    for r in res["results"]:
        for s in r["sizes"]:
            lines.append(f"| {r['device']} | {s['voxels']} | {_v(s['ms'])} |")
    lines.append("")
    for r in res["results"]:
        b1, a = r["batch1"], r["all360"]
        if r["device"] == "cpu":
            lines.append(f"Targets (cpu, batch 1, {res['machine']['threads']} threads): front <= {FRONT_CPU_MS:.0f} ms: "
                         f"{b1['total']:.0f} ms, {'met' if b1['total'] <= FRONT_CPU_MS else 'NOT met'}; 360 <= "
                         f"{ALL_CPU_MS:.0f} ms: {a['total']:.0f} ms, {'met' if a['total'] <= ALL_CPU_MS else 'NOT met'}; "
                         f"the 360-degree model's whole frame <= {MODEL360_CPU_MS:.0f} ms (four frames a second): {a['total']:.0f} ms, "
                         f"{'met' if a['total'] <= MODEL360_CPU_MS else 'NOT met'}"
                         + ("" if a["own"] else " (a cost figure: this checkpoint is front-only)") + "."
                         + _bf16_targets(r))
        else:
            lines.append(cuda_target_line(r))
    return "\n".join(lines)


def cuda_targets(r: dict) -> dict:
    """The GPU targets of one device's result, judged on the network alone (completion + semantic, batch 1,
    the 360-degree input): the fusion runs on the CPU whatever the GPU does, so the whole frame's FPS is
    reported beside it, not judged. Peak memory: one fp32 predictor loaded, weights included. Per precision
    (fp32, and tf32 / bf16 where measured): {"network_fps", "frame_fps", "met"}; plus "peak_mb", "peak_met"."""
    out = {}
    for name, a in (("fp32", r["all360"]), ("tf32", r.get("tf32", {}).get("all360")),
                    ("bf16", r.get("bf16", {}).get("all360"))):
        if a:
            out[name] = {"network_fps": a["network_fps"], "frame_fps": a["fps"], "met": a["network_fps"] >= ALL_CUDA_FPS}
    a = r["all360"]
    peak = a.get("peak_total_mb") or a["peak_mb"]
    out["peak_mb"], out["peak_met"] = peak, peak <= ALL_CUDA_PEAK_MB
    return out


def cuda_target_line(r: dict) -> str:
    t = cuda_targets(r)
    per = "; ".join(f"{name} {v['network_fps']:.0f} FPS network only ({'met' if v['met'] else 'NOT met'}), "
                    f"{v['frame_fps']:.0f} FPS whole frame" for name, v in t.items() if isinstance(v, dict))
    return (f"Targets ({r['device']}, batch 1, 360; set for an H100): network >= {ALL_CUDA_FPS:.0f} FPS: {per}; "
            f"peak (one fp32 predictor, weights included) <= {ALL_CUDA_PEAK_MB:.0f} MB: {t['peak_mb']:.0f} MB, "
            f"{'met' if t['peak_met'] else 'NOT met'}. Precision: {r.get('fp32_precision', 'torch defaults')}.")
