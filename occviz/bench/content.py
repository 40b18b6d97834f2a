"""``occviz bench content``: the content index (``occmodel.pipeline.content``) of a dataset of v1.0-trainval's
size, built and queried.

The tables are ``occviz bench tables``' (850 scenes, 34k keyframes at scale 1.0, six cameras with a calibration
of their own per scene: the index projects the grid once per distinct calibration, so this is its worst
case). Each keyframe gets an Occ3D ``labels.npz`` in the real layout, ``gts/<scene>/<sample token>/``: hard
links (symbolic where the file system has none) of the label files of a dataset given, the embedded one by
default, taken in turn, so the disk holds a few hundred files' bytes, and every keyframe's file is read and
counted as a real one would be.

Each measurement runs in a fresh child process (wall time, CPU time, peak RSS its own), the table index
already cached:
- ``build``: the content index built from every label file (and cached);
- ``open + query``: the cached index opened (every label file's stats checked against it) and one query
  answered, ``--has bus --within 20 --in-view --min-voxels 50 --scene-desc night``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from occviz.bench.tables import VERSION, generate_tables

QUERY = "--has bus --within 20 --in-view --min-voxels 50 --scene-desc night"

CHILD = r"""
import json, resource, sys, time
mode, root, query = sys.argv[1:4]
from occmodel.data.nuscenes import NuScenes
from occmodel.pipeline.content import open_content
from occmodel.pipeline.query import parse_query, select
ds = NuScenes(root, cache=True)
ds.index
t0 = time.perf_counter()
index = open_content(ds)
t1 = time.perf_counter()
sel = select(index, parse_query(query))
t2 = time.perf_counter()
u = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"open_s": t1 - t0, "query_s": t2 - t1, "wall_s": t2 - t0, "cpu_s": u.ru_utime + u.ru_stime,
                  "peak_rss_mb": u.ru_maxrss / 1024, "keyframes": len(index), "matched": int(len(sel.positions)),
                  "index_mb": (index.voxels.nbytes + index.boxes.nbytes) / 1e6}))
"""


def link_labels(root: Path, source: Path, progress=print) -> int:
    """A labels.npz for every keyframe of the tables under ``root``, linked from the label files under
    ``source`` (a dataroot's ``gts/``) in turn; also one night scene in ten. Returns the number linked."""
    files = sorted((source / "gts").glob("*/*/labels.npz"))
    if not files:
        raise FileNotFoundError(f"{source}/gts holds no labels.npz to link")
    d = root / VERSION
    scenes = json.loads((d / "scene.json").read_bytes())
    for i, s in enumerate(scenes):  # the tables' scenes all say "generated": a description worth asking for
        s["description"] = "Night, rain, parked cars" if i % 10 == 3 else "Parked cars, intersection"
    (d / "scene.json").write_text(json.dumps(scenes))
    scene_of = {s["token"]: s["name"] for s in scenes}
    samples = json.loads((d / "sample.json").read_bytes())
    for n, smp in enumerate(samples):
        target = root / "gts" / scene_of[smp["scene_token"]] / smp["token"] / "labels.npz"
        if target.exists():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        src = files[n % len(files)]
        try:
            os.link(src, target)
        except OSError:
            target.symlink_to(src)
        if progress and (n + 1) % 5000 == 0:
            progress(f"  linked {n + 1:,}/{len(samples):,} label files")
    return len(samples)


def measure(mode: str, root: Path, cache_home: Path) -> dict:
    env = {**os.environ, "XDG_CACHE_HOME": str(cache_home)}
    repo = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    p = subprocess.run([sys.executable, "-c", CHILD, mode, str(root), QUERY], stdout=subprocess.PIPE, text=True, env=env)
    if p.returncode:
        raise RuntimeError(f"{mode} failed (exit {p.returncode})")
    return json.loads(p.stdout.strip().splitlines()[-1])


def bench_content(scale: float = 1.0, out: Path | None = None, labels: Path | None = None, progress=print) -> dict:
    """Tables at ``scale`` (reused where ``out`` holds them), label files linked from ``labels`` (a dataroot;
    default the embedded dataset), the index built once and then opened and queried."""
    if labels is None:
        from occmodel.data.cache import embedded_dataroot

        labels = embedded_dataroot(progress=True)
    work = Path(out) if out else Path(tempfile.mkdtemp(prefix="occviz-bench-content-"))
    cache_home = Path(tempfile.mkdtemp(prefix="occviz-bench-cache-"))
    try:
        if not (work / VERSION / "sample_data.json").is_file():
            progress(f"writing tables at scale {scale} to {work} ...")
            generate_tables(work, scale, progress=progress)
        t0 = time.perf_counter()
        n = link_labels(work, Path(labels), progress)
        progress(f"{n:,} label files linked in {time.perf_counter() - t0:.0f} s; indexing the tables ...")
        subprocess.run([sys.executable, "-c", "import sys; from occmodel.data.nuscenes import NuScenes; NuScenes(sys.argv[1], cache=True).index",
                        str(work)], check=True, env={**os.environ, "XDG_CACHE_HOME": str(cache_home),
                                                     "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
        results = {}
        for label in ("build", "open + query"):
            progress(f"measuring {label} ...")
            results[label] = measure(label, work, cache_home)
        return {"scale": scale, "keyframes": n, "query": QUERY, "results": results}
    finally:
        shutil.rmtree(cache_home, ignore_errors=True)
        if out is None:
            shutil.rmtree(work, ignore_errors=True)


def format_content_bench(r: dict, machine_line: str = "") -> str:
    b, q = r["results"]["build"], r["results"]["open + query"]
    lines = [f"content index: scale {r['scale']}, {r['keyframes']:,} keyframes" + (f"; {machine_line}" if machine_line else ""),
             f"{'':16s} {'wall (s)':>9s} {'CPU (s)':>8s} {'peak RSS (MB)':>14s}",
             f"{'build':16s} {b['open_s']:9.1f} {b['cpu_s']:8.1f} {b['peak_rss_mb']:14.0f}   "
             f"{1e3 * b['open_s'] / max(1, b['keyframes']):.1f} ms per keyframe, index {b['index_mb']:.0f} MB",
             f"{'open + query':16s} {q['wall_s']:9.2f} {q['cpu_s']:8.1f} {q['peak_rss_mb']:14.0f}   "
             f"open {q['open_s']:.2f} s, query {1e3 * q['query_s']:.1f} ms: {q['matched']:,} matches of {r['query']}"]
    return "\n".join(lines)
