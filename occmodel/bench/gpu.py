"""``occmodel bench gpu``: the one command a GPU machine needs, sized to finish within 10 minutes on an H100.

1. the CUDA tests (``TEST_FILES``: every engine layer and its gradients on the GPU against dense conv3d
   and the reference backend, bf16, the bundled checkpoint against its CPU predictions, aten-call
   budgets and ``torch.cuda.set_sync_debug_mode``; training steps, image features and the collectives'
   devices on CUDA), in a child process that is waited for (and killed at its time limit). A skipped
   test fails the check: on a GPU machine a skip means a check that did not run (a whole-model check
   without ../shared, a CUDA test that found no GPU), not a pass;
2. ``bench engine --device cuda`` (TF32 off for the sparse and the dense side alike);
3. ``bench model --device cuda``: network-only and whole-frame FPS, peak memory of one predictor, fp32,
   TF32 and bf16 whole frames alternating;
4. ``bench train --device cuda`` at batch 8, and two-process DDP training on NCCL (``torchrun``) when two
   GPUs are there;
and writes every section to one Markdown report (``--report``). Needs a clone of the repository.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
TEST_FILES = ("tests/test_sparse_cuda.py", "tests/test_sparse_ops.py", "tests/test_model_cuda.py")
TEST_TIMEOUT_S = 240
DDP_TIMEOUT_S = 150


@dataclass
class TestOutcome:
    """What one pytest run reported (from its JUnit XML)."""

    passed: int = 0
    failed: int = 0
    errors: int = 0
    skipped: int = 0
    skipped_reasons: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # failed / errored test ids

    @property
    def ok(self) -> bool:
        """True only when tests ran and every one passed: a skip is a check that did not run."""
        return self.passed > 0 and not (self.failed or self.errors or self.skipped)

    def summary(self) -> str:
        s = f"{self.passed} passed, {self.failed} failed, {self.errors} errors, {self.skipped} skipped"
        if self.skipped:
            s += " (a skip fails this check): " + "; ".join(self.skipped_reasons[:5])
        if self.problems:
            s += "; failing: " + ", ".join(self.problems[:10])
        return s


def junit_outcome(path: str | Path) -> TestOutcome:
    """Count the testcases of a pytest ``--junitxml`` file by their outcome; a missing or unreadable file
    (pytest died) is one error."""
    out = TestOutcome()
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        out.errors, out.problems = 1, [f"no test report ({type(e).__name__})"]
        return out
    for case in root.iter("testcase"):
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        kinds = {child.tag for child in case}
        if "failure" in kinds:
            out.failed += 1
            out.problems.append(name)
        elif "error" in kinds:
            out.errors += 1
            out.problems.append(name)
        elif "skipped" in kinds:
            if case.find("skipped").get("type") == "pytest.xfail":  # an expected failure is not a missed check
                out.passed += 1
                continue
            out.skipped += 1
            out.skipped_reasons.append(f"{case.get('name')}: {case.find('skipped').get('message', '')[:120]}")
        else:
            out.passed += 1
    return out


def run_tests(files=TEST_FILES, timeout_s: int = TEST_TIMEOUT_S) -> TestOutcome:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "junit.xml"
        try:
            subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                            f"--junitxml={xml}", *files], cwd=REPO, env=env, timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            out = junit_outcome(xml)
            out.errors += 1
            out.problems.append(f"stopped after {timeout_s} s")
            return out
        return junit_outcome(xml)


def run_ddp(data, nproc: int = 2, timeout_s: int = DDP_TIMEOUT_S) -> dict:
    """``occmodel train`` under ``torchrun --nproc_per_node nproc`` on CUDA (NCCL) for one short epoch."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    from occmodel.data.dataroot import as_dataset

    ds = as_dataset(data)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc), "--master_port", str(port),
               "-m", "occmodel.cli", "train", "--data", str(ds.dataroot), "--version", ds.version,
               "--occ-root", str(ds.occ.root), "--out", str(Path(tmp) / "ddp.safetensors"),
               "--epochs", "1", "--batch-size", "2", "--limit-frames", str(8 * nproc), "--device", "cuda"]
        t0 = time.perf_counter()
        try:
            r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=False)
            rc, tail = r.returncode, (r.stdout + r.stderr)[-1500:]
        except subprocess.TimeoutExpired:
            rc, tail = 124, f"stopped after {timeout_s} s"
        return {"nproc": nproc, "rc": rc, "seconds": time.perf_counter() - t0, "tail": tail}


