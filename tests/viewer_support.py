"""Shared pieces of the viewer tests: a tiny random-init checkpoint and the CLI runner."""

from __future__ import annotations

import contextlib
import queue
import re
import signal
import subprocess
import threading
import time

import rerun.chunk as rrc
import torch

from conftest import start_cli

@contextlib.contextmanager
def torch_threads(n: int = 1):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


URL = re.compile(r"at (http://127\.0\.0\.1:(\d+))")

def start_session(*args, timeout_s: float = 300) -> tuple[subprocess.Popen, int]:
    """Start `occviz session ...` serving Viser; returns the process and the port it printed."""
    return start_serving("session", *args, timeout_s=timeout_s)


def start_serving(*args, timeout_s: float = 300) -> tuple[subprocess.Popen, int]:
    """Start an `occviz ...` command that serves Viser; returns the process and the port it printed."""
    proc = start_cli("occviz", *args)
    lines: queue.Queue = queue.Queue()
    # Read on a thread: keeps the pipe drained while the server runs, and lets the wait time out.
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stdout], daemon=True).start()
    seen, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            continue
        seen.append(line)
        m = URL.search(line)
        if m:
            proc.output_lines = lines  # what it prints later, for stop() to show if it hangs
            return proc, int(m.group(2))
    proc.kill()
    proc.wait()
    raise AssertionError(f"occviz {args[0]} printed no URL:\n" + "".join(seen))


def stop(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGINT)  # Ctrl-C, as a user stops it
    try:
        return proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        # still running: SIGABRT makes faulthandler (PYTHONFAULTHANDLER in ENV) print every thread's stack
        proc.send_signal(signal.SIGABRT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        time.sleep(0.5)  # let the reader thread drain the pipe
        out, q = [], getattr(proc, "output_lines", None)
        while q is not None and not q.empty():
            out.append(q.get_nowait())
        raise AssertionError("the server did not stop within 30 s of Ctrl-C; its output after the URL:\n" + "".join(out)[-6000:])


def rank_rows(path, entity: str, comp: str) -> list[tuple[int, object]]:
    """[(rank, value)] of one component, read from the rank timeline."""
    rows = []
    for chunk in rrc.RrdReader(str(path)).stream():
        if chunk.entity_path.lstrip("/") != entity:
            continue
        rb = chunk.to_record_batch()
        if "rank" not in rb.schema.names or comp not in rb.schema.names:
            continue
        rows += [(r, v) for r, v in zip(rb.column("rank").to_pylist(), rb.column(comp).to_pylist()) if v is not None]
    return sorted(rows, key=lambda rv: rv[0])


def describe(frame, sources=None, region: str = "all"):
    """One frame (read by the test) through the pipeline's per-frame step and described, as the viewer
    does it: (FrameLayers, the first source's frame metrics)."""
    from occmodel.pipeline.frames import Item, evaluate_frame
    from occviz.layers.frame import describe_frame, source_list
    from occviz.pipeline.run import scoring

    sources = source_list(sources)
    return describe_frame(evaluate_frame(Item(frame.sample_token, frame.index), frame, sources, region, scoring()), sources)
