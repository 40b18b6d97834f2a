"""CPU time of whole frames of several checkpoints in one run, alternating (the speed study's latency;
docs/speed-study.md): per checkpoint the 360-degree whole frame (fusion + network) at fp32 and bf16 and the
front-only input at fp32, as ``time.process_time`` with one torch thread, the minimum over 4 rounds of 3
frames of the embedded val split; plus the voxels each decoder level keeps. On a machine shared with other
jobs wall time swings by several times from minute to minute; CPU time much less.

    python -m occmodel.bench.cpu_time OUT.json CKPT|bundled [CKPT ...]   (the first one is the ratios' base)
"""
import sys, time, json, torch, numpy as np
torch.set_num_threads(1)
from occmodel.data.cache import embedded_dataroot
from occmodel.bench.model import _tokens, fuse_for, setting
from occmodel.model.predictor import Predictor
ds, toks = _tokens(embedded_dataroot(), 3)
names = sys.argv[2:]
preds = {p: {"fp32": Predictor(None if p == "bundled" else p), "bf16": Predictor(None if p == "bundled" else p, precision="bf16")} for p in names}
best = {p: {k: [1e9] * len(toks) for k in ("360 fp32", "360 bf16", "front fp32")} for p in names}
kept = {}
for r in range(4):
    for p in (names if r % 2 == 0 else names[::-1]):
        for key in best[p]:
            kind, prec = key.split()
            pr = preds[p][prec]
            cams, sw = setting(kind, pr.model.cfg)
            for i, t in enumerate(toks):
                fr = ds.frame(t, sweeps=sw - 1)
                a = time.process_time()
                f = fuse_for(fr, pr.model.cfg, cams, sw)
                out = pr.predict_fused(f)
                best[p][key][i] = min(best[p][key][i], time.process_time() - a)
                if key == "360 fp32" and i == 0:
                    kept[p] = [int(l.kept.sum()) for l in out.levels]
res = {p: {k: float(np.mean(v) * 1e3) for k, v in best[p].items()} | {"kept": kept[p]} for p in names}
json.dump(res, open(sys.argv[1], "w"), indent=1)
b = res[names[0]]
for p in names:
    print(f"{p:45s} " + "  ".join(f"{k} {res[p][k]:6.1f} ms (x{b[k]/res[p][k]:.2f})" for k in best[p]) + f"  kept {res[p]['kept']}")
