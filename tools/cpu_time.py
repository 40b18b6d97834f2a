"""CPU time of whole frames of several checkpoints in one run, alternating (the speed study's latency;
docs/speed-study.md): per checkpoint the 360-degree whole frame (fusion + network) at fp32 and bf16 and the
front-only input at fp32, as ``time.process_time`` with one torch thread, the minimum over 4 rounds of 3
frames of the embedded val split; plus the voxels each decoder level keeps. On a machine shared with other
jobs wall time swings by several times from minute to minute; CPU time much less.

    python tools/cpu_time.py OUT.json CKPT|bundled [CKPT ...]   (the first one is the ratios' base)
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch

from occmodel.bench.model import bench_tokens, fuse_for, setting
from occmodel.data.cache import embedded_dataroot
from occmodel.model.predictor import Predictor

KINDS = ("360 fp32", "360 bf16", "front fp32")


def measure(checkpoints: list[str], rounds: int = 4, frames: int = 3) -> dict:
    """Checkpoint ("bundled" or a path) -> {kind: mean over the frames of the best CPU ms, "kept": voxels per level}."""
    torch.set_num_threads(1)
    ds, toks = bench_tokens(embedded_dataroot(), frames)
    preds = {p: {prec: Predictor(None if p == "bundled" else p, precision=prec) for prec in ("fp32", "bf16")} for p in checkpoints}
    best = {p: {k: [1e9] * len(toks) for k in KINDS} for p in checkpoints}
    kept = {}
    for r in range(rounds):
        for p in (checkpoints if r % 2 == 0 else checkpoints[::-1]):
            for key in KINDS:
                kind, prec = key.split()
                pr = preds[p][prec]
                cams, sw = setting(kind, pr.model.cfg)
                for i, t in enumerate(toks):
                    fr = ds.frame(t, sweeps=sw - 1)
                    a = time.process_time()
                    out = pr.predict_fused(fuse_for(fr, pr.model.cfg, cams, sw))
                    best[p][key][i] = min(best[p][key][i], time.process_time() - a)
                    if key == "360 fp32" and i == 0:
                        kept[p] = [int(level.kept.sum()) for level in out.levels]
    return {p: {k: float(np.mean(v) * 1e3) for k, v in best[p].items()} | {"kept": kept[p]} for p in checkpoints}


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    out, checkpoints = argv[0], argv[1:]
    res = measure(checkpoints)
    with open(out, "w") as f:
        json.dump(res, f, indent=1)
    base = res[checkpoints[0]]
    for p in checkpoints:
        print(f"{p:45s} " + "  ".join(f"{k} {res[p][k]:6.1f} ms (x{base[k] / res[p][k]:.2f})" for k in KINDS) + f"  kept {res[p]['kept']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
