"""The READ-token escapes an outside tester found in the `Sql` call (issue 13), one test per class, both backends.

Each of these succeeded on the code before graph_store/user_sql.py: a role switched back to the login role,
server files read, several statements in one call (COMMIT, then writes), the timeout lifted, pooled sessions
poisoned for ingest, a CTE in a subquery whitelisting a file path, sequences advanced and settings read.
"""
from __future__ import annotations

import json

import pytest
import sqlalchemy as sa

from api.queries import run_sql
from urbansg.core.errors import QueryFailedError, QueryTimeoutError, SqlRefusedError, StoreError


@pytest.fixture(scope="module")
def served(city_store):
    """The city store, confined as `urbansg serve` confines it before the first call."""
    store = city_store[0]
    store.confine_for_serving("2GB")
    return store


def sql(store, text: str, **kw):
    return run_sql(store, text, **{"max_rows": 100, "timeout_s": 5.0, **kw})


only_pg = pytest.mark.parametrize("city_store", ["postgresql"], indirect=True)
only_duckdb = pytest.mark.parametrize("city_store", ["duckdb"], indirect=True)


@only_pg
def test_user_sql_runs_as_the_reader_role_and_cannot_switch_back(served):
    assert sql(served, "SELECT current_user, session_user").rows == (("urbansg_sql_reader", "urbansg_sql_reader"),)
    for text in ("SELECT set_config('role', 'postgres', false)", "SELECT set_config('role', 'none', false), "
                 "pg_read_file('/etc/hostname')", "SELECT set_config('session_authorization', 'postgres', false)"):
        with pytest.raises(QueryFailedError, match="permission denied"):
            sql(served, text)
    assert sql(served, "SELECT current_user").rows == (("urbansg_sql_reader",),)


@only_pg
@pytest.mark.parametrize("text", [
    "SELECT pg_read_file('/etc/hostname')", "SELECT * FROM pg_ls_dir('.')", "SELECT lo_import('/etc/hostname')",
    "SELECT pg_read_binary_file('/etc/hostname')",
])
def test_server_files_are_not_readable(served, text):
    with pytest.raises(QueryFailedError):
        sql(served, text)


@only_pg
@pytest.mark.parametrize("text", [
    "SELECT 1; COMMIT; CREATE TABLE escaped (a int)", "COMMIT", "SET statement_timeout = 0",
    "SET ROLE postgres", "DO $$ BEGIN CREATE TABLE escaped (a int); END $$", "COPY objects TO STDOUT",
    "CREATE TEMP TABLE escaped AS SELECT 1", "WITH d AS (DELETE FROM graph_nodes RETURNING 1) SELECT * FROM d",
])
def test_only_one_query_per_call(served, text):
    with pytest.raises(QueryFailedError):
        sql(served, text)
    with served.engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT to_regclass('escaped')").scalar() is None
        assert conn.exec_driver_sql("SELECT count(*) FROM graph_nodes").scalar() > 0


@only_pg
def test_a_function_call_cannot_lift_the_timeout(served):
    with pytest.raises(QueryTimeoutError):
        sql(served, "SELECT set_config('statement_timeout', '0', false), pg_sleep(3)", timeout_s=0.5)
    with pytest.raises(QueryTimeoutError):
        sql(served, "SELECT pg_sleep(3)", timeout_s=0.5)


@only_pg
def test_settings_and_locks_do_not_outlive_the_call(served):
    """The pool hands the next caller a clean session; the store's own connections never see user settings."""
    baseline = sql(served, "SELECT current_setting('search_path'), current_setting('work_mem')").rows
    for _ in range(8):  # more calls than pooled connections
        sql(served, "SELECT set_config('search_path', 'nowhere', false), set_config('work_mem', '64kB', false), "
                    "set_config('default_transaction_read_only', 'on', false), pg_advisory_lock(4242)")
    assert sql(served, "SELECT current_setting('search_path'), current_setting('work_mem')").rows == baseline
    with served.engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT pg_try_advisory_lock(4242)").scalar() is True
        conn.exec_driver_sql("SELECT pg_advisory_unlock(4242)")
    served.register_agent("after-poisoning", "ingest still commits")
    assert served.get_agent("after-poisoning") is not None


def test_sequences_are_out_of_reach(served):
    if served.dialect == "postgresql":
        with pytest.raises(QueryFailedError, match="permission denied"):
            sql(served, "SELECT nextval('keyframe_arrival_seq')")
    else:
        with pytest.raises(SqlRefusedError):
            sql(served, "SELECT nextval('keyframe_arrival_seq')")
    with pytest.raises(QueryFailedError):
        sql(served, "SELECT currval('keyframe_arrival_seq')")


