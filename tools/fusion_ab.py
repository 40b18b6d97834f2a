"""The fusion before and after a change, the same frames alternating in one run: median wall ms and median
CPU ms (all threads) per frame of ``fuse`` for the 360 input (six cameras, 3 sweeps) and the front-only input,
each from a fresh read (images not decoded), 2 torch threads.

    git show REV:occmodel/model/fusion.py > OLD_FUSION.py
    python tools/fusion_ab.py OLD_FUSION.py [ROUNDS]
"""

from __future__ import annotations

import importlib.util
import statistics
import sys
import time

import torch

from occmodel.bench.machine import describe, machine
from occmodel.bench.model import bench_tokens
from occmodel.data.cache import embedded_dataroot
from occmodel.model import fusion as new


def load_module(path: str):
    spec = importlib.util.spec_from_file_location("oldfusion", path)
    old = importlib.util.module_from_spec(spec)
    sys.modules["oldfusion"] = old
    spec.loader.exec_module(old)
    return old


def measure(old, rounds: int = 4, frames: int = 6) -> dict:
    """(module, input, clock) -> per-frame ms of every round but the first (a warm-up)."""
    torch.set_num_threads(2)
    ds, toks = bench_tokens(embedded_dataroot(), frames)
    R = {(m, k, c): [] for m in ("old", "new") for k in ("360", "front") for c in ("wall", "cpu")}
    for r in range(rounds):
        for t in toks:
            for name, mod in ((("old", old), ("new", new)) if r % 2 == 0 else (("new", new), ("old", old))):
                for kind, cams, sw in (("360", new.CHANNELS, 3), ("front", new.FRONT_ONLY, 1)):
                    fr = ds.frame(t, sweeps=sw - 1)
                    a, b = time.perf_counter(), time.process_time()
                    mod.fuse(fr, None, cams, sw)
                    if r:
                        R[(name, kind, "wall")].append((time.perf_counter() - a) * 1e3)
                        R[(name, kind, "cpu")].append((time.process_time() - b) * 1e3)
    return R


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    start = machine()
    R = measure(load_module(argv[0]), int(argv[1]) if len(argv) > 1 else 4)
    print(describe(start))
    print("| input | old wall ms | new wall ms | speed-up | old CPU ms | new CPU ms |\n|---|---:|---:|---:|---:|---:|")
    m = {k: statistics.median(v) for k, v in R.items()}
    for kind in ("360", "front"):
        print(f"| {kind} | {m[('old', kind, 'wall')]:.1f} | {m[('new', kind, 'wall')]:.1f} | "
              f"{m[('old', kind, 'wall')] / m[('new', kind, 'wall')]:.2f}x | {m[('old', kind, 'cpu')]:.1f} | {m[('new', kind, 'cpu')]:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
