"""PostgreSQL's pooled connections: pinged only after they sat idle, and a dead one is replaced unseen."""
from __future__ import annotations

import time

import pytest
import sqlalchemy as sa

from graph_store import engine as store_engine
from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from helpers import pg_admin_connection

pytestmark = pytest.mark.postgres


@pytest.fixture
def counted_store(pg_url, monkeypatch):
    """A store whose engine pings after 0.3 s idle, with its pings counted."""
    monkeypatch.setattr(store_engine, "PING_AFTER_IDLE_S", 0.3)
    upgrade_to_head(pg_url)
    store = open_store(pg_url)
    pings = []
    ping = store.engine.dialect.do_ping
    monkeypatch.setattr(store.engine.dialect, "do_ping", lambda c: (pings.append(time.monotonic()), ping(c))[1])
    try:
        yield store, pings
    finally:
        store.close()


def _read(store) -> int:
    with store.read() as conn:
        return conn.execute(sa.text("SELECT count(*) FROM agents")).scalar_one()


def test_a_connection_in_use_moments_ago_is_not_pinged(counted_store):
    store, pings = counted_store
    _read(store)
    before = len(pings)
    for _ in range(20):
        _read(store)
    assert len(pings) == before  # back-to-back queries: no extra round trip each
    time.sleep(0.4)
    _read(store)
    assert len(pings) == before + 1  # idle longer than the threshold: pinged once


def test_a_terminated_connection_is_replaced_before_the_caller_sees_it(counted_store, pg_url):
    store, pings = counted_store
    _read(store)
    database = pg_url.rsplit("/", 1)[1]
    admin = pg_admin_connection()
    try:
        killed = admin.execute("SELECT count(*) FROM (SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                               "WHERE datname = %s AND pid <> pg_backend_pid()) t", (database,)).fetchone()[0]
    finally:
        admin.close()
    assert killed >= 1
    time.sleep(0.4)
    assert _read(store) == 0  # the dead pooled connection failed its ping and was replaced
    assert pings


def test_a_search_on_a_connection_that_died_in_use_invalidates_it(counted_store, pg_url):
    """The node search runs on the driver's cursor (graph_store.queries._execute): a backend that dies under it
    surfaces as SQLAlchemy's wrapped error with the connection invalidated, and the next query gets a new one."""
    from api.queries import NodeQuery, find_nodes
    from graph_store import queries as store_queries

    store, _ = counted_store
    database = pg_url.rsplit("/", 1)[1]
    with store.read() as conn:
        pid = conn.exec_driver_sql("SELECT pg_backend_pid()").scalar_one()
        admin = pg_admin_connection()
        try:
            admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
            deadline = time.monotonic() + 5
            while admin.execute("SELECT count(*) FROM pg_stat_activity WHERE pid = %s AND datname = %s",
                                (pid, database)).fetchone()[0] and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            admin.close()
        with pytest.raises(sa.exc.DBAPIError) as raised:
            store_queries.search_nodes(conn, store_queries.NodeSearch(center=(0.0, 0.0), radius=5.0))
        assert raised.value.connection_invalidated and conn.invalidated
    assert find_nodes(store, NodeQuery(near=(0.0, 0.0), radius=5.0)).matches == ()
