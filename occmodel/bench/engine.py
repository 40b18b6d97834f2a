"""Benchmark of the sparse-convolution engine against its old per-offset loop and dense torch convolutions.

Input: a LiDAR-like scene on the 200x200x16 grid (a ground height field, one voxel per column, plus
scattered "object" voxels), batch 1. Per layer we report medians over ``repeats`` runs after warm-up of
- ``kmap_ms``: building the kernel map from scratch (coordinate index included);
- ``fwd_ms``: forward with the kernel map cached (inference, no autograd), default (table) backend;
- ``fwd_bwd_ms``: forward + backward (gradients of features and weights);
- ``old_fwd_ms`` / ``old_fwd_bwd_ms``: the same with the reference backend (the engine's original
  per-offset gather / matmul / index_add loop), in the same run on the same map;
- ``peak_mb``: peak memory of forward + backward beyond what existed before. CUDA: torch.cuda.max_memory_allocated.
  CPU: the peak of the summed sizes of the live tensors created during the call, tracked per operator with a
  TorchDispatchMode (operator-internal scratch buffers, e.g. of MKL-DNN convolutions, are not seen);
- the same layer run dense (torch.nn.functional.conv3d / conv_transpose3d on the full grid), and speed-up ratios.
"""

from __future__ import annotations

import statistics
import time
import weakref

import torch
import torch.nn.functional as TF
from torch.utils._python_dispatch import TorchDispatchMode

from occmodel.sparse import SparseTensor
from occmodel.sparse import nn as spnn
from occmodel.sparse.backend import ReferenceBackend, TableBackend, TableSettings, get_backend, use_backend
from occmodel.sparse.tensor import INDEX_PAD

from .machine import describe, machine

# the engine's targets (2 CPU threads): the subm 3x3x3 32->32 forward at 50k voxels
SUBM_TARGET_MS = 12.0
SUBM_TARGET_SPEEDUP = 2.0
GROWTH_SIZES = (10_000, 25_000, 50_000, 100_000, 150_000, 200_000)

GRID = (200, 200, 16)


