"""Roads: a centre polyline parameterised by arc length, plus its cross-section.

Cross-section, from the centre line outwards on each side: half the median, ``lanes`` driving lanes,
one optional side slot (a parking lane or a bike lane), then the sidewalk. "Left" is +lateral
(the left of the direction of increasing s); traffic drives on the right.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PARK_W = 2.3
BIKE_W = 1.7


def integrate(start_xy, heading: float, segments, step: float = 0.5) -> np.ndarray:
    """Polyline from piecewise-constant curvature segments [(length_m, curvature_1_per_m), ...]."""
    pts = [np.asarray(start_xy, dtype=np.float64)]
    h = heading
    for length, kappa in segments:
        n = max(1, int(np.ceil(length / step)))
        ds = length / n
        for _ in range(n):
            h_mid = h + 0.5 * kappa * ds
            pts.append(pts[-1] + ds * np.array([np.cos(h_mid), np.sin(h_mid)]))
            h += kappa * ds
    return np.array(pts)


@dataclass
class Road:
    pts: np.ndarray  # (M,2) centre line
    lanes: int = 1  # driving lanes per direction
    lane_w: float = 3.4
    median: float = 0.0  # raised island width (0: painted centre line)
    slot: tuple[str, str] = ("none", "none")  # (right, left): "parking" | "bike" | "none"
    sidewalk: float = 3.0
    crossings: list = field(default_factory=list)  # (s, half_width_of_crossing_road) on this road

    def __post_init__(self) -> None:
        seg = np.hypot(*np.diff(self.pts, axis=0).T)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        d = np.gradient(self.pts, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def slot_w(self, side: int) -> float:
        kind = self.slot[0 if side < 0 else 1]
        return PARK_W if kind == "parking" else BIKE_W if kind == "bike" else 0.0

    def half(self, side: int) -> float:
        """Distance from the centre line to the curb on ``side`` (-1 right, +1 left)."""
        return self.median / 2 + self.lanes * self.lane_w + self.slot_w(side)

    def lane_lateral(self, direction: int, lane: int) -> float:
        """Lateral offset of lane ``lane`` (0 = innermost) for traffic going ``direction``."""
        return -direction * (self.median / 2 + self.lane_w * (lane + 0.5))

    def slot_lateral(self, side: int) -> float:
        return side * (self.median / 2 + self.lanes * self.lane_w + self.slot_w(side) / 2)

    def at(self, s, lateral=0.0):
        """(x, y, heading) at arc length(s) ``s``, shifted ``lateral`` metres to the left."""
        s = np.asarray(s, dtype=np.float64)
        x = np.interp(s, self.s, self.pts[:, 0])
        y = np.interp(s, self.s, self.pts[:, 1])
        h = np.interp(s, self.s, self.heading)
        lat = np.asarray(lateral, dtype=np.float64)
        return x - lat * np.sin(h), y + lat * np.cos(h), h

    def line(self, s0: float, s1: float, lateral: float, step: float = 0.5) -> np.ndarray:
        """(K,2) points of the offset line between arc lengths s0 and s1."""
        s0, s1 = max(s0, 0.0), min(s1, self.length)
        if s1 <= s0:
            return np.zeros((0, 2))
        s = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / step)) + 1))
        x, y, _ = self.at(s, lateral)
        return np.stack([x, y], axis=1)

    def free_ranges(self, s0: float, s1: float, margin: float) -> list[tuple[float, float]]:
        """Sub-ranges of [s0, s1] away from crossings (their road area plus ``margin``)."""
        ranges = [(s0, s1)]
        for sc, hw in self.crossings:
            lo, hi = sc - hw - margin, sc + hw + margin
            nxt = []
            for a, b in ranges:
                if hi <= a or lo >= b:
                    nxt.append((a, b))
                    continue
                if lo > a:
                    nxt.append((a, lo))
                if hi < b:
                    nxt.append((hi, b))
            ranges = nxt
        return [(a, b) for a, b in ranges if b - a > 0.5]

    def near_crossing(self, s: float, margin: float) -> bool:
        return any(abs(s - sc) < hw + margin for sc, hw in self.crossings)
