"""RayIoU, SparseOcc's ray-based occupancy metric (loaders/ray_metrics.py, loaders/ego_pose_dataset.py
and its ``dvr`` ray-casting kernel), in torch: the same code runs on CPU and CUDA tensors.

Protocol:

- **Directions** (:func:`ray_directions`): pitches -(pi/2 - atan(k)) for k = 1..10, then the last
  step added again while the last pitch is below 0.21 rad (39 pitches); azimuths 0..359 degrees in
  1-degree steps; 14,040 unit vectors, pitch-major.
- **Origins** (:func:`keyframe_origins`): the LiDAR position of every keyframe of the scene, in this
  keyframe's ego frame; those with |x| < 39 m and |y| < 39 m kept; more than 8 thinned to the 8 at
  ``round(linspace(0, n - 1, 8))``. Rays are origin-major: ray ``t * 14040 + j`` leaves origin t.
- **Casting** (:func:`cast`): Amanatides-Woo traversal in voxel units from the voxel holding the
  origin (``int()`` of its grid coordinate, as the kernel takes it). The first voxel whose label is
  not free gives the ray's label and depth, the distance at which the ray leaves that voxel. A ray
  that leaves the grid without a hit gets the label of the last voxel inside (free, necessarily) and
  the distance at which it left. On a tie between next boundaries the kernel steps x only when x's is
  strictly nearest, else y when y's is strictly nearer than z's, else z. A ray that never enters the
  grid (its origin outside it, pointing away) keeps the kernel's initial values: depth -0.4 m (-1
  voxel) and the label of voxel (0, 0, 0). Endpoints are rounded to float32 before the direction is
  formed, as the kernel receives them.
- **Scoring** (:class:`RayIoU`): rays whose ground-truth label is free are dropped. For each class
  c below the label set's free id (``occmodel.data.labelsets``: Occ3D 0..16, OpenOcc v2 0..15) and
  threshold t of 1, 2, 4 m: GT_c = kept rays with ground-truth label c, PRED_c = kept
  rays with predicted label c, TP_c = kept rays with both labels c and |depth_pred - depth_gt| < t;
  counts are summed over all frames; IoU = TP / (GT + PRED - TP). RayIoU@t is the mean over the
  classes whose GT + PRED is not 0 (0/0 classes are skipped, numpy.nanmean in the reference), and
  RayIoU the mean of the three. ``mask_camera`` is not used. Where the label set has flow,
  :func:`score_frame` also sums mAVE's flow errors over the true positives at 2 m
  (``occmodel.eval.occscore``).

Engines: on a CPU :func:`cast` runs :mod:`occmodel.eval.ray_kernel` (numba): one ray after another,
voxel by voxel, each stopping at its first surface, the distances computed as below. Where numba is
missing, and on CUDA, the torch cast runs; both give the same labels and depths bit for bit.
:func:`reference_path` runs RayIoU as it was before the compiled cast (torch, and each keyframe's origins
found by walking its scene again), the benchmark's same-run baseline.

How the torch cast is fast without a compiled kernel: all rays advance together, one torch operation
per step for every ray still going. Each step jumps across the largest box around the current voxel
that a capped Chebyshev distance transform of the occupancy proves empty, leaving it where the ray
does (a box of one voxel is exactly the kernel's single step, tie rule included). Near surfaces the
rays step voxel by voxel; through empty space they cross up to 2 * (JUMP_MAX - 1) + 1 voxels at once.
Beside the cube each step also tries a one-layer slab (x-y distance transform within the voxel's own
z layer, capped at SLAB_MAX) and takes whichever box the ray leaves later: rays skimming the ground
then cross a layer per step instead of shrinking cubes. ``cast(..., rays=...)`` casts only some rays
(:func:`score_prediction` casts a prediction only where scoring keeps the ray).
Hit voxels and depths equal the per-voxel traversal's (:func:`cast_per_ray`), up to the rounding of
a ray passing within ~1e-12 voxels of a voxel edge at the end of a jump. Rays whose origin lies
outside the grid take single steps throughout, like the kernel.
"""

from __future__ import annotations

import functools
import math
import weakref
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from occmodel.classes import FREE
from occmodel.data.keyframes import scene_items
from occmodel.data.labelsets import OCC3D, LabelSet
from occmodel.eval.occscore import MAVE_THRESHOLD, flow_counts
from occmodel.geometry import GRID_MIN, GRID_SHAPE, VOXEL_SIZE, invert