@only_pg
def test_a_privileged_reader_login_is_refused(city_store):
    store = city_store[0]
    from graph_store.user_sql import UserSql

    privileged = UserSql(store, reader_url=store.url)  # the service's own (superuser) login
    try:
        with pytest.raises(SqlRefusedError, match="superuser"):
            privileged.run("SELECT 1", max_rows=1, timeout_s=1)
    finally:
        privileged.close()


# -- DuckDB: engine switches, and a parse tree resolved scope by scope ----------------------------------
@pytest.fixture
def secret_file(tmp_path):
    path = tmp_path / "tokens.json"
    path.write_text(json.dumps({"car1": "s3cret"}))
    return str(path)


@only_duckdb
@pytest.mark.parametrize("template", [
    'SELECT * FROM (WITH "{p}" AS (SELECT 1) SELECT 1) s, "{p}"',
    "SELECT * FROM (WITH \"{p}\" AS (SELECT 1) SELECT 1) s, '{p}'",
    'WITH "{p}" AS (SELECT * FROM "{p}") SELECT * FROM "{p}"',
    'SELECT (SELECT count(*) FROM (WITH x AS (SELECT 1) SELECT 1)) FROM "{p}"',
    "SELECT * FROM read_text('{p}')", "SELECT * FROM read_json_auto('{p}')",
    "WITH RECURSIVE \"{p}\"(n) AS (SELECT * FROM '{p}' UNION ALL SELECT 1) SELECT * FROM \"{p}\"",
])
def test_a_cte_in_another_scope_does_not_whitelist_a_file(served, template, secret_file):
    with pytest.raises(SqlRefusedError):
        sql(served, template.format(p=secret_file))


@only_duckdb
def test_the_served_instance_reads_no_file_even_past_the_guard(served, secret_file):
    """Defence in depth: the engine itself refuses, whatever a parser might let through."""
    for text, refusal in ((f"SELECT * FROM read_text('{secret_file}')", "disabled by configuration"),
                          ("SET enable_external_access = true", "configuration has been locked")):
        with served.engine.connect() as conn, pytest.raises(sa.exc.DBAPIError, match=refusal):
            conn.exec_driver_sql(text)
    with served.engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT current_setting('memory_limit')").scalar().startswith("1.8")


@only_duckdb
@pytest.mark.parametrize("text", [
    "SELECT current_setting('memory_limit')", "SELECT current_setting('temp_directory')",
    "SELECT * FROM duckdb_settings()", "SELECT * FROM information_schema.tables", "SELECT * FROM pg_catalog.pg_class",
    "SELECT * FROM duckdb_tables()", "SELECT getvariable('x')", "COPY objects TO STDOUT",
    "SELECT * FROM main.\"/etc/hostname\"", "SELECT * FROM query('SELECT 1')",
])
def test_settings_and_catalogs_are_out_of_reach(served, text):
    with pytest.raises(SqlRefusedError):
        sql(served, text)


@pytest.mark.parametrize("text,expected", [
    ("WITH a AS (SELECT 1 AS n), b AS (SELECT n + 1 AS n FROM a) SELECT n FROM b", ((2,),)),
    ("WITH RECURSIVE r(n) AS (SELECT 1 UNION ALL SELECT n + 1 FROM r WHERE n < 3) SELECT sum(n) FROM r", ((6,),)),
    ("SELECT (SELECT count(*) FROM (WITH t AS (SELECT * FROM graph_nodes) SELECT * FROM t) s) > 0", ((True,),)),
    ("SELECT count(*) FROM (VALUES (1), (2), (3)) v(n)", ((3,),)),
])
def test_ordinary_queries_still_work(served, text, expected):
    assert sql(served, text).rows == expected


def test_a_timeout_is_typed_on_both_backends(served):
    slow = ("SELECT pg_sleep(3)" if served.dialect == "postgresql"
            else "SELECT count(*) FROM range(100000000) a, range(100000) b")
    with pytest.raises(QueryTimeoutError):
        sql(served, slow, timeout_s=0.3)
    assert sql(served, "SELECT 1").rows == ((1,),)  # and the next call runs normally


def test_store_errors_are_not_user_errors():
    assert not issubclass(QueryTimeoutError, QueryFailedError) and issubclass(QueryFailedError, StoreError)
