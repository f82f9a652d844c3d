"""A real gRPC server on a free loopback port, with tokens for three agents and one reader."""
from __future__ import annotations

import pytest

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from urbansg.server import IngestServer
from helpers import make_settings

@pytest.fixture
def start_server(tmp_path):
    """Factory: start_server(db_url=None, **ingest_limits) -> (server, address)."""
    started = []

    def start(db_url: str | None = None, slam: bool = False, roles: tuple[str, ...] | None = None, **ingest):
        url = db_url or f"duckdb:///{tmp_path / f'ingest{len(started)}.duckdb'}"
        upgrade_to_head(url)
        server = IngestServer(make_settings(url, slam, roles, **ingest), open_store(url)).start()
        started.append(server)
        return server, f"127.0.0.1:{server.port}"

    yield start
    for server in started:
        server.stop(grace_s=1.0)


@pytest.fixture
def server(start_server):
    return start_server()
