"""A simulated agent as a FrameSource; agents of one simulation share its world and traffic."""
from __future__ import annotations

from typing import Iterator

from urbansg.sources.base import Frame
from urbansg.sources.sim.run import Simulation


class SimAgentSource:
    def __init__(self, sim: Simulation, agent: int, name: str) -> None:
        if not 0 <= agent < sim.n_agents:
            raise IndexError(f"agent {agent} not in 0..{sim.n_agents - 1}")
        self.sim = sim
        self.agent = agent
        self.name = f"{name}#agent{agent}"

    def __len__(self) -> int:
        return self.sim.config.frames

    def __iter__(self) -> Iterator[Frame]:
        return self.sim.frames(self.agent)

    def frames_from(self, start: int) -> Iterator[Frame]:
        """Frames ``start``, ``start``+1, ... without generating the ones before (the simulation seeds
        every draw by frame, so they are the same frames iteration from 0 would reach)."""
        return self.sim.frames(self.agent, start)

    def frame(self, k: int) -> Frame:
        return self.sim.frame(self.agent, k)
