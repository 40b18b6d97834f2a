"""End to end in a real browser: `occviz session` serves the Viser page, headless Chromium opens it,
waits for the WebGL canvas and draws the ground-truth voxels (checked on the screenshot)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from occmodel.classes import FREE, PALETTE
from occmodel.data.nuscenes import NuScenes
from viewer_browser import Browser, chromium_path
from viewer_support import start_session, stop

pytestmark = pytest.mark.slow

SESSION = """
[select]
scenes = "first"
frames = 1
[model]
enabled = false
[view]
backend = "viser"
layers = ["gt"]   # only voxels: any class colour on the screenshot comes from them
port = 0
"""


def hue(rgb) -> np.ndarray:
    return cv2.cvtColor(np.asarray(rgb, np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2HSV)[:, 0, 0].astype(int)  # 0..179


def class_coloured_fraction(img: np.ndarray, classes) -> float:
    """Share of pixels with a saturated colour of one of the palette's ``classes`` (shading changes
    brightness and saturation, not hue)."""
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).reshape(-1, 3).astype(int)
    saturated = hsv[:, 1] > 60
    ref = hue(PALETTE[[c for c in classes if PALETTE[c].max() - PALETTE[c].min() > 60]])  # classes with a hue
    d = np.abs(hsv[:, :1] - ref[None, :])
    near = (np.minimum(d, 180 - d) <= 6).any(axis=1)
    return float((saturated & near).mean())


@pytest.mark.skipif(chromium_path() is None, reason="chromium is not installed (apt-get install -y chromium)")
def test_headless_chromium_draws_the_ground_truth(small_dataset, tmp_path):
    ds = NuScenes(small_dataset)
    sem = ds.frame(ds.sample_tokens(ds.scenes[0].token)[0]).gt.semantics
    classes = set(np.unique(sem[sem != FREE]).tolist())
    session = tmp_path / "browser.toml"
    session.write_text(SESSION)
    proc, port = start_session(session, "--dataroot", small_dataset)
    try:
        with Browser(1024, 640) as browser:
            browser.open(f"http://127.0.0.1:{port}/")
            assert browser.wait_for("document.querySelector('canvas') !== null", 60), "no canvas on the page"
            # Software WebGL draws ~10^5 boxes slowly: take shots until the scene has faded in.
            deadline, frac, shot = time.monotonic() + 180, 0.0, None
            while time.monotonic() < deadline:
                shot = browser.screenshot(tmp_path / "viser.png")
                img = cv2.imread(str(shot))[:, :, ::-1]
                h, w = img.shape[:2]
                scene = img[int(0.3 * h):, : int(0.6 * w)]  # below the toast, left of the control panel
                frac = class_coloured_fraction(scene, classes)
                if frac > 0.05:
                    break
                time.sleep(2)
            print(f"screenshot: {shot} ({frac:.1%} of the scene in class colours)")
            assert scene.std() > 10, "the 3D view is blank"
            assert frac > 0.05, f"ground-truth colours cover only {frac:.1%} of the 3D view ({shot})"
            # the page's own control panel rendered too
            assert "occviz" in (browser.evaluate("document.body.innerText") or "")
    finally:
        assert stop(proc) == 0
