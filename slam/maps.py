"""Map membership: agents whose keyframes are not linked by loop edges live in separate maps.

A map's frame is its anchor keyframe (the first keyframe of its first agent). When a verified loop
links two maps, the one anchored earlier (lower node key = earlier arrival) survives and absorbs the
other, whose anchor prior is then dropped from the pose graph.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class MapInfo:
    map_id: str
    anchor_key: int
    agents: list[str] = field(default_factory=list)


class MapRegistry:
    def __init__(self) -> None:
        self._map_of: dict[str, str] = {}
        self.maps: dict[str, MapInfo] = {}

    def new_agent(self, agent_id: str, anchor_key: int) -> str:
        map_id = f"map-{agent_id}"
        self.maps[map_id] = MapInfo(map_id, anchor_key, [agent_id])
        self._map_of[agent_id] = map_id
        return map_id

    def map_of(self, agent_id: str) -> str:
        return self._map_of[agent_id]

    def agents_in(self, map_id: str) -> list[str]:
        return list(self.maps[map_id].agents)

    def join(self, map_a: str, map_b: str) -> tuple[MapInfo, MapInfo]:
        """Merge two maps; returns (survivor, absorbed)."""
        a, b = self.maps[map_a], self.maps[map_b]
        survivor, absorbed = (a, b) if a.anchor_key < b.anchor_key else (b, a)
        for agent in absorbed.agents:
            self._map_of[agent] = survivor.map_id
        survivor.agents.extend(absorbed.agents)
        del self.maps[absorbed.map_id]
        return survivor, absorbed

    def snapshot(self) -> dict[str, str]:
        return dict(self._map_of)
