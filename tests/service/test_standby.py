"""Issue 16, item 4: queries from a hot standby. A PostgreSQL cluster of the test's own streams from another (both
made with Debian's tools, removed afterwards); query servers on the primary and on the standby answer alike at
every revision the standby has replayed, and a revision it has not replayed is UNAVAILABLE with its lag, never an
older graph."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import grpc
import psycopg
import pytest

from api.client import QueryClient, field_of
from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from helpers import READER_TOKEN, make_settings
from test_roles import _health
from urbansg import pgcluster
from urbansg.core.config import QuerySettings
from urbansg.core.errors import ConfigError
from urbansg.core.results import NodeQuery
from urbansg.procs import free_port, wait_healthy
from urbansg.server import STANDBY_HEALTH, IngestServer

pytestmark = [pytest.mark.postgres, pytest.mark.slow]


@pytest.fixture(scope="module")
def replicated():
    """(primary URL, standby URL) of two fresh clusters; the primary's store is at the migration head."""
    try:
        pgcluster.major_version()
    except ConfigError as exc:
        pytest.skip(str(exc))
    tag = f"usgt{os.getpid()}"
    primary = pgcluster.create_primary(f"{tag}p", free_port(), ("urbansg",))
    standby = None
    try:
        upgrade_to_head(primary.url("urbansg"))
        standby = pgcluster.create_standby(f"{tag}s", free_port(), primary.url("urbansg"))
        yield primary.url("urbansg"), standby.url("urbansg")
    finally:
        for cluster in (standby, primary):
            if cluster is not None:
                pgcluster.drop(cluster)
        assert not pgcluster.exists(primary)


def _write_revisions(url: str, n: int, first_x: float = 0.0) -> int:
    """``n`` graph revisions on the primary: each creates a tree and moves the previous one; the last revision."""
    with open_store(url) as store:
        last = None
        for i in range(n):
            with store.graph_revision("observations", f"step {i}") as g:
                node = g.create_node("static", "object", position=(first_x + 10.0 * i, 5.0, 0.0), label="tree")
                if last is not None:
                    g.retransform_node(last, position=(first_x + 10.0 * i - 9.0, 5.5, 0.0))
                last = node
        return store.current_graph_revision()


def _wait_replayed(standby_url: str, revision: int, timeout_s: float = 30.0) -> None:
    with open_store(standby_url) as store:
        deadline = time.monotonic() + timeout_s
        while store.current_graph_revision() < revision:
            assert time.monotonic() < deadline, f"the standby did not replay revision {revision}"
            time.sleep(0.05)


def _replay(standby_url: str, action: str) -> None:
    with psycopg.connect(standby_url, autocommit=True) as conn:
        conn.execute(f"SELECT pg_wal_replay_{action}()")


@pytest.fixture
def query_servers(replicated):
    """Query servers on the primary and on the standby (a 0.5 s standby wait)."""
    primary_url, standby_url = replicated
    servers = []
    for url in (primary_url, standby_url):
        settings = make_settings(url, roles=("query",)).model_copy(update={"query": QuerySettings(standby_wait_s=0.5)})
        servers.append(IngestServer(settings, open_store(url)).start())
    yield tuple(f"127.0.0.1:{s.port}" for s in servers)
    for server in servers:
        server.stop(grace_s=1.0)


def test_the_standby_knows_it_is_one_and_reports_its_lag(replicated):
    primary_url, standby_url = replicated
    revision = _write_revisions(primary_url, 2)
    _wait_replayed(standby_url, revision)
    with open_store(primary_url) as primary, open_store(standby_url) as standby:
        assert not primary.replay_state().standby
        state = standby.replay_state()
        assert state.standby and state.revision == revision and not state.paused
        assert state.last_replay_age_s is not None and 0 <= state.last_replay_age_s < 60
        assert "standby at graph revision" in state.describe()