def assemble_report(sections: list[tuple[str, str]], verdict: str) -> str:
    """One Markdown report: the verdict first, then each (title, body) section."""
    lines = ["# occmodel bench gpu", "", verdict, ""]
    for title, body in sections:
        lines += [f"## {title}", "", body.rstrip(), ""]
    return "\n".join(lines)


def run_gpu_check(data, repeats: int = 30, console=None, report: str | Path = "bench-gpu-report.md") -> int:
    """Exit code: 0 when every CUDA test passed (none skipped) and the DDP run (if any) succeeded; the
    benchmarks' targets are reported, not enforced."""
    if not torch.cuda.is_available():
        raise ValueError("no CUDA GPU visible to torch (torch.cuda.is_available() is False); run this check on a "
                         "machine with one and a CUDA build of torch")
    missing = [f for f in TEST_FILES if not (REPO / f).is_file()]
    if missing:
        raise FileNotFoundError(f"{missing[0]} not found beside the package; run this check from a clone of the repository")
    say = console.print if console is not None else print
    t0 = time.perf_counter()
    sections: list[tuple[str, str]] = []
    n_gpus = torch.cuda.device_count()

    say(f"[1/5] CUDA tests ({torch.cuda.get_device_name(0)}, {n_gpus} GPU{'s' if n_gpus > 1 else ''}) ...")
    tests = run_tests()
    say(f"CUDA tests: {'passed' if tests.ok else 'FAILED'}: {tests.summary()} ({time.perf_counter() - t0:.0f} s)")
    sections.append(("CUDA tests", f"{'PASSED' if tests.ok else 'FAILED'}: {tests.summary()}"))

    def section(title, fn):
        say(f"{title} ...")
        try:
            body = fn()
        except Exception as e:  # one failing bench must not lose the others' figures
            body = f"FAILED: {type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
        sections.append((title, body))
        say(body)

    from occmodel.bench.engine import format_table, run_engine_bench
    from occmodel.bench.model import format_report, run_model_bench
    from occmodel.bench.train import format_report as train_report, run_train_bench

    section("[2/5] bench engine --device cuda", lambda: format_table(
        run_engine_bench(device="cuda", repeats=10, dense_repeats=3, progress=False, growth=False)))
    section("[3/5] bench model --device cuda", lambda: format_report(
        run_model_bench(data, None, devices=["cuda"], repeats=repeats, dense=True, console=console, bf16=True)))
    section("[4/5] bench train --device cuda", lambda: train_report(
        run_train_bench(data, "cuda", batch_size=8, steps=10, warmup=2, limit_frames=16)))
    ddp_ok = True
    if n_gpus >= 2:
        def ddp():
            nonlocal ddp_ok
            r = run_ddp(data, 2)
            ddp_ok = r["rc"] == 0
            return (f"torchrun --nproc_per_node 2 occmodel train --device cuda (NCCL): "
                    f"{'passed' if ddp_ok else 'FAILED (exit %d)' % r['rc']} in {r['seconds']:.0f} s\n\n```\n{r['tail']}\n```")
        section("[5/5] DDP training on NCCL, 2 processes", ddp)
    else:
        sections.append(("[5/5] DDP training on NCCL", "not run: one GPU (needs two)"))
        say("[5/5] DDP training on NCCL: not run (one GPU)")
    ok = tests.ok and ddp_ok
    verdict = (f"{'PASSED' if ok else 'FAILED'} in {time.perf_counter() - t0:.0f} s on {n_gpus} x "
               f"{torch.cuda.get_device_name(0)}, torch {torch.__version__}")
    Path(report).write_text(assemble_report(sections, verdict))
    say(f"GPU check {verdict}; report written to {report}")
    return 0 if ok else 1
