"""Procedural street layout: roads and crossings, then buildings, parks, parking lots, street
furniture, a construction zone, a bus stop, parked and moving traffic, pedestrians and cyclists.

Everything is placed through the ground map's footprint bookkeeping, so nothing overlaps and every
object stands on the surface it belongs on. Moving traffic shares a speed per lane (nobody rear-ends
anybody); the ego's lane only carries traffic ahead of it that is faster than the ego.
"""

from __future__ import annotations

import cv2
import numpy as np

from occmodel.classes import CLASS_INDEX as C
from occmodel.data.synth import materials as M
from occmodel.data.synth import models, objects
from occmodel.data.synth.ground import GroundMap, draw_markings, draw_roads
from occmodel.data.synth.primitives import Prims, concat, place
from occmodel.data.synth.roads import Road, integrate
from occmodel.data.synth.world import Agent, World

KEYFRAME_DT = 0.5  # seconds between keyframes (2 Hz)
EGO_S0 = 170.0  # arc length on the main road where the ego starts
MAP_MARGIN = 85.0  # ground map margin around the ego's path (LiDAR range 70 m)

TERRAIN, SIDEWALK, ROAD, FLAT = C["terrain"], C["sidewalk"], C["driveable_surface"], C["other_flat"]


def _rect(x, y, yaw, lx, ly) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.array([[-lx / 2, -ly / 2], [lx / 2, -ly / 2], [lx / 2, ly / 2], [-lx / 2, ly / 2]])
    return np.stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]], axis=1)


class _Builder:
    def __init__(self, rng: np.random.Generator, gm: GroundMap) -> None:
        self.rng, self.gm = rng, gm
        self.static: list[Prims] = []
        self.agents: list[Agent] = []
        self.lamps: list[np.ndarray] = []
        self.objects: list[objects.SceneObject] = []
        self._next = 1
        self.counts: dict[str, int] = {}

    def new_id(self) -> int:
        self._next += 1
        return self._next - 1

    def put(self, parts: Prims, x, y, yaw, size, allowed, margin=0.15, tag: str = "", state: str = "parked") -> bool:
        corners = _rect(x, y, yaw, size[0] + 2 * margin, size[1] + 2 * margin)
        if not self.gm.footprint_free(corners, allowed):
            return False
        self.objects += objects.from_parts(parts, pose=(x, y, yaw), state=state)
        placed = place(parts, x, y, yaw)
        placed.tex = np.where(placed.tex == M.TEX_BODY, M.TEX_BODY_PARKED, placed.tex).astype(np.int8)
        self.static.append(placed)
        if tag:
            self.counts[tag] = self.counts.get(tag, 0) + 1
        return True

    def move(self, parts: Prims, road: Road, lateral, s0, speed, direction, tag: str = "") -> None:
        self.objects += objects.from_parts(parts, agent=len(self.agents))
        self.agents.append(Agent(parts, road, lateral, s0, speed, direction))
        if tag:
            self.counts[tag] = self.counts.get(tag, 0) + 1


# --- roads ---------------------------------------------------------------------------------------
def _main_road(rng, travel: float) -> Road:
    lanes = int(rng.choice([1, 2], p=[0.45, 0.55]))
    median = float(rng.uniform(2.0, 3.5)) if lanes == 2 and rng.random() < 0.5 else 0.0
    slots = tuple(str(rng.choice(["parking", "bike", "none"], p=[0.55, 0.3, 0.15])) for _ in range(2))
    total = EGO_S0 + travel + 260.0
    shape = rng.choice(["straight", "curve", "s"], p=[0.3, 0.45, 0.25])
    if shape == "straight":
        segs = [(total, 0.0)]
    else:
        radius = rng.uniform(55.0, 160.0)
        angle = np.radians(rng.uniform(25.0, 75.0))
        k = rng.choice([-1.0, 1.0]) / radius
        start = EGO_S0 + rng.uniform(-30.0, 0.7 * travel + 10.0)
        arc = radius * angle
        if shape == "curve":
            segs = [(start, 0.0), (arc, k), (max(total - start - arc, 10.0), 0.0)]
        else:
            segs = [(start, 0.0), (arc / 2, k), (arc / 2, -k), (max(total - start - arc, 10.0), 0.0)]
    pts = integrate((0.0, 0.0), rng.uniform(-np.pi, np.pi), segs)
    return Road(pts, lanes, float(rng.uniform(3.2, 3.6)), median, slots, float(rng.uniform(2.6, 4.6)))


