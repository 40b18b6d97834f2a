"""The ground truth checked against the sensors: per keyframe, the voxels each check flags.

Checks (docs/audit.md gives each one's definition, limits and thresholds):

- ``missing``: voxels labelled free that hold at least ``MIN_RETURNS`` LiDAR returns of the static world
  (the keyframe and its ``SWEEPS - 1`` previous sweeps, motion-compensated; returns inside moving boxes,
  each box moved back along its velocity to the return's time, removed). A scene without annotations has
  no boxes to remove moving objects by, so there the keyframe's own sweep alone counts.
- ``unsupported``: occupied voxels inside the observed region (mask_lidar or mask_camera) with no return
  of the scene's sweeps (every keyframe's, carried into this one's ego frame) and no box of this keyframe
  (grown by ``BOX_MARGIN``) within ``SUPPORT`` voxels.
- ``outside_box``: voxels of a movable class outside every box grown by ``BOX_MARGIN``.
- ``trail``: static-class voxels inside the volume a moving box swept over the scene's keyframes, less
  where the boxes are now (grown by ``BOX_MARGIN``) and less the box's bottom ``FLOOR`` (the ground).
- ``unobserved``: labels (not free) outside both masks.
- ``mask_camera``: voxels where mask_camera differs from Occ3D's camera visibility rule recomputed from
  the labels and the six cameras (``occmodel.data.visibility``).

The box checks need annotations: a scene without any box reports them as not available, never as zero.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from occmodel import geometry
from occmodel.classes import CLASS_INDEX, FREE
from occmodel.data import visibility
from occmodel.eval import audit_boxes as B
from occmodel.geometry import GRID_SHAPE

CHECKS = ("missing", "unsupported", "outside_box", "trail", "unobserved", "mask_camera")
BOX_CHECKS = ("outside_box", "trail")
NOT_AVAILABLE = "not available (no annotations)"

MIN_RETURNS = 2  # returns in a free voxel before it counts as missing: one noisy return is not a fault
SWEEPS = 5  # the keyframe and its 4 previous sweeps (a quarter second of a 20 Hz LiDAR)
MOVING_SPEED = 0.5  # m/s: a box faster than this is a moving object (its returns are not the static world)
MOVING_DISTANCE = 1.0  # m: an instance whose boxes over the scene lie further apart than this has moved
BOX_MARGIN = 0.4  # m: a box grown by one voxel on each side (a labelled voxel touches the box, its centre may not)
FLOOR = 0.3  # m: voxel centres this close above a box's bottom are the ground it stands on, not its trail
SUPPORT = 1  # voxels: a label is supported by a return or a box this close
# The ego vehicle's own body (ego frame, metres: x from the rear axle, y, z): its returns are not the world.
EGO_BODY = ((-1.0, 4.0), (-1.1, 1.1), (-1.0, 2.2))
MOVABLE = tuple(CLASS_INDEX[n] for n in ("bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
                                         "trailer", "truck"))
THRESHOLDS = {"min_returns": MIN_RETURNS, "sweeps": SWEEPS, "moving_speed_m_s": MOVING_SPEED,
              "moving_distance_m": MOVING_DISTANCE, "box_margin_m": BOX_MARGIN, "floor_m": FLOOR, "support_voxels": SUPPORT}

_MOVABLE = np.zeros(FREE + 1, bool)
_MOVABLE[list(MOVABLE)] = True


def unknown_check(name: str) -> str:
    return f"--check {name}: unknown check; expected one of {', '.join(CHECKS)}"


@dataclass
class Keyframe:
    """What the audit keeps of one keyframe while its scene is audited (no images).

    ``points``: (N,3) float32 static-world returns in this keyframe's ego frame (its sweep and the previous
    ones), ``sweep``: (N,) int16 which sweep each is from (0: the keyframe's); ``cameras``: (cam_to_ego at
    the LiDAR time, K, (H, W)) per camera, the poses Occ3D's camera mask is cast from."""

    sample_token: str
    scene_name: str
    index: int
    ego_to_global: np.ndarray
    gt: object  # occmodel.data.frame.OccupancyGT
    boxes: list
    cameras: list
    points: np.ndarray
    sweep: np.ndarray


@dataclass
class Flagged:
    """The voxels one check flagged on one keyframe: (N,3) int32 [x, y, z] indices (None once dropped to
    save memory: ``count`` stays); ``detail``: counts of the kinds a check tells apart (mask_camera: which
    way the mask is wrong)."""

    voxels: np.ndarray | None
    detail: dict = field(default_factory=dict)
    count: int = -1

    def __post_init__(self):
        if self.count < 0:
            self.count = len(self.voxels)


