"""Drawing one frame's layers into a Viser scene, keeping exactly one node per shown layer.

Every layer has a fixed node name (``occviz.layers.names.node_name``: ``/occ/<layer>`` (voxel and ray
points layers), ``/lidar``, one
frustum per camera: ``/cam_front``, ``/cam_front_left``, ...). Drawing a layer again
under the same name makes Viser replace the node, so frame changes never accumulate nodes;
``LayerNodes`` remembers what each node currently shows so that unchanged layers are not re-sent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable

import numpy as np
import trimesh

from occmodel import geometry
from occmodel.data.frame import FRONT
from occviz.layers.boxes import BoxSet
from occviz.layers.frame import CameraLayers, FrameLayers, Points, Voxels
from occviz.layers.shapes import Arrows
from occviz.layers.names import camera_node, node_name  # noqa: F401 (camera_node: importable from here)

# Voxel boxes are shrunk a little so neighbouring voxels keep a visible seam: a solid wall of
# same-coloured boxes otherwise reads as one slab.
SEAM = 0.92


def box_mesh(size) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of one box of edge lengths ``size`` (metres, times ``SEAM``), centred on the
    origin: trimesh's box, 8 corners and 12 outward-facing triangles."""
    box = trimesh.creation.box(extents=np.broadcast_to(np.asarray(size, np.float64), (3,)) * SEAM)
    return np.ascontiguousarray(box.vertices, np.float32), np.ascontiguousarray(box.faces, np.uint32)


def add_voxels(scene, name: str, v: Voxels):
    """One batched mesh: an instanced box per voxel."""
    vertices, faces = box_mesh(v.size)
    n = len(v)
    return scene.add_batched_meshes_simple(
        name,
        vertices,
        faces,
        batched_wxyzs=np.broadcast_to(np.array([1, 0, 0, 0], np.float32), (n, 4)).copy(),
        batched_positions=v.centers(),
        batched_colors=np.ascontiguousarray(v.colors, np.uint8),
        lod="off",  # 12 triangles per box: nothing to simplify
        cast_shadow=False,
        receive_shadow=False,
        flat_shading=True,
    )


def add_lidar(scene, name: str, layers: FrameLayers):
    return scene.add_point_cloud(name, layers.lidar_3d.positions, layers.lidar_3d.colors, point_size=0.06, point_shape="circle")


def add_points(scene, name: str, points: Points, point_size: float = 0.15):
    """A 3D points layer (``rays/<outcome>``: ray hit points in their outcome's colour)."""
    return scene.add_point_cloud(name, np.ascontiguousarray(points.positions, np.float32), np.ascontiguousarray(points.colors, np.uint8),
                                 point_size=point_size, point_shape="circle")


def _segments(scene, name: str, a: np.ndarray, b: np.ndarray, colors: np.ndarray, pixels: float):
    """Segments a[i]-b[i] (N,3), ``pixels`` wide on screen whatever the zoom."""
    pts = np.ascontiguousarray(np.stack([a, b], axis=1), np.float32)  # (N, 2, 3)
    cols = np.ascontiguousarray(np.repeat(np.asarray(colors, np.uint8)[:, None], 2, axis=1))
    return scene.add_line_segments(name, pts, cols, thickness=pixels, thickness_units="screen")


def add_boxes(scene, name: str, boxes: BoxSet):
    """The boxes' 12 edges each and their velocity arrows (a line from the centre), one line-segment node."""
    from occmodel.geometry import BOX_EDGES

    corners = boxes.corners()
    a, b = corners[:, BOX_EDGES[:, 0]].reshape(-1, 3), corners[:, BOX_EDGES[:, 1]].reshape(-1, 3)
    colors = np.repeat(boxes.colors, len(BOX_EDGES), axis=0)
    v = boxes.arrows()
    a, b = np.concatenate([a, v.origins]), np.concatenate([b, v.origins + v.vectors])
    return _segments(scene, name, a, b, np.concatenate([colors, v.colors]), pixels=2.0)


def add_arrows(scene, name: str, arrows: Arrows):
    """Flow arrows as segments from each voxel centre, in their speed colours."""
    return _segments(scene, name, arrows.origins, arrows.origins + arrows.vectors, arrows.colors, pixels=1.5)


def add_camera(scene, name: str, cam: CameraLayers, image: np.ndarray, scale: float = 2.0):
    """One camera's frustum at its pose in the ego frame, with ``image`` on its far plane.

    nuScenes cameras are x right, y down, z forward, the convention Viser's frustums use."""
    K = cam.intrinsics
    # The intrinsics are for the original resolution (image_hw); the shown image may be smaller.
    h, w = cam.image_hw
    fov = 2.0 * float(np.arctan2(h / 2.0, K[1, 1]))
    T = cam.cam_to_ego
    return scene.add_camera_frustum(
        name, fov=fov, aspect=w / h, scale=scale, image=image, format="jpeg", jpeg_quality=80,
        wxyz=geometry.matrix_to_quat(T[:3, :3]), position=T[:3, 3], color=(255, 200, 0) if cam.channel == FRONT else (200, 200, 200),
    )


@dataclass
class _Shown:
    key: Hashable  # what the node holds: (frame index, filters) -- same key, same content
    handle: object


class LayerNodes:
    """The scene nodes of the shown layers and what each holds.

    ``show(layer, key, draw)`` draws the layer unless its node already holds ``key``;
    ``hide(layer, frame_key)`` hides a node that still shows the current frame (re-showing it is then
    free) and removes one from another frame (stale data never lingers, hidden or not)."""

    def __init__(self, scene):
        self.scene = scene
        self._shown: dict[str, _Shown] = {}

    def show(self, layer: str, key: Hashable, draw) -> bool:
        """Make ``layer`` visible with content ``key``; ``draw(scene, node_name)`` returns a handle or
        None (nothing to draw, e.g. an empty voxel set). Returns True when something was sent."""
        cur = self._shown.get(layer)
        if cur is not None and cur.key == key:
            if cur.handle is not None:
                cur.handle.visible = True
            return False
        handle = draw(self.scene, node_name(layer))
        if handle is None:
            self._remove(layer)
        self._shown[layer] = _Shown(key, handle)
        return True

    def hide(self, layer: str, frame_key: Hashable) -> None:
        cur = self._shown.get(layer)
        if cur is None:
            return
        if cur.handle is not None and cur.key[0] == frame_key:
            cur.handle.visible = False
        else:
            self._remove(layer)
            del self._shown[layer]

    def _remove(self, layer: str) -> None:
        cur = self._shown.get(layer)
        if cur is not None and cur.handle is not None:
            cur.handle.remove()
            cur.handle = None

    def drop(self, layer: str) -> None:
        """Forget a layer entirely (the current frame does not have it)."""
        self._remove(layer)
        self._shown.pop(layer, None)

    def names(self) -> set[str]:
        return {node_name(k) for k, v in self._shown.items() if v.handle is not None}
