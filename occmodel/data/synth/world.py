"""A scene's world: ground map, static objects, moving agents, the ego's path and the lighting."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from occmodel.data.synth.ground import GroundMap
from occmodel.data.synth.objects import SceneObject
from occmodel.data.synth.primitives import Prims, concat, place
from occmodel.data.synth.roads import Road


@dataclass
class Agent:
    """Something that moves along a road at constant speed (speed 0: stands still)."""

    parts: Prims  # object frame
    road: Road
    lateral: float
    s0: float
    speed: float
    direction: int  # +1 towards increasing s, -1 against

    def pose(self, t: float) -> tuple[float, float, float]:
        s = self.s0 + self.direction * self.speed * t
        x, y, h = self.road.at(s, self.lateral)
        return float(x), float(y), float(h) + (0.0 if self.direction > 0 else np.pi)


@dataclass
class World:
    index: int
    night: bool
    ground: GroundMap
    static: Prims
    agents: list[Agent]
    roads: list[Road]
    ego_lateral: float
    ego_s0: float
    ego_speed: float
    sun: np.ndarray  # unit vector towards the sun (world frame)
    lamps: np.ndarray  # (L,3) street-lamp light positions
    description: str
    objects: list[SceneObject] = field(default_factory=list)  # what nuScenes would box
    tags: dict = field(default_factory=dict)

    @property
    def ego_road(self) -> Road:
        return self.roads[0]

    def ego_pose(self, t: float) -> tuple[float, float, float]:
        """(x, y, yaw) of the ego's rear axle at time t seconds after the scene's first keyframe."""
        x, y, h = self.ego_road.at(self.ego_s0 + self.ego_speed * t, self.ego_lateral)
        return float(x), float(y), float(h)

    def box_at(self, o: SceneObject, t: float) -> tuple[np.ndarray, float]:
        """Centre (3,) and yaw of object ``o``'s box in the world at time t."""
        x, y, h = self.agents[o.agent].pose(t) if o.agent >= 0 else o.pose
        c, s = np.cos(h), np.sin(h)
        cx, cy, cz = o.center
        return np.array([x + c * cx - s * cy, y + s * cx + c * cy, cz]), float(h)

    def velocity_at(self, o: SceneObject, t: float) -> np.ndarray:
        """(2,) world x/y velocity of object ``o`` at time t (along its road's tangent)."""
        if o.agent < 0:
            return np.zeros(2)
        a = self.agents[o.agent]
        _, _, h = a.pose(t)
        return a.speed * np.array([np.cos(h), np.sin(h)])

    def static_prims(self, xy, radius: float) -> Prims:
        """The static world within ``radius`` of ``xy`` (what accumulated sweeps keep in the world frame)."""
        xy = np.asarray(xy, dtype=np.float64)
        st = self.static
        reach = np.hypot(st.half[:, 0], st.half[:, 1])
        return st.subset(np.hypot(st.center[:, 0] - xy[0], st.center[:, 1] - xy[1]) - reach < radius)

    def prims_at(self, t: float, xy, radius: float) -> Prims:
        """Everything whose footprint comes within ``radius`` metres of ``xy`` at time t."""
        return concat([self.static_prims(xy, radius), self.agent_prims_at(t, xy, radius)])

    def agent_prims_at(self, t: float, xy, radius: float) -> Prims:
        """The moving agents near ``xy`` at time t, in the world frame."""
        parts = []
        for a in self.agents:
            x, y, h = a.pose(t)
            if np.hypot(x - xy[0], y - xy[1]) < radius + 20.0:
                parts.append(place(a.parts, x, y, h))
        return concat(parts)