@dataclass
class KeyframeAudit:
    """One keyframe's checks: check -> Flagged, or None where the check is not available (no annotations)."""

    sample_token: str
    scene_name: str
    index: int
    results: dict

    def total(self) -> int:
        return sum(r.count for r in self.results.values() if r is not None)

    def counts_only(self) -> "KeyframeAudit":
        """The same audit without the voxel lists (what a ranking over many keyframes keeps)."""
        results = {k: None if r is None else Flagged(None, r.detail, r.count) for k, r in self.results.items()}
        return KeyframeAudit(self.sample_token, self.scene_name, self.index, results)


def _flagged(vol: np.ndarray, **detail) -> Flagged:
    return Flagged(np.argwhere(vol).astype(np.int32), detail)


def dilate(vol: np.ndarray, r: int) -> np.ndarray:
    """``vol`` grown by ``r`` voxels along every axis (a (2r+1)^3 cube: the three axes one after another)."""
    out = np.asarray(vol, bool)
    for axis in range(3):
        grown = out.copy()
        for s in range(1, r + 1):
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[axis], b[axis] = slice(s, None), slice(None, -s)
            grown[tuple(a)] |= out[tuple(b)]
            grown[tuple(b)] |= out[tuple(a)]
        out = grown
    return out


def _voxel_grid(xyz: np.ndarray) -> np.ndarray:
    """(200,200,16) int64 returns per voxel."""
    ijk, ok = geometry.points_to_voxels(xyz)
    flat = np.ravel_multi_index(ijk[ok].T, GRID_SHAPE)
    return np.bincount(flat, minlength=int(np.prod(GRID_SHAPE))).reshape(GRID_SHAPE)


def moving_returns(xyz: np.ndarray, time_lag: np.ndarray, boxes) -> np.ndarray:
    """(N,) bool: returns inside a moving box where that box was when the return was measured (its centre
    moved back by velocity x time lag), the box grown by ``BOX_MARGIN``."""
    out = np.zeros(len(xyz), bool)
    for b in boxes:
        v = np.asarray(b.velocity, np.float64)
        if not np.all(np.isfinite(v)) or np.hypot(*v) <= MOVING_SPEED:
            continue
        near = np.linalg.norm(xyz[:, :2] - b.center[:2], axis=1) <= np.hypot(*b.size[:2]) / 2 + BOX_MARGIN + np.hypot(*v) * time_lag
        if not near.any():
            continue
        at = xyz[near].copy()
        at[:, :2] += v[None, :] * time_lag[near, None]  # the return carried forward to the box's keyframe position
        out[np.flatnonzero(near)[B.inside(at, b.center, b.size, b.yaw, BOX_MARGIN)]] = True
    return out


def keyframe(frame, sweeps: int = SWEEPS) -> Keyframe:
    """What the audit needs of ``frame`` (a Frame with ground truth): its static-world returns, boxes, masks
    and camera poses."""
    ms = frame.multisweep(sweeps)
    lo, hi = np.array([a for a, _ in EGO_BODY]), np.array([b for _, b in EGO_BODY])
    ego = np.all((ms.xyz >= lo) & (ms.xyz <= hi), axis=1)
    keep = ~ego & ~moving_returns(ms.xyz, ms.time_lag, frame.boxes)
    to_ego = geometry.invert(frame.ego_to_global_lidar)
    cams = [(to_ego @ c.ego_to_global @ c.cam_to_ego, c.intrinsics, c.image_hw) for c in frame.cameras.values()]
    return Keyframe(frame.sample_token, frame.scene_name, frame.index, frame.ego_to_global_lidar, frame.gt, list(frame.boxes),
                    cams, ms.xyz[keep].astype(np.float32), ms.sweep[keep])


# --- the checks of one keyframe ----------------------------------------------------------------------
def missing(kf: Keyframe, annotated: bool) -> Flagged:
    pts = kf.points if annotated else kf.points[kf.sweep == 0]
    return _flagged((_voxel_grid(pts) >= MIN_RETURNS) & (kf.gt.semantics == FREE))


SCENE_CELL = 0.1  # m: the scene's returns are kept as one point per cell this size (a voxel is 0.4 m)


def scene_cloud(scene: list[Keyframe]) -> np.ndarray:
    """(M,3) float64 global points: every keyframe's static-world returns, one per ``SCENE_CELL`` cube
    (the cube's centre, at most 0.09 m from the returns it stands for): what ``unsupported`` looks for
    near a label, carried into each keyframe once instead of every keyframe's sweeps into every other."""
    cells = [np.unique(np.floor(geometry.transform_points(kf.ego_to_global, kf.points.astype(np.float64)) / SCENE_CELL)
                       .astype(np.int64), axis=0) for kf in scene]
    return (np.unique(np.concatenate(cells), axis=0) + 0.5) * SCENE_CELL


