"""Per-scene metadata decided before any geometry: names, split, day/night, log (vehicle, place,
date), timestamps of every keyframe and where the scene sits in the global frame."""

from __future__ import annotations

import datetime as dt
import hashlib
from dataclasses import dataclass

import numpy as np

from occmodel.data.synth.rig import FIRE_JITTER_US, REAL_CAMERAS

LOCATIONS = (
    ("singapore-onenorth", "n015", 8),
    ("singapore-queenstown", "n015", 8),
    ("singapore-hollandvillage", "n015", 8),
    ("boston-seaport", "n008", -4),
)
KEYFRAME_US = 500_000
SWEEPS_PER_KEYFRAME = 10  # LIDAR_TOP spins at 20 Hz, keyframes are taken at 2 Hz


def token(seed: int, *key) -> str:
    """32 lowercase hex characters, a pure function of the seed and the key."""
    text = ":".join(["occviz-synth", str(int(seed))] + [str(k) for k in key])
    return hashlib.md5(text.encode()).hexdigest()


@dataclass(frozen=True)
class ScenePlan:
    index: int  # 0-based
    name: str  # "scene-0001"
    split: str  # "train" | "val"
    night: bool
    location: str
    vehicle: str
    logfile: str
    date_captured: str
    lidar_ts: tuple[int, ...]  # keyframe LiDAR timestamps, microseconds
    cam_ts: dict  # channel -> keyframe timestamps of that camera (rig.REAL_CAMERAS' offsets, jittered)
    sweep_ts: tuple[tuple[int, ...], ...]  # per keyframe, the LiDAR sweeps until the next keyframe
    offset: tuple[float, float]  # world -> global translation (x, y)

    def t_of(self, ts_us: int) -> float:
        """Seconds since the scene's first keyframe."""
        return (ts_us - self.lidar_ts[0]) / 1e6


def val_count(n_scenes: int) -> int:
    return 0 if n_scenes < 2 else max(1, n_scenes // 5)


def night_indices(n_scenes: int) -> set[int]:
    """The last (validation) scene and, from 5 scenes up, the 4th (training) scene are at night."""
    out = set()
    if n_scenes >= 2:
        out.add(n_scenes - 1)
    if n_scenes >= 5:
        out.add(3)
    return out


def plan_scenes(seed: int, n_scenes: int, frames: int) -> list[ScenePlan]:
    rng = np.random.default_rng([int(seed), 0xA11])
    n_val = val_count(n_scenes)
    nights = night_indices(n_scenes)
    plans = []
    for i in range(n_scenes):
        loc, vehicle, tz = LOCATIONS[int(rng.integers(len(LOCATIONS)))]
        night = i in nights
        day = dt.date(2018, 7, 23) + dt.timedelta(days=int(rng.integers(0, 70)))
        hour = int(rng.integers(19, 22)) if night else int(rng.integers(8, 17))
        local = dt.datetime(day.year, day.month, day.day, hour, int(rng.integers(60)), int(rng.integers(60)))
        tzinfo = dt.timezone(dt.timedelta(hours=tz))
        log_start = local.replace(tzinfo=tzinfo)
        sign = "+" if tz >= 0 else "-"
        logfile = f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{sign}{abs(tz):02d}00"
        t0 = int(log_start.timestamp() * 1_000_000) + int(rng.integers(5_000_000, 90_000_000)) + int(rng.integers(0, 999))
        jitter = rng.integers(-2000, 2001, frames)
        jitter[0] = 0
        lidar = [t0 + k * KEYFRAME_US + int(jitter[k]) for k in range(frames)]
        rng.integers(10_000, 20_001, frames)  # the old CAM_FRONT offsets: drawn still, so later draws keep their values
        sub = np.random.default_rng([int(seed), i, 0x5EE9])  # camera and sweep times, a stream of their own
        cam = {ch: tuple(t + off + int(j) for t, j in zip(lidar, sub.integers(-FIRE_JITTER_US, FIRE_JITTER_US + 1, frames)))
               for ch, (_, _, _, off) in REAL_CAMERAS.items()}
        sweeps = []
        for k in range(frames):
            if k + 1 == frames:
                sweeps.append(())
                continue
            gap = lidar[k + 1] - lidar[k]
            sweeps.append(tuple(lidar[k] + (m * gap) // SWEEPS_PER_KEYFRAME + int(sub.integers(-200, 201))
                                for m in range(1, SWEEPS_PER_KEYFRAME)))
        plans.append(
            ScenePlan(
                index=i,
                name=f"scene-{i + 1:04d}",
                split="val" if i >= n_scenes - n_val else "train",
                night=night,
                location=loc,
                vehicle=vehicle,
                logfile=logfile,
                date_captured=f"{local:%Y-%m-%d}",
                lidar_ts=tuple(lidar),
                cam_ts=cam,
                sweep_ts=tuple(sweeps),
                offset=(float(rng.uniform(400.0, 1600.0)), float(rng.uniform(400.0, 1600.0))),
            )
        )
    return plans