THRESHOLDS: tuple[float, ...] = (1.0, 2.0, 4.0)
ORIGIN_LIMIT = 39.0  # metres: origins with |x| or |y| at or beyond this are dropped
MAX_ORIGINS = 8
MAX_STEPS = 1000  # the kernel's cap on traversal steps per ray
JUMP_MAX = 8  # cap of the distance transform: jumps cross at most 2 * JUMP_MAX - 1 voxels
SLAB_MAX = 16  # cap of the one-layer (x-y) distance transform


# --- directions and origins -------------------------------------------------------------------
def pitch_angles() -> np.ndarray:
    """The 39 pitch angles (radians, ascending) of the protocol's rays."""
    p = [-(math.pi / 2 - math.atan(k)) for k in range(1, 11)]
    while p[-1] < 0.21:
        p.append(p[-1] + (p[-1] - p[-2]))
    return np.array(p)


def ray_directions() -> np.ndarray:
    """(14040, 3) float32 unit vectors, pitch-major, azimuth 0..359 degrees within each pitch."""
    return _directions().copy()


@functools.lru_cache(maxsize=1)
def _directions() -> np.ndarray:  # computed once: every frame scored asks for them
    p = pitch_angles()[:, None]
    a = np.deg2rad(np.arange(0, 360, 1))[None, :]
    xyz = np.stack([np.cos(p) * np.cos(a), np.cos(p) * np.sin(a), np.sin(p) + 0 * a], -1)
    return xyz.reshape(-1, 3).astype(np.float32)


def keyframe_origins(lidar_positions: np.ndarray, ego_to_global: np.ndarray) -> np.ndarray:
    """Ray origins of one keyframe: ``lidar_positions`` (N, 3) the global LiDAR position of each
    keyframe of its scene in time order (itself included), ``ego_to_global`` (4, 4) this keyframe's
    ego pose (at its LiDAR timestamp) -> (<= 8, 3) float64 positions in its ego frame."""
    pos = np.asarray(lidar_positions, dtype=np.float64).reshape(-1, 3)
    g2e = invert(np.asarray(ego_to_global, dtype=np.float64))
    local = pos @ g2e[:3, :3].T + g2e[:3, 3]
    kept = local[(np.abs(local[:, 0]) < ORIGIN_LIMIT) & (np.abs(local[:, 1]) < ORIGIN_LIMIT)]
    if len(kept) > MAX_ORIGINS:
        kept = kept[np.round(np.linspace(0, len(kept) - 1, MAX_ORIGINS)).astype(np.int64)]
    return kept


def _scene_poses(dataset, scene_token: str) -> tuple[list[str], np.ndarray, list[np.ndarray]]:
    """A scene's keyframe tokens, their global LiDAR positions (ego pose @ LiDAR calibration
    translation) and their ego poses, in time order."""
    tokens = [it.sample_token for it in scene_items(dataset, scene_token)]
    poses = [dataset.lidar_pose(tok) for tok in tokens]
    positions = np.array([e2g[:3, :3] @ l2e[:3, 3] + e2g[:3, 3] for e2g, l2e in poses])
    return tokens, positions, [e2g for e2g, _ in poses]


def scene_origins(dataset, scene_token: str) -> dict[str, np.ndarray]:
    """sample token -> :func:`keyframe_origins` for every keyframe of a scene, its poses read once."""
    tokens, positions, e2g = _scene_poses(dataset, scene_token)
    return {tok: keyframe_origins(positions, pose) for tok, pose in zip(tokens, e2g)}


# dataset -> scene token -> sample token -> origins: a scene's origins are found once, not once per keyframe
_SCENE_ORIGINS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_PER_KEYFRAME = [False]  # the baseline's way (reference_path): each keyframe walks its scene again


def dataset_origins(dataset, sample_token: str) -> np.ndarray:
    """:func:`keyframe_origins` of a keyframe of a :class:`occmodel.data.nuscenes.NuScenes`: its
    scene's keyframes' LiDAR positions (ego pose @ LiDAR calibration translation). The scene's
    origins are computed on its first keyframe and kept while the dataset lives."""
    scene, _ = dataset.resolve(sample_token)
    if _PER_KEYFRAME[0]:
        _, positions, _ = _scene_poses(dataset, scene.token)
        return keyframe_origins(positions, dataset.lidar_pose(sample_token)[0])
    scenes = _SCENE_ORIGINS.setdefault(dataset, {})
    if scene.token not in scenes:
        scenes[scene.token] = scene_origins(dataset, scene.token)
    return scenes[scene.token][sample_token]


# --- casting ----------------------------------------------------------------------------------
def _as_tensor(x, dtype=None, device=None) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = np.ascontiguousarray(x)
        x = torch.from_numpy(x if x.flags.writeable else x.copy())  # torch warns on read-only memory
    t = x
    return t.to(device=device if device is not None else t.device, dtype=dtype or t.dtype)


