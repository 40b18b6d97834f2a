"""The ground: a flat plane z = 0 carrying a 2D class map (driveable, sidewalk, terrain, other_flat),
an albedo texture (asphalt noise, paint, paving seams, grass) and a LiDAR reflectivity map, all
rasterised at ``RES`` metres in the scene-local world frame with OpenCV drawing.
"""

from __future__ import annotations

import cv2
import numpy as np

from occmodel.classes import CLASS_INDEX as C
from occmodel.data.synth import materials as M
from occmodel.data.synth.roads import Road

RES = 0.15  # metres per ground cell
SHIFT = 3  # OpenCV sub-pixel bits for drawing
PAINT = M.VARIANT_RGB[C["driveable_surface"]][0]


class GroundMap:
    def __init__(self, x0: float, y0: float, width_m: float, height_m: float) -> None:
        self.x0, self.y0 = float(x0), float(y0)
        self.w = int(np.ceil(width_m / RES))
        self.h = int(np.ceil(height_m / RES))
        self.cls = np.full((self.h, self.w), C["terrain"], np.uint8)
        self.albedo: np.ndarray | None = None  # (h,w,3) uint8, made by finish()
        self.refl: np.ndarray | None = None  # (h,w) uint8 reflectivity * 255
        self.occ = np.zeros((self.h, self.w), np.uint8)  # footprints of placed objects
        self._paint = np.zeros((self.h, self.w), np.uint8)  # paint coverage 0..255 (antialiased)
        self._seam = np.zeros((self.h, self.w), np.uint8)

    # --- coordinates ------------------------------------------------------------------------
    def px(self, xy: np.ndarray) -> np.ndarray:
        """World (K,2) -> OpenCV fixed-point pixel coordinates (K,2) int32 (col, row)."""
        p = (np.asarray(xy, dtype=np.float64) - [self.x0, self.y0]) / RES
        return np.round(p * (1 << SHIFT)).astype(np.int32)

    def cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell (row, col) of world points and whether they fall on the map."""
        c = np.floor((np.asarray(x) - self.x0) / RES).astype(np.int64)
        r = np.floor((np.asarray(y) - self.y0) / RES).astype(np.int64)
        inside = (c >= 0) & (c < self.w) & (r >= 0) & (r < self.h)
        return np.clip(r, 0, self.h - 1), np.clip(c, 0, self.w - 1), inside

    def class_at(self, x, y) -> np.ndarray:
        r, c, inside = self.cells(x, y)
        return np.where(inside, self.cls[r, c], C["terrain"]).astype(np.uint8)

    def refl_at(self, x, y) -> np.ndarray:
        r, c, inside = self.cells(x, y)
        return np.where(inside, self.refl[r, c], int(M.REFLECTIVITY[C["terrain"]] * 255)) / 255.0

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return (self.x0 + margin <= x <= self.x0 + self.w * RES - margin) and (
            self.y0 + margin <= y <= self.y0 + self.h * RES - margin
        )

    # --- drawing ----------------------------------------------------------------------------
    def band(self, pts: np.ndarray, width: float, cls: int) -> None:
        if len(pts) < 2:
            return
        th = max(1, int(round(width / RES)))
        cv2.polylines(self.cls, [self.px(pts)], False, int(cls), th, cv2.LINE_8, SHIFT)

    def polygon(self, corners: np.ndarray, cls: int) -> None:
        cv2.fillConvexPoly(self.cls, self.px(corners), int(cls), cv2.LINE_8, SHIFT)

    def paint_line(self, pts: np.ndarray, width: float = 0.15) -> None:
        if len(pts) < 2:
            return
        th = max(1, int(round(width / RES)))
        cv2.polylines(self._paint, [self.px(pts)], False, 255, th, cv2.LINE_AA, SHIFT)

    def paint_poly(self, corners: np.ndarray) -> None:
        cv2.fillConvexPoly(self._paint, self.px(corners), 255, cv2.LINE_AA, SHIFT)

    def seams(self, a: np.ndarray, b: np.ndarray) -> None:
        """Thin dark lines from each a[i] to b[i] (both (K,2))."""
        if len(a) == 0:
            return
        segs = np.stack([self.px(a), self.px(b)], axis=1)
        cv2.polylines(self._seam, list(segs), False, 255, 1, cv2.LINE_AA, SHIFT)

    # --- placement bookkeeping --------------------------------------------------------------
    def footprint_free(self, corners: np.ndarray, allowed: tuple[int, ...], mark: bool = True) -> bool:
        """True (and marks the footprint taken) when the polygon lies on the map, only on cells of
        the ``allowed`` classes, and on no footprint placed before."""
        p = (np.asarray(corners) - [self.x0, self.y0]) / RES
        lo = np.floor(p.min(0)).astype(int) - 1
        hi = np.ceil(p.max(0)).astype(int) + 2
        if lo[0] < 0 or lo[1] < 0 or hi[0] > self.w or hi[1] > self.h:
            return False
        patch = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
        q = np.round((p - lo) * (1 << SHIFT)).astype(np.int32)
        cv2.fillConvexPoly(patch, q, 1, cv2.LINE_8, SHIFT)
        m = patch.astype(bool)
        cls = self.cls[lo[1]:hi[1], lo[0]:hi[0]][m]
        occ = self.occ[lo[1]:hi[1], lo[0]:hi[0]]
        if occ[m].any() or not np.isin(cls, allowed).all():
            return False
        if mark:
            occ[m] = 1
        return True

    # --- texture ----------------------------------------------------------------------------
    def finish(self, rng: np.random.Generator) -> None:
        """Bake albedo and reflectivity from the class map, paint and seams (whole-array ops only)."""
        h, w = self.h, self.w
        lut = np.zeros((256, 3), np.float32)
        amp_low = np.zeros(256, np.float32)
        amp_fine = np.zeros(256, np.float32)
        for c, rgb in M.BASE_RGB.items():
            lut[c] = rgb
        for c, lo, fi in ((C["driveable_surface"], 0.07, 0.05), (C["sidewalk"], 0.05, 0.04),
                          (C["terrain"], 0.12, 0.10), (C["other_flat"], 0.06, 0.05)):
            amp_low[c], amp_fine[c] = lo, fi
        cls = self.cls
        fine = rng.standard_normal((h, w), dtype=np.float32)
        low = _smooth_noise(rng, h, w, 6.0) + 0.5 * _smooth_noise(rng, h, w, 1.2)
        shade = 1.0 + amp_low[cls] * low + amp_fine[cls] * fine
        # Dry patches in the grass, paving seams, paint: weights in 0..1 over the whole map.
        dry = np.clip(_smooth_noise(rng, h, w, 4.0) * 0.6, 0.0, 1.0) * (cls == C["terrain"])
        seam = self._seam.astype(np.float32) * np.float32(0.18 / 255)
        seam *= (cls == C["sidewalk"]) | (cls == C["other_flat"])
        paint = self._paint.astype(np.float32) * np.float32(1 / 255)
        paint *= (cls == C["driveable_surface"]) | (cls == C["other_flat"])
        keep = shade * (1.0 - seam) * (1.0 - paint)
        alb = lut[cls] * (keep * (1.0 - dry))[..., None]
        alb += np.array([150, 140, 85], np.float32) * (keep * dry)[..., None]
        alb += np.array(PAINT, np.float32) * (paint * (1.0 + 0.04 * fine))[..., None]
        self.albedo = np.clip(alb, 0, 255).astype(np.uint8)
        refl = M.REFLECTIVITY[np.minimum(cls, 16)] * (1 - paint) + M.PAINT_REFLECTIVITY * paint
        self.refl = np.clip(refl * 255, 0, 255).astype(np.uint8)
        del self._paint, self._seam


def _smooth_noise(rng: np.random.Generator, h: int, w: int, metres: float) -> np.ndarray:
    """Value noise with features of about ``metres``, roughly unit variance."""
    cell = max(2, int(round(metres / RES)))
    small = rng.standard_normal((h // cell + 3, w // cell + 3)).astype(np.float32)
    big = cv2.resize(small, ((w // cell + 3) * cell, (h // cell + 3) * cell), interpolation=cv2.INTER_CUBIC)
    return big[cell : cell + h, cell : cell + w]


def draw_roads(gm: GroundMap, roads: list[Road]) -> None:
    """Class map: sidewalks of every road first, then every carriageway on top (so crossings are
    clean), then medians away from crossings."""
    for r in roads:
        pts = r.line(0.0, r.length, (r.half(1) - r.half(-1)) / 2, 1.0)
        gm.band(pts, r.half(1) + r.half(-1) + 2 * r.sidewalk, C["sidewalk"])
    for r in roads:
        pts = r.line(0.0, r.length, (r.half(1) - r.half(-1)) / 2, 1.0)
        gm.band(pts, r.half(1) + r.half(-1), C["driveable_surface"])
    for r in roads:
        if r.median <= 0:
            continue
        for a, b in r.free_ranges(0.0, r.length, 4.0):
            gm.band(r.line(a, b, 0.0, 1.0), r.median, C["other_flat"])


def draw_markings(gm: GroundMap, r: Road, stop_lines: bool = True) -> None:
    """Lane paint, paving seams, stop lines and zebra crossings of one road."""
    free = r.free_ranges(0.0, r.length, 1.5)
    for a, b in free:
        if r.median <= 0:
            if r.lanes == 1:
                _dashed(gm, r, a, b, 0.0, 3.0, 6.0)
            else:
                gm.paint_line(r.line(a, b, 0.12, 1.0))
                gm.paint_line(r.line(a, b, -0.12, 1.0))
        for side in (-1, 1):
            edge = r.median / 2 + r.lanes * r.lane_w
            if r.median > 0:
                gm.paint_line(r.line(a, b, side * (r.median / 2 + 0.25), 1.0))
            for lane in range(1, r.lanes):
                _dashed(gm, r, a, b, side * (r.median / 2 + lane * r.lane_w), 3.0, 9.0)
            if r.slot_w(side) > 0:
                gm.paint_line(r.line(a, b, side * edge, 1.0), 0.15 if r.slot[(side + 1) // 2] == "bike" else 0.12)
            else:
                gm.paint_line(r.line(a, b, side * (edge - 0.25), 1.0))
    # Paving seams across the sidewalks every 1.2 m.
    for side in (-1, 1):
        inner, outer = r.half(side), r.half(side) + r.sidewalk
        s = np.arange(0.0, r.length, 1.2)
        x0, y0, _ = r.at(s, side * inner)
        x1, y1, _ = r.at(s, side * outer)
        gm.seams(np.stack([x0, y0], 1), np.stack([x1, y1], 1))
        for frac in (0.35, 0.7):
            pts = r.line(0.0, r.length, side * (inner + frac * r.sidewalk), 1.0)
            if len(pts) > 1:
                cv2.polylines(gm._seam, [gm.px(pts)], False, 255, 1, cv2.LINE_AA, SHIFT)
    if not stop_lines:
        return
    for sc, hw in r.crossings:
        for direction in (1, -1):
            # Approach of traffic going `direction`: stop line then zebra before the crossing road.
            s_stop = sc - direction * (hw + 4.5)
            lat_in, lat_out = -direction * r.median / 2, -direction * (r.median / 2 + r.lanes * r.lane_w)
            if 0 < s_stop < r.length:
                gm.paint_line(np.array([r.at(s_stop, lat_in)[:2], r.at(s_stop, lat_out)[:2]], np.float64), 0.4)
            s_z = sc - direction * (hw + 2.2)
            lat_l = -r.half(-1) + 0.3
            lat_r = r.half(1) - 0.3
            for lat in np.arange(lat_l, lat_r - 0.4, 1.0):
                corners = [
                    r.at(s_z - 1.4, lat)[:2], r.at(s_z + 1.4, lat)[:2],
                    r.at(s_z + 1.4, lat + 0.5)[:2], r.at(s_z - 1.4, lat + 0.5)[:2],
                ]
                gm.paint_poly(np.array(corners, dtype=np.float64))


def _dashed(gm: GroundMap, r: Road, a: float, b: float, lateral: float, dash: float, gap: float) -> None:
    s = a
    while s < b:
        gm.paint_line(r.line(s, min(s + dash, b), lateral, 0.5))
        s += dash + gap
