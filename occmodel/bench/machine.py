"""What a benchmark ran on: CPU model and cores (from lscpu, else /proc/cpuinfo), torch and its threads, GPU."""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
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


def machine() -> dict:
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
    return out


def describe(m: dict) -> str:
    """One line: 'Machine: <cpu>, <cores> cores, <threads> torch threads, torch <v>[, <gpu>], load <x>'."""
    s = f"Machine: {m['cpu']}, {m['cores']} cores, {m['threads']} torch threads, torch {m['torch']}"
    if "gpu" in m:
        s += f", {m['gpu']}"
    if "load" in m:
        s += f"; load average {m['load']:.2f} at the start (other processes share these cores: numbers are noisy above ~1 per core)"
    return s