def _cross_roads(rng, main: Road, travel: float) -> list[Road]:
    out = []
    s_first = EGO_S0 + rng.uniform(12.0, travel + 35.0)
    spots = [s_first]
    if rng.random() < 0.55:
        for _ in range(10):
            s2 = EGO_S0 + rng.uniform(-50.0, travel + 70.0)
            if abs(s2 - s_first) > 60.0:
                spots.append(s2)
                break
    for sc in spots:
        x, y, h = main.at(sc)
        slots = tuple(str(rng.choice(["parking", "none"], p=[0.35, 0.65])) for _ in range(2))
        cross = Road(np.zeros((2, 2)), 1, float(rng.uniform(3.1, 3.5)), 0.0, slots, float(rng.uniform(2.2, 3.6)))
        u = np.array([-np.sin(h), np.cos(h)])  # the main road's left
        tee = rng.random() < 0.35
        reach = 190.0
        if tee:
            side = rng.choice([-1.0, 1.0])
            a, b = np.array([x, y]), np.array([x, y]) + side * reach * u
            s_on_cross = 0.0
        else:
            a, b = np.array([x, y]) - reach * u, np.array([x, y]) + reach * u
            s_on_cross = reach
        n = int(np.ceil(np.linalg.norm(b - a) / 1.0))
        cross = Road(np.linspace(a, b, n + 1), cross.lanes, cross.lane_w, 0.0, cross.slot, cross.sidewalk)
        cross_hw = max(cross.half(1), cross.half(-1)) + cross.sidewalk
        main_hw = max(main.half(1), main.half(-1)) + main.sidewalk
        main.crossings.append((sc, cross_hw))
        cross.crossings.append((s_on_cross, main_hw))
        out.append(cross)
    return out


def _ground(main: Road, travel: float) -> GroundMap:
    path = main.line(EGO_S0, EGO_S0 + travel + 1.0, 0.0, 1.0)
    lo, hi = path.min(0) - MAP_MARGIN, path.max(0) + MAP_MARGIN
    return GroundMap(lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1])


def _visible_range(gm: GroundMap, road: Road) -> tuple[float, float]:
    inside = [
        s for s in np.arange(0.0, road.length, 2.0) if gm.contains(*road.at(s)[:2], margin=-10.0)
    ]
    return (min(inside), max(inside)) if inside else (0.0, 0.0)


# --- roadside ------------------------------------------------------------------------------------
def _buildings(b: _Builder, road: Road, side: int, a: float, c: float) -> None:
    rng = b.rng
    edge = road.half(side) + road.sidewalk
    x = a + rng.uniform(0.0, 3.0)
    while x < c - 6.0:
        w = min(rng.uniform(8.0, 22.0), c - x)
        if w < 6.0:
            break
        depth = rng.uniform(9.0, 16.0)
        setback = rng.uniform(0.4, 2.5)
        height = 3.1 * rng.integers(2, 8) + rng.uniform(0.0, 1.2)
        px, py, hd = road.at(x + w / 2, side * (edge + setback + depth / 2))
        bid = b.new_id()
        b.put(models.building(rng, bid, w, depth, height), px, py, hd, (w, depth), (TERRAIN,), 0.3, "building")
        x += w + rng.uniform(0.5, 5.0)


def _trees(b: _Builder, road: Road, side: int, a: float, c: float, spacing, lat_range) -> None:
    rng = b.rng
    edge = road.half(side) + road.sidewalk
    s = a + rng.uniform(0, spacing[0])
    while s < c:
        lat = side * (edge + rng.uniform(*lat_range))
        px, py, hd = road.at(s, lat)
        b.put(models.tree(rng, b.new_id()), px, py, 0.0, (2.2, 2.2), (TERRAIN,), 0.2, "tree")
        s += rng.uniform(*spacing)


def _hedges(b: _Builder, road: Road, side: int, a: float, c: float, lateral_gap: float) -> None:
    rng = b.rng
    edge = road.half(side) + road.sidewalk
    s = a + rng.uniform(0.0, 4.0)
    while s < c - 3.0:
        length = min(rng.uniform(4.0, 14.0), c - s)
        wdt, hgt = rng.uniform(0.7, 1.3), rng.uniform(0.8, 1.6)
        px, py, hd = road.at(s + length / 2, side * (edge + lateral_gap + wdt / 2))
        b.put(models.hedge(rng, b.new_id(), length, wdt, hgt), px, py, hd, (length, wdt), (TERRAIN,), 0.1, "hedge")
        s += length + rng.uniform(1.0, 8.0)


