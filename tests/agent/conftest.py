"""Fixtures of the agent tests: one short simulated drive (generated once), a real server."""
from __future__ import annotations

import pytest

SIM_SPEC = "sim:procedural?seed=5&blocks=3&agents=1&frames=30&width=240&height=135"


class FrameList:
    """A FrameSource over frames generated once (simulating costs more than the agent)."""

    def __init__(self, frames, name="sim-drive", sim=None):
        self.frames, self.name, self.sim = frames, name, sim

    def __len__(self):
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)


@pytest.fixture(scope="session")
def sim_drive() -> FrameList:
    """30 frames (23 m) of one simulated agent with four 240x135 cameras and simulated detections."""
    from urbansg.sources.spec import open_dataset

    source = open_dataset(SIM_SPEC)
    return FrameList(list(source), sim=source.sim)


@pytest.fixture
def agent_server(tmp_path):
    """Factory: start() -> (server, address); a real ingest server on a free loopback port."""
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head
    from helpers import make_settings
    from urbansg.server import IngestServer

    started = []

    def start():
        url = f"duckdb:///{tmp_path / f'agent{len(started)}.duckdb'}"
        upgrade_to_head(url)
        server = IngestServer(make_settings(url), open_store(url)).start()
        started.append(server)
        return server, f"127.0.0.1:{server.port}"

    yield start
    for server in started:
        server.stop(grace_s=1.0)
