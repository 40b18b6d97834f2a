"""Viewer benchmarks: how to draw voxels in Rerun, and how fast a scene goes to .rrd."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

from occmodel import geometry
from occmodel.classes import PALETTE
from occmodel.data.occ3d import load_labels
from occviz.layers import names


def voxel_archetypes(ijk: np.ndarray, colors: np.ndarray) -> dict[str, object]:
    """The three ways Rerun can draw the same voxels."""
    centers = geometry.voxel_centers(ijk).astype(np.float32)
    half = geometry.VOXEL_SIZE / 2
    return {
        "VoxelGridMap": lambda: rr.VoxelGridMap(ijk.astype(np.int32), [geometry.VOXEL_SIZE] * 3, colors=colors, translation=geometry.GRID_MIN),
        "Points3D": lambda: rr.Points3D(centers, colors=colors, radii=half),
        "Boxes3D": lambda: rr.Boxes3D(centers=centers, half_sizes=np.full_like(centers, half), colors=colors, fill_mode="solid"),
    }


def bench_voxel_logging(labels_path: str | Path, frames: int = 20) -> list[dict]:
    """Log one Occ3D frame's non-free voxels ``frames`` times per archetype to an .rrd; report
    file size and logging time (median per frame)."""
    gt = load_labels(labels_path)
    ijk = np.argwhere(gt.semantics != 17)
    colors = PALETTE[gt.semantics[gt.semantics != 17]]
    rows = []
    for name, make in voxel_archetypes(ijk, colors).items():
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "v.rrd")
            rec = rr.RecordingStream("occviz-bench")
            rec.save(path)
            times = []
            for i in range(frames):
                rec.set_time("frame", sequence=i)
                t0 = time.perf_counter()
                rec.log(names.voxel_path(names.GT), make())
                times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            rec.flush()
            rec.disconnect()
            flush = time.perf_counter() - t0
            size = os.path.getsize(path)
        rows.append({"archetype": name, "voxels": len(ijk), "log_ms": 1000 * float(np.median(times)), "flush_s": flush, "bytes_per_frame": size / frames})
    return rows


def format_voxel_table(rows: list[dict]) -> str:
    lines = ["| archetype | voxels/frame | log (ms/frame, median) | flush (s) | .rrd size per frame |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['archetype']} | {r['voxels']} | {r['log_ms']:.1f} | {r['flush_s']:.2f} | {r['bytes_per_frame'] / 1e6:.2f} MB |")
    return "\n".join(lines)
