"""Boxes in the rendered pictures: box wireframes over a 3D panel (its virtual camera) and box footprints
with velocity arrows over a BEV panel (its orthographic camera). The camera panels' wireframes are the
viewer's (``occviz.layers.boxes.draw_wireframes``)."""

from __future__ import annotations

import cv2
import numpy as np

from occmodel import geometry
from occviz.layers.boxes import BoxSet
from occviz.sinks.render.camera import Camera

NEAR = 0.1  # metres: edges are cut at this depth in front of a panel's camera


def _line(img: np.ndarray, p, q, color, thickness: int) -> None:
    cv2.line(img, (int(round(p[0])), int(round(p[1]))), (int(round(q[0])), int(round(q[1]))),
             tuple(int(c) for c in color), thickness, cv2.LINE_AA)


def draw_boxes_3d(view: np.ndarray, boxes: BoxSet, camera: Camera, thickness: int = 1) -> None:
    """The boxes' edges seen by a perspective panel camera, over the panel ``view`` (in place)."""
    if not len(boxes):
        return
    corners = boxes.corners()
    R, t = camera.ego_from_camera[:3, :3], camera.ego_from_camera[:3, 3]
    cam = (corners.reshape(-1, 3) - t) @ R
    cam = cam.reshape(-1, 8, 3)
    a, b = cam[:, geometry.BOX_EDGES[:, 0]].reshape(-1, 3), cam[:, geometry.BOX_EDGES[:, 1]].reshape(-1, 3)
    a, b, kept = geometry.clip_segments(a, b, NEAR)
    colors = np.repeat(boxes.colors, len(geometry.BOX_EDGES), axis=0)[kept]
    pa, pb = geometry.pinhole(a[kept], camera.K), geometry.pinhole(b[kept], camera.K)
    for p, q, c in zip(pa, pb, colors):
        _line(view, p, q, c, thickness)


def draw_footprints(view: np.ndarray, boxes: BoxSet, camera: Camera, thickness: int = 1) -> None:
    """The boxes' footprints (their bottom faces) on a BEV panel's orthographic camera, with the velocity
    arrows, over the panel ``view`` (in place)."""
    if not len(boxes):
        return
    bottom = boxes.corners()[:, [2, 3, 7, 6]]  # the devkit's bottom corners, in order around the face
    uv, _ = camera.project(bottom.reshape(-1, 3))
    for quad, c in zip(uv.reshape(-1, 4, 2), boxes.colors):
        cv2.polylines(view, [np.rint(quad).astype(np.int32)], True, tuple(int(x) for x in c), thickness, cv2.LINE_AA)
    arrows = boxes.arrows()
    if len(arrows):
        o, _ = camera.project(arrows.origins)
        e, _ = camera.project(arrows.origins + arrows.vectors)
        for p, q, c in zip(o, e, arrows.colors):
            cv2.arrowedLine(view, (int(round(p[0])), int(round(p[1]))), (int(round(q[0])), int(round(q[1]))),
                            tuple(int(x) for x in c), thickness, cv2.LINE_AA, tipLength=0.25)
