"""Alembic migration scripts (versions/), run through graph_store.migrate: the only way the schema changes.

Alembic has no DuckDB dialect of its own; defining the implementation here registers it (by subclassing) for
anything that loads the scripts, without the scripts importing the store."""
from __future__ import annotations

from alembic.ddl.impl import DefaultImpl


class DuckDBImpl(DefaultImpl):
    __dialect__ = "duckdb"
    transactional_ddl = True  # DuckDB's DDL is transactional
