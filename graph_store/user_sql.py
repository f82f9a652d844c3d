"""Analysts' SQL (the query service's ``Sql`` call), confined by the database engines themselves.

The threat model is in docs/SECURITY.md. In short:
- PostgreSQL: user SQL never runs on the service's login. It runs on connections of its own, logged in as
  ``urbansg_sql_reader`` (migration 0006: SELECT only, a member of no role, read-only by default), as the body of
  ``DECLARE ... CURSOR FOR`` (only a query can follow: no SET, COMMIT, DO, COPY or data-modifying WITH), sent
  through the extended query protocol (one statement per message: the server refuses ``a; b``), inside a
  READ ONLY transaction with a statement timeout. Before a connection goes back to its pool, ``DISCARD ALL``
  resets whatever a function call changed (settings, advisory locks, prepared statements).
- DuckDB: the server's database instance is confined at start (``enable_external_access = false``,
  ``lock_configuration = true``: graph_store.engine), so no statement can read or write files or change
  settings. On top, the statement must parse as ONE SELECT whose every table reference resolves, in its own
  scope, to a table/view of the store or to a CTE visible there; table functions and the functions that reach
  sequences or settings are refused.
"""
from __future__ import annotations

import json
import threading

import sqlalchemy as sa
from sqlalchemy.engine import make_url

from graph_store.readonly import run_user_statement, user_error_of
from graph_store.scene_reads import CURRENT_REVISION_SQL
from urbansg.core.results import QueryResult
from urbansg.core.errors import OverloadedError, SqlRefusedError, StoreError

SQL_READER_ROLE = "urbansg_sql_reader"
CURSOR_NAME = "urbansg_user_sql"
SAFE_TABLE_FUNCTIONS = frozenset({"range", "generate_series", "unnest"})
# scalar functions that reach past the store's rows: sequences (nextval advances them) and settings
REFUSED_FUNCTIONS = frozenset({"nextval", "currval", "setval", "current_setting", "getvariable"})
READER_POOL_SIZE = 4
READER_POOL_WAIT_S = 2.0


class UserSql:
    """Runs one analyst's statement at a time per pooled connection; see the module docstring."""

    def __init__(self, store, reader_url: str | None = None):
        self.store = store
        self.reader_url = reader_url
        self._engine: sa.Engine | None = None
        self._lock = threading.Lock()

    def run(self, sql: str, *, max_rows: int, timeout_s: float) -> QueryResult:
        if self.store.dialect == "duckdb":
            with self.store.engine.connect() as conn:
                check_duckdb_select(conn, sql)
                return run_user_statement(conn, sql, max_rows, timeout_s, "duckdb")
        return self._run_postgres(sql, max_rows, timeout_s)

    def close(self) -> None:
        with self._lock:
            if self._engine is not None:
                self._engine.dispose()
                self._engine = None

    # -- PostgreSQL ------------------------------------------------------------------------------
    def _reader_engine(self) -> sa.Engine:
        with self._lock:
            if self._engine is None:
                url = self.reader_url or make_url(self.store.url).set(username=SQL_READER_ROLE, password=None)
                self._engine = sa.create_engine(
                    url, pool_size=READER_POOL_SIZE, max_overflow=0, pool_timeout=READER_POOL_WAIT_S,
                    pool_pre_ping=True, connect_args={"application_name": "urbansg-user-sql", "prepare_threshold": None,
                                                      "options": "-c default_transaction_read_only=on"})
            return self._engine

    def _run_postgres(self, sql: str, max_rows: int, timeout_s: float) -> QueryResult:
        try:
            conn = self._reader_engine().connect()
        except sa.exc.TimeoutError as exc:
            raise OverloadedError(f"all {READER_POOL_SIZE} SQL connections are busy; resend in a moment") from exc
        except sa.exc.OperationalError as exc:
            raise StoreError(f"user SQL cannot log in as {SQL_READER_ROLE} ({_first_line(exc)}): run "
                             "`urbansg db upgrade`, or give its login as URBANSG_QUERY__SQL_READER_URL") from exc
        with conn:
            raw = conn.connection.driver_connection
            if not conn.connection.info.get("urbansg_reader_checked"):
                raw.autocommit = True  # our own BEGIN READ ONLY ... ROLLBACK around each statement
                _check_reader_login(raw)
                conn.connection.info["urbansg_reader_checked"] = True
            try:
                return _declare_and_fetch(raw, sql, max_rows, timeout_s)
            finally:
                _reset(conn, raw)


def _check_reader_login(raw) -> None:
    """Never run user text on a login that can do more than read (a misconfigured reader URL)."""
    row = raw.execute("SELECT rolsuper, rolinherit, (SELECT count(*) FROM pg_auth_members WHERE member = r.oid) "
                      "FROM pg_roles r WHERE rolname = current_user").fetchone()
    if row is None or row[0] or row[2]:
        raise SqlRefusedError("user SQL is off: its login is a superuser or a member of other roles; give it the "
                              f"{SQL_READER_ROLE} login (see docs/SECURITY.md)")


