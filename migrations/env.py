"""Alembic environment: migrations run programmatically through graph_store.migrate."""
from __future__ import annotations

from alembic import context

import migrations  # noqa: F401  (registers Alembic's DuckDB implementation)


def run_migrations_online() -> None:
    connection = context.config.attributes["connection"]
    context.configure(connection=connection, target_metadata=None, transaction_per_migration=True)
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    raise SystemExit("offline (SQL script) migrations are not supported; use `urbansg db upgrade --db URL`")
run_migrations_online()