def test_as_of_answers_on_the_standby_equal_the_primarys(replicated, query_servers):
    primary_url, standby_url = replicated
    last = _write_revisions(primary_url, 4, first_x=100.0)
    _wait_replayed(standby_url, last)
    sql = "SELECT node_id, version, x, y, valid_from, valid_to FROM graph_node_versions ORDER BY node_id, version"
    with QueryClient(query_servers[0], READER_TOKEN) as on_primary, \
            QueryClient(query_servers[1], READER_TOKEN) as on_standby:
        for revision in range(1, last + 1):
            query = NodeQuery(revision=revision, limit=100_000)
            assert on_standby.find_nodes(query) == on_primary.find_nodes(query)
        near = NodeQuery(near=(130.0, 5.0), k=2)
        assert on_standby.find_nodes(near) == on_primary.find_nodes(near) and on_primary.find_nodes(near).matches
        assert on_standby.find_nodes(near).revision == last
        assert on_standby.sql(sql) == on_primary.sql(sql) and on_primary.sql(sql).revision == last
        assert on_standby.events(0, last) == on_primary.events(0, last) != []


def test_a_revision_not_replayed_is_unavailable_with_the_lag_then_answered(replicated, query_servers):
    primary_url, standby_url = replicated
    replayed = _write_revisions(primary_url, 1, first_x=300.0)
    _wait_replayed(standby_url, replayed)
    _replay(standby_url, "pause")
    try:
        newer = _write_revisions(primary_url, 1, first_x=400.0)
        with QueryClient(query_servers[1], READER_TOKEN) as on_standby:
            for ask in (lambda: on_standby.find_nodes(NodeQuery(revision=newer)),
                        lambda: on_standby.find_nodes(NodeQuery(min_revision=newer)),
                        lambda: on_standby.sql("SELECT count(*) FROM objects", min_revision=newer),
                        lambda: on_standby.events(0, newer)):
                started = time.monotonic()
                with pytest.raises(grpc.RpcError) as refused:
                    ask()
                assert refused.value.code() == grpc.StatusCode.UNAVAILABLE
                assert time.monotonic() - started >= 0.4  # it waited query.standby_wait_s first
                message = refused.value.details()
                assert f"graph revision {newer} is not replayed" in message and "replay is paused" in message
                assert f"standby at graph revision {replayed}" in message
                assert field_of(refused.value) in ("as_of_revision", "min_revision", "until_revision")
            # without a revision asked, the answer is the standby's and says so
            assert on_standby.find_nodes(NodeQuery(limit=100_000)).revision == replayed
            assert on_standby.sql("SELECT 1").revision == replayed
            threading.Timer(0.2, _replay, (standby_url, "resume")).start()
            with QueryClient(query_servers[0], READER_TOKEN) as on_primary:
                want = on_primary.find_nodes(NodeQuery(revision=newer, limit=100_000))
                assert on_standby.find_nodes(NodeQuery(revision=newer, limit=100_000)) == want  # waited for replay
    finally:
        _replay(standby_url, "resume")


def test_the_standby_streams_events_by_polling(replicated, query_servers):
    primary_url, standby_url = replicated
    start = _write_revisions(primary_url, 1, first_x=500.0)
    _wait_replayed(standby_url, start)
    with QueryClient(query_servers[1], READER_TOKEN) as on_standby:
        stream = on_standby.subscribe_events(since_revision=start, timeout_s=20)
        newer = _write_revisions(primary_url, 1, first_x=600.0)
        first = next(stream)
        assert first.revision == newer


def test_serve_on_a_standby_runs_queries_only(replicated, tmp_path):
    _, standby_url = replicated
    with pytest.raises(ConfigError, match="hot standby"):
        IngestServer(make_settings(standby_url, roles=("ingest", "query")), open_store(standby_url))
    port = free_port()
    log = open(tmp_path / "standby-query.log", "w")
    env = {**os.environ, "URBANSG_TOKENS": f"*analyst={READER_TOKEN}"}
    process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", standby_url, "--listen",
                                f"127.0.0.1:{port}", "--roles", "query"], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_healthy(f"127.0.0.1:{port}", process, 60)
        assert (_health(f"127.0.0.1:{port}", ""), _health(f"127.0.0.1:{port}", STANDBY_HEALTH)) == \
            ("SERVING", "SERVING")
    finally:
        process.terminate()
        process.wait(30)
        log.close()
    refused = subprocess.run([sys.executable, "-m", "urbansg.cli", "serve", "--db", standby_url, "--listen",
                              f"127.0.0.1:{free_port()}", "--roles", "ingest"], env=env, capture_output=True,
                             text=True, timeout=60)
    assert refused.returncode != 0 and "Traceback" not in refused.stderr
    assert "hot standby" in refused.stderr.strip().splitlines()[-1]  # one line after the server's log lines
