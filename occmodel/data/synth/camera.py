"""CAM_FRONT: a pinhole camera ray-cast per pixel into the same world the LiDAR sees.

The ground is a ray-plane intersection for every pixel, textured from the ground map; each object
is tested only on the pixels of its projected bounding box (clipped at the near plane, so the
window is exact for boxes straddling the camera). Shading is Lambertian under a sun, with soft
ground shadows from a shadow raster; night scenes use street lamps and headlights instead.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from occmodel.data.synth import materials as M
from occmodel.data.synth.ground import RES, GroundMap
from occmodel.data.synth.primitives import Prims
from occmodel.data.synth.raycast import cast_windows, surface

WIDTH, HEIGHT = 1600, 900
NEAR = 0.05
JPEG_QUALITY = 90
_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


@lru_cache(maxsize=4)
def _pixel_rays(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(H,W,3) float32 camera-frame rays through pixel centres, z = 1 (so t is depth)."""
    u = (np.arange(WIDTH, dtype=np.float32) + 0.5 - cx) / fx
    v = (np.arange(HEIGHT, dtype=np.float32) + 0.5 - cy) / fy
    d = np.empty((HEIGHT, WIDTH, 3), np.float32)
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    d.setflags(write=False)
    return d


def _windows(prims: Prims, o: np.ndarray, R: np.ndarray, K: np.ndarray):
    """Per primitive: the image rows/columns its (near-clipped) bounding box projects onto."""
    if len(prims) == 0:
        return
    pc = (prims.corners() - o) @ R  # camera frame
    cand = [pc]
    z = pc[..., 2]
    for a, b in _EDGES:
        za, zb = z[:, a], z[:, b]
        with np.errstate(divide="ignore", invalid="ignore"):
            f = (NEAR - za) / (zb - za)
        p = pc[:, a] + f[:, None] * (pc[:, b] - pc[:, a])
        ok = ((za - NEAR) * (zb - NEAR) < 0)[:, None]
        cand.append(np.where(ok, p, np.nan)[:, None, :])
    pts = np.concatenate(cand, axis=1)  # (N,20,3)
    valid = pts[..., 2] >= NEAR - 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pts[..., 0] / pts[..., 2] + K[0, 2]
        v = K[1, 1] * pts[..., 1] / pts[..., 2] + K[1, 2]
    inf = np.inf
    u_lo = np.where(valid, u, inf).min(1)
    u_hi = np.where(valid, u, -inf).max(1)
    v_lo = np.where(valid, v, inf).min(1)
    v_hi = np.where(valid, v, -inf).max(1)
    c0 = np.clip(np.floor(u_lo) - 1, 0, WIDTH)
    c1 = np.clip(np.ceil(u_hi) + 1, 0, WIDTH)
    r0 = np.clip(np.floor(v_lo) - 1, 0, HEIGHT)
    r1 = np.clip(np.ceil(v_hi) + 1, 0, HEIGHT)
    for i in np.nonzero(valid.any(1) & (c1 > c0) & (r1 > r0))[0]:
        yield i, (slice(int(r0[i]), int(r1[i])), slice(int(c0[i]), int(c1[i])))