def scene_hits(kf: Keyframe, cloud: np.ndarray) -> np.ndarray:
    """(200,200,16) bool: voxels of ``kf``'s grid holding one of its own returns or a point of the scene's
    ``cloud`` (global)."""
    hits = np.zeros(GRID_SHAPE, bool)
    for xyz in (kf.points, geometry.transform_points(geometry.invert(kf.ego_to_global), cloud)):
        ijk, ok = geometry.points_to_voxels(xyz)
        hits[ijk[ok, 0], ijk[ok, 1], ijk[ok, 2]] = True
    return hits


def unsupported(kf: Keyframe, cloud: np.ndarray) -> Flagged:
    gt = kf.gt
    # a box supports what lies within its margin too: the returns there were taken out as the moving object's
    support = dilate(scene_hits(kf, cloud) | B.volume(kf.boxes, BOX_MARGIN), SUPPORT)
    observed = np.asarray(gt.mask_lidar, bool) | np.asarray(gt.mask_camera, bool)
    return _flagged((gt.semantics != FREE) & observed & ~support)


def outside_box(kf: Keyframe) -> Flagged:
    return _flagged(_MOVABLE[kf.gt.semantics] & ~B.volume(kf.boxes, BOX_MARGIN))


def _tracks(scene: list[Keyframe]) -> dict[str, list[tuple[Keyframe, object]]]:
    """instance token -> its boxes over the scene, in keyframe order."""
    tracks: dict[str, list] = {}
    for kf in scene:
        for b in kf.boxes:
            tracks.setdefault(b.instance_token, []).append((kf, b))
    return tracks


def _moved(track) -> bool:
    centres = np.array([(kf.ego_to_global @ np.append(b.center, 1.0))[:3] for kf, b in track])
    fast = any(np.all(np.isfinite(b.velocity)) and np.hypot(*b.velocity) > MOVING_SPEED for _, b in track)
    return fast or float(np.max(np.linalg.norm(centres - centres[0], axis=1))) > MOVING_DISTANCE


def trail(kf: Keyframe, scene: list[Keyframe]) -> Flagged:
    to_here = geometry.invert(kf.ego_to_global)
    path = np.zeros(GRID_SHAPE, bool)
    for track in _tracks(scene).values():
        if not _moved(track):
            continue
        here = []
        for other, b in track:
            c, yaw = B.carried(b.center, b.yaw, to_here @ other.ego_to_global)
            here.append((c, np.asarray(b.size, np.float64), yaw))
        path |= B.swept(here, FLOOR)
    sem = kf.gt.semantics
    static = (sem != FREE) & ~_MOVABLE[sem]
    return _flagged(path & ~B.volume(kf.boxes, BOX_MARGIN) & static)


def unobserved(kf: Keyframe) -> Flagged:
    gt = kf.gt
    return _flagged((gt.semantics != FREE) & ~np.asarray(gt.mask_lidar, bool) & ~np.asarray(gt.mask_camera, bool))


def mask_camera(kf: Keyframe) -> Flagged:
    stored = np.asarray(kf.gt.mask_camera, bool)
    rule = visibility.camera_mask(np.asarray(kf.gt.semantics) != FREE, kf.cameras).astype(bool)
    return _flagged(stored != rule, marked_not_visible=int(np.count_nonzero(stored & ~rule)),
                    visible_not_marked=int(np.count_nonzero(rule & ~stored)))


def audit_scene(scene: list[Keyframe], checks=CHECKS) -> list[KeyframeAudit]:
    """Every keyframe of one scene (all its keyframes with ground truth, in order) through ``checks``."""
    annotated = any(kf.boxes for kf in scene)
    cloud = scene_cloud(scene) if "unsupported" in checks else None
    out = []
    for kf in scene:
        results: dict = {}
        for name in checks:
            if name in BOX_CHECKS and not annotated:
                results[name] = None
            elif name == "missing":
                results[name] = missing(kf, annotated)
            elif name == "unsupported":
                results[name] = unsupported(kf, cloud)
            elif name == "trail":
                results[name] = trail(kf, scene)
            else:
                results[name] = {"outside_box": outside_box, "unobserved": unobserved, "mask_camera": mask_camera}[name](kf)
        out.append(KeyframeAudit(kf.sample_token, kf.scene_name, kf.index, results))
    return out
