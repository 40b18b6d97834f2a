"""Street objects as a few primitives each, in the object's own frame (x forward, y left, z up,
origin on the ground under the object's centre). Sizes follow real ones (nuScenes box statistics).

Vehicles ride a ground clearance of >= 0.2 m, so their voxels never share the ground layer
(z in [-0.2, 0.2)) with the road under them.
"""

from __future__ import annotations

import numpy as np

from occmodel.classes import CLASS_INDEX as C
from occmodel.data.synth import materials as M
from occmodel.data.synth.primitives import PartList, Prims


def _tint(rng: np.random.Generator, base: np.ndarray, amount: float = 0.08) -> np.ndarray:
    """Per-object colour variation that stays close to the class colour."""
    f = 1.0 + rng.uniform(-amount, amount)
    jitter = rng.uniform(-0.03, 0.03, 3)
    return np.clip(base * f + jitter, 0.0, 1.0)


def car(rng, obj_id: int) -> tuple[Prims, tuple[float, float]]:
    length, width = rng.uniform(4.1, 4.9), rng.uniform(1.75, 1.95)
    height = rng.uniform(1.45, 1.7)
    body = _tint(rng, M.rgb(C["car"]))
    p = PartList()
    clear = 0.3
    belt = clear + 0.6
    p.box(0, 0, clear, length, width, belt - clear, C["car"], body, M.TEX_BODY)
    cab_len = length * rng.uniform(0.48, 0.56)
    p.box(-0.07 * length, 0, belt, cab_len, width * 0.86, height - belt, C["car"], body, M.TEX_CABIN)
    _axles(p, length, width, C["car"], 0.33)
    return p.build(obj_id, M.REFLECTIVITY), (length, width)


def _axles(p: PartList, length: float, width: float, cls: int, radius: float) -> None:
    """Front and rear wheel pairs as one box each, poking 2 cm out of the body's sides. Tyres are
    near-black with a hint of the class colour (materials.tyre_rgb), so they still read as it."""
    tyre = M.unit(M.tyre_rgb(cls))
    for x in (length / 2 - 0.85, -length / 2 + 0.8):
        p.box(x, 0, 0.2, 2 * radius, width + 0.04, 2 * radius - 0.2, cls, tyre, M.TEX_TYRE)


def truck(rng, obj_id: int, with_box: bool = True) -> tuple[Prims, tuple[float, float]]:
    """Box truck (7-9 m) or, with ``with_box=False``, a tractor unit for a trailer."""
    width = rng.uniform(2.4, 2.55)
    col = _tint(rng, M.rgb(C["truck"]))
    p = PartList()
    if with_box:
        length = rng.uniform(7.0, 9.0)
        cab = 2.3
        p.box(length / 2 - cab / 2, 0, 0.45, cab, width, 2.6, C["truck"], col, M.TEX_CABIN)
        p.box(-cab / 2, 0, 0.9, length - cab - 0.2, width, rng.uniform(2.6, 3.0), C["truck"], col, M.TEX_BODY)
        _axles(p, length, width - 0.1, C["truck"], 0.5)
    else:
        length = rng.uniform(5.8, 6.5)
        p.box(length / 2 - 1.3, 0, 0.5, 2.6, width, 2.9, C["truck"], col, M.TEX_CABIN)
        p.box(-1.3, 0, 0.5, length - 2.6, width, 0.8, C["truck"], col)
        _axles(p, length, width - 0.1, C["truck"], 0.5)
    return p.build(obj_id, M.REFLECTIVITY), (length, width)


def trailer(rng, obj_id: int) -> tuple[Prims, tuple[float, float]]:
    length, width = rng.uniform(11.0, 13.0), 2.5
    p = PartList()
    p.box(0, 0, 1.1, length, width, rng.uniform(2.7, 2.9), C["trailer"], _tint(rng, M.rgb(C["trailer"])), M.TEX_BODY)
    tyre = M.unit(M.tyre_rgb(C["truck"]))
    for x in (-length / 2 + 1.2, -length / 2 + 2.5):
        p.box(x, 0, 0.2, 1.0, width - 0.1, 0.9, C["trailer"], tyre, M.TEX_TYRE)
    return p.build(obj_id, M.REFLECTIVITY), (length, width)


def bus(rng, obj_id: int) -> tuple[Prims, tuple[float, float]]:
    length, width = rng.uniform(11.0, 12.2), 2.55
    p = PartList()
    p.box(0, 0, 0.35, length, width, rng.uniform(2.85, 2.95), C["bus"], _tint(rng, M.rgb(C["bus"])), M.TEX_BUS)
    _axles(p, length, width - 0.1, C["bus"], 0.5)
    return p.build(obj_id, M.REFLECTIVITY), (length, width)


