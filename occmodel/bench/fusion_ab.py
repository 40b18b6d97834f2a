"""The fusion before and after a change, the same frames alternating in one run: median wall ms and median
CPU ms (all threads) per frame of ``fuse`` for the 360 input (six cameras, 3 sweeps) and the front-only input,
each from a fresh read (images not decoded), 2 torch threads.

    git show REV:occmodel/model/fusion.py > /tmp/old_fusion.py
    python -m occmodel.bench.fusion_ab /tmp/old_fusion.py [ROUNDS]
"""
import sys, time, statistics, importlib.util, torch
torch.set_num_threads(2)
from occmodel.data.cache import embedded_dataroot
from occmodel.bench.model import _tokens
from occmodel.bench.machine import describe, machine
from occmodel.model import fusion as new
spec = importlib.util.spec_from_file_location("oldfusion", sys.argv[1]); old = importlib.util.module_from_spec(spec)
sys.modules["oldfusion"] = old; spec.loader.exec_module(old)
start = machine()
ds, toks = _tokens(embedded_dataroot(), 6)
R = {(m, k, c): [] for m in ("old", "new") for k in ("360", "front") for c in ("wall", "cpu")}
for r in range(int(sys.argv[2]) if len(sys.argv) > 2 else 4):
    for t in toks:
        for name, mod in ((("old", old), ("new", new)) if r % 2 == 0 else (("new", new), ("old", old))):
            for kind, cams, sw in (("360", new.CHANNELS, 3), ("front", new.FRONT_ONLY, 1)):
                fr = ds.frame(t, sweeps=sw - 1)
                a, b = time.perf_counter(), time.process_time()
                mod.fuse(fr, None, cams, sw)
                if r:
                    R[(name, kind, "wall")].append((time.perf_counter() - a) * 1e3); R[(name, kind, "cpu")].append((time.process_time() - b) * 1e3)
print(describe(start))
print("| input | old wall ms | new wall ms | speed-up | old CPU ms | new CPU ms |\n|---|---:|---:|---:|---:|---:|")
for kind in ("360", "front"):
    m = {k: statistics.median(v) for k, v in R.items()}
    print(f"| {kind} | {m[('old', kind, 'wall')]:.1f} | {m[('new', kind, 'wall')]:.1f} | {m[('old', kind, 'wall')] / m[('new', kind, 'wall')]:.2f}x | {m[('old', kind, 'cpu')]:.1f} | {m[('new', kind, 'cpu')]:.1f} |")