def _parking_lot(b: _Builder, road: Road, side: int, a: float, c: float) -> None:
    rng, gm = b.rng, b.gm
    if c - a < 20.0:
        return
    edge = road.half(side) + road.sidewalk
    depth = rng.uniform(15.5, 18.0)
    inner, outer = edge + 0.5, edge + 0.5 + depth
    poly = np.concatenate([road.line(a + 1, c - 1, side * inner, 1.0), road.line(a + 1, c - 1, side * outer, 1.0)[::-1]])
    if not gm.footprint_free(poly, (TERRAIN,), mark=False):
        return
    cv2.fillPoly(gm.cls, [gm.px(poly)], FLAT, cv2.LINE_8, 3)
    b.counts["parking_lot"] = b.counts.get("parking_lot", 0) + 1
    for row_lat in (inner + 2.6, outer - 2.6):
        for st in np.arange(a + 2.5, c - 2.5, 2.6):
            x0, y0, _ = road.at(st - 1.3, side * (row_lat - 2.5))
            x1, y1, _ = road.at(st - 1.3, side * (row_lat + 2.5))
            gm.paint_line(np.array([[x0, y0], [x1, y1]]), 0.12)
            if rng.random() < 0.65:
                px, py, hd = road.at(st, side * row_lat)
                yaw = hd + np.pi / 2 * rng.choice([-1, 1])
                parts, size = models.car(rng, b.new_id())
                b.put(parts, px, py, yaw, size, (FLAT,), 0.1, "car")


def _construction_zone(b: _Builder, road: Road, lo: float, hi: float) -> bool:
    rng = b.rng
    for _ in range(25):
        side = int(rng.choice([-1, 1]))
        length = rng.uniform(16.0, 24.0)
        s0 = rng.uniform(lo, hi)
        if road.near_crossing(s0, length / 2 + 12.0) or road.near_crossing(s0 + length, 12.0):
            continue
        edge = road.half(side) + road.sidewalk
        depth = rng.uniform(9.0, 13.0)
        area = np.concatenate([road.line(s0, s0 + length, side * (edge + 0.3), 1.0),
                               road.line(s0, s0 + length, side * (edge + 0.3 + depth), 1.0)[::-1]])
        if not b.gm.footprint_free(area, (TERRAIN,), mark=False):
            continue
        # Excavator in the middle of the site, turned a little.
        px, py, hd = road.at(s0 + length / 2, side * (edge + 0.3 + depth / 2))
        parts, size = models.construction_vehicle(rng, b.new_id())
        b.put(parts, px, py, hd + rng.uniform(-0.6, 0.6), size, (TERRAIN,), 0.3, "construction_vehicle")
        # Barriers fence the site on the street side and the two ends.
        for st in np.arange(s0 + 1.1, s0 + length - 1.0, 2.15):
            px, py, hd = road.at(st, side * (edge + 0.6))
            parts, size = models.barrier(rng, b.new_id())
            b.put(parts, px, py, hd, size, (TERRAIN, SIDEWALK), 0.02, "barrier")
        for st in (s0 + 0.4, s0 + length - 0.4):
            for lat in np.arange(1.6, depth - 0.5, 2.15):
                px, py, hd = road.at(st, side * (edge + 0.3 + lat))
                parts, size = models.barrier(rng, b.new_id())
                b.put(parts, px, py, hd + np.pi / 2, size, (TERRAIN,), 0.02, "barrier")
        # Cones along the curb (in the parking/bike slot if there is one, else on the sidewalk).
        lat_c = road.slot_lateral(side) if road.slot_w(side) > 0 else side * (road.half(side) + 0.4)
        for st in np.arange(s0 - 6.0, s0 + length + 6.0, 3.0):
            px, py, hd = road.at(st, lat_c)
            parts, size = models.traffic_cone(rng, b.new_id())
            b.put(parts, px, py, hd, size, (ROAD, SIDEWALK), 0.05, "traffic_cone")
        b.counts["construction_zone"] = 1
        return True
    return False