def _declare_and_fetch(raw, sql: str, max_rows: int, timeout_s: float) -> QueryResult:
    import psycopg

    body = sql.strip().rstrip(";")
    raw.execute("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY")  # one snapshot: the revision and the rows
    raw.execute(f"SET LOCAL statement_timeout = {max(1, int(timeout_s * 1000))}")
    revision = raw.execute(CURRENT_REVISION_SQL).fetchone()[0]
    try:
        # binary=True sends it through the extended protocol: one statement only, and no parameter parsing
        raw.execute(f"DECLARE {CURSOR_NAME} NO SCROLL CURSOR FOR\n{body}\n", binary=True)
        cursor = raw.execute(f"FETCH FORWARD {max_rows + 1} FROM {CURSOR_NAME}")
        columns = tuple(d.name for d in cursor.description or ())
        rows = cursor.fetchall()
    except psycopg.Error as exc:
        raise _postgres_error(exc, timeout_s) from exc
    return QueryResult(columns, tuple(tuple(r) for r in rows[:max_rows]), len(rows) > max_rows, revision)


def _postgres_error(exc, timeout_s: float) -> Exception:
    if getattr(exc, "sqlstate", None) == "42601":  # the body of DECLARE CURSOR must be one query
        return SqlRefusedError(f"query refused: {_first_line(exc)} (user SQL is one SELECT, VALUES or TABLE statement)")
    return user_error_of(exc, timeout_s)


def _reset(conn: sa.Connection, raw) -> None:
    """Undo whatever the statement changed before the connection can serve anyone again."""
    try:
        raw.execute("ROLLBACK")
        raw.execute("DISCARD ALL")
    except Exception:  # noqa: BLE001 - a connection that cannot be reset is not reused
        conn.invalidate()


def _first_line(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None) or exc
    return (str(orig).strip().splitlines() or [type(orig).__name__])[0]


# -- DuckDB ---------------------------------------------------------------------------------------
def _relations(conn: sa.Connection) -> set[str]:
    rows = conn.exec_driver_sql("SELECT table_name FROM information_schema.tables WHERE table_schema = 'main'").all()
    return {r[0].lower() for r in rows}


def check_duckdb_select(conn: sa.Connection, sql: str) -> None:
    """Refuse anything but one SELECT over the store's own tables/views (resolved scope by scope)."""
    raw = conn.connection.driver_connection
    tree = json.loads(raw.execute("SELECT json_serialize_sql(?)", [sql]).fetchone()[0])
    if tree.get("error"):
        raise SqlRefusedError(f"query refused: only one SELECT statement is allowed ({tree.get('error_message', '')})")
    if len(tree["statements"]) != 1:
        raise SqlRefusedError(f"query refused: exactly one SELECT statement is allowed, got {len(tree['statements'])}")
    _ScopeCheck(_relations(conn)).visit(tree["statements"][0], frozenset())


class _ScopeCheck:
    """Walks DuckDB's parse tree; a CTE name is visible only inside the query that declares it, and to a CTE
    declared after it there (a CTE's own body does not see its name, except the step of a recursive one)."""

    def __init__(self, known: set[str]):
        self.known = known

    def visit(self, value, scope: frozenset[str]) -> None:
        if isinstance(value, list):
            for child in value:
                self.visit(child, scope)
            return
        if not isinstance(value, dict):
            return
        if isinstance(value.get("cte_map"), dict):
            scope = self._ctes(value["cte_map"].get("map", []), scope)
        self._check_node(value, scope)
        for key, child in value.items():
            if key == "cte_map":
                continue
            if key == "right" and value.get("type") == "RECURSIVE_CTE_NODE":  # the recursive step sees itself
                self.visit(child, scope | {value.get("cte_name", "").lower()})
            else:
                self.visit(child, scope)

    def _ctes(self, entries: list, scope: frozenset[str]) -> frozenset[str]:
        for entry in entries:
            self.visit(entry["value"], scope)  # sees only the CTEs declared before it
            scope = scope | {entry["key"].lower()}
        return scope

    def _check_node(self, node: dict, scope: frozenset[str]) -> None:
        kind = node.get("type")
        if kind == "TABLE_FUNCTION":
            name = node["function"].get("function_name", "").lower()
            if name not in SAFE_TABLE_FUNCTIONS:
                raise SqlRefusedError(f"query refused: table function {name}() is not allowed (no file or catalog "
                                      "access here)")
        elif kind == "BASE_TABLE":
            name = node.get("table_name", "").lower()
            if node.get("catalog_name") or node.get("schema_name", "") not in ("", "main"):
                raise SqlRefusedError(f"query refused: only the store's own tables and views may be read, not {name!r}")
            if name not in self.known and name not in scope:
                raise SqlRefusedError(f"query refused: unknown table or view {name!r} (files and system catalogs "
                                      "cannot be read here)")
        elif node.get("class") == "FUNCTION" and node.get("function_name", "").lower() in REFUSED_FUNCTIONS:
            raise SqlRefusedError(f"query refused: {node['function_name']}() reaches sequences or settings, "
                                  "which user SQL may not")

