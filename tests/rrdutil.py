"""Read an .rrd back into plain Python for assertions (rerun-sdk 0.41: rerun.chunk.RrdReader)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import rerun.chunk as rrc


class Recording:
    """entity path -> component column name -> list of (frame index or None for static, value)."""

    def __init__(self, path: str | Path):
        self.columns: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        for chunk in rrc.RrdReader(str(path)).stream():
            rb = chunk.to_record_batch()
            names = rb.schema.names
            times = rb.column("frame").to_pylist() if "frame" in names else [None] * rb.num_rows
            ranks = rb.column("rank").to_pylist() if "rank" in names else [None] * rb.num_rows
            for name in names:
                if name.startswith("rerun.controls") or name in ("frame", "log_time", "timestamp", "rank"):
                    continue
                values = rb.column(name).to_pylist()
                for t, r, v in zip(times, ranks, values):
                    if v is not None:
                        self.columns[chunk.entity_path.lstrip("/")][name].append((t if t is not None else r, v))

    @property
    def paths(self) -> set[str]:
        return set(self.columns)

    def rows(self, path: str, component: str) -> list:
        """[(frame, value)] sorted by frame, for one component column (e.g. 'VoxelGridMap:voxel_indices')."""
        return sorted(self.columns[path][component], key=lambda tv: (tv[0] is None, tv[0] or 0))

    def frames(self, path: str, component: str) -> list[int]:
        return [t for t, _ in self.rows(path, component)]