def _furniture(b: _Builder, road: Road, side: int, a: float, c: float) -> None:
    """Lamps, trees in pits, signs, bins, parked bicycles and standing people on a sidewalk."""
    rng = b.rng
    half, sw = road.half(side), road.sidewalk
    toward_road = 0.0 if side < 0 else np.pi  # object +y (lamp arm) points at the road centre
    s = a + rng.uniform(0.0, 12.0)
    while s < c:
        px, py, hd = road.at(s, side * (half + 0.6))
        lamp_h = rng.uniform(6.5, 8.5)
        if b.put(models.street_lamp(rng, b.new_id(), lamp_h), px, py, hd + toward_road, (0.3, 0.3), (SIDEWALK,), 0.1,
                 "lamp"):
            head = np.array(road.at(s, side * (half + 0.6 - 1.5))[:2])
            b.lamps.append(np.array([head[0], head[1], lamp_h - 0.45]))
        mid = s + rng.uniform(12.0, 16.0)
        # Street trees in pits on most sidewalks: the canopy over the kerb that real streets have.
        if sw >= 2.6 and mid < c and rng.random() < 0.9:
            px, py, _ = road.at(mid, side * (half + 0.9))
            b.put(models.tree(rng, b.new_id()), px, py, 0.0, (0.6, 0.6), (SIDEWALK,), 0.1, "tree")
        s += rng.uniform(26.0, 36.0)
    s = a + rng.uniform(0.0, 10.0)
    while s < c:
        r = rng.random()
        px, py, hd = road.at(s, side * (half + sw - 0.5))
        if r < 0.35:
            parts, size = models.others(rng, b.new_id())
            b.put(parts, px, py, hd, size, (SIDEWALK,), 0.05, "others")
        elif r < 0.55:
            px, py, hd = road.at(s, side * (half + 0.7))
            parts, size = models.bicycle(rng, b.new_id(), rider=False)
            b.put(parts, px, py, hd, size, (SIDEWALK,), 0.05, "bicycle")
        elif r < 0.65:
            px, py, hd = road.at(s, side * (half + 0.55))
            b.put(models.traffic_sign(rng, b.new_id()), px, py, hd, (0.2, 0.7), (SIDEWALK,), 0.05, "sign")
        elif r < 0.8 and sw > 2.4:
            px, py, hd = road.at(s, side * (half + sw * rng.uniform(0.4, 0.6)))
            parts, size = models.pedestrian(rng, b.new_id())
            b.put(parts, px, py, rng.uniform(-np.pi, np.pi), size, (SIDEWALK,), 0.05, "pedestrian")
        s += rng.uniform(6.0, 16.0)


def _walkers(b: _Builder, road: Road, side: int, a: float, c: float, density: float) -> None:
    rng = b.rng
    half, sw = road.half(side), road.sidewalk
    lo = half + (1.45 if sw >= 3.2 else 0.95)
    hi = half + sw - 1.05
    if hi <= lo:
        return
    for _ in range(rng.poisson(density * (c - a))):
        parts, _ = models.pedestrian(rng, b.new_id())
        b.move(parts, road, side * rng.uniform(lo, hi), rng.uniform(a, c), rng.uniform(0.9, 1.6),
               int(rng.choice([-1, 1])), "pedestrian")


def _parked(b: _Builder, road: Road, side: int, a: float, c: float) -> None:
    rng = b.rng
    lat = road.slot_lateral(side)
    yaw_off = 0.0 if side < 0 else np.pi
    s = a + rng.uniform(0.0, 4.0)
    while s < c:
        r = rng.random()
        if r < 0.25:
            s += rng.uniform(3.0, 9.0)
            continue
        oid = b.new_id()
        if r < 0.86:
            parts, size, tag = *models.car(rng, oid), "car"
        elif r < 0.93:
            parts, size, tag = *models.motorcycle(rng, oid, rider=False), "motorcycle"
        else:
            parts, size, tag = *models.truck(rng, oid), "truck"
        px, py, hd = road.at(s + size[0] / 2, lat)
        if size[0] < 2.5:
            yaw = hd + yaw_off + rng.uniform(-0.3, 0.3)
        else:
            yaw = hd + yaw_off
        b.put(parts, px, py, yaw, size, (ROAD,), 0.1, tag)
        s += size[0] + rng.uniform(0.8, 2.5)


