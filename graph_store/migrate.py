"""Schema migrations (Alembic, scripts in migrations/): the only way the schema is created or changed."""
from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory

import migrations  # the scripts' location; importing it registers Alembic's DuckDB implementation
from graph_store.engine import create_store_engine, normalise_url
from urbansg.core.errors import SchemaVersionError



SCRIPT_LOCATION = str(Path(migrations.__file__).resolve().parent)


def _alembic_config() -> Config:
    config = Config()
    config.set_main_option("script_location", SCRIPT_LOCATION)
    return config


def head_revision() -> str:
    heads = ScriptDirectory.from_config(_alembic_config()).get_heads()
    if len(heads) != 1:
        raise SchemaVersionError(f"the migrations have {len(heads)} heads ({heads}); they must have exactly one")
    return heads[0]


def revision_of(connection: sa.Connection) -> str | None:
    return MigrationContext.configure(connection).get_current_revision()


def current_revision(url: str) -> str | None:
    engine = create_store_engine(url, read_only=True)
    try:
        with engine.connect() as connection:
            return revision_of(connection)
    finally:
        engine.dispose()


def _migrate(engine: sa.Engine, step, target: str) -> str:
    config = _alembic_config()
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        step(config, target)
    with engine.connect() as connection:
        return revision_of(connection) or "base"


def upgrade_engine(engine: sa.Engine, target: str = "head") -> str:
    return _migrate(engine, command.upgrade, target)


def downgrade_engine(engine: sa.Engine, target: str) -> str:
    return _migrate(engine, command.downgrade, target)


def upgrade_to_head(url: str) -> str:
    engine = create_store_engine(url)
    try:
        return upgrade_engine(engine)
    finally:
        engine.dispose()


def require_head(engine: sa.Engine, url: str) -> None:
    """Refuse a database that is not at the single migration head, saying how to fix it."""
    head = head_revision()
    with engine.connect() as connection:
        current = revision_of(connection)
    if current != head:
        state = "empty (no schema)" if current is None else f"at schema revision {current}"
        raise SchemaVersionError(
            f"the database {normalise_url(url)} is {state}, this urbansg expects revision {head}: "
            f"run `urbansg db upgrade --db {url}`"
        )
