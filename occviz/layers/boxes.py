"""The boxes layer: a keyframe's 3D boxes (``Frame.boxes``) as the viewers draw them, in 3D and as
wireframes on each camera image.

Each box is coloured by the Occ3D class its nuScenes category maps to (the devkit's detection names;
every other category is Occ3D's ``others``), labelled with its category and the first characters of
its instance token (one object keeps its label from frame to frame), and carries a velocity arrow
(the box's velocity over one second, from its centre; none where the velocity is unknown).

On a camera, a box is drawn when the devkit's ``box_in_image`` (``BoxVisibility.ANY``) would draw it:
at least one corner in front of the camera by more than 1 m and inside the image. Its 12 edges are
then cut at a plane 0.1 m in front of the camera (the devkit projects corners behind the camera too,
which flips them across the image) and projected with the pinhole model.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from occmodel import geometry
from occmodel.classes import CLASS_INDEX, DETECTION_NAMES, PALETTE
from occviz.layers.shapes import Arrows, Lines2D

OTHERS_COLOR = np.array([170, 170, 170], np.uint8)  # "others" is black in the palette: invisible on a dark view
INSTANCE_CHARS = 6  # of the instance token in a label: enough to tell a frame's objects apart
MIN_DEPTH = 1.0  # box_in_image: a corner counts as visible beyond this depth (metres)
NEAR = 0.1  # edges are cut here (metres in front of the camera): the devkit's "in front" depth


def occ3d_class(category: str) -> int:
    """A nuScenes category name -> its Occ3D class id (``others`` for categories Occ3D does not score)."""
    return CLASS_INDEX[DETECTION_NAMES.get(category, "others")]


def box_color(category: str) -> np.ndarray:
    c = occ3d_class(category)
    return OTHERS_COLOR if c == CLASS_INDEX["others"] else PALETTE[c]


def box_label(box) -> str:
    return f"{box.category} {box.instance_token[:INSTANCE_CHARS]}"


@dataclass
class BoxSet:
    """The boxes of one keyframe in its ego frame. centers (N,3); sizes (N,3) full extents along the
    box's own x, y, z (length, width, height); yaws (N,) radians about ego z; colors (N,3) uint8;
    labels: N strings; velocities (N,2) m/s along ego x, y (NaN: unknown)."""

    centers: np.ndarray
    sizes: np.ndarray
    yaws: np.ndarray
    colors: np.ndarray
    labels: list[str]
    velocities: np.ndarray

    def __len__(self) -> int:
        return len(self.centers)

    def corners(self) -> np.ndarray:
        """(N,8,3) corners in the devkit's order."""
        return np.stack([geometry.box_corners(c, (s[1], s[0], s[2]), y) for c, s, y in zip(self.centers, self.sizes, self.yaws)]) \
            if len(self) else np.zeros((0, 8, 3))

    def arrows(self) -> Arrows:
        """The velocity arrows (one second of motion from each centre, in the box's colour) of the
        boxes whose velocity is known."""
        known = np.isfinite(self.velocities).all(axis=1)
        vec = np.zeros((int(known.sum()), 3), np.float32)
        vec[:, :2] = self.velocities[known]
        return Arrows(self.centers[known].astype(np.float32), vec, self.colors[known])


def box_set(boxes) -> BoxSet:
    """``Frame.boxes`` -> a BoxSet."""
    n = len(boxes)
    return BoxSet(
        centers=np.array([b.center for b in boxes], np.float64).reshape(n, 3),
        sizes=np.array([(b.size[1], b.size[0], b.size[2]) for b in boxes], np.float64).reshape(n, 3),
        yaws=np.array([b.yaw for b in boxes], np.float64),
        colors=np.array([box_color(b.category) for b in boxes], np.uint8).reshape(n, 3),
        labels=[box_label(b) for b in boxes],
        velocities=np.array([b.velocity for b in boxes], np.float64).reshape(n, 2),
    )


def wireframes(boxes: BoxSet, ego_to_cam: np.ndarray, K: np.ndarray, image_hw: tuple[int, int]) -> Lines2D:
    """The edges of the boxes one camera sees (module docstring), as image segments in their box's colour."""
    if not len(boxes):
        return Lines2D.empty()
    corners = boxes.corners()
    cam = geometry.transform_points(ego_to_cam, corners.reshape(-1, 3)).reshape(-1, 8, 3)
    h, w = image_hw
    segs, cols = [], []
    for b in range(len(boxes)):
        c = cam[b]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = geometry.pinhole(c, K)
        visible = (c[:, 2] > MIN_DEPTH) & (uv[:, 0] > 0) & (uv[:, 0] < w) & (uv[:, 1] > 0) & (uv[:, 1] < h)
        if not visible.any():
            continue
        a, e, kept = geometry.clip_segments(c[geometry.BOX_EDGES[:, 0]], c[geometry.BOX_EDGES[:, 1]], NEAR)
        pa, pe = geometry.pinhole(a[kept], K), geometry.pinhole(e[kept], K)
        segs.append(np.stack([pa, pe], axis=1))
        cols.append(np.broadcast_to(boxes.colors[b], (int(kept.sum()), 3)))
    if not segs:
        return Lines2D.empty()
    return Lines2D(np.concatenate(segs).astype(np.float32), np.concatenate(cols).astype(np.uint8))


def draw_wireframes(img: np.ndarray, lines: Lines2D, sx: float = 1.0, sy: float = 1.0, thickness: int = 1) -> None:
    """Image segments drawn over ``img`` (in place), their coordinates scaled by (sx, sy) for a resized
    picture, pixel centres kept (u' = (u + 0.5) sx - 0.5)."""
    for (p, q), c in zip(lines.segments.astype(np.float64), lines.colors):
        a = (int(round((p[0] + 0.5) * sx - 0.5)), int(round((p[1] + 0.5) * sy - 0.5)))
        b = (int(round((q[0] + 0.5) * sx - 0.5)), int(round((q[1] + 0.5) * sy - 0.5)))
        cv2.line(img, a, b, tuple(int(x) for x in c), thickness, cv2.LINE_AA)