def _semi(b: _Builder, rng) -> tuple[Prims, float]:
    """Tractor and trailer as one moving unit (two objects), origin at the middle of the whole."""
    tractor, (lt, _) = models.truck(rng, b.new_id(), with_box=False)
    trail, (ll, _) = models.trailer(rng, b.new_id())
    total = lt + ll - 1.2
    tractor.center[:, 0] += total / 2 - lt / 2
    trail.center[:, 0] += -total / 2 + ll / 2
    b.counts["trailer"] = b.counts.get("trailer", 0) + 1
    b.counts["truck"] = b.counts.get("truck", 0) + 1
    return concat([tractor, trail]), total


def _vehicle(b: _Builder, rng, allow_big: bool = True, kind: str | None = None) -> tuple[Prims, float, str]:
    r = rng.random()
    if kind == "bus":
        r = 0.9
    elif kind == "semi":
        r = 0.95
    oid = b.new_id()
    if r < 0.76 or not allow_big:
        if r < 0.06:
            parts, size = models.motorcycle(rng, oid, rider=True)
            return parts, size[0], "motorcycle"
        parts, size = models.car(rng, oid)
        return parts, size[0], "car"
    if r < 0.85:
        parts, size = models.truck(rng, oid)
        return parts, size[0], "truck"
    if r < 0.93:
        parts, size = models.bus(rng, oid)
        return parts, size[0], "bus"
    parts, length = _semi(b, rng)
    return parts, length, ""


def _traffic(b: _Builder, main: Road, speed: float, travel: float, duration: float) -> None:
    rng = b.rng
    for direction in (1, -1):
        for lane in range(main.lanes):
            lat = main.lane_lateral(direction, lane)
            ego_lane = direction == 1 and lane == main.lanes - 1
            if ego_lane:
                v = speed + rng.uniform(0.6, 2.5)
                s, s_end = EGO_S0 + rng.uniform(11.0, 30.0), EGO_S0 + travel + 150.0
            elif direction == 1:
                v = max(2.0, speed + rng.uniform(-2.5, 3.0))
                s, s_end = EGO_S0 - 90.0, EGO_S0 + travel + 140.0
            else:
                v = rng.uniform(5.0, 12.0)
                s, s_end = EGO_S0 - 70.0, EGO_S0 + travel + 90.0 + v * duration
            # The outer oncoming lane brings a bus and a semi-trailer past the ego during the scene:
            # the first vehicle placed beyond each target arc length is made one.
            forced = []
            if direction == -1 and lane == main.lanes - 1:
                for frac, kind in ((0.35, "semi"), (0.75, "bus")):
                    tm = frac * duration
                    forced.append([EGO_S0 + speed * tm + rng.uniform(15.0, 35.0) + v * tm, kind])
            while s < s_end:
                kind = None
                for f in forced:
                    if f[1] and s >= f[0] - 20.0:
                        kind, f[1] = f[1], None
                        break
                parts, length, tag = _vehicle(b, rng, allow_big=not ego_lane or rng.random() < 0.5, kind=kind)
                s += length / 2
                b.move(parts, main, lat, s, v, direction, tag)
                s += length / 2 + rng.uniform(7.0, 45.0)
        side = -direction
        if main.slot[0 if side < 0 else 1] == "bike":
            v = rng.uniform(3.5, 5.5)
            s = EGO_S0 - 60.0 + rng.uniform(0, 30)
            while s < EGO_S0 + travel + 100.0:
                parts, _ = models.bicycle(rng, b.new_id(), rider=True)
                b.move(parts, main, main.slot_lateral(side), s, v, direction, "bicycle")
                s += rng.uniform(18.0, 60.0)


def _waiting(b: _Builder, cross: Road) -> None:
    """Vehicles queued at the stop lines of a side road."""
    rng = b.rng
    for sc, hw in cross.crossings:
        for direction in (1, -1):
            s = sc - direction * (hw + 5.2)
            if not (2.0 < s < cross.length - 2.0):
                continue
            for _ in range(rng.integers(0, 4)):
                parts, length, tag = _vehicle(b, rng)
                px, py, hd = cross.at(s - direction * length / 2, cross.lane_lateral(direction, 0))
                b.put(parts, px, py, hd + (0.0 if direction > 0 else np.pi), (length, 2.6), (ROAD,), 0.0, tag, "stopped")
                s -= direction * (length + rng.uniform(1.5, 3.0))