def construction_vehicle(rng, obj_id: int) -> tuple[Prims, tuple[float, float]]:
    """An excavator: tracks, turntable body, cab, boom and stick."""
    col = _tint(rng, M.rgb(C["construction_vehicle"]))
    dark = np.array([0.16, 0.16, 0.16], np.float32)
    cv = C["construction_vehicle"]
    p = PartList()
    p.box(0, 0.95, 0.2, 4.2, 0.7, 0.75, cv, dark)
    p.box(0, -0.95, 0.2, 4.2, 0.7, 0.75, cv, dark)
    p.box(-0.3, 0, 0.95, 3.2, 2.5, 1.15, cv, col)
    p.box(0.55, 0.65, 2.1, 1.1, 0.95, 1.35, cv, col, M.TEX_CABIN)
    p.box(1.9, -0.35, 2.1, 2.6, 0.45, 0.5, cv, col)  # boom
    p.box(3.1, -0.35, 0.7, 0.4, 0.4, 1.9, cv, col)  # stick
    p.box(3.15, -0.35, 0.35, 0.9, 1.0, 0.45, cv, dark)  # bucket
    return p.build(obj_id, M.REFLECTIVITY), (4.6, 2.6)


def motorcycle(rng, obj_id: int, rider: bool) -> tuple[Prims, tuple[float, float]]:
    col = _tint(rng, M.rgb(C["motorcycle"]), 0.2)
    p = PartList()
    p.box(0, 0, 0.22, 2.05, 0.5, 0.6, C["motorcycle"], col)
    p.box(0.2, 0, 0.82, 0.9, 0.6, 0.25, C["motorcycle"], col)
    if rider:
        p.box(-0.15, 0, 0.95, 0.45, 0.5, 0.65, C["motorcycle"], col)
        p.ell(-0.05, 0, 1.78, 0.15, 0.16, C["motorcycle"], col)
    return p.build(obj_id, M.REFLECTIVITY), (2.1, 0.8)


def bicycle(rng, obj_id: int, rider: bool) -> tuple[Prims, tuple[float, float]]:
    """Two wheels (thin discs as boxes), the frame, saddle and handlebar; a rider on top if asked."""
    col = _tint(rng, M.rgb(C["bicycle"]))
    b = C["bicycle"]
    p = PartList()
    for x in (0.55, -0.55):
        p.box(x, 0, 0.0, 0.64, 0.06, 0.64, b, col)
    p.box(0.0, 0, 0.45, 1.0, 0.07, 0.1, b, col)  # down tube / chain stay
    p.box(0.05, 0, 0.72, 0.8, 0.06, 0.07, b, col)  # top tube
    p.box(-0.3, 0, 0.45, 0.08, 0.08, 0.42, b, col)  # seat tube
    p.box(-0.3, 0, 0.87, 0.26, 0.14, 0.06, b, col)  # saddle
    p.box(0.45, 0, 0.45, 0.07, 0.07, 0.55, b, col)  # head tube
    p.box(0.45, 0, 0.98, 0.08, 0.6, 0.06, b, col)  # handlebar
    if rider:
        p.box(-0.1, 0, 0.95, 0.4, 0.42, 0.65, b, col)
        p.ell(0.0, 0, 1.72, 0.12, 0.13, b, col)
    return p.build(obj_id, M.REFLECTIVITY), (1.75, 0.6)


def pedestrian(rng, obj_id: int) -> tuple[Prims, tuple[float, float]]:
    h = rng.uniform(1.6, 1.85)
    col = _tint(rng, M.rgb(C["pedestrian"]), 0.12)
    p = PartList()
    legs = 0.47 * h
    p.box(0, 0, 0.0, 0.26, 0.36, legs, C["pedestrian"], col)
    p.box(0, 0, legs, 0.3, 0.48, 0.36 * h, C["pedestrian"], col)
    p.ell(0, 0, h - 0.11, 0.11, 0.12, C["pedestrian"], col)
    return p.build(obj_id, M.REFLECTIVITY), (0.6, 0.6)


def traffic_cone(rng, obj_id: int) -> tuple[Prims, tuple[float, float]]:
    col = M.rgb(C["traffic_cone"])
    p = PartList()
    p.box(0, 0, 0.0, 0.4, 0.4, 0.05, C["traffic_cone"], col)
    p.cyl(0, 0, 0.05, 0.15, 0.3, C["traffic_cone"], col)
    p.cyl(0, 0, 0.35, 0.09, 0.35, C["traffic_cone"], col, M.TEX_CONE)
    return p.build(obj_id, M.REFLECTIVITY), (0.4, 0.4)


def barrier(rng, obj_id: int, length: float = 2.0) -> tuple[Prims, tuple[float, float]]:
    p = PartList()
    p.box(0, 0, 0.0, length, 0.5, 1.0, C["barrier"], M.rgb(C["barrier"]), M.TEX_STRIPES)
    return p.build(obj_id, M.REFLECTIVITY), (length, 0.5)


