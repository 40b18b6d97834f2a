"""Read an .rrd back into plain Python for assertions (rerun-sdk 0.41: rerun.chunk.RrdReader)."""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from pathlib import Path

import rerun.chunk as rrc


class Recording:
    """entity path -> component column name -> list of (frame index or None for static, value)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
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


class Layout:
    """The default blueprint stored in an .rrd, read back: containers and views by id.

    ``grid(name)`` -> (grid_columns, [(view name, origin, contents)]) in the container's order."""

    def __init__(self, path: str | Path):
        reader = rrc.RrdReader(str(path))
        self.entities: dict[str, dict[str, object]] = defaultdict(dict)
        for store in reader.blueprints():
            for chunk in reader.stream(store=store):
                rb = chunk.to_record_batch()
                for name in rb.schema.names:
                    if ":" not in name:  # components only (not the time columns)
                        continue
                    values = [v for v in rb.column(name).to_pylist() if v is not None]
                    if values:
                        self.entities[chunk.entity_path.strip("/")][name] = values[-1]

    @staticmethod
    def _one(v):
        return v[0] if isinstance(v, list) and len(v) == 1 else v

    def view(self, vid: str) -> tuple[str, str, list[str]]:
        e, c = self.entities[vid], self.entities.get(f"{vid}/ViewContents", {})
        return (self._one(e.get("ViewBlueprint:display_name")), self._one(e.get("ViewBlueprint:space_origin")),
                list(c.get("ViewContents:query", [])))

    def grid(self, name: str) -> tuple[int, list[tuple[str, str, list[str]]]]:
        for path, e in self.entities.items():
            if path.startswith("container/") and self._one(e.get("ContainerBlueprint:display_name")) == name:
                return self._one(e.get("ContainerBlueprint:grid_columns")), [self.view(v) for v in e["ContainerBlueprint:contents"]]
        raise KeyError(f"no container named {name!r}")


def _canonical(value):
    """A value read back from an .rrd, with floats rounded to 4 decimals: equal data gives equal text even
    where the last bit of a float differs between CPUs' vector paths."""
    if isinstance(value, float):
        return round(value, 4)
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, dict):
        return {k: _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (bytes, bytearray)):
        return hashlib.sha256(value).hexdigest()
    return value


def digest(path: str | Path) -> dict[str, dict[str, dict[str, str]]]:
    """entity -> component -> frame (or "static") -> sha256 of the canonical values logged there."""
    rec = Recording(path)
    out: dict[str, dict[str, dict[str, str]]] = {}
    for entity, columns in sorted(rec.columns.items()):
        if entity.startswith("__properties"):  # the recording's start time: differs every run
            continue
        for component, rows in sorted(columns.items()):
            per_frame: dict[str, list] = defaultdict(list)
            for t, v in rows:
                per_frame["static" if t is None else str(t)].append(_canonical(v))
            out.setdefault(entity, {})[component] = {
                t: hashlib.sha256(json.dumps(vs, sort_keys=True).encode()).hexdigest()[:16] for t, vs in sorted(per_frame.items())}
    return out