def _signals(b: _Builder, main: Road) -> None:
    rng = b.rng
    for sc, hw in main.crossings:
        for direction in (1, -1):
            side = -direction  # the curb on the right of the approaching traffic
            px, py, hd = main.at(sc - direction * (hw - 0.8), side * (main.half(side) + 0.7))
            yaw = hd + (0.0 if side < 0 else np.pi)
            b.put(models.traffic_light(rng, b.new_id()), px, py, yaw, (0.4, 0.4), (SIDEWALK,), 0.05, "traffic_light")


def _bus_stop(b: _Builder, main: Road, lo: float, hi: float) -> bool:
    rng = b.rng
    sides = [sd for sd in (-1, 1) if main.slot[0 if sd < 0 else 1] == "parking"]
    if not sides:
        return False
    for _ in range(20):
        side = int(rng.choice(sides))
        s = rng.uniform(lo, hi)
        if main.near_crossing(s, 16.0):
            continue
        parts, size = models.bus(rng, b.new_id())
        px, py, hd = main.at(s, main.slot_lateral(side))
        if not b.put(parts, px, py, hd + (0.0 if side < 0 else np.pi), size, (ROAD,), 0.2, "bus", "stopped"):
            continue
        px, py, hd = main.at(s, side * (main.half(side) + main.sidewalk - 1.0))
        b.put(models.bus_shelter(rng, b.new_id()), px, py, hd + (0.0 if side > 0 else np.pi), (4.0, 1.8),
              (SIDEWALK,), 0.05, "bus_shelter")
        for _ in range(rng.integers(1, 4)):
            px, py, hd = main.at(s + rng.uniform(-4, 4), side * (main.half(side) + rng.uniform(0.6, 1.4)))
            parts, size = models.pedestrian(rng, b.new_id())
            b.put(parts, px, py, rng.uniform(-np.pi, np.pi), size, (SIDEWALK,), 0.05, "pedestrian")
        return True
    return False


def _in_view_extras(b: _Builder, main: Road, lo: float, hi: float) -> None:
    """Small classes a street scene should show, placed where the ego passes: a few parked bicycles
    and motorcycles on the sidewalk, and a paved plaza (other_flat) with bins beside it."""
    rng = b.rng
    want = {"bicycle": int(rng.integers(2, 5)), "motorcycle": int(rng.integers(1, 3))}
    for _ in range(60):
        if not any(want.values()):
            break
        kind = "bicycle" if want["bicycle"] else "motorcycle"
        side = int(rng.choice([-1, 1]))
        s = rng.uniform(lo, hi)
        if main.near_crossing(s, 8.0):
            continue
        px, py, hd = main.at(s, side * (main.half(side) + 0.7))
        oid = b.new_id()
        parts, size = models.bicycle(rng, oid, rider=False) if kind == "bicycle" else models.motorcycle(rng, oid, rider=False)
        if b.put(parts, px, py, hd, size, (SIDEWALK,), 0.05, kind):
            want[kind] -= 1
    for _ in range(30):
        side = int(rng.choice([-1, 1]))
        s0, length, depth = rng.uniform(lo, hi), rng.uniform(8.0, 14.0), rng.uniform(5.0, 9.0)
        edge = main.half(side) + main.sidewalk
        if main.near_crossing(s0 + length / 2, length / 2 + 6.0):
            continue
        poly = np.concatenate([main.line(s0, s0 + length, side * (edge - 0.05), 1.0),
                               main.line(s0, s0 + length, side * (edge + depth), 1.0)[::-1]])
        if not b.gm.footprint_free(poly, (TERRAIN, SIDEWALK), mark=False):
            continue
        cv2.fillPoly(b.gm.cls, [b.gm.px(poly)], FLAT, cv2.LINE_8, 3)
        b.counts["plaza"] = 1
        for _ in range(rng.integers(1, 4)):
            px, py, hd = main.at(s0 + rng.uniform(1.0, length - 1.0), side * (edge + rng.uniform(1.0, depth - 1.0)))
            parts, size = models.others(rng, b.new_id())
            b.put(parts, px, py, hd, size, (FLAT,), 0.1, "others")
        break


