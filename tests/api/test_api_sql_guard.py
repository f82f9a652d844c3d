"""The Sql path reads the views, and refuses writes and file access on both backends."""
from __future__ import annotations

import pytest

from api.queries import run_sql
from urbansg.core.errors import StoreError, ValidationError


@pytest.fixture
def store(city_store):
    return city_store[0]


def test_reads_views_with_a_row_limit(store, city_store):
    city = city_store[1]
    result = run_sql(store, "SELECT object_id, label FROM objects ORDER BY object_id", max_rows=5)
    assert len(result.rows) == 5 and result.truncated
    count = run_sql(store, "SELECT count(*) FROM graph_nodes_current").rows[0][0]
    assert count == int(city.live(None).sum())
    cte = run_sql(store, "WITH t AS (SELECT * FROM events) SELECT count(*) FROM t").rows[0][0]
    assert cte == len(store.events(0))


@pytest.mark.parametrize("sql", [
    "DELETE FROM graph_nodes", "INSERT INTO agents VALUES ('x', '', 0)", "CREATE TABLE t (a INT)",
    "DROP VIEW objects", "UPDATE graph_node_versions SET x = 0", "SELECT 1; DELETE FROM graph_nodes",
])
def test_refuses_writes(store, sql):
    before = run_sql(store, "SELECT count(*) FROM graph_node_versions").rows
    with pytest.raises(StoreError):
        run_sql(store, sql)
    assert run_sql(store, "SELECT count(*) FROM graph_node_versions").rows == before


@pytest.mark.parametrize("sql", [
    "SELECT * FROM read_csv('/etc/passwd')", "SELECT * FROM read_text('/etc/hostname')",
    "SELECT * FROM '/etc/passwd'", "SELECT * FROM read_parquet('/tmp/x.parquet')",
    "SELECT * FROM objects o JOIN read_csv_auto('/etc/passwd') p ON true",
    "SELECT * FROM (SELECT * FROM read_blob('/etc/hostname'))", "COPY objects TO '/tmp/urbansg_leak.csv'",
    "SELECT pg_read_file('/etc/hostname')", "SELECT * FROM pg_ls_dir('.')",
    "COPY (SELECT 1) TO '/tmp/urbansg_leak.csv'", "ATTACH '/tmp/urbansg_other.duckdb' AS o",
    "SELECT lo_import('/etc/hostname')",
])
def test_refuses_file_access(store, sql, tmp_path):
    with pytest.raises(StoreError):
        run_sql(store, sql)
    import os
    assert not os.path.exists("/tmp/urbansg_leak.csv") and not os.path.exists("/tmp/urbansg_other.duckdb")


def test_bad_arguments_name_the_field(store):
    with pytest.raises(ValidationError) as error:
        run_sql(store, "SELECT 1", max_rows=0)
    assert error.value.field == "max_rows"
    with pytest.raises(ValidationError) as error:
        run_sql(store, "   ")
    assert error.value.field == "sql"
