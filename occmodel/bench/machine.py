"""What a benchmark ran on: CPU model and cores (from lscpu, else /proc/cpuinfo), torch and its threads, GPU,
the load average, and a speed probe (a fixed GEMM and a fixed row gather timed at the start): a shared
machine's speed can swing by more than the changes a benchmark compares (1.7x within an hour on the
2-core machine of BENCHMARKS.md), so runs are comparable only at a similar probe."""

from __future__ import annotations

import os
import platform
import shutil
import statistics
import subprocess
import time
from pathlib import Path

import torch


def _lscpu() -> dict:
    exe = shutil.which("lscpu")
    if not exe:
        return {}
    try:
        text = subprocess.run([exe], capture_output=True, text=True, timeout=10, check=False).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        out[key.strip()] = value.strip()
    return out


def speed_probe(repeats: int = 5) -> dict:
    """{"gemm_gflops": fp32 1024^3 matmul, "bf16_gemm_gflops": the same in bf16 (several times the fp32 rate
    where the CPU has AMX, below it where bf16 is emulated: what ``--precision bf16`` can gain),
    "gather_gbs": 256k random rows of 32 floats gathered}, medians at torch's thread count, on the CPU (~0.3 s)."""
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(1024, 1024, generator=g), torch.randn(1024, 1024, generator=g)
    x = torch.randn(1 << 18, 32, generator=g)
    idx = torch.randint(0, x.shape[0], (x.shape[0],), generator=g)

    def median_s(fn) -> float:
        fn()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    gemm = median_s(lambda: a @ b)
    ah, bh = a.bfloat16(), b.bfloat16()
    gemm16 = median_s(lambda: ah @ bh)
    gather = median_s(lambda: x.index_select(0, idx))
    return {"gemm_gflops": 2 * 1024 ** 3 / gemm / 1e9, "bf16_gemm_gflops": 2 * 1024 ** 3 / gemm16 / 1e9,
            "gather_gbs": 2 * x.numel() * 4 / gather / 1e9}


def machine(probe: bool = True) -> dict:
    info = _lscpu()
    cpu = info.get("Model name", "")
    if not cpu:
        try:
            cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                        if ln.startswith("model name")), "")
        except OSError:
            cpu = ""
    out = {
        "cpu": cpu or platform.processor() or "unknown CPU",
        "cores": int(info.get("CPU(s)", 0) or os.cpu_count() or 0),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
    if torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(0)
    try:
        out["load"] = os.getloadavg()[0]
    except OSError:
        pass
    if probe:
        out.update(speed_probe())
    return out


def describe(m: dict) -> str:
    """One line: 'Machine: <cpu>, <cores> cores, <threads> torch threads, torch <v>[, <gpu>], load <x>'."""
    s = f"Machine: {m['cpu']}, {m['cores']} cores, {m['threads']} torch threads, torch {m['torch']}"
    if "gpu" in m:
        s += f", {m['gpu']}"
    if "load" in m:
        s += f"; load average {m['load']:.2f} at the start (other processes share these cores: numbers are noisy above ~1 per core)"
    if "gemm_gflops" in m:
        bf16 = f" (bf16 {m['bf16_gemm_gflops']:.0f})" if "bf16_gemm_gflops" in m else ""
        s += (f"; speed probe: fp32 GEMM {m['gemm_gflops']:.0f} GFLOP/s{bf16}, row gather {m['gather_gbs']:.1f} GB/s "
              "(compare runs at similar probes)")
    return s
