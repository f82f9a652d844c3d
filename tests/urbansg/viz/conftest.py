"""A small DuckDB store shared by the picture tests (built once, closed, then opened read-only by the tests)."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory):
    """(url, facts) of ``viz_city.tiny_graph`` on DuckDB; the file is closed so readers can open it."""
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head
    from viz_city import tiny_graph

    url = f"duckdb:///{tmp_path_factory.mktemp('viz') / 'tiny.duckdb'}"
    upgrade_to_head(url)
    with open_store(url) as store:
        facts = tiny_graph(store)
    return url, facts


@pytest.fixture(scope="session")
def city_store(tmp_path_factory):
    """(url, facts) of a small ``viz_city.simulated_city`` (2 agents, joined at the second pose revision)."""
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head
    from viz_city import simulated_city

    url = f"duckdb:///{tmp_path_factory.mktemp('viz') / 'city.duckdb'}"
    upgrade_to_head(url)
    with open_store(url) as store:
        facts = simulated_city(store, blocks=(3, 3), n_agents=2, spacing_m=8.0, route_m=250.0)
    return url, facts
