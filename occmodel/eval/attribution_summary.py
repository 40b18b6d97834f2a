"""Where a frame's, a scene's or a split's missed voxels were lost: counts and shares per stage, per
ground-truth class and per distance band, and per-level recall; as data (``to_dict``, JSON-ready) and
as Markdown (the viewer's summary document, ``occmodel eval``'s report).

Built from :class:`occmodel.eval.attribution.Attribution` records; summaries add up (``+``), so a scene
is the sum of its frames. Distances are those of the voxel centre from the ego origin in the xy
plane; the grid's corners lie ~57 m out, so a third band holds what lies beyond 40 m.
"""

from __future__ import annotations

import math

import numpy as np

from occmodel import geometry
from occmodel.eval.attribution import NO_LEVELS_MESSAGE, Attribution, stage_names
from occmodel.classes import CLASS_NAMES, NUM_CLASSES
from occmodel.eval.metrics import DISTANCE_BANDS

# The metrics' distance bands (occmodel.eval.metrics.DISTANCE_BANDS), plus what lies beyond them (the grid's
# corners), so that the bands of a table add up to its total.
BANDS: tuple[tuple[float, float], ...] = (*DISTANCE_BANDS.values(), (max(hi for _, hi in DISTANCE_BANDS.values()), math.inf))
BAND_NAMES: tuple[str, ...] = (*DISTANCE_BANDS, f"{BANDS[-1][0]:g}m+")


def band_of(ijk: np.ndarray) -> np.ndarray:
    """(N,) band index of finest-grid voxels, by the xy distance of their centres from the ego."""
    xy = geometry.voxel_centers(np.asarray(ijk).reshape(-1, 3))[:, :2]
    edges = np.array([lo for lo, _ in BANDS[1:]])  # contiguous bands: each starts where the last ends
    return np.searchsorted(edges, np.linalg.norm(xy, axis=1), side="right")


def _share(n: int | float, total: int | float) -> float:
    return float(n) / float(total) if total else float("nan")


