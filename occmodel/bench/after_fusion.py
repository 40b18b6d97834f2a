"""The network right after its fusion, against the network back to back, with the fusion's point
products on torch's threads (the default, ``geometry.points_matmul``) and on numpy's BLAS (the code
before), in one run.

Why: numpy's BLAS runs a product of ~84k points on a thread pool of its own, whose threads then keep
spinning for a while; on a 2-core machine they took a core from the network that ran next. Each round
runs every frame with one setting, then (after a pause in which spinning threads fall asleep) with the
other, the order alternating, so that a slow spell of a shared machine hits both alike.

    python -m occmodel.bench.after_fusion [--data DIR] [--frames 6] [--rounds 4] [--threads 2] [--input own|front]

Prints medians in ms per frame: read + fusion, and the network after it, per setting, and the
network back to back (the same fused input run twice in a row) as the floor.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time

import torch

from occmodel import geometry
from occmodel.bench.machine import describe, machine
from occmodel.bench.model import bench_tokens, fuse_for
from occmodel.runtime.errors import DataError
from occmodel.model.fusion import fuse
from occmodel.model.predictor import Predictor, to_sparse

SETTINGS = {"torch": contextlib.nullcontext, "numpy": geometry.numpy_products}
PAUSE_S = 0.5


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def run(data, n_frames: int = 6, rounds: int = 4, kind: str = "own") -> dict:
    """``kind``: ``own`` (the bundled model's input: six cameras, 3 sweeps) or ``front`` (the paper's input
    laid out in its channels, as ``bench model`` times it)."""
    ds, tokens = bench_tokens(data, n_frames)
    pred = Predictor()
    cfg = pred.model.cfg

    def fused_frame(token):
        if kind == "front":
            return fuse_for(ds.frame(token), cfg)
        return fuse(ds.frame(token, sweeps=cfg.sweeps - 1), pred.model.image_encoder, cfg.cameras, cfg.sweeps)

    def network(fused) -> float:
        with torch.inference_mode():
            t0 = time.perf_counter()
            completed, _ = pred.net.completion(to_sparse([fused]))
            pred.net.semantic(completed).argmax(1)
            return _ms(t0)

    out = {name: {"fusion": [], "after": []} for name in SETTINGS}
    floor = []
    names = list(SETTINGS)
    for r in range(rounds + 1):  # round 0 warms up
        for name in names if r % 2 else names[::-1]:  # each setting's frames as one block, in turn first
            time.sleep(PAUSE_S)  # the other block's BLAS threads, if any, go to sleep in between
            for token in tokens:
                t0 = time.perf_counter()
                with SETTINGS[name]():
                    fused = fused_frame(token)
                fusion_ms = _ms(t0)
                after = network(fused)
                back = network(fused)
                if r:
                    out[name]["fusion"].append(fusion_ms)
                    out[name]["after"].append(after)
                    floor.append(back)
    res = {name: {k: statistics.median(v) for k, v in d.items()} for name, d in out.items()}
    res["back to back"] = statistics.median(floor)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m occmodel.bench.after_fusion", description=__doc__.split("\n")[0])
    ap.add_argument("--data", "--dataroot", dest="data", default=None, help="dataroot (default: the embedded synthetic set)")
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--input", choices=("own", "front"), default="own",
                    help="own: the bundled model's six-camera, 3-sweep input; front: the paper's")
    a = ap.parse_args(argv)
    if a.frames < 1 or a.rounds < 1 or a.threads < 1:
        print("error: --frames, --rounds and --threads must be at least 1", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    start = machine()  # the load average before this run adds its own
    try:
        if a.data is None:
            from occmodel.data import cache

            data = cache.embedded_dataroot()
        else:
            data = a.data
        res = run(data, a.frames, a.rounds, a.input)
    except (OSError, ValueError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(describe(start))
    print("| point products | read + fusion ms | network right after ms |\n|---|---:|---:|")
    for name in SETTINGS:
        print(f"| {name} | {res[name]['fusion']:.1f} | {res[name]['after']:.1f} |")
    print(f"network back to back (the same input again): {res['back to back']:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
