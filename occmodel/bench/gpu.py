"""``occmodel bench gpu``: the one GPU check, sized to finish within 10 minutes on one GPU.

1. the engine tests that run on CUDA (``tests/test_sparse_cuda.py``: every layer and its gradients on
   the GPU against dense conv3d and the reference backend, bf16, the bundled checkpoint against its CPU
   predictions; ``tests/test_sparse_ops.py``: aten-call budgets and ``torch.cuda.set_sync_debug_mode``),
   in a child process that is waited for (and killed at the time limit);
2. ``occmodel bench model --device cuda`` (front-only and 360-degree input, old loop, dense twin; and, when
   the tests passed, bf16 whole frames alternating with fp32's).
Needs a clone of the repository (the tests live beside the package).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
TEST_FILES = ("tests/test_sparse_cuda.py", "tests/test_sparse_ops.py")
TEST_TIMEOUT_S = 300


def run_gpu_check(data, repeats: int = 50, console=None) -> int:
    """Exit code: 0 when the tests passed (the benchmark's targets are reported, not enforced)."""
    if not torch.cuda.is_available():
        raise ValueError("no CUDA GPU visible to torch (torch.cuda.is_available() is False); run this check on a "
                         "machine with one and a CUDA build of torch")
    missing = [f for f in TEST_FILES if not (REPO / f).is_file()]
    if missing:
        raise FileNotFoundError(f"{missing[0]} not found beside the package; run this check from a clone of the repository")
    say = console.print if console is not None else print
    t0 = time.perf_counter()
    say(f"[1/2] engine tests on CUDA ({torch.cuda.get_device_name(0)}) ...")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    try:
        rc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", *TEST_FILES], cwd=REPO, env=env,
                            timeout=TEST_TIMEOUT_S, check=False).returncode
    except subprocess.TimeoutExpired:
        say(f"engine tests: stopped after {TEST_TIMEOUT_S} s")
        rc = 1
    say(f"engine tests: {'passed' if rc == 0 else 'FAILED'} ({time.perf_counter() - t0:.0f} s)")
    from occmodel.bench.model import format_report, run_model_bench

    say("[2/2] bench model --device cuda ...")
    res = run_model_bench(data, None, devices=["cuda"], repeats=repeats, dense=True, console=console, bf16=rc == 0)
    say(format_report(res))
    say(f"GPU check done in {time.perf_counter() - t0:.0f} s")
    return 0 if rc == 0 else 1
