"""Solid primitives the synthetic world is made of, stored as a struct of arrays so the ray caster
and the voxeliser can work on all of them with numpy.

Three kinds, each rotated only about the vertical axis (yaw), which keeps every test cheap and exact:
- BOX: oriented box; ``half`` = half extents along its local x, y, z;
- CYL: vertical cylinder; ``half`` = (radius, radius, half height);
- ELL: vertical-axis spheroid; ``half`` = (radius, radius, half height); yaw is irrelevant.
``center`` is the geometric centre. Object parts are built in an object frame (x forward, y left,
z up, origin on the ground) and placed with :func:`place`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX, CYL, ELL = 0, 1, 2


@dataclass
class Prims:
    kind: np.ndarray  # (N,) int8
    center: np.ndarray  # (N,3) float64
    half: np.ndarray  # (N,3) float64
    yaw: np.ndarray  # (N,) float64
    cls: np.ndarray  # (N,) uint8 class id (occmodel.classes)
    obj: np.ndarray  # (N,) int32 object instance id, >= 1 (0 is the ground)
    albedo: np.ndarray  # (N,3) float32 0..1
    tex: np.ndarray  # (N,) int8 texture code (materials.TEX_*)
    reflect: np.ndarray  # (N,) float32 LiDAR reflectivity 0..1

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def subset(self, sel) -> "Prims":
        return Prims(*(getattr(self, f)[sel] for f in _FIELDS))

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds (lo, hi), each (N,3)."""
        c, s = np.abs(np.cos(self.yaw)), np.abs(np.sin(self.yaw))
        box = self.kind == BOX
        ex = np.where(box, self.half[:, 0] * c + self.half[:, 1] * s, self.half[:, 0])
        ey = np.where(box, self.half[:, 0] * s + self.half[:, 1] * c, self.half[:, 1])
        ext = np.stack([ex, ey, self.half[:, 2]], axis=1)
        return self.center - ext, self.center + ext

    def corners(self) -> np.ndarray:
        """(N,8,3) corners of each primitive's oriented bounding box (world frame)."""
        sx = np.array([-1, 1, 1, -1, -1, 1, 1, -1], dtype=np.float64)
        sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], dtype=np.float64)
        sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1], dtype=np.float64)
        lx = sx[None] * self.half[:, 0:1]
        ly = sy[None] * self.half[:, 1:2]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = self.center[:, 0:1] + c * lx - s * ly
        y = self.center[:, 1:2] + s * lx + c * ly
        z = self.center[:, 2:3] + sz[None] * self.half[:, 2:3]
        return np.stack([x, y, z], axis=-1)


_FIELDS = ("kind", "center", "half", "yaw", "cls", "obj", "albedo", "tex", "reflect")


def empty() -> Prims:
    return Prims(
        np.zeros(0, np.int8),
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros(0),
        np.zeros(0, np.uint8),
        np.zeros(0, np.int32),
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.int8),
        np.zeros(0, np.float32),
    )


def concat(parts: list[Prims]) -> Prims:
    parts = [p for p in parts if len(p)]
    if not parts:
        return empty()
    return Prims(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


class PartList:
    """Accumulates the parts of one object in its own frame; :meth:`build` makes a Prims."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def box(self, x, y, z0, lx, ly, lz, cls, albedo, tex=0, reflect=None, yaw=0.0):
        """Box of size (lx,ly,lz) whose bottom face is centred at (x, y, z0)."""
        self.rows.append((BOX, (x, y, z0 + lz / 2), (lx / 2, ly / 2, lz / 2), yaw, cls, albedo, tex, reflect))
        return self

    def cyl(self, x, y, z0, r, h, cls, albedo, tex=0, reflect=None):
        self.rows.append((CYL, (x, y, z0 + h / 2), (r, r, h / 2), 0.0, cls, albedo, tex, reflect))
        return self

    def ell(self, x, y, zc, r, rz, cls, albedo, tex=0, reflect=None):
        self.rows.append((ELL, (x, y, zc), (r, r, rz), 0.0, cls, albedo, tex, reflect))
        return self

    def build(self, obj_id: int, default_reflect: np.ndarray) -> Prims:
        n = len(self.rows)
        if n == 0:
            return empty()
        kind = np.array([r[0] for r in self.rows], np.int8)
        cls = np.array([r[4] for r in self.rows], np.uint8)
        refl = np.array(
            [default_reflect[r[4]] if r[7] is None else r[7] for r in self.rows], np.float32
        )
        return Prims(
            kind,
            np.array([r[1] for r in self.rows], np.float64),
            np.array([r[2] for r in self.rows], np.float64),
            np.array([r[3] for r in self.rows], np.float64),
            cls,
            np.full(n, obj_id, np.int32),
            np.array([r[5] for r in self.rows], np.float32).reshape(n, 3),
            np.array([r[6] for r in self.rows], np.int8),
            refl,
        )


def place(local: Prims, x: float, y: float, yaw: float) -> Prims:
    """Object-frame parts -> world frame, the object origin at (x, y, 0) heading ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    ctr = local.center.copy()
    ctr[:, 0] = x + c * local.center[:, 0] - s * local.center[:, 1]
    ctr[:, 1] = y + s * local.center[:, 0] + c * local.center[:, 1]
    out = Prims(*(getattr(local, f) for f in _FIELDS))
    out.center = ctr
    out.yaw = local.yaw + yaw
    return out