class AttributionSummary:
    """Counts of missed voxels by stage (``stage_names(n_levels)``), by GT class x stage and by
    distance band x stage, plus per-level GT cells and kept GT cells, over ``frames`` frames."""

    def __init__(self, strides: list[tuple[int, int, int]] | None = None):
        """``strides``: the decoder's, coarse to fine; None = those of the first frame added (a summary
        that has traced no frame takes the strides of the first one it gets)."""
        self.frames = 0
        self.frames_without_levels = 0  # predictions that could not be traced (read from files)
        self._reset(strides or [])

    def _reset(self, strides) -> None:
        self.strides = [tuple(int(v) for v in s) for s in strides]
        self.stages = stage_names(len(self.strides))
        s = len(self.stages)
        self.by_class = np.zeros((NUM_CLASSES, s), np.int64)
        self.by_band = np.zeros((len(BANDS), s), np.int64)
        self.gt_cells = np.zeros(len(self.strides), np.int64)
        self.gt_cells_kept = np.zeros(len(self.strides), np.int64)

    @classmethod
    def of(cls, att: Attribution) -> "AttributionSummary":
        out = cls(att.strides)
        out.add(att)
        return out

    def add(self, att: Attribution) -> None:
        if self.frames == 0 and att.strides != self.strides:
            self._reset(att.strides)
        if att.strides != self.strides:
            raise ValueError(f"decoder strides {att.strides} differ from this summary's {self.strides}: "
                             "attributions of different architectures do not add up")
        s = att.stage_index()
        n = len(self.stages)
        self.by_class += np.bincount(att.gt_class.astype(np.int64) * n + s, minlength=NUM_CLASSES * n).reshape(NUM_CLASSES, n)
        self.by_band += np.bincount(band_of(att.ijk) * n + s, minlength=len(BANDS) * n).reshape(len(BANDS), n)
        self.gt_cells += att.gt_cells
        self.gt_cells_kept += att.gt_cells_kept
        self.frames += 1

    def __add__(self, other: "AttributionSummary") -> "AttributionSummary":
        if self.frames and other.frames and other.strides != self.strides:
            raise ValueError(f"decoder strides {other.strides} differ from {self.strides}: summaries do not add up")
        out = AttributionSummary()
        for part in (self, other):
            if part.frames:  # one that traced no frame (predictions without levels) adds only its count
                if out.frames == 0:
                    out._reset(part.strides)
                for name in ("by_class", "by_band", "gt_cells", "gt_cells_kept"):
                    setattr(out, name, getattr(out, name) + getattr(part, name))
                out.frames += part.frames
            out.frames_without_levels += part.frames_without_levels
        return out

    def state(self) -> dict:
        """Everything the summary counts, as plain numbers and lists (what ``from_state`` rebuilds)."""
        return {"strides": [list(t) for t in self.strides], "frames": self.frames,
                "frames_without_levels": self.frames_without_levels,
                **{name: getattr(self, name).tolist() for name in ("by_class", "by_band", "gt_cells", "gt_cells_kept")}}

    @classmethod
    def from_state(cls, state: dict) -> "AttributionSummary":
        out = cls([tuple(t) for t in state["strides"]])
        out.frames, out.frames_without_levels = int(state["frames"]), int(state["frames_without_levels"])
        for name in ("by_class", "by_band", "gt_cells", "gt_cells_kept"):
            value = np.asarray(state[name], np.int64).reshape(getattr(out, name).shape)
            setattr(out, name, value)
        return out

    # --- figures -------------------------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        return {name: int(v) for name, v in zip(self.stages, self.by_class.sum(0))}

    @property
    def missed(self) -> int:
        """False negatives + wrong-class voxels."""
        return int(self.by_class.sum())

    @property
    def false_negatives(self) -> int:
        return self.missed - self.counts["wrong_class"]

    @property
    def level_recall(self) -> list[float]:
        return [_share(k, n) for k, n in zip(self.gt_cells_kept, self.gt_cells)]

    def to_dict(self) -> dict:
        """JSON-ready (NaN -> None): what ``occmodel eval --json`` writes under ``attribution``."""

        def num(v: float):
            return None if isinstance(v, float) and math.isnan(v) else v

        counts = self.counts
        total = self.missed
        return {
            "frames": self.frames,
            "frames_without_levels": self.frames_without_levels,
            **({"note": NO_LEVELS_MESSAGE} if self.frames_without_levels else {}),
            "stages": list(self.stages),
            "missed": total,
            "false_negatives": self.false_negatives,
            "counts": counts,
            "shares": {k: num(_share(v, total)) for k, v in counts.items()},
            "by_class": {CLASS_NAMES[c]: dict(zip(self.stages, map(int, row))) for c, row in enumerate(self.by_class) if row.any()},
            "by_band": {b: dict(zip(self.stages, map(int, row))) for b, row in zip(BAND_NAMES, self.by_band)},
            "levels": [
                {"level": k, "stride": list(s), "gt_cells": int(n), "gt_cells_kept": int(kept), "recall": num(r)}
                for k, (s, n, kept, r) in enumerate(zip(self.strides, self.gt_cells, self.gt_cells_kept, self.level_recall))
            ],
        }

    # --- Markdown ----------------------------------------------------------------------------------
    def label(self, stage: str) -> str:
        if stage.startswith("pruned/"):
            k = int(stage.split("/")[1])
            return f"pruned at level {k} (stride {'x'.join(map(str, self.strides[k]))})"
        return {"not_generated": "never generated (no parent site)", "head_free": "semantic head said free",
                "wrong_class": "wrong class"}[stage]

    def markdown(self, heading: str = "## Where the missed voxels were lost") -> str:
        total = self.missed
        lines = [heading, ""]
        if self.frames_without_levels:
            n = self.frames_without_levels
            lines += [f"Not traced in {n} frame{'s' if n != 1 else ''}: {NO_LEVELS_MESSAGE}.", ""]
        if self.frames == 0:
            return "\n".join(lines + (["No frame traced."] if not self.frames_without_levels else []))
        if total == 0:
            lines.append(f"No missed voxel inside the evaluation mask ({self.frames} frames).")
        else:
            lines += [f"{total} missed voxels inside the evaluation mask over {self.frames} frames: "
                      f"{self.false_negatives} false negatives (predicted free) and {self.counts['wrong_class']} "
                      "of the wrong class. Each is counted at the first stage that lost it (levels coarse to fine); "
                      "a distance column gives the voxels of that band (share of the band's missed voxels).", ""]
            cell = lambda n, t: f"{n} ({100 * _share(n, t):.0f} %)" if t else "0"  # noqa: E731
            lines += ["| stage | voxels | share | " + " | ".join(BAND_NAMES) + " |", "|---|---:|---:|" + "---:|" * len(BANDS)]
            band_tot = self.by_band.sum(1)
            for j, stage in enumerate(self.stages):
                n = int(self.by_class[:, j].sum())
                bands = " | ".join(cell(int(self.by_band[b, j]), int(band_tot[b])) for b in range(len(BANDS)))
                lines.append(f"| {self.label(stage)} | {n} | {100 * _share(n, total):.1f} % | {bands} |")
            lines.append(f"| **all** | **{total}** | 100 % | " + " | ".join(str(int(t)) for t in band_tot) + " |")
            lines += ["", "Per ground-truth class (share of the class's missed voxels):", "",
                      "| class | missed | " + " | ".join(s.replace("_", " ") for s in self.stages) + " |",
                      "|---|---:|" + "---:|" * len(self.stages)]
            for c in np.argsort(-self.by_class.sum(1), kind="stable"):
                row = self.by_class[c]
                if row.any():
                    t = int(row.sum())
                    lines.append(f"| {CLASS_NAMES[c]} | {t} | " + " | ".join(cell(int(v), t) for v in row) + " |")
        lines += ["", "| decoder level | stride | GT cells | kept | recall |", "|---|---|---:|---:|---:|"]
        for k, (s, n, kept, r) in enumerate(zip(self.strides, self.gt_cells, self.gt_cells_kept, self.level_recall)):
            rec = "—" if math.isnan(r) else f"{100 * r:.1f} %"
            lines.append(f"| {k} | {'x'.join(map(str, s))} | {int(n)} | {int(kept)} | {rec} |")
        return "\n".join(lines)