def shadow_raster(ground: GroundMap, prims: Prims, sun: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """uint8 (h,w) ground-map raster: 255 where the sun is blocked. Each primitive's box shadow
    on z = 0 is the convex hull of its corners projected along the sun direction."""
    out = np.zeros((ground.h, ground.w), np.uint8) if base is None else base.copy()
    if len(prims) == 0:
        return out
    c = prims.corners()
    k = c[..., 2:3] / max(sun[2], 0.05)
    flat = c[..., :2] - k * sun[None, None, :2]
    px = ((flat - [ground.x0, ground.y0]) / RES * 8).astype(np.int64)
    big = 8 * max(ground.w, ground.h) * 4
    px = np.clip(px, -big, big).astype(np.int32)
    for i in range(len(prims)):
        hull = cv2.convexHull(px[i])
        cv2.fillConvexPoly(out, hull, 255, cv2.LINE_8, 3)
    return out


def _ground_sample(img: np.ndarray, x: np.ndarray, y: np.ndarray, ground: GroundMap, border) -> np.ndarray:
    mx = ((x - ground.x0) / RES - 0.5).astype(np.float32)
    my = ((y - ground.y0) / RES - 0.5).astype(np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)


def _hash_noise(p: np.ndarray, scale: float) -> np.ndarray:
    """Smooth-ish procedural noise in [-1, 1] from 3D positions (no lookup tables)."""
    x, y, z = p[:, 0] * scale, p[:, 1] * scale, p[:, 2] * scale
    return (np.sin(x * 1.7 + z * 2.3) * np.sin(y * 1.9 - z * 1.1 + 0.7) + 0.5 * np.sin(x * 4.1 + y * 3.7 + z * 5.3)) / 1.5


def _textures(prims: Prims, idx: np.ndarray, p: np.ndarray, n: np.ndarray, local: np.ndarray, night: bool):
    """Albedo (M,3) and emission (M,3) of object hits, 0..1."""
    alb = prims.albedo[idx].astype(np.float32).copy()
    emit = np.zeros_like(alb)
    tex = prims.tex[idx]
    half = prims.half[idx]
    glass = M.variant(M.CLASS_INDEX["manmade"], 0)
    car_glass = M.variant(M.CLASS_INDEX["car"], 0)
    # Face coordinates: u along the face, v height above the primitive's base.
    side_x = np.abs(n[:, 2]) < 0.5
    face_u = np.where(np.abs(local[:, 0]) / np.maximum(half[:, 0], 1e-6) > np.abs(local[:, 1]) / np.maximum(half[:, 1], 1e-6),
                      local[:, 1], local[:, 0])
    v = local[:, 2] + half[:, 2]
    m = (tex == M.TEX_FACADE) & side_x
    if m.any():
        u, vv = face_u[m] + 100.0, v[m]
        upper = (vv > 3.3) & ((vv % 3.1) > 0.9) & ((vv % 3.1) < 2.3) & ((u % 2.7) > 0.55) & ((u % 2.7) < 2.05)
        shop = (vv > 0.35) & (vv < 2.7) & ((u % 6.5) > 0.7) & ((u % 6.5) < 5.6)
        win = (upper | shop) & (vv < 2 * half[m, 2] - 0.5)
        a = alb[m]
        shade = 0.9 + 0.2 * np.sin(idx[m] * 12.9898 + np.floor(u / 2.7) * 3.1 + np.floor(vv / 3.1) * 1.7)[:, None]
        a[win] = glass * shade[win]
        ledge = ~win & ((vv % 3.1) < 0.18) & (vv > 3.0)
        a[ledge] *= 0.85
        alb[m] = a
        if night:
            lit = win & (np.sin(idx[m] * 7.13 + np.floor(u / 2.7) * 5.3 + np.floor(vv / 3.1) * 9.1) > 0.35)
            e = emit[m]
            e[lit] = np.array([1.0, 0.8, 0.5], np.float32) * 0.55
            emit[m] = e
    m = (tex == M.TEX_FACADE) & ~side_x
    alb[m] *= 0.72  # flat roofs
    m = (tex == M.TEX_CABIN) & side_x
    if m.any():
        top = v[m] > 2 * half[m, 2] - 0.07
        rel = np.abs(face_u[m])
        ext = np.where(np.abs(local[m, 0]) / np.maximum(half[m, 0], 1e-6) > np.abs(local[m, 1]) / np.maximum(half[m, 1], 1e-6),
                       half[m, 1], half[m, 0])
        pillar = rel > ext - 0.09
        a = alb[m]
        g = ~top & ~pillar & (v[m] > 0.04)
        a[g] = car_glass
        alb[m] = a
    m = tex == M.TEX_BUS
    if m.any():
        h = 2 * half[m, 2]
        vv = v[m]
        front = np.abs(local[m, 0]) > half[m, 0] - 0.02
        band = (vv > 0.38 * h) & (vv < 0.86 * h) & (((face_u[m] + 50) % 1.6) > 0.12)
        wind = front & (vv > 0.3 * h) & (vv < 0.9 * h)
        a = alb[m]
        a[(band | wind) & side_x[m]] = car_glass
        alb[m] = a
    m = tex == M.TEX_FOLIAGE
    if m.any():
        f = _hash_noise(p[m], 2.2)
        alb[m] *= (0.82 + 0.22 * f)[:, None]
    m = tex == M.TEX_CONE
    if m.any():
        band = (v[m] > 0.12) & (v[m] < 0.22)
        a = alb[m]
        a[band] = M.variant(M.CLASS_INDEX["traffic_cone"], 0)
        alb[m] = a
    m = tex == M.TEX_STRIPES
    if m.any():
        stripe = (np.floor((local[m, 0] + local[m, 2] + 10.0) / 0.45) % 2) == 0
        a = alb[m]
        a[stripe & side_x[m]] = np.array([0.94, 0.94, 0.94], np.float32)
        alb[m] = a
    m = tex == M.TEX_SIGN
    if m.any():
        rim = np.maximum(np.abs(local[m, 1]), np.abs(local[m, 2])) > half[m, 1] - 0.06
        a = alb[m]
        a[rim] = np.array([0.75, 0.1, 0.1], np.float32)
        alb[m] = a
    m = tex == M.TEX_SIGNAL
    if m.any():
        face = np.abs(local[m, 0]) > half[m, 0] - 0.01
        lamp_z = np.array([0.3, 0.0, -0.3])
        cols = np.array([[1.0, 0.15, 0.1], [1.0, 0.7, 0.1], [0.2, 1.0, 0.4]], np.float32)
        on = (idx[m] % 3)
        for k in range(3):
            disc = face & (np.hypot(local[m, 1], local[m, 2] - lamp_z[k]) < 0.11)
            e = emit[m]
            a = alb[m]
            lit = disc & (on == k)
            a[disc] = cols[k] * 0.25
            e[lit] = cols[k] * (0.9 if night else 0.7)
            alb[m], emit[m] = a, e
    m = tex == M.TEX_LAMP
    if m.any() and night:
        under = n[m, 2] < -0.5
        e = emit[m]
        e[under] = np.array([1.0, 0.9, 0.7], np.float32) * 1.2
        emit[m] = e
    return alb, emit


def render(
    prims: Prims,
    ground: GroundMap,
    cam_to_world: np.ndarray,
    K: np.ndarray,
    sun: np.ndarray,
    shadows: np.ndarray,
    night: bool,
    lamps: np.ndarray,
    ego_to_world: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB uint8 (H,W,3), depth (H,W) float32 (inf = sky) and object index (H,W) (-1 = ground/sky)."""
    R = cam_to_world[:3, :3]
    o = cam_to_world[:3, 3]
    d_cam = _pixel_rays(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    dirs = d_cam @ R.T.astype(np.float32)
    dz = dirs[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -1e-6, np.float32(-o[2]) / dz, np.float32(np.inf)).astype(np.float32)
    t[t > 400.0] = np.inf
    idx = np.full(t.shape, -1, np.int32)
    cast_windows(prims, o, dirs, _windows(prims, o, R, K), t, idx)

    color = np.empty((HEIGHT, WIDTH, 3), np.float32)
    sky = ~np.isfinite(t)
    gnd = ~sky & (idx < 0)
    obj = idx >= 0
    # Sky: bright haze at the horizon, deeper blue above (dark navy at night).
    elev = dz[sky] / np.linalg.norm(dirs[sky], axis=1)
    hz = np.clip(elev / 0.5, 0, 1)[:, None]
    if night:
        color[sky] = (np.array([22, 24, 38], np.float32) * (1 - hz) + np.array([4, 5, 12], np.float32) * hz) / 255.0
    else:
        color[sky] = (np.array([196, 214, 232], np.float32) * (1 - hz) + np.array([92, 142, 214], np.float32) * hz) / 255.0
    # Ground.
    pg = o[None, :] + t[gnd][:, None] * dirs[gnd]
    gx, gy = pg[:, 0], pg[:, 1]
    border = tuple(float(v) for v in M.BASE_RGB[M.CLASS_INDEX["terrain"]])
    alb_g = _ground_sample(ground.albedo, gx[:, None], gy[:, None], ground, border)[:, 0, :].astype(np.float32) / 255.0
    if night:
        light_g = _night_light(pg, np.array([0.0, 0.0, 1.0]), lamps, ego_to_world)
    else:
        sh = _ground_sample(shadows, gx[:, None], gy[:, None], ground, 0)[:, 0].astype(np.float32) / 255.0
        direct = max(sun[2], 0.0)
        light_g = (0.58 + 0.42 * direct * (1.0 - 0.75 * sh))[:, None]
    color[gnd] = alb_g * light_g
    # Objects.
    if obj.any():
        ii = idx[obj]
        p = o[None, :] + t[obj][:, None].astype(np.float64) * dirs[obj].astype(np.float64)
        n, local = surface(prims, ii, p)
        alb, emit = _textures(prims, ii, p, n, local, night)
        if night:
            light = _night_light(p, n, lamps, ego_to_world)
        else:
            ndl = np.clip(n @ sun, 0.0, 1.0)
            sky_up = 0.08 * np.clip(n[:, 2], 0, 1)
            light = (0.58 + sky_up + 0.42 * ndl)[:, None]
        color[obj] = alb * light + emit
    if night:
        color *= 0.85
        color += rng.normal(0.0, 0.012, color.shape).astype(np.float32)
    else:
        color += rng.normal(0.0, 0.008, color.shape).astype(np.float32)
    img = np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return img, t, idx


def _night_light(p: np.ndarray, n: np.ndarray, lamps: np.ndarray, ego_to_world: np.ndarray) -> np.ndarray:
    """(M,3) light at night: a little moonlight, warm street lamps (inverse square) and the ego's headlights."""
    n = np.broadcast_to(n, p.shape)
    light = np.full((len(p), 3), 0.035, np.float32)
    lamp_col = np.array([1.0, 0.82, 0.55], np.float32)
    near = lamps[np.hypot(lamps[:, 0] - p[:, 0].mean(), lamps[:, 1] - p[:, 1].mean()) < 90.0] if len(lamps) else lamps
    for L in near:
        v = L[None, :] - p
        d2 = (v * v).sum(1)
        ndl = np.clip((n * v).sum(1) / np.sqrt(d2), 0.0, 1.0)
        light += (lamp_col[None, :] * (ndl * 28.0 / (d2 + 4.0))[:, None]).astype(np.float32)
    # Headlights: two forward spots from the bumper, cosine-power falloff.
    fwd = ego_to_world[:3, 0]
    for side in (-0.7, 0.7):
        src = ego_to_world[:3, :3] @ np.array([3.8, side, 0.7]) + ego_to_world[:3, 3]
        v = p - src
        d2 = (v * v).sum(1)
        dist = np.sqrt(d2)
        cosang = (v @ fwd) / np.maximum(dist, 1e-6)
        spot = np.clip((cosang - 0.82) / 0.18, 0, 1) ** 2
        ndl = np.clip(-(n * v).sum(1) / np.maximum(dist, 1e-6), 0, 1)
        light += (np.array([0.95, 0.95, 1.0], np.float32)[None, :] * (spot * ndl * 60.0 / (d2 + 9.0))[:, None]).astype(np.float32)
    return light


def encode_jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG image")
    return buf.tobytes()
