"""SQLAlchemy engines for the two backends, and translation of their lock / connection errors."""
from __future__ import annotations

import glob
import os
import time
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import make_url

from urbansg.core.errors import DatabaseUnreachableError, StoreError, StoreLockedError


DUCKDB_CHECKPOINT_THRESHOLD = "1GB"


def normalise_url(url: str) -> str:
    """Accept ``postgresql://`` and ``postgres://`` (psycopg 3 driver) and ``duckdb:///PATH``."""
    if url.startswith("postgres://"):
        url = "postgresql://" + url[len("postgres://"):]
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url[len("postgresql://"):]
    if not (url.startswith("duckdb://") or url.startswith("postgresql+psycopg://")):
        raise StoreError(f"unsupported store URL {url!r}: use duckdb:///PATH or postgresql://USER@HOST:PORT/DB")
    return url


def dialect_of(url: str) -> str:
    return "duckdb" if normalise_url(url).startswith("duckdb") else "postgresql"


def spatial_extension_path() -> str:
    """The DuckDB spatial extension shipped by the ``duckdb-extension-spatial`` package (loads offline)."""
    import duckdb_extension_spatial

    pattern = os.path.join(os.path.dirname(duckdb_extension_spatial.__file__), "extensions", "*", "spatial.duckdb_extension")
    found = sorted(glob.glob(pattern))
    if not found:
        raise StoreError("duckdb-extension-spatial is installed but holds no spatial.duckdb_extension; reinstall it")
    return found[-1]


def duckdb_path(url: str) -> str | None:
    """The database file of a DuckDB URL (None for in-memory)."""
    database = make_url(normalise_url(url)).database
    return None if database in (None, "", ":memory:") else database


def describe_url(url: str) -> str:
    """A store named without credentials: ``duckdb FILE`` or ``postgresql HOST:PORT/DB``."""
    parsed = make_url(normalise_url(url))
    if parsed.drivername.startswith("duckdb"):
        return f"duckdb {Path(parsed.database or ':memory:').name}"
    return f"postgresql {parsed.host or ''}:{parsed.port or 5432}/{parsed.database or ''}"


def create_store_engine(url: str, *, read_only: bool = False) -> sa.Engine:
    url = normalise_url(url)
    if url.startswith("duckdb"):
        return _duckdb_engine(url, read_only=read_only)
    try:
        import psycopg  # noqa: F401
    except ImportError:
        raise StoreError("a PostgreSQL store needs the PostgreSQL driver: pip install 'urbansg[postgres]'") from None
    engine = sa.create_engine(url, pool_size=8, max_overflow=8)
    _ping_when_idle(engine, PING_AFTER_IDLE_S)
    return engine


PING_AFTER_IDLE_S = 1.0  # a pooled PostgreSQL connection idle longer than this is pinged before use


def _ping_when_idle(engine: sa.Engine, idle_s: float) -> None:
    """SQLAlchemy's ``pool_pre_ping`` costs a round trip on every checkout, as much as a whole radius query
    (docs/BENCHMARKS.md, "Peers and floors"). A connection that was in use within the last ``idle_s`` is trusted; an older one is pinged, and
    one that fails is replaced before the caller sees it (``DisconnectionError``: the pool retries the checkout), as
    after a database restart or a terminated backend."""
    @sa.event.listens_for(engine, "checkin")
    def _checked_in(dbapi_connection, record):
        record.info["checked_in_at"] = time.monotonic()

    @sa.event.listens_for(engine, "checkout")
    def _checked_out(dbapi_connection, record, proxy):
        if time.monotonic() - record.info.get("checked_in_at", float("-inf")) <= idle_s:
            return
        try:
            engine.dialect.do_ping(dbapi_connection)
        except Exception as exc:  # any driver error: the connection is unusable
            raise sa.exc.DisconnectionError(f"stale pooled connection: {exc}") from exc


def _duckdb_engine(url: str, *, read_only: bool) -> sa.Engine:
    path = duckdb_path(url)
    if path is not None:
        if read_only and not Path(path).exists():  # a reader never creates anything
            raise DatabaseUnreachableError(f"no database at {path}: create it with `urbansg db upgrade --db {url}`")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    config = {"allow_unsigned_extensions": "true"}
    if read_only:
        config["access_mode"] = "READ_ONLY"
    engine = sa.create_engine(url, connect_args={"config": config}, poolclass=sa.pool.QueuePool, pool_size=4)
    extension = spatial_extension_path()

    @sa.event.listens_for(engine, "connect")
    def _load_spatial(dbapi_connection, _record):  # every connection needs the extension loaded
        dbapi_connection.execute(f"LOAD '{extension}'")
        if not read_only and not _configuration_locked(dbapi_connection):
            # The default 16 MB threshold checkpoints every ~50 scans and caps ingest near 170 keyframes/s;
            # the writer checkpoints when idle instead (Store.checkpoint_if_idle), see docs/BENCHMARKS.md.
            dbapi_connection.execute(f"SET checkpoint_threshold = '{DUCKDB_CHECKPOINT_THRESHOLD}'")

    _probe_lock(engine, url)
    return engine


def _configuration_locked(dbapi_connection) -> bool:
    return dbapi_connection.execute("SELECT current_setting('lock_configuration')").fetchone()[0] in (True, "true")


def confine_duckdb(engine: sa.Engine, memory_limit: str) -> None:
    """Make the process's DuckDB instance of ``engine`` safe to serve user SQL from, for the rest of its life.

    The switches are per database INSTANCE, not per connection (checked on DuckDB 1.5): with external access off
    no statement on any connection reads or writes a file (the database file, its WAL and spill files are the
    engine's own and still work; so do registered Arrow tables, the writer's bulk path), and with the
    configuration locked nothing can SET it back. Every later connection of the engine re-applies it, in case
    DuckDB opened a new instance after the last connection closed.
    """
    def confine(dbapi_connection, _record=None) -> None:
        if _configuration_locked(dbapi_connection):
            return
        dbapi_connection.execute(f"SET memory_limit = '{memory_limit}'")
        dbapi_connection.execute("SET enable_external_access = false")
        dbapi_connection.execute("SET lock_configuration = true")

    sa.event.listen(engine, "connect", confine)
    with engine.connect() as conn:
        confine(conn.connection.driver_connection)


def _probe_lock(engine: sa.Engine, url: str) -> None:
    """Open one connection now, so a second writer process fails at once with a clear message."""
    try:
        with engine.connect():
            pass
    except Exception as exc:  # duckdb raises IOException on a held lock
        text = str(exc)
        if "lock" in text.lower():
            raise StoreLockedError(
                f"the DuckDB database {duckdb_path(url)} is open for writing in another process "
                f"(DuckDB allows one writer): stop that process (e.g. `urbansg serve`) or use PostgreSQL "
                f"for several processes. Detail: {text.splitlines()[0]}"
            ) from exc
        raise StoreError(f"cannot open {url}: {text.splitlines()[0]}") from exc
