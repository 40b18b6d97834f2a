"""The error colours (tp / fp / fn / wrong_class) are none of the class colours and stay apart for colour-blind
readers: measured with CIEDE2000 (checked here against Sharma, Wu and Dalal's published test pairs) after
Machado, Oliveira and Fernandes' (2009) simulation of protanopia, deuteranopia and tritanopia."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from occmodel.classes import CLASS_NAMES, PALETTE
from occviz.layers.frame import ERROR_COLORS

# Machado et al. 2009, severity 1.0, applied to linear RGB
CVD = {
    "normal": np.eye(3),
    "protanopia": np.array([[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216], [-0.003882, -0.048116, 1.051998]]),
    "deuteranopia": np.array([[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413], [-0.011820, 0.042940, 0.968881]]),
    "tritanopia": np.array([[1.255528, -0.076749, -0.178779], [-0.078411, 0.930809, 0.147602], [0.004733, 0.691367, 0.303900]]),
}
SRGB_TO_XYZ = np.array([[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750], [0.0193339, 0.1191920, 0.9503041]])
D65 = np.array([0.95047, 1.0, 1.08883])


def linear(rgb) -> np.ndarray:
    c = np.asarray(rgb, float) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def lab(lin: np.ndarray) -> np.ndarray:
    xyz = lin @ SRGB_TO_XYZ.T / D65
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def seen(rgb, vision: str) -> np.ndarray:
    return lab(np.clip(CVD[vision] @ linear(rgb), 0.0, 1.0))


def ciede2000(lab1, lab2) -> float:
    (L1, a1, b1), (L2, a2, b2) = lab1, lab2
    cbar = (np.hypot(a1, b1) + np.hypot(a2, b2)) / 2
    g = 0.5 * (1 - np.sqrt(cbar ** 7 / (cbar ** 7 + 25 ** 7)))
    a1p, a2p = (1 + g) * a1, (1 + g) * a2
    c1, c2 = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1, h2 = np.degrees(np.arctan2(b1, a1p)) % 360, np.degrees(np.arctan2(b2, a2p)) % 360
    dh = 0.0 if c1 * c2 == 0 else (h2 - h1 - 360 if h2 - h1 > 180 else h2 - h1 + 360 if h2 - h1 < -180 else h2 - h1)
    d_l, d_c, d_h = L2 - L1, c2 - c1, 2 * np.sqrt(c1 * c2) * np.sin(np.radians(dh / 2))
    lbar, cbarp = (L1 + L2) / 2, (c1 + c2) / 2
    if c1 * c2 == 0:
        hbar = h1 + h2
    elif abs(h1 - h2) <= 180:
        hbar = (h1 + h2) / 2
    else:
        hbar = (h1 + h2 + 360) / 2 if h1 + h2 < 360 else (h1 + h2 - 360) / 2
    t = (1 - 0.17 * np.cos(np.radians(hbar - 30)) + 0.24 * np.cos(np.radians(2 * hbar))
         + 0.32 * np.cos(np.radians(3 * hbar + 6)) - 0.20 * np.cos(np.radians(4 * hbar - 63)))
    s_l = 1 + 0.015 * (lbar - 50) ** 2 / np.sqrt(20 + (lbar - 50) ** 2)
    s_c, s_h = 1 + 0.045 * cbarp, 1 + 0.015 * cbarp * t
    r_t = -np.sin(np.radians(60 * np.exp(-(((hbar - 275) / 25) ** 2)))) * 2 * np.sqrt(cbarp ** 7 / (cbarp ** 7 + 25 ** 7))
    return float(np.sqrt((d_l / s_l) ** 2 + (d_c / s_c) ** 2 + (d_h / s_h) ** 2 + r_t * (d_c / s_c) * (d_h / s_h)))


@pytest.mark.parametrize("lab1, lab2, want", [  # Sharma, Wu, Dalal (2005), Table 1: pairs 1, 7, 17, 25
    ((50.0, 2.6772, -79.7751), (50.0, 0.0, -82.7485), 2.0425),
    ((50.0, 0.0, 0.0), (50.0, -1.0, 2.0), 2.3669),
    ((50.0, 2.5, 0.0), (73.0, 25.0, -18.0), 27.1492),
    ((60.2574, -34.0099, 36.2677), (60.4626, -34.1751, 39.4387), 1.2644),
])
def test_the_colour_difference_is_ciede2000(lab1, lab2, want):
    assert ciede2000(lab1, lab2) == pytest.approx(want, abs=1e-4)


def test_the_simulation_keeps_grey_grey_and_white_white():
    # Machado's matrices map achromatic colours onto themselves: the simulation is applied as published
    for vision in CVD:
        for v in (0, 128, 255):
            assert ciede2000(seen((v, v, v), vision), seen((v, v, v), "normal")) < 0.5


@pytest.mark.parametrize("error", sorted(ERROR_COLORS))
def test_no_error_colour_is_near_a_class_colour(error):
    # an error drawn among classes must not read as one: at least 20 CIEDE2000 units from each class colour
    for name, colour in zip(CLASS_NAMES, PALETTE):
        d = ciede2000(seen(ERROR_COLORS[error], "normal"), seen(colour, "normal"))
        assert d >= 20, (error, name, round(d, 1))


@pytest.mark.parametrize("vision", sorted(CVD))
def test_error_colours_stay_apart_for_colour_blind_readers(vision):
    for (na, a), (nb, b) in itertools.combinations(sorted(ERROR_COLORS.items()), 2):
        d = ciede2000(seen(a, vision), seen(b, vision))
        assert d >= 25, (vision, na, nb, round(d, 1))