def _rays(origins: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins and unit directions in voxel units, float64, as the kernel receives them: origin and
    endpoint (origin + direction) rounded to float32 grid coordinates, the direction their difference."""
    o, d = _ray_parts(origins, directions)
    return o[:, None].expand(-1, len(directions), 3).reshape(-1, 3), d


def _ray_parts(origins: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_rays` as (T, 3) origins, one per origin, and (T*D, 3) directions."""
    off = torch.as_tensor(GRID_MIN, dtype=torch.float64, device=origins.device)
    o = ((origins.double() - off) / VOXEL_SIZE).float().double()  # (T, 3)
    e = ((origins.double()[:, None] + directions.double()[None]) - off) / VOXEL_SIZE  # (T, D, 3)
    r = e.float().double() - o[:, None]
    d = r / torch.linalg.vector_norm(r, dim=-1, keepdim=True)
    return o, d.reshape(-1, 3)


def empty_radius(occupied: torch.Tensor, cap: int = JUMP_MAX, axes=(0, 1, 2), start: torch.Tensor | None = None) -> torch.Tensor:
    """(X, Y, Z) uint8: 0 on occupied voxels, else the Chebyshev distance (over ``axes``) to the
    nearest occupied voxel, capped at ``cap``: every voxel w with max|w - v| < radius[v] over
    ``axes`` (and w = v along the other axes) is empty. Separable: one min-max pass per axis.
    ``start``: an already capped field over other axes to extend (``occupied`` then unused)."""
    if start is None:
        f = torch.full(occupied.shape, cap, dtype=torch.uint8, device=occupied.device)
        f.masked_fill_(occupied, 0)
    else:
        f = start.clamp(max=cap)
    for axis in axes:
        n = f.shape[axis]
        g = f.clone()
        for s in range(1, min(cap, n)):
            near = g.narrow(axis, s, n - s)
            torch.minimum(near, f.narrow(axis, 0, n - s).clamp(min=s), out=near)
            near = g.narrow(axis, 0, n - s)
            torch.minimum(near, f.narrow(axis, s, n - s).clamp(min=s), out=near)
        f = g
    return f


def _padded(field: torch.Tensor, pad: int) -> torch.Tensor:
    """An (X, Y, Z) uint8 field padded by ``pad`` voxels of 255 ("outside"), flat in (z, y, x) order."""
    code = torch.full([n + 2 * pad for n in field.shape], 255, dtype=torch.uint8, device=field.device)
    code[pad:-pad, pad:-pad, pad:-pad] = field
    return code.permute(2, 1, 0).reshape(-1)


PASSES = [0, 0, 0]  # passes, ray-passes (working set summed over passes) and rays of the last cast(): diagnostics


ENGINES: tuple[str, ...] = ("auto", "compiled", "torch")


def cast(labels, origins, directions, free: int = FREE, jump: int = JUMP_MAX, rays=None,
         slab: int = SLAB_MAX, index: bool = False, engine: str | None = None) -> tuple[torch.Tensor, ...]:
    """Cast every direction from every origin through a label volume.

    ``labels`` (200, 200, 16) class ids indexed [x, y, z]; ``origins`` (T, 3) metres in the ego
    frame; ``directions`` (D, 3) unit vectors. Returns (labels (T*D,) uint8, depths (T*D,) float32
    metres), origin-major, on ``labels``' device. ``rays``: only these rays (int indices into the
    T*D origin-major rays, or a (T*D,) bool mask), results in that order. ``engine``: ``compiled``
    (:mod:`occmodel.eval.ray_kernel`, one ray after another, CPU), ``torch`` (every ray at once,
    the jumps below; CPU or CUDA) or ``auto`` (None: :func:`default_engine`), the same results.
    With ``torch``, ``jump=1`` steps voxel by voxel everywhere (slower, same result); ``slab=1`` turns
    the one-layer boxes off.
    ``index``: also (T*D,) int64, the flat [x, y, z] index (x * 3200 + y * 16 + z) of the voxel that
    gave each ray its label (the kernel's ``coord_index``, where per-voxel values such as flow are read;
    unspecified for rays that hit nothing, whose label is free)."""
    lab = _as_tensor(labels)
    dev = lab.device
    lab = lab.to(torch.uint8)
    if tuple(lab.shape) != GRID_SHAPE:
        raise ValueError(f"labels have shape {tuple(lab.shape)}, expected {GRID_SHAPE}")
    jump = max(1, int(jump))
    slab = max(1, int(slab)) if jump > 1 else 1
    dirs = _as_tensor(directions, torch.float64, dev).reshape(-1, 3)
    o, d = _ray_parts(_as_tensor(origins, torch.float64, dev).reshape(-1, 3), dirs)
    sel = None
    if rays is not None:
        sel = _as_tensor(rays, device=dev).reshape(-1)
        if sel.dtype == torch.bool:
            if sel.numel() != d.shape[0]:
                raise ValueError(f"ray mask has {sel.numel()} entries, expected {d.shape[0]}")
            sel = sel.nonzero()[:, 0]
        sel = sel.long()
    if _engine(engine, dev) == "compiled":  # it picks each ray's origin and direction itself
        out = _cast_compiled(lab, o, d, sel, len(dirs), free)
        return out if index else out[:2]
    o = o[:, None].expand(-1, len(dirs), 3).reshape(-1, 3)
    if sel is not None:
        o, d = o[sel], d[sel]
    # Columns are kept in (z, y, x) order from here on: argmin's first-minimum rule then is the
    # kernel's tie rule (z before y before x when next boundaries are equal).
    o, d = o.flip(1).contiguous(), d.flip(1).contiguous()
    shape = GRID_SHAPE[::-1]
    n_rays = o.shape[0]
    f64 = dict(dtype=torch.float64, device=dev)
    size = torch.tensor(shape, **f64)
    flat_lab = lab.permute(2, 1, 0).reshape(-1)
    out_lab = flat_lab[0].expand(n_rays).clone()  # the kernel's values for a ray that never enters
    out_d = torch.full((n_rays,), -1.0, **f64)
    out_i = torch.zeros(n_rays, dtype=torch.int64, device=dev)  # (z, y, x)-flat until the end
    PASSES[:] = [0, 0, n_rays]
    if n_rays == 0:
        return (out_lab, out_d.float(), out_i) if index else (out_lab, out_d.float())
    # empty radii, padded by `pad` voxels of "outside" (255) so that any voxel a jump reaches can be
    # looked up: cubes (all axes) and one-layer slabs (x and y only)
    pad = max(jump, slab)
    occ = lab != free
    if slab >= jump:
        flat_r = empty_radius(occ, slab, axes=(0, 1))
        code, scode = _padded(empty_radius(occ, jump, axes=(2,), start=flat_r), pad), _padded(flat_r, pad)
    else:
        code = _padded(empty_radius(occ, jump), pad)
        scode = _padded(empty_radius(occ, slab, axes=(0, 1)), pad) if slab > 1 else None
    pshape = [n + 2 * pad for n in shape]
    strides = torch.tensor([pshape[1] * pshape[2], pshape[2], 1], **f64)
    lo = torch.full((3,), -pad, **f64).expand(n_rays, 3)
    hi = (size + (pad - 1)).expand(n_rays, 3)
    offset = float(pad * (pshape[1] * pshape[2] + pshape[2] + 1))
    lab_strides = torch.tensor([shape[1] * shape[2], shape[2], 1], **f64)
    zero_d = d == 0
    step = torch.where(d >= 0, 1.0, -1.0).to(torch.float64)
    pos = (step > 0).to(torch.float64)
    flat_axes = torch.tensor([0.0, 1.0, 1.0], **f64)  # a slab spans y and x, not z
    # Distances to boundaries are (b - o) / d, as the kernel computes its first ones: rays symmetric
    # about an axis then tie exactly where the kernel's do. An axis the ray does not move along has
    # d = +0.0 and b - o > 0 (b is above trunc(o)), so its distance is +inf.
    t_grid = torch.where(zero_d, math.inf, (pos * size - o) / d).amin(1)  # where each ray leaves the grid
    v = torch.trunc(o)
    exact = ((o >= 0) & (o < size)).all(1)
    all_exact = bool(exact.all())
    # rays from outside the grid (or from the sliver that int() truncation maps onto its first layer)
    # take single steps, as the kernel does, until they enter or cannot any more
    hcap = torch.where(exact, math.inf, 0.0)[:, None].to(torch.float64) if not all_exact else None
    idx = torch.arange(n_rays, device=dev)
    was = exact.clone()
    alive = torch.ones(n_rays, dtype=torch.bool, device=dev)
    n_dead = 0
    axes = torch.arange(3, device=dev)
    for it in range(MAX_STEPS + 1):
        PASSES[0] = it + 1
        PASSES[1] += len(v)
        # finished rays keep moving until the next compaction; their lookups are clamped to the volume
        flat = (torch.mv(torch.clamp(v, lo[: len(v)], hi[: len(v)]), strides) + offset).long()
        kc = code[flat]
        inside = kc != 255
        hit = kc == 0
        h = torch.where(inside, kc.to(torch.float64) - 1, 0.0).clamp_(min=0)[:, None]
        if not all_exact:
            h = torch.minimum(h, hcap)
        base = v + pos
        t = (torch.addcmul(base, step, h) - o) / d  # leaving the box v +- h
        t_next, ax = t.min(1)
        if scode is not None:
            ks = torch.where(inside, scode[flat].to(torch.float64) - 1, 0.0).clamp_(min=0)[:, None] * flat_axes
            if not all_exact:
                ks = torch.minimum(ks, hcap)
            ts = (torch.addcmul(base, step, ks) - o) / d  # leaving the slab
            ts_next, ax_s = ts.min(1)
            use = ts_next > t_next
            t_next = torch.where(use, ts_next, t_next)
            ax = torch.where(use, ax_s, ax)
            h = torch.where(use[:, None], ks, h)
        left = ~inside if all_exact else ~inside & was
        fin = hit | left
        if not all_exact:
            fin |= ~inside & ~was & (((v < 0) & (step < 0)) | ((v >= size) & (step > 0))).any(1)
            if it == MAX_STEPS:
                fin[:] = True
        fin &= alive
        f = fin.nonzero()[:, 0]
        if len(f):
            fh = hit[f]
            flat = torch.mv(v[f].clamp(min=0), lab_strides).long().clamp_(max=flat_lab.numel() - 1)
            out_lab[idx[f]] = torch.where(fh, flat_lab[flat], torch.where(left[f], free, flat_lab[0]))
            out_d[idx[f]] = torch.where(fh, t_next[f], torch.where(left[f], t_grid[f], -1.0))
            if index:
                out_i[idx[f]] = flat
            alive[f] = False
            n_dead += len(f)
            if n_dead == len(idx):
                break
            if n_dead * 4 >= len(idx):  # compact
                keep = alive.nonzero()[:, 0]
                idx, v, o, d, zero_d, step, pos, t_grid, h, t_next, ax, alive = (
                    x[keep] for x in (idx, v, o, d, zero_d, step, pos, t_grid, h, t_next, ax, alive))
                if not all_exact:
                    hcap, was, inside, exact = hcap[keep], was[keep], inside[keep], exact[keep]
                n_dead = 0
        if not all_exact:
            was = was | inside
        # advance: the exit axis moves past the box, the others to where the ray then is (a one-voxel box: unchanged)
        # Another axis' boundary B crossed at the same distance counts as crossed when the kernel's tie
        # rule steps that axis first (z before y before x), its distance computed as the kernel's are.
        at = torch.addcmul(o, d, t_next[:, None])
        b = torch.round(at)
        tb = (b - o) / d
        crossed = (tb < t_next[:, None]) | ((tb == t_next[:, None]) & (axes < ax[:, None]))
        p = b - (crossed != (step > 0)).to(torch.float64)
        p = torch.minimum(torch.maximum(torch.where(zero_d, v, p), v - h), v + h)
        v = torch.where(axes == ax[:, None], torch.addcmul(v, step, h + 1), p)
    if index:
        nx, ny, nz = GRID_SHAPE
        out_i = (out_i % nx) * (ny * nz) + ((out_i // nx) % ny) * nz + out_i // (nx * ny)
        return out_lab, (out_d * VOXEL_SIZE).float(), out_i
    return out_lab, (out_d * VOXEL_SIZE).float()


_ENGINE = ["auto"]  # what engine=None means: set_engine()


def set_engine(engine: str) -> str:
    """Make ``engine`` what :func:`cast` uses when not told (the benchmark's baseline runs ``torch``);
    returns the one it replaces."""
    if engine not in ENGINES:
        raise ValueError(f"cast engine {engine!r}: expected one of {', '.join(ENGINES)}")
    before, _ENGINE[0] = _ENGINE[0], engine
    return before


@contextmanager
def reference_path():
    """Within: RayIoU the way it was computed before the compiled cast, the baseline ``occmodel bench
    scoring`` times in the same run: the torch cast, and each keyframe's origins found by walking its
    scene's keyframes again (twice per frame scored). The same results, slower."""
    before, _PER_KEYFRAME[0] = _PER_KEYFRAME[0], True
    engine = set_engine("torch")
    try:
        yield
    finally:
        _PER_KEYFRAME[0] = before
        set_engine(engine)


def default_engine(device: torch.device | str = "cpu") -> str:
    """``compiled`` for a CPU volume when numba is installed, else ``torch``."""
    from occmodel.eval import ray_kernel

    return "compiled" if torch.device(device).type == "cpu" and ray_kernel.AVAILABLE else "torch"


def _engine(engine: str | None, device: torch.device) -> str:
    engine = _ENGINE[0] if engine is None else engine
    if engine not in ENGINES:
        raise ValueError(f"cast engine {engine!r}: expected one of {', '.join(ENGINES)}")
    if engine == "auto":
        return default_engine(device)
    if engine == "compiled":
        from occmodel.eval import ray_kernel

        if not ray_kernel.AVAILABLE:
            raise ValueError("cast engine 'compiled' needs numba: pip install numba, or use engine 'torch'")
        if device.type != "cpu":
            raise ValueError(f"cast engine 'compiled' runs on the CPU; the labels are on {device}: use engine 'torch'")
    return engine


def _cast_compiled(lab: torch.Tensor, o: torch.Tensor, d: torch.Tensor, sel: torch.Tensor | None, n_dirs: int,
                   free: int) -> tuple[torch.Tensor, ...]:
    from occmodel.eval import ray_kernel

    rays = np.arange(d.shape[0]) if sel is None else sel.numpy()
    PASSES[:] = [0, 0, len(rays)]
    out_lab, out_t, out_i = ray_kernel.traverse(lab.numpy(), o.numpy(), d.numpy(), rays, n_dirs, free, MAX_STEPS)
    return torch.from_numpy(out_lab), torch.from_numpy(out_t * VOXEL_SIZE).float(), torch.from_numpy(out_i)


def cast_per_ray(labels, origins, directions, free: int = FREE) -> tuple[np.ndarray, np.ndarray]:
    """The same cast, one ray at a time in plain Python, stepping voxel by voxel as the kernel does:
    the baseline the vectorised :func:`cast` is timed against (slow: for a few hundred rays)."""
    lab = np.asarray(labels.cpu() if isinstance(labels, torch.Tensor) else labels)
    o_all, d_all = _rays(_as_tensor(origins, torch.float64).reshape(-1, 3).cpu(),
                         _as_tensor(directions, torch.float64).reshape(-1, 3).cpu())
    nx, ny, nz = GRID_SHAPE
    out_lab = np.empty(len(o_all), np.uint8)
    out_d = np.empty(len(o_all), np.float32)
    for i, (o, dvec) in enumerate(zip(o_all.tolist(), d_all.tolist())):
        vx, vy, vz = (int(c) for c in o)
        s = [1 if c >= 0 else -1 for c in dvec]
        tm = [((v + (st > 0)) - oc) / dc if dc != 0 else math.inf for v, st, oc, dc in zip((vx, vy, vz), s, o, dvec)]
        td = [st / dc if dc != 0 else math.inf for st, dc in zip(s, dvec)]
        was, last, found = False, None, None
        for _ in range(MAX_STEPS + 1):
            inside = 0 <= vx < nx and 0 <= vy < ny and 0 <= vz < nz
            if inside:
                was = True
            elif was:
                break
            if tm[0] < tm[1] and tm[0] < tm[2]:
                dist = tm[0]; vxo, vyo, vzo = vx, vy, vz; vx += s[0]; tm[0] += td[0]
            elif tm[1] < tm[2]:
                dist = tm[1]; vxo, vyo, vzo = vx, vy, vz; vy += s[1]; tm[1] += td[1]
            else:
                dist = tm[2]; vxo, vyo, vzo = vx, vy, vz; vz += s[2]; tm[2] += td[2]
            if inside:
                last = (int(lab[vxo, vyo, vzo]), dist)
                if lab[vxo, vyo, vzo] != free:
                    found = last
                    break
        res = found or last or (int(lab[0, 0, 0]), -1.0)
        out_lab[i], out_d[i] = res[0], res[1] * VOXEL_SIZE
    return out_lab, out_d


# --- scoring ----------------------------------------------------------------------------------
def _np(x) -> np.ndarray:
    return x.cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def ray_counts(gt_label, gt_depth, pred_label, pred_depth, labels: LabelSet = OCC3D) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """One frame's counts over its kept rays (ground truth not free): GT (C,), PRED (C,), TP (3, C)
    per threshold, C the label set's non-free classes, and the number of kept rays."""
    gl, gd, pl, pd = (_np(x) for x in (gt_label, gt_depth, pred_label, pred_depth))
    if not (gl.shape == gd.shape == pl.shape == pd.shape):
        raise ValueError(f"ray arrays differ in shape: {gl.shape}, {gd.shape}, {pl.shape}, {pd.shape}")
    keep = gl != labels.free
    return _kept_counts(gl[keep], gd[keep], pl[keep], pd[keep], labels)


def true_positives(gl, gd, pl, pd, threshold: float) -> np.ndarray:
    """bool per ray: the same class and |depth_pred - depth_gt| < ``threshold`` metres."""
    err = np.abs(np.asarray(pd, np.float64) - np.asarray(gd, np.float64))
    return (np.asarray(gl) == np.asarray(pl)) & (err < threshold)


def _kept_counts(gl, gd, pl, pd, labels: LabelSet = OCC3D) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    gl, pl = gl.astype(np.int64), pl.astype(np.int64)
    n, c = len(labels.names), labels.num_semantic
    gt = np.bincount(gl, minlength=n)[:c]
    pred = np.bincount(pl, minlength=n)[:c]
    tp = np.stack([np.bincount(gl[true_positives(gl, gd, pl, pd, t)], minlength=n)[:c] for t in THRESHOLDS])
    return gt, pred, tp, int(len(gl))


@dataclass
class FrameRays:
    """One frame's ray scores: ``counts`` as :func:`ray_counts` returns them; ``flow`` the mAVE sums
    (``occmodel.eval.occscore.flow_counts``) where both the prediction and the ground truth carry flow."""

    counts: tuple
    flow: tuple | None = None


def score_prediction(pred_labels, gt_label, gt_depth, origins, directions=None, labels: LabelSet = OCC3D) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """:func:`ray_counts` of a predicted label volume against a frame's ground-truth rays (e.g. from
    :func:`occmodel.eval.ray_cache.gt_rays`), casting the prediction only along the rays scoring
    keeps (ground truth not free): the same counts as casting every ray, for a fraction of the time.
    ``origins`` and ``directions`` (default :func:`ray_directions`) those the ground truth was cast
    with. Feed the result to :meth:`RayIoU.add_counts`."""
    return score_frame(pred_labels, gt_label, gt_depth, origins, directions, labels).counts


def score_frame(pred_labels, gt_label, gt_depth, origins, directions=None, labels: LabelSet = OCC3D,
                pred_flow=None, gt_volume=None, gt_flow=None) -> FrameRays:
    """:func:`score_prediction`, and with ``pred_flow`` and ``gt_flow`` ((200,200,16,2) volumes) and the
    ground-truth label volume ``gt_volume`` also the frame's mAVE sums (:func:`score_rays`)."""
    gl, gd = _np(gt_label).reshape(-1), _np(gt_depth).reshape(-1)
    dirs = ray_directions() if directions is None else directions
    n = len(np.asarray(_np(origins)).reshape(-1, 3)) * len(np.asarray(_np(dirs)).reshape(-1, 3))
    if gl.shape != (n,) or gd.shape != (n,):
        raise ValueError(f"ground-truth rays have shapes {gl.shape}, {gd.shape}, expected ({n},) for these origins")
    keep = np.flatnonzero(gl != labels.free)
    with_flow = pred_flow is not None and gt_flow is not None and gt_volume is not None and labels.has_flow
    out = cast(pred_labels, origins, dirs, free=labels.free, rays=keep, index=with_flow)
    pl, pd = _np(out[0]), _np(out[1])
    if not with_flow:
        return FrameRays(_kept_counts(gl[keep], gd[keep], pl, pd, labels))
    pf = np.asarray(pred_flow, np.float32).reshape(-1, 2)[_np(out[2])]
    return score_rays(gl, gd, keep, pl, pd, labels, pf, gt_flow_lookup(gt_volume, gt_flow, origins, dirs, labels))


def gt_flow_lookup(gt_volume, gt_flow, origins, directions, labels: LabelSet):
    """ray indices -> (M, 2) ground-truth flow of the voxel each of those rays hits (the ground truth
    cast again along them only)."""
    flat = np.asarray(gt_flow, np.float32).reshape(-1, 2)

    def at(rays: np.ndarray) -> np.ndarray:
        return flat[_np(cast(gt_volume, origins, directions, free=labels.free, rays=rays, index=True)[2])]

    return at


def score_rays(gl, gd, keep, pl, pd, labels: LabelSet = OCC3D, pred_flow=None, gt_flow_at=None) -> FrameRays:
    """One frame's scores from its rays: ``gl``, ``gd`` every ground-truth ray, ``keep`` the indices of
    those scored (ground truth not free), ``pl``, ``pd`` (and ``pred_flow`` (M, 2)) the prediction along
    them. mAVE sums (with ``pred_flow`` and ``gt_flow_at``, see :func:`gt_flow_lookup`): each ray of a
    flow class that is a true positive at 2 m, its flow error between the voxels hit."""
    counts = _kept_counts(gl[keep], gd[keep], pl, pd, labels)
    if pred_flow is None or gt_flow_at is None or not labels.has_flow:
        return FrameRays(counts)
    tp = true_positives(gl[keep], gd[keep], pl, pd, MAVE_THRESHOLD) & np.isin(gl[keep], labels.flow_ids)
    rays = keep[tp]
    return FrameRays(counts, flow_counts(gl[rays], gt_flow_at(rays), np.asarray(pred_flow)[tp], labels))


def _key(t: float) -> str:
    return f"{t:g}"


class RayIoU:
    """RayIoU over many frames: counts summed, IoU taken at the end (as the reference does).

    ``result()``: ``{"mean": x, "at": {"1": x, "2": x, "4": x}, "class": {name: {"1": x, "2": x,
    "4": x} or None}, "frames": n, "rays": n}``, fractions 0..1. A class that neither the ground
    truth nor the prediction shows on any kept ray (0/0) is None and left out of the means; "mean"
    and the "at" values are None when every class is. "rays": the rays scored (ground truth not free).
    """

    def __init__(self, labels: LabelSet = OCC3D) -> None:
        self.labels = labels
        self.gt = np.zeros(labels.num_semantic, np.int64)
        self.pred = np.zeros(labels.num_semantic, np.int64)
        self.tp = np.zeros((len(THRESHOLDS), labels.num_semantic), np.int64)
        self.frames = 0
        self.rays = 0

    def add(self, gt_label, gt_depth, pred_label, pred_depth) -> None:
        self.add_counts(*ray_counts(gt_label, gt_depth, pred_label, pred_depth, self.labels))

    def add_counts(self, gt, pred, tp, n) -> None:
        """One frame's counts as :func:`ray_counts` or :func:`score_prediction` return them."""
        self.gt += gt
        self.pred += pred
        self.tp += tp
        self.frames += 1
        self.rays += n

    def iou(self) -> np.ndarray:
        """(3, C) float64, NaN where GT + PRED is 0."""
        union = self.gt + self.pred - self.tp
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(union > 0, self.tp / np.maximum(union, 1), np.nan)

    def result(self) -> dict:
        iou = self.iou()
        valid = ~np.isnan(iou[0])
        at = {_key(t): (float(iou[j][valid].mean()) if valid.any() else None) for j, t in enumerate(THRESHOLDS)}
        mean = float(np.mean(list(at.values()))) if valid.any() else None
        names = self.labels.names
        classes = {names[c]: ({_key(t): float(iou[j, c]) for j, t in enumerate(THRESHOLDS)} if valid[c] else None)
                   for c in range(self.labels.num_semantic)}
        return {"mean": mean, "at": at, "class": classes, "frames": self.frames, "rays": self.rays}


# --- the viewer's rays layer ------------------------------------------------------------------
def ray_outcomes(gt_label, gt_depth, pred_label, pred_depth, threshold: float = 2.0, free: int = FREE) -> dict[str, np.ndarray]:
    """Where each ray whose ground truth hits a surface went wrong or right: name -> int64 indices.

    Rays taken: ground-truth label not free (a ray that leaves the grid without a hit has the free
    label, so these are exactly the rays that hit) and depth >= 0 (the kernel's never-entered rays
    are left out). Disjoint sets, taken in this order: ``missed`` the prediction hits nothing along
    the ray (free label); ``tp`` same class within ``threshold`` metres; ``wrong_class`` within it,
    another class; ``early`` the predicted surface at least ``threshold`` before the ground truth's;
    ``late`` at least ``threshold`` behind it."""
    gl, gd, pl, pd = (_np(x) for x in (gt_label, gt_depth, pred_label, pred_depth))
    hit = (gl != free) & (gd >= 0)
    missed = hit & (pl == free)
    rest = hit & ~missed
    diff = pd.astype(np.float64) - gd.astype(np.float64)
    near = rest & (np.abs(diff) < threshold)
    sets = {
        "missed": missed,
        "tp": near & (pl == gl),
        "wrong_class": near & (pl != gl),
        "early": rest & ~near & (diff < 0),
        "late": rest & ~near & (diff > 0),
    }
    return {k: np.flatnonzero(m) for k, m in sets.items()}


def hit_points(origins, directions, depth, index=None) -> np.ndarray:
    """(M, 3) float32 ego-frame points origin + depth * direction of the rays ``index`` (all when
    None), rays numbered origin-major as :func:`cast` numbers them."""
    o = np.asarray(_np(origins), np.float64).reshape(-1, 3)
    dirs = np.asarray(_np(directions), np.float64).reshape(-1, 3)
    depth = np.asarray(_np(depth), np.float64).reshape(-1)
    index = np.arange(len(depth)) if index is None else np.asarray(index, np.int64)
    n = len(dirs)
    return (o[index // n] + depth[index, None] * dirs[index % n]).astype(np.float32)