def _roadside(b: _Builder, road: Road, lo: float, hi: float, main: bool) -> None:
    rng = b.rng
    for side in (-1, 1):
        for a, c in road.free_ranges(lo, hi, 3.0):
            _furniture(b, road, side, a, c)
            if road.slot[0 if side < 0 else 1] == "parking":
                _parked(b, road, side, *(_shrink(a, c, 5.0)))
            _walkers(b, road, side, a, c, 0.05 if main else 0.03)
        s = lo
        while s < hi:
            length = rng.uniform(35.0, 85.0)
            kind = rng.choice(["urban", "park", "parking", "open"], p=[0.56, 0.17, 0.12, 0.15])
            for a, c in road.free_ranges(s, min(s + length, hi), 2.0):
                if kind == "urban":
                    _buildings(b, road, side, a, c)
                    _trees(b, road, side, a, c, (14.0, 30.0), (20.0, 28.0))
                elif kind == "park":
                    _hedges(b, road, side, a, c, 0.6)
                    _trees(b, road, side, a, c, (4.0, 9.0), (3.5, 24.0))
                elif kind == "parking":
                    _parking_lot(b, road, side, a, c)
                    _hedges(b, road, side, a, c, 0.05)
                else:
                    _hedges(b, road, side, a, c, 1.5)
                    _trees(b, road, side, a, c, (8.0, 20.0), (3.0, 14.0))
                    _buildings(b, road, side, a, c)
            s += length


def _shrink(a: float, c: float, m: float) -> tuple[float, float]:
    return a + m, max(a + m, c - m)


def _describe(counts: dict, crossings: int, night: bool, rng) -> str:
    bits = []
    if counts.get("construction_zone"):
        bits.append("construction zone")
    if counts.get("bus_shelter"):
        bits.append("bus stop")
    if crossings:
        bits.append("intersection" if crossings == 1 else f"{crossings} intersections")
    if counts.get("parking_lot"):
        bits.append("parking lot")
    if counts.get("pedestrian", 0) > 10:
        bits.append("many peds")
    elif counts.get("pedestrian"):
        bits.append("peds")
    bits.append("parked cars" if counts.get("car", 0) > 15 else "light traffic")
    rng.shuffle(bits)
    text = ", ".join(bits)
    text = text[0].upper() + text[1:]
    return ("Night, " + text[0].lower() + text[1:]) if night else text


def build_world(seed: int, index: int, frames: int, night: bool) -> World:
    """Deterministic world of scene ``index`` for ``seed`` (independent of the other scenes)."""
    rng = np.random.default_rng([int(seed), int(index), 0x5EED])
    speed = float(rng.uniform(4.0, 10.0))
    duration = (frames - 1) * KEYFRAME_DT + 0.1
    travel = speed * duration
    main = _main_road(rng, travel)
    crosses = _cross_roads(rng, main, travel)
    roads = [main] + crosses
    gm = _ground(main, travel)
    draw_roads(gm, roads)
    b = _Builder(rng, gm)
    lo, hi = _visible_range(gm, main)
    # The features every scene shows go first, in view of the ego.
    _construction_zone(b, main, EGO_S0 + 8.0, EGO_S0 + travel + 25.0)
    _bus_stop(b, main, EGO_S0 + 10.0, EGO_S0 + travel + 40.0)
    _signals(b, main)
    _in_view_extras(b, main, EGO_S0 - 5.0, EGO_S0 + travel + 30.0)
    for cr in crosses:
        _waiting(b, cr)
    _roadside(b, main, lo, hi, main=True)
    for cr in crosses:
        _roadside(b, cr, *_visible_range(gm, cr), main=False)
    _traffic(b, main, speed, travel, duration)
    if main.median > 0:
        for a, c in main.free_ranges(lo, hi, 6.0):
            s = a + 2.0
            while s < c - 4.0:
                length = min(rng.uniform(4.0, 12.0), c - s - 2.0)
                px, py, hd = main.at(s + length / 2, 0.0)
                b.put(models.hedge(rng, b.new_id(), length, main.median * 0.5, rng.uniform(0.6, 1.0)), px, py, hd,
                      (length, main.median * 0.5), (FLAT,), 0.05, "hedge")
                s += length + rng.uniform(4.0, 15.0)
    for r in roads:
        draw_markings(gm, r)
    gm.finish(rng)
    el, az = np.radians(rng.uniform(32.0, 62.0)), rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return World(
        index=index,
        night=night,
        ground=gm,
        static=concat(b.static),
        agents=b.agents,
        roads=roads,
        ego_lateral=main.lane_lateral(1, main.lanes - 1),
        ego_s0=EGO_S0,
        ego_speed=speed,
        sun=sun,
        lamps=np.array(b.lamps).reshape(-1, 3),
        objects=b.objects,
        description=_describe(b.counts, len(crosses), night, rng),
        tags=dict(b.counts),
    )
