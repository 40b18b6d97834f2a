"""A scene's world: ground map, static objects, moving agents, the ego's path and the lighting."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from occmodel.data.synth.ground import GroundMap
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
    tags: dict = field(default_factory=dict)

    @property
    def ego_road(self) -> Road:
        return self.roads[0]

    def ego_pose(self, t: float) -> tuple[float, float, float]:
        """(x, y, yaw) of the ego's rear axle at time t seconds after the scene's first keyframe."""
        x, y, h = self.ego_road.at(self.ego_s0 + self.ego_speed * t, self.ego_lateral)
        return float(x), float(y), float(h)

    def prims_at(self, t: float, xy, radius: float) -> Prims:
        """Everything whose footprint comes within ``radius`` metres of ``xy`` at time t."""
        xy = np.asarray(xy, dtype=np.float64)
        st = self.static
        reach = np.hypot(st.half[:, 0], st.half[:, 1])
        near = np.hypot(st.center[:, 0] - xy[0], st.center[:, 1] - xy[1]) - reach < radius
        return concat([st.subset(near), self.agent_prims_at(t, xy, radius)])

    def agent_prims_at(self, t: float, xy, radius: float) -> Prims:
        """The moving agents near ``xy`` at time t, in the world frame."""
        parts = []
        for a in self.agents:
            x, y, h = a.pose(t)
            if np.hypot(x - xy[0], y - xy[1]) < radius + 20.0:
                parts.append(place(a.parts, x, y, h))
        return concat(parts)