# --- input --------------------------------------------------------------------------------------
def lidar_like_coords(voxels: int, grid=GRID, stride=(1, 1, 1), seed: int = 0) -> torch.Tensor:
    """(N,4) unique coords, N == voxels (or the grid size if smaller): 80% on a smooth ground height
    field (one voxel per column), the rest scattered uniformly. Coordinates in finest units at ``stride``.

    Rows come in lexicographic (x, y, z) order, the order a voxeliser built on ``torch.unique`` returns;
    a random row order costs the gathers/scatters cache misses (about 1.6x on the subm conv on CPU)."""
    g = torch.Generator().manual_seed(seed)
    cx, cy, cz = (n // s for n, s in zip(grid, stride))
    total = cx * cy * cz
    voxels = min(voxels, total)
    n_surface = min(int(0.8 * voxels), cx * cy)
    cols = torch.randperm(cx * cy, generator=g)[:n_surface]
    x, y = cols // cy, cols % cy
    xf, yf = x.double() / cx, y.double() / cy
    h = (0.25 + 0.12 * torch.sin(6.0 * xf) + 0.1 * torch.cos(5.0 * yf + 1.0) + 0.05 * torch.sin(17.0 * xf * yf)) * cz
    z = h.round().long().clamp(0, cz - 1)
    keys = (x * cy + y) * cz + z
    taken = torch.zeros(total, dtype=torch.bool)
    taken[keys] = True
    free = (~taken).nonzero().squeeze(1)
    extra = free[torch.randperm(free.numel(), generator=g)[: voxels - n_surface]]
    keys = torch.cat([keys, extra])
    cells = torch.stack([keys // (cy * cz), (keys // cz) % cy, keys % cz], 1)
    coords = torch.cat([torch.zeros(keys.numel(), 1, dtype=torch.long), cells * torch.tensor(stride)], 1)
    return coords[torch.argsort(keys)]


# --- measurement --------------------------------------------------------------------------------
class _LiveBytes(TorchDispatchMode):
    """Peak of the summed sizes of live tensors created by operators inside the mode."""

    def __init__(self):
        super().__init__()
        self.live = 0
        self.peak = 0
        self._seen: set[int] = set()

    def _release(self, ptr: int, nbytes: int) -> None:
        self._seen.discard(ptr)
        self.live -= nbytes

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor) and t.device.type == "cpu":
                st = t.untyped_storage()
                ptr, nbytes = st.data_ptr(), st.nbytes()
                if ptr and ptr not in self._seen:  # views and in-place results share an existing storage
                    self._seen.add(ptr)
                    self.live += nbytes
                    self.peak = max(self.peak, self.live)
                    weakref.finalize(t, self._release, ptr, nbytes)
        return out


def cuda_device(device) -> torch.device | None:
    """The CUDA device ``device`` names, with its index (``cuda`` = the current one), or None for any
    other device: timers and memory counters then read that GPU, not cuda:0."""
    dev = torch.device(device)
    if dev.type != "cuda":
        return None
    return dev if dev.index is not None else torch.device("cuda", torch.cuda.current_device())


def _sync(device) -> None:
    dev = cuda_device(device)
    if dev is not None:
        torch.cuda.synchronize(dev)


def _median_ms(fn, device, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _peak_mb(fn, device) -> float:
    dev = cuda_device(device)
    if dev is not None:
        torch.cuda.synchronize(dev)
        base = torch.cuda.memory_allocated(dev)
        torch.cuda.reset_peak_memory_stats(dev)
        fn()
        torch.cuda.synchronize(dev)
        return (torch.cuda.max_memory_allocated(dev) - base) / 2**20
    mode = _LiveBytes()
    with mode:
        fn()
    return mode.peak / 2**20


# --- the layers ---------------------------------------------------------------------------------
def _cases(device, voxels: int, channels: int):
    """One dict per layer: name, module m, input x, call(m, x), kmap (rebuilds the map from scratch, or None),
    dense(w, b, grid) (the dense equivalent) and dense_shape (the grid it runs on)."""
    c = channels
    fine = lidar_like_coords(voxels).to(device)
    coarse_in = lidar_like_coords(voxels // 2, stride=(2, 2, 2), seed=1).to(device)  # -> ~8x children

    def sp(coords, stride):
        feats = torch.randn(coords.shape[0], c, device=device)
        return SparseTensor(coords, feats, stride)

    be = get_backend()
    subm3 = spnn.SubMConv3d(c, c, 3).to(device)
    subm1 = spnn.SubMConv3d(c, c, 1).to(device)
    down = spnn.Conv3d(c, c, 2, stride=2).to(device)
    gen = spnn.GenerativeConvTranspose3d(c, c, 2, stride=2).to(device)
    tr = spnn.ConvTranspose3d(c, c, 2, stride=2).to(device)
    x1 = sp(fine, (1, 1, 1))
    xg = sp(coarse_in, (2, 2, 2))
    # the non-generative transpose goes from the downsampled scene back onto the fine scene
    with torch.no_grad():
        xd = down(x1)
    xd = SparseTensor(xd.coords, torch.randn(len(xd), c, device=device), (2, 2, 2), cache=x1.cache)
    coarse_shape = tuple(n // 2 for n in GRID)

    def kmap_subm3():
        be.subm_map(be.coord_index(fine, (1, 1, 1), INDEX_PAD), (3, 3, 3))

    return [
        dict(name="subm 3x3x3", m=subm3, x=x1, call=lambda m, x: m(x), kmap=kmap_subm3,
             dense=lambda w, b, d: TF.conv3d(d, w, b, padding=1), dense_shape=GRID),
        dict(name="subm 1x1x1", m=subm1, x=x1, call=lambda m, x: m(x), kmap=None,
             dense=lambda w, b, d: TF.conv3d(d, w, b), dense_shape=GRID),
        dict(name="conv k2s2", m=down, x=x1, call=lambda m, x: m(x),
             kmap=lambda: be.down_map(fine, (1, 1, 1), (2, 2, 2)),
             dense=lambda w, b, d: TF.conv3d(d, w, b, stride=2), dense_shape=GRID),
        dict(name="generative transpose k2s2", m=gen, x=xg, call=lambda m, x: m(x),
             kmap=lambda: be.generative_map(coarse_in, (1, 1, 1), (2, 2, 2)),
             dense=lambda w, b, d: TF.conv_transpose3d(d, w, b, stride=2), dense_shape=coarse_shape),
        dict(name="transpose k2s2 (onto target)", m=tr, x=xd, call=lambda m, x: m(x, x1),
             kmap=lambda: be.transpose_map(be.coord_index(xd.coords, (2, 2, 2), INDEX_PAD), fine, (2, 2, 2),
                                           (1, 1, 1), (2, 2, 2)),
             dense=lambda w, b, d: TF.conv_transpose3d(d, w, b, stride=2), dense_shape=coarse_shape),
    ]


def run_engine_bench(device: str = "cpu", voxels: int = 50_000, channels: int = 32, repeats: int = 20,
                     dense_repeats: int = 3, progress: bool = True, growth: bool = True,
                     growth_sizes=GROWTH_SIZES) -> dict:
    """{"machine", "rows": one per layer (module docstring), "growth": subm fwd against voxels + fit}."""
    if torch.device(device).type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device='cuda' requested but torch.cuda.is_available() is False; use device='cpu'")
    torch.manual_seed(0)
    out = {"machine": machine(), "device": str(device), "voxels": voxels, "channels": channels}
    if torch.device(device).type == "cuda":
        # torch's defaults give dense cuDNN convolutions TF32 and the sparse cuBLAS GEMMs not: same for both
        from occmodel.runtime.precision import set_fp32_precision

        set_fp32_precision("fp32")
        out["fp32_precision"] = "fp32 (TF32 off for cuBLAS and cuDNN)"
    cases = _cases(device, voxels, channels)
    rows = []
    from rich.progress import Progress

    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task("engine bench", total=len(cases) + 2)
        for case in cases:
            bar.update(task, description=case["name"])
            rows.append(_bench_case(case, device, repeats, dense_repeats))
            bar.advance(task)
        bar.update(task, description="subm 3x3x3 bf16")
        rows.append(_bench_bf16(cases[0], device, repeats))
        bar.advance(task)
        out["rows"] = rows
        if growth:
            bar.update(task, description="growth 10k-200k")
            out["growth"] = growth_sweep(device, channels, max(3, repeats // 2), growth_sizes)
        bar.advance(task)
    return out


def _fwd_fn(m, x, call):
    def fwd():
        with torch.no_grad():
            call(m, x)

    return fwd


def _bench_bf16(case, device, repeats) -> dict:
    m, x, call = case["m"], case["x"], case["call"]
    with use_backend(TableBackend(cpu=TableSettings(dtype=torch.bfloat16), cuda=TableSettings(
            fill=0.0, split_elems=1 << 62, chunk_bytes=0, drop_empty=False, dtype=torch.bfloat16))):
        fwd = _fwd_fn(m, x, call)
        fwd()
        ms = _median_ms(fwd, device, repeats, warmup=2)
    return dict(layer=case["name"] + " bf16", n_in=len(x), n_out=len(x), device=str(device), fwd_ms=ms)


def growth_sweep(device, channels: int = 32, repeats: int = 10, sizes=GROWTH_SIZES) -> dict:
    """SubM 3x3x3 forward (cached map) at each size, default and reference backend; least-squares line
    ms = a + b * voxels per backend: slope b (ms per 10k voxels) and R^2."""
    m = spnn.SubMConv3d(channels, channels, 3).to(device)
    points = []
    for n in sizes:
        coords = lidar_like_coords(n).to(device)
        x = SparseTensor(coords, torch.randn(len(coords), channels, device=device))
        fwd = _fwd_fn(m, x, lambda m, x: m(x))
        fwd()
        row = {"voxels": len(coords), "ms": _median_ms(fwd, device, repeats, warmup=1)}
        with use_backend(ReferenceBackend()):
            fwd()
            row["old_ms"] = _median_ms(fwd, device, repeats, warmup=1)
        points.append(row)
    return {"points": points, "fit": _fit(points, "ms"), "old_fit": _fit(points, "old_ms")}


def _fit(points, key) -> dict:
    xs = [p["voxels"] / 1e4 for p in points]
    ys = [p[key] for p in points]
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx if sxx else 0.0
    intercept = my - slope * mx
    ss_res = sum((y - intercept - slope * x) ** 2 for x, y in zip(xs, ys))
    ss_tot = sum((y - my) ** 2 for y in ys)
    return {"slope_ms_per_10k": slope, "intercept_ms": intercept, "r2": 1 - ss_res / ss_tot if ss_tot else 1.0}


def _bench_case(case, device, repeats, dense_repeats) -> dict:
    m, x, call = case["m"], case["x"], case["call"]
    with torch.no_grad():
        y = call(m, x)  # builds and caches the kernel map
    grad = torch.randn_like(y.feats)

    def fwd():
        with torch.no_grad():
            call(m, x)

    def fwd_bwd():
        xr = x.replace(x.feats.detach().requires_grad_(True))
        call(m, xr).feats.backward(grad)

    row = dict(layer=case["name"], n_in=len(x), n_out=len(y), device=str(device))
    row["kmap_ms"] = _median_ms(case["kmap"], device, repeats) if case["kmap"] else 0.0
    row["fwd_ms"] = _median_ms(fwd, device, repeats, warmup=2)
    row["fwd_bwd_ms"] = _median_ms(fwd_bwd, device, repeats, warmup=2)
    m.zero_grad(set_to_none=True)
    row["peak_mb"] = _peak_mb(fwd_bwd, device)
    with use_backend(ReferenceBackend()):  # the old per-offset loop on the same (cached) map
        row["old_fwd_ms"] = _median_ms(fwd, device, repeats, warmup=2)
        row["old_fwd_bwd_ms"] = _median_ms(fwd_bwd, device, repeats, warmup=2)
    m.zero_grad(set_to_none=True)
    row["speedup_old_fwd"] = row["old_fwd_ms"] / max(row["fwd_ms"], 1e-9)

    w, b = m.dense_weight()
    w = w.detach()
    cin = w.shape[1] if "transpose" not in case["name"] else w.shape[0]
    dense = torch.randn(1, cin, *case["dense_shape"], device=device)

    def dfwd():
        with torch.no_grad():
            case["dense"](w, b, dense)

    wg = w.clone().requires_grad_(True)

    def dfwd_bwd():
        d = dense.detach().requires_grad_(True)
        case["dense"](wg, b, d).sum().backward()

    row["dense_fwd_ms"] = _median_ms(dfwd, device, dense_repeats)
    row["dense_fwd_bwd_ms"] = _median_ms(dfwd_bwd, device, dense_repeats)
    row["dense_peak_mb"] = _peak_mb(dfwd_bwd, device)
    row["speedup_fwd"] = row["dense_fwd_ms"] / max(row["fwd_ms"], 1e-9)
    row["speedup_fwd_bwd"] = row["dense_fwd_bwd_ms"] / max(row["fwd_bwd_ms"], 1e-9)
    return row


def format_table(res: dict) -> str:
    """Markdown tables of a :func:`run_engine_bench` result, the machine first and the targets last."""
    rows = res["rows"]
    lines = [describe(res["machine"]), f"Device: {res['device']}; {res['channels']} -> {res['channels']} channels, float32 "
             "unless marked" + (f" ({res['fp32_precision']})" if res.get("fp32_precision") else "")
             + "; medians; old loop = reference backend (the original per-offset loop), same run.", ""]
    head = ("| layer | in -> out voxels | kmap build ms | fwd ms | old loop fwd ms | vs old loop | fwd+bwd ms | "
            "old loop fwd+bwd ms | peak MB (fwd+bwd) | dense fwd ms | dense fwd+bwd ms | dense peak MB | vs dense fwd |")
    lines += [head, "|" + "---|" * 13]
    for r in rows:
        if "old_fwd_ms" not in r:  # the bf16 row: forward only
            lines.append(f"| {r['layer']} | {r['n_in']:,} -> {r['n_out']:,} | | {r['fwd_ms']:.1f} | | | | | | | | | |")
            continue
        lines.append(
            f"| {r['layer']} | {r['n_in']:,} -> {r['n_out']:,} | {r['kmap_ms']:.1f} | {r['fwd_ms']:.1f} | "
            f"{r['old_fwd_ms']:.1f} | {r['speedup_old_fwd']:.1f}x | {r['fwd_bwd_ms']:.1f} | {r['old_fwd_bwd_ms']:.1f} | "
            f"{r['peak_mb']:.0f} | {r['dense_fwd_ms']:.0f} | {r['dense_fwd_bwd_ms']:.0f} | {r['dense_peak_mb']:.0f} | "
            f"{r['speedup_fwd']:.1f}x |"
        )
    g = res.get("growth")
    if g:
        lines += ["", "| subm 3x3x3 voxels | fwd ms | old loop fwd ms |", "|---:|---:|---:|"]
        lines += [f"| {p['voxels']:,} | {p['ms']:.1f} | {p['old_ms']:.1f} |" for p in g["points"]]
        f, o = g["fit"], g["old_fit"]
        lines += ["", f"Growth fit (least squares, ms = a + b * voxels/10k): engine slope {f['slope_ms_per_10k']:.2f} ms per "
                      f"10k voxels, intercept {f['intercept_ms']:.1f} ms, R^2 {f['r2']:.3f}; old loop slope "
                      f"{o['slope_ms_per_10k']:.2f} ms per 10k, R^2 {o['r2']:.3f}."]
        slower = [p["voxels"] for p in g["points"] if p["ms"] >= p["old_ms"]]
        lines.append("Faster than the old loop at every size: " + (
            "yes." if not slower else "NO (not at " + ", ".join(f"{v:,}" for v in slower) + " voxels)."))
    subm = next((r for r in rows if r["layer"] == "subm 3x3x3"), None)
    if subm is not None and res["voxels"] == 50_000 and res["channels"] == 32:
        ok_ms = subm["fwd_ms"] <= SUBM_TARGET_MS
        ok_x = subm["speedup_old_fwd"] >= SUBM_TARGET_SPEEDUP
        lines += ["", f"Target subm 3x3x3 32->32 at 50k voxels, fp32 forward <= {SUBM_TARGET_MS:.0f} ms "
                      f"(at 2 threads): {subm['fwd_ms']:.1f} ms, {'met' if ok_ms else 'NOT met'}; >= "
                      f"{SUBM_TARGET_SPEEDUP:.0f}x the old loop: {subm['speedup_old_fwd']:.1f}x, "
                      f"{'met' if ok_x else 'NOT met'} ({res['machine']['threads']} threads in this run)."]
    return "\n".join(lines)
