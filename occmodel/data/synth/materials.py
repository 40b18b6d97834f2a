"""What things look like: camera albedo per class (with the few variants a class may take),
LiDAR reflectivity, and texture codes the renderer understands.

The colours are plausible street colours chosen to stay mutually distinct, so a pixel's colour
tells its class (the camera/LiDAR alignment test relies on it: ``reference_colors``).
"""

from __future__ import annotations

import numpy as np

from occmodel.classes import CLASS_INDEX

# Texture codes (camera only; the LiDAR and the labels ignore them).
TEX_PLAIN = 0
TEX_FACADE = 1  # building: window grid, shop windows on the ground floor
TEX_CABIN = 2  # vehicle cabin: glass sides, painted roof
TEX_BUS = 3  # bus: window band along the sides
TEX_FOLIAGE = 4  # crowns and hedges: leafy blotches
TEX_CONE = 5  # traffic cone: white reflective band
TEX_STRIPES = 6  # barrier: red/white stripes
TEX_SIGNAL = 7  # traffic light head: lamps
TEX_SIGN = 8  # sign plate: white face with a red rim
TEX_LAMP = 9  # street-lamp head (emissive at night)
TEX_BODY = 10  # vehicle body: head lights in front, tail lights at the back (emissive at night)
TEX_TYRE = 11  # wheels
TEX_BODY_PARKED = 12  # a TEX_BODY whose lamps stay off at night

_C = CLASS_INDEX

# Base albedo (sRGB 0..255) per class: what a face of that class looks like in full daylight.
BASE_RGB: dict[int, tuple[int, int, int]] = {
    _C["others"]: (112, 52, 150),  # purple recycling bins, crates
    _C["barrier"]: (240, 130, 45),  # orange plastic barriers
    _C["bicycle"]: (205, 60, 170),  # magenta frames
    _C["bus"]: (196, 36, 40),  # red city buses
    _C["car"]: (38, 82, 170),  # blue-ish cars
    _C["construction_vehicle"]: (240, 178, 0),  # construction yellow
    _C["motorcycle"]: (105, 105, 25),  # olive
    _C["pedestrian"]: (180, 140, 215),  # lavender coats
    _C["traffic_cone"]: (255, 78, 18),  # safety orange
    _C["trailer"]: (118, 34, 66),  # maroon containers
    _C["truck"]: (24, 132, 140),  # teal box trucks
    _C["driveable_surface"]: (80, 80, 84),  # asphalt
    _C["other_flat"]: (164, 102, 84),  # red pavers (islands, parking)
    _C["sidewalk"]: (172, 156, 136),  # warm concrete paving
    _C["terrain"]: (118, 140, 62),  # grass
    _C["manmade"]: (236, 198, 140),  # warm cream facades, concrete
    _C["vegetation"]: (44, 98, 38),  # foliage
}

# Extra colours a class legitimately shows over large areas (glass, paint, trunks), each far from
# every other class's colours. Small details (cone bands, barrier stripes, bus glass, pole metal)
# use colours of their own that are not references.
VARIANT_RGB: dict[int, list[tuple[int, int, int]]] = {
    _C["driveable_surface"]: [(222, 222, 214), (150, 150, 148)],  # lane paint, and paint edges half over asphalt
    _C["manmade"]: [(95, 120, 165)],  # window glass
    _C["car"]: [(30, 45, 80)],  # car glass
    _C["bus"]: [(52, 26, 36)],  # bus glass, tinted
    _C["vegetation"]: [(100, 72, 40)],  # trunks
}
METAL_RGB = (226, 196, 146)  # painted poles: the facade hue, a little darker
WHEELED = (_C["car"], _C["truck"], _C["bus"])  # a trailer's tinted tyres would sit on the bus glass


def tyre_rgb(cls: int) -> tuple[int, int, int]:
    """Tyres: near-black, tinted by the vehicle class's colour."""
    return tuple(int(round(8 + 0.3 * v)) for v in BASE_RGB[cls])


for _c in WHEELED:
    VARIANT_RGB.setdefault(_c, []).append(tyre_rgb(_c))  # light, warm-grey poles (close to the facades' hue)
CONE_BAND_RGB = (240, 240, 240)
# The renderer's light levels in daylight (shadowed ground ... sunlit face); references are the
# class colours at these levels, so a pixel is judged by hue, not by how much sun it gets.
LIGHT_LEVELS = (0.72, 0.8, 0.88, 0.96, 1.04, 1.12)
GROUND_LIGHT_LEVELS = (0.8, 0.88, 0.96, 1.04)  # flat ground: in shadow or in the sun, nothing between
GROUND = (_C["driveable_surface"], _C["other_flat"], _C["sidewalk"], _C["terrain"])

# LiDAR reflectivity 0..1 (intensity scales with it): paint and signs bright, vegetation low.
REFLECTIVITY = np.array(
    [0.30, 0.55, 0.35, 0.35, 0.35, 0.40, 0.30, 0.18, 0.60, 0.30, 0.35, 0.07, 0.14, 0.20, 0.10, 0.25, 0.09],
    dtype=np.float32,
)
PAINT_REFLECTIVITY = 0.85
SIGN_REFLECTIVITY = 1.0


def rgb(cls: int) -> np.ndarray:
    """Base albedo of a class as float32 RGB in 0..1."""
    return np.asarray(BASE_RGB[cls], dtype=np.float32) / 255.0


def variant(cls: int, i: int) -> np.ndarray:
    return np.asarray(VARIANT_RGB[cls][i], dtype=np.float32) / 255.0


def unit(rgb255) -> np.ndarray:
    return np.asarray(rgb255, dtype=np.float32) / 255.0


def reference_colors() -> tuple[np.ndarray, np.ndarray]:
    """(M,3) float32 RGB 0..255 reference colours and (M,) class ids: every class's base colour and
    variants at every daylight level. A pixel "has the colour of class c" when its nearest
    reference belongs to c."""
    cols, ids = [], []
    for c, base in BASE_RGB.items():
        for col in [base] + VARIANT_RGB.get(c, []):
            for level in GROUND_LIGHT_LEVELS if c in GROUND else LIGHT_LEVELS:
                cols.append(np.minimum(np.asarray(col, np.float32) * level, 255.0))
                ids.append(c)
    return np.asarray(cols, dtype=np.float32), np.asarray(ids, dtype=np.int64)


def nearest_class(pixels_rgb: np.ndarray) -> np.ndarray:
    """(N,3) RGB 0..255 -> (N,) class id of the nearest reference colour."""
    ref, ids = reference_colors()
    p = np.asarray(pixels_rgb, dtype=np.float32)
    d = ((p[:, None, :] - ref[None, :, :]) ** 2).sum(-1)
    return ids[np.argmin(d, axis=1)]
