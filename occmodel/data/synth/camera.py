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
# Daylight: a bright sky (much of nuScenes is overcast) plus a sun; levels stay in materials.LIGHT_LEVELS.
AMBIENT, DIFFUSE = 0.78, 0.3
_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def _world_rays(K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(H,W,3) float32 world-frame rays through pixel centres, scaled so camera depth z = 1 (t is depth)."""
    u = ((np.arange(WIDTH) + 0.5 - K[0, 2]) / K[0, 0]).astype(np.float32)
    v = ((np.arange(HEIGHT) + 0.5 - K[1, 2]) / K[1, 1]).astype(np.float32)
    R = R.astype(np.float32)
    d = np.empty((HEIGHT, WIDTH, 3), np.float32)
    for j in range(3):  # d = u * R[:,0] + v * R[:,1] + R[:,2]
        np.add((u * R[j, 0])[None, :], (v * R[j, 1] + R[j, 2])[:, None], out=d[..., j])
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
    near = np.where(valid, pts[..., 2], np.inf).min(1)  # no hit on i is closer than this depth
    todo = np.nonzero(valid.any(1) & (c1 > c0) & (r1 > r0))[0]
    for i in todo[np.argsort(near[todo], kind="stable")]:
        yield i, (slice(int(r0[i]), int(r1[i])), slice(int(c0[i]), int(c1[i]))), float(near[i])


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
    """Bilinear lookup of a ground-map raster at world points (N,) -> (N,) or (N,C)."""
    n = len(x)
    cols = 1024  # OpenCV's remap wants both sides of its maps below 32767
    rows = max(1, -(-n // cols))
    mx = np.full(rows * cols, -10.0, np.float32)
    my = np.full(rows * cols, -10.0, np.float32)
    mx[:n] = (x - ground.x0) / RES - 0.5
    my[:n] = (y - ground.y0) / RES - 0.5
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    return out.reshape(rows * cols, *img.shape[2:])[:n]


def _unit_hash(ids: np.ndarray, salt: float) -> np.ndarray:
    """Deterministic pseudo-random number in [0, 1) per object id."""
    x = np.sin(ids.astype(np.float64) * 12.9898 + salt * 78.233) * 43758.5453
    return x - np.floor(x)


def _hash_noise(p: np.ndarray, scale: float) -> np.ndarray:
    """Smooth-ish procedural noise in [-1, 1] from 3D positions (no lookup tables)."""
    x, y, z = p[:, 0] * scale, p[:, 1] * scale, p[:, 2] * scale
    return (np.sin(x * 1.7 + z * 2.3) * np.sin(y * 1.9 - z * 1.1 + 0.7) + 0.5 * np.sin(x * 4.1 + y * 3.7 + z * 5.3)) / 1.5


def _mod(x: np.ndarray, m: float) -> np.ndarray:
    """x mod m for x >= 0, via floor (numpy's float % is many times slower)."""
    return x - np.floor(x * (1.0 / m)) * m


def _face_coords(local: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For box hits: (u along the face, v above the base, half-length of the face along u)."""
    on_x = np.abs(local[:, 0]) * half[:, 1] > np.abs(local[:, 1]) * half[:, 0]  # on a +-x face
    u = np.where(on_x, local[:, 1], local[:, 0])
    ext = np.where(on_x, half[:, 1], half[:, 0])
    return u, local[:, 2] + half[:, 2], ext


def _textures(prims: Prims, idx: np.ndarray, p: np.ndarray, n: np.ndarray, local: np.ndarray, night: bool):
    """Albedo (M,3) and emission (M,3) of object hits, 0..1, texture by texture."""
    alb = prims.albedo[idx]
    emit = np.zeros_like(alb)
    tex = prims.tex[idx]
    half32 = prims.half.astype(np.float32)
    for code in np.flatnonzero(np.bincount(tex, minlength=16)):
        if code == M.TEX_PLAIN:
            continue
        g = np.flatnonzero(tex == code)
        a, e = alb[g], emit[g]
        lc, nn, hf = local[g], n[g], half32[idx[g]]
        side = np.abs(nn[:, 2]) < 0.5
        u, v, ext = _face_coords(lc, hf)
        ids = prims.obj[idx[g]]  # object ids: stable from frame to frame (primitive indices are not)
        if code == M.TEX_FACADE:
            # Per-building storey height, window pitch and width, from the object id (hashed per
            # primitive, then looked up per pixel).
            storey = (3.0 + 0.5 * _unit_hash(prims.obj, 1.0)).astype(np.float32)[idx[g]]
            pitch = (2.3 + 1.0 * _unit_hash(prims.obj, 2.0)).astype(np.float32)[idx[g]]
            wfrac = (0.45 + 0.3 * _unit_hash(prims.obj, 3.0)).astype(np.float32)[idx[g]]
            uu = u + 100.0
            fl = v - np.floor(np.maximum(v, 0) / storey) * storey
            col = (uu - np.floor(uu / pitch) * pitch) / pitch
            upper = (v > storey + 0.2) & (fl > 0.3 * storey) & (fl < 0.75 * storey) & (np.abs(col - 0.5) < wfrac / 2)
            shopc = _mod(uu, 6.5)
            shop = (v > 0.35) & (v < 2.7) & (shopc > 0.7) & (shopc < 5.6)
            win = side & (upper | shop) & (v < 2 * hf[:, 2] - 0.5)
            wv = np.flatnonzero(win)
            shade = 0.97 + 0.06 * np.sin(ids[wv] * 12.9898 + np.floor(uu[wv] / pitch[wv]) * 3.1 + np.floor(v[wv] / storey[wv]) * 1.7)
            a[wv] = M.unit(M.VARIANT_RGB[M.CLASS_INDEX["manmade"]][0]) * shade[:, None]
            a[side & ~win & (fl < 0.18) & (v > storey)] *= 0.92  # floor ledges
            a[~side] *= 0.72  # flat roofs
            if night:
                lit = win & (np.sin(ids * 7.13 + np.floor(uu / pitch) * 5.3 + np.floor(v / storey) * 9.1) > 0.35)
                e[lit] = np.array([1.0, 0.8, 0.5], np.float32) * 0.55
        elif code == M.TEX_CABIN:
            glass = side & (v < 2 * hf[:, 2] - 0.07) & (np.abs(u) < ext - 0.09) & (v > 0.04)
            is_car = prims.cls[idx[g]] == M.CLASS_INDEX["car"]
            a[glass & is_car] = M.variant(M.CLASS_INDEX["car"], 0)
            # Trucks and machines: glass tinted by their paint.
            tinted = glass & ~is_car
            a[tinted] = a[tinted] * 0.62 + np.array([0.02, 0.03, 0.06], np.float32)
        elif code == M.TEX_BUS:
            h = 2 * hf[:, 2]
            front = np.abs(lc[:, 0]) > hf[:, 0] - 0.02
            band = (v > 0.38 * h) & (v < 0.86 * h) & (_mod(u + 50, 1.6) > 0.12)
            wind = front & (v > 0.3 * h) & (v < 0.9 * h)
            a[(band | wind) & side] = M.variant(M.CLASS_INDEX["bus"], 0)
        elif code == M.TEX_FOLIAGE:
            a *= (0.92 + 0.12 * _hash_noise(p[g], 2.2))[:, None]
        elif code == M.TEX_CONE:
            a[(v > 0.12) & (v < 0.22)] = M.unit(M.CONE_BAND_RGB)
        elif code == M.TEX_STRIPES:
            stripe = (np.floor((lc[:, 0] + lc[:, 2] + 10.0) / 0.45).astype(np.int64) & 1) == 0
            a[stripe & side] = np.array([0.94, 0.94, 0.94], np.float32)
        elif code == M.TEX_SIGN:
            a[np.maximum(np.abs(lc[:, 1]), np.abs(lc[:, 2])) > hf[:, 1] - 0.06] = np.array([0.75, 0.1, 0.1], np.float32)
        elif code == M.TEX_SIGNAL:
            face = np.abs(lc[:, 0]) > hf[:, 0] - 0.01
            cols = np.array([[1.0, 0.15, 0.1], [1.0, 0.7, 0.1], [0.2, 1.0, 0.4]], np.float32)
            on = ids.astype(np.int64) % 3
            for k, zk in enumerate((0.3, 0.0, -0.3)):
                disc = face & (np.hypot(lc[:, 1], lc[:, 2] - zk) < 0.11)
                a[disc] = cols[k] * 0.25
                e[disc & (on == k)] = cols[k] * (0.9 if night else 0.7)
        elif code in (M.TEX_BODY, M.TEX_BODY_PARKED):
            # Lamps near the corners of the front (+x) and rear (-x) faces.
            end = np.abs(lc[:, 0]) > hf[:, 0] - 0.01
            corner = end & (np.abs(np.abs(lc[:, 1]) - (hf[:, 1] - 0.3)) < 0.17) & (np.abs(v - 0.7 * 2 * hf[:, 2]) < 0.09)
            front = lc[:, 0] > 0
            head, tail = corner & front, corner & ~front
            a[head] = np.array([0.92, 0.9, 0.8], np.float32)
            a[tail] = np.array([0.6, 0.05, 0.05], np.float32)
            if night and code == M.TEX_BODY:
                e[head] = np.array([1.0, 0.95, 0.8], np.float32) * 1.5
                e[tail] = np.array([1.0, 0.1, 0.05], np.float32) * 0.9
        elif code == M.TEX_LAMP and night:
            e[nn[:, 2] < -0.5] = np.array([1.0, 0.9, 0.7], np.float32) * 1.2
        alb[g], emit[g] = a, e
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
    """RGB uint8 (H,W,3), depth (H,W) float32 (inf = sky) and object index (H,W) (-1 = ground/sky).

    ``shadows``: by day the ground-map shadow raster (shadow_raster), at night the lamp light
    on the ground (lamp_raster)."""
    R = cam_to_world[:3, :3]
    o = cam_to_world[:3, 3]
    dirs = _world_rays(K, R)
    dz = dirs[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -1e-6, np.float32(-o[2]) / dz, np.float32(np.inf)).astype(np.float32)
    t[t > 400.0] = np.inf
    idx = np.full(t.shape, -1, np.int32)
    cast_windows(prims, o, dirs, _windows(prims, o, R, K), t, idx)

    tf, ixf, df, blocks, pixels = _shading_samples(t, idx, dirs)
    color = np.empty((tf.size, 3), np.float32)
    finite = np.isfinite(tf)
    sky = np.flatnonzero(~finite)
    gnd = np.flatnonzero(finite & (ixf < 0))
    obj = np.flatnonzero(ixf >= 0)
    o32 = o.astype(np.float32)
    # Sky: bright haze at the horizon, deeper blue above (dark navy at night).
    color[sky] = _sky(df[sky], night)
    # Ground.
    pg = o32 + tf[gnd, None] * df[gnd]
    gx, gy = pg[:, 0], pg[:, 1]
    border = tuple(float(v) for v in M.BASE_RGB[M.CLASS_INDEX["terrain"]])
    alb_g = _ground_sample(ground.albedo, gx, gy, ground, border).astype(np.float32) * np.float32(1 / 255)
    # Centimetre grain the ground raster is too coarse for (it matters only close to the camera).
    grain = np.sin(gx * 41.3 + gy * 13.1 + np.sin(gy * 5.3) * 3.0) * np.sin(gy * 37.9 - gx * 11.7 + np.sin(gx * 4.1) * 3.0)
    alb_g *= (1.0 + 0.025 * grain)[:, None]
    if night:
        # Ground at night: baked lamp pools (``shadows`` holds camera.lamp_raster then) + headlights.
        lamp = _ground_sample(shadows, gx, gy, ground, 0.0)
        up = np.broadcast_to(np.array([0.0, 0.0, 1.0], np.float32), pg.shape)
        head = _headlights(pg, up, ego_to_world)
        light_g = 0.02 + LAMP_RGB * lamp[:, None] + np.array([0.95, 0.95, 1.0], np.float32) * head[:, None]
    else:
        sh = _ground_sample(shadows, gx, gy, ground, 0).astype(np.float32) * np.float32(1 / 255)
        direct = np.float32(max(sun[2], 0.0))
        light_g = (AMBIENT + DIFFUSE * direct * (1.0 - 0.8 * sh))[:, None].astype(np.float32)
    color[gnd] = alb_g * light_g
    # Objects.
    if obj.size:
        ii = ixf[obj]
        p = o32 + tf[obj, None] * df[obj]
        n, local = surface(prims, ii, p)
        alb, emit = _textures(prims, ii, p, n, local, night)
        if night:
            alb *= _night_light(p, n, lamps, ego_to_world)
        else:
            s0, s1, s2 = (np.float32(v) for v in sun)
            ndl = np.clip(n[:, 0] * s0 + n[:, 1] * s1 + n[:, 2] * s2, 0.0, 1.0)
            light = AMBIENT + np.float32(0.05) * np.clip(n[:, 2], 0, 1) + np.float32(DIFFUSE) * ndl
            alb *= light[:, None]
        alb += emit
        color[obj] = alb
    color = _scatter_samples(color, blocks, pixels)
    dy, dx = (int(v) for v in rng.integers(0, _NOISE_PAD, 2))
    color += _noise_tile(night)[dy:dy + HEIGHT, dx:dx + WIDTH]
    # Scale, round and saturate to uint8 in one pass (|x| folds the odd negative noise sample back up).
    img = cv2.convertScaleAbs(color, alpha=255.0 * (0.85 if night else 1.0))
    return img, t, idx


def _shading_samples(t: np.ndarray, idx: np.ndarray, dirs: np.ndarray):
    """Where to evaluate textures and light: once per 2x2 pixel block whose four pixels see the same
    primitive (or all ground, or all sky), at the block's centre; per pixel in the other blocks, so
    every silhouette and occlusion edge stays exact at full resolution.

    Returns flat (t, primitive index, ray) per sample, then the uniform block indices and the pixel
    indices the samples stand for, in that order.
    """
    h2, w2 = HEIGHT // 2, WIDTH // 2
    kind = np.where(np.isfinite(t), idx, -2)
    k4 = kind.reshape(h2, 2, w2, 2)
    a = k4[:, 0, :, 0]
    uni = (a == k4[:, 0, :, 1]) & (a == k4[:, 1, :, 0]) & (a == k4[:, 1, :, 1])
    blocks = np.flatnonzero(uni)
    t4 = t.reshape(h2, 2, w2, 2)
    with np.errstate(invalid="ignore"):
        tb = (t4[:, 0, :, 0] + t4[:, 0, :, 1] + t4[:, 1, :, 0] + t4[:, 1, :, 1]).reshape(-1)[blocks] * np.float32(0.25)
    d4 = dirs.reshape(h2, 2, w2, 2, 3)
    # Rays are affine in the pixel coordinates, so the mean of the four is the block-centre ray.
    db = ((d4[:, 0, :, 0] + d4[:, 1, :, 1]) * np.float32(0.5)).reshape(-1, 3)[blocks]
    by, bx = np.divmod(np.flatnonzero(~uni), w2)
    rows = (2 * by)[:, None] + np.array([0, 0, 1, 1])
    cols = (2 * bx)[:, None] + np.array([0, 1, 0, 1])
    pixels = (rows * WIDTH + cols).reshape(-1)
    tf = np.concatenate([tb, t.reshape(-1)[pixels]])
    ixf = np.concatenate([a.reshape(-1)[blocks], idx.reshape(-1)[pixels]])
    df = np.concatenate([db, dirs.reshape(-1, 3)[pixels]])
    return tf, ixf, df, blocks, pixels


def _scatter_samples(color: np.ndarray, blocks: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(H,W,3) image from the per-sample colours of :func:`_shading_samples`."""
    h2, w2 = HEIGHT // 2, WIDTH // 2
    nb = len(blocks)
    half = np.zeros((h2 * w2, 3), np.float32)
    half[blocks] = color[:nb]
    # Nearest-neighbour 2x upsampling copies each block colour to its four pixels.
    img = cv2.resize(half.reshape(h2, w2, 3), (WIDTH, HEIGHT), interpolation=cv2.INTER_NEAREST)
    flat = img.reshape(HEIGHT * WIDTH, 3)
    flat[pixels] = color[nb:]
    return img


_NOISE_PAD = 64


@lru_cache(maxsize=2)
def _noise_tile(night: bool) -> np.ndarray:
    """Fixed Gaussian sensor noise (colour units 0..1); each frame adds a random crop of it, which
    is cheap and deterministic."""
    g = np.random.default_rng(12345).standard_normal((HEIGHT + _NOISE_PAD, WIDTH + _NOISE_PAD, 3), dtype=np.float32)
    g *= np.float32(0.012 if night else 0.008)
    g.setflags(write=False)
    return g


def _sky(d: np.ndarray, night: bool) -> np.ndarray:
    """Sky colour for world ray directions (M,3): a haze-to-blue gradient with faint clouds, and a
    hazy skyline of far-away blocks and trees along the horizon (beyond every sensor's range)."""
    horiz = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    tan_e = d[:, 2] / horiz  # tangent of the elevation: all the gradient needs
    hz = np.clip(tan_e * 2.0, 0, 1)[:, None]
    lo_c, hi_c = ((22, 24, 38), (4, 5, 12)) if night else ((196, 214, 232), (92, 142, 214))
    lo_c, hi_c = np.array(lo_c, np.float32) / 255, np.array(hi_c, np.float32) / 255
    col = lo_c + hz * (hi_c - lo_c)
    if not night:
        # Clouds: smooth noise over the direction, only where it is strong.
        up = np.maximum(d[:, 2], 0.05 * horiz)
        x, y = d[:, 0] / up, d[:, 1] / up
        c = np.sin(x * 0.9 + np.sin(y * 0.7) * 2.0) * np.sin(y * 1.1 - np.sin(x * 0.5) * 1.5)
        cover = (np.clip(c - 0.35, 0, 1) * np.clip(tan_e * 8.0, 0, 1))[:, None]
        col += (0.55 * cover) * (np.float32(0.97) - col)
    # Skyline (elevations below ~3.5 degrees only): block heights step with the azimuth, trees between.
    band = np.flatnonzero(tan_e < 0.062)
    az = np.arctan2(d[band, 1], d[band, 0])
    blocks = np.floor(az * 40.0)
    hb = 0.012 + 0.035 * _unit_hash(blocks, 5.0) * (_unit_hash(blocks, 6.0) > 0.35)
    trees = 0.012 + 0.006 * np.sin(az * 300.0) * np.sin(az * 130.0 + 1.0)
    far = tan_e[band] < np.maximum(hb, trees)
    sel = band[far]
    if night:
        col[sel] = np.array([14, 15, 24], np.float32) / 255.0
    else:
        tone = (hb > trees)[far][:, None]
        block = np.array([165, 175, 190], np.float32) / 255.0
        treec = np.array([120, 140, 130], np.float32) / 255.0
        col[sel] = col[sel] * 0.35 + np.where(tone, block, treec) * 0.65
    return col


LAMP_RGB = np.array([1.0, 0.82, 0.55], np.float32)
LAMP_POWER = 14.0  # inverse-square pools: bright under the lamp, dark a few metres away
LAMP_REACH = 30.0  # metres; beyond it a lamp adds less than the moonlight


def lamp_raster(ground: GroundMap, lamps: np.ndarray) -> np.ndarray:
    """float32 (h,w) irradiance of the street lamps on the ground, baked once per scene (lamps
    don't move), sampled per pixel like the albedo."""
    out = np.zeros((ground.h, ground.w), np.float32)
    r = int(np.ceil(LAMP_REACH / RES))
    for L in lamps:
        c0 = int(np.floor((L[0] - ground.x0) / RES))
        r0 = int(np.floor((L[1] - ground.y0) / RES))
        rs, cs = slice(max(r0 - r, 0), min(r0 + r, ground.h)), slice(max(c0 - r, 0), min(c0 + r, ground.w))
        if rs.stop <= rs.start or cs.stop <= cs.start:
            continue
        y = ground.y0 + (np.arange(rs.start, rs.stop, dtype=np.float32) + 0.5) * RES - L[1]
        x = ground.x0 + (np.arange(cs.start, cs.stop, dtype=np.float32) + 0.5) * RES - L[0]
        d2 = x[None, :] ** 2 + y[:, None] ** 2 + np.float32(L[2] ** 2)
        out[rs, cs] += LAMP_POWER * (np.float32(L[2]) / np.sqrt(d2)) / (d2 + 2.0)  # cos(incidence) / d^2
    return out


def _headlights(p: np.ndarray, n: np.ndarray, ego_to_world: np.ndarray) -> np.ndarray:
    """(M,) white light of the ego's two headlights: forward spots from the bumper."""
    fwd = ego_to_world[:3, 0].astype(np.float32)
    out = np.zeros(len(p), np.float32)
    for side in (-0.7, 0.7):
        src = (ego_to_world[:3, :3] @ np.array([3.8, side, 0.7]) + ego_to_world[:3, 3]).astype(np.float32)
        v = p - src
        d2 = (v * v).sum(1)
        inv = 1.0 / np.maximum(np.sqrt(d2), 1e-6)
        spot = np.clip(((v @ fwd) * inv - 0.82) / 0.18, 0, 1) ** 2
        ndl = np.clip(-(n * v).sum(1) * inv, 0, 1)
        out += spot * ndl * 60.0 / (d2 + 9.0)
    return out


def _night_light(p: np.ndarray, n: np.ndarray, lamps: np.ndarray, ego_to_world: np.ndarray) -> np.ndarray:
    """(M,3) light on object hits at night: a little moonlight, the street lamps within reach of
    each hit (inverse square), the ego's headlights."""
    light = np.full((len(p), 3), 0.02, np.float32)
    for L in lamps.astype(np.float32):
        near = np.flatnonzero((np.abs(p[:, 0] - L[0]) < LAMP_REACH) & (np.abs(p[:, 1] - L[1]) < LAMP_REACH))
        if near.size == 0:
            continue
        v = L - p[near]
        d2 = (v * v).sum(1)
        ndl = np.clip((n[near] * v).sum(1) / np.sqrt(d2), 0.0, 1.0)
        light[near] += LAMP_RGB * (ndl * LAMP_POWER / (d2 + 2.0))[:, None]
    light += np.array([0.95, 0.95, 1.0], np.float32) * _headlights(p, n, ego_to_world)[:, None]
    return light


def encode_jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG image")
    return buf.tobytes()