def others(rng, obj_id: int) -> tuple[Prims, tuple[float, float]]:
    """Bins, crates and dumpsters: the "others" class."""
    col = _tint(rng, M.rgb(C["others"]))
    p = PartList()
    kind = rng.integers(3)
    if kind == 0:  # wheelie bin
        size = (0.6, 0.7, 1.05)
    elif kind == 1:  # stack of crates
        size = (rng.uniform(0.8, 1.2), rng.uniform(0.6, 1.0), rng.uniform(0.5, 1.0))
    else:  # dumpster
        size = (1.9, 1.2, 1.3)
    p.box(0, 0, 0.0, *size, C["others"], col)
    return p.build(obj_id, M.REFLECTIVITY), (size[0], size[1])


def building(rng, obj_id: int, width: float, depth: float, height: float) -> Prims:
    """A block: width along the street (object x), depth away from it (object y)."""
    col = _tint(rng, M.rgb(C["manmade"]), 0.1)
    p = PartList()
    p.box(0, 0, 0.0, width, depth, height, C["manmade"], col, M.TEX_FACADE)
    if rng.random() < 0.5:  # roof structure
        p.box(rng.uniform(-0.2, 0.2) * width, 0, height, width * 0.3, depth * 0.3, 1.8, C["manmade"], col)
    return p.build(obj_id, M.REFLECTIVITY)


def street_lamp(rng, obj_id: int, height: float) -> Prims:
    """Pole at the origin, arm reaching over the road along +y."""
    metal = M.unit(M.METAL_RGB)
    p = PartList()
    p.cyl(0, 0, 0.0, 0.1, height, C["manmade"], metal)
    p.box(0, 0.8, height - 0.15, 0.12, 1.6, 0.12, C["manmade"], metal)
    p.box(0, 1.5, height - 0.35, 0.3, 0.6, 0.2, C["manmade"], metal, M.TEX_LAMP)
    return p.build(obj_id, M.REFLECTIVITY)


def traffic_sign(rng, obj_id: int) -> Prims:
    metal = M.unit(M.METAL_RGB)
    p = PartList()
    p.cyl(0, 0, 0.0, 0.045, 2.3, C["manmade"], metal)
    p.box(0, 0, 2.2, 0.06, 0.65, 0.65, C["manmade"], np.array([0.92, 0.92, 0.92], np.float32), M.TEX_SIGN,
          reflect=M.SIGN_REFLECTIVITY)
    return p.build(obj_id, M.REFLECTIVITY)


def traffic_light(rng, obj_id: int) -> Prims:
    """Pole with the signal head on an arm over the road (+y)."""
    metal = M.unit(M.METAL_RGB)
    p = PartList()
    p.cyl(0, 0, 0.0, 0.13, 5.6, C["manmade"], metal)
    p.box(0, 2.2, 5.3, 0.15, 4.4, 0.15, C["manmade"], metal)
    p.box(0, 3.6, 4.3, 0.35, 0.4, 1.0, C["manmade"], np.array([0.12, 0.12, 0.13], np.float32), M.TEX_SIGNAL)
    return p.build(obj_id, M.REFLECTIVITY)


def bus_shelter(rng, obj_id: int) -> Prims:
    metal = M.unit(M.METAL_RGB)
    p = PartList()
    p.box(0, 0.0, 2.35, 4.0, 1.8, 0.12, C["manmade"], metal)
    p.box(0, 0.8, 0.0, 4.0, 0.1, 2.35, C["manmade"], M.variant(C["manmade"], 0))
    p.box(-1.95, 0, 0.0, 0.1, 1.8, 2.35, C["manmade"], metal)
    return p.build(obj_id, M.REFLECTIVITY)


def tree(rng, obj_id: int) -> Prims:
    trunk_h = rng.uniform(1.8, 3.2)
    r = rng.uniform(1.4, 2.8)
    rz = r * rng.uniform(0.9, 1.4)
    p = PartList()
    p.cyl(0, 0, 0.0, rng.uniform(0.14, 0.26), trunk_h + 0.4 * rz, C["vegetation"], M.variant(C["vegetation"], 0))
    crown = _tint(rng, M.rgb(C["vegetation"]), 0.15)
    p.ell(0, 0, trunk_h + rz, r, rz, C["vegetation"], crown, M.TEX_FOLIAGE)
    return p.build(obj_id, M.REFLECTIVITY)


def hedge(rng, obj_id: int, length: float, width: float, height: float) -> Prims:
    p = PartList()
    p.box(0, 0, 0.0, length, width, height, C["vegetation"], _tint(rng, M.rgb(C["vegetation"]), 0.12),
          M.TEX_FOLIAGE)
    return p.build(obj_id, M.REFLECTIVITY)
