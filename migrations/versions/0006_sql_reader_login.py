"""Schema v6: user SQL logs in as its own privilege-less role on PostgreSQL (docs/SECURITY.md).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16

Until v5 the query service ran user SQL on the service's own login under ``SET LOCAL ROLE``; a function call in
the statement could set the role back. From v6 the ``Sql`` call opens its own connections AS
``urbansg_sql_reader``: a LOGIN role that is a member of no other role (so there is nothing to switch to), with
SELECT on the schema's tables and views and nothing else (no sequences, no CREATE, no TEMP use is possible from
the single read-only DECLARE CURSOR statement the server sends). Session defaults of the role: read-only
transactions, statement and idle timeouts. Roles are cluster-wide, so every statement here is idempotent.
DuckDB has no roles: nothing to do there.
"""
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

SQL_READER_ROLE = "urbansg_sql_reader"
ROLE_DEFAULTS = {
    "default_transaction_read_only": "on",
    "statement_timeout": "300s",
    "idle_in_transaction_session_timeout": "60s",
}


def upgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    schema = op.get_bind().exec_driver_sql("SELECT current_schema()").scalar_one()
    # ALTER ROLE only when something differs: concurrent upgrades of two databases of one cluster would
    # otherwise race on the same pg_authid row ("tuple concurrently updated")
    op.execute(f"""
        DO $$ BEGIN
          IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = '{SQL_READER_ROLE}') THEN
            CREATE ROLE {SQL_READER_ROLE};
          END IF;
          IF EXISTS (SELECT FROM pg_roles WHERE rolname = '{SQL_READER_ROLE}' AND (NOT rolcanlogin OR rolinherit
                     OR rolsuper OR rolcreatedb OR rolcreaterole OR rolreplication OR rolbypassrls)) THEN
            ALTER ROLE {SQL_READER_ROLE} WITH LOGIN NOINHERIT NOSUPERUSER NOCREATEDB NOCREATEROLE NOREPLICATION
              NOBYPASSRLS;
          END IF;
        END $$""")
    for name, value in ROLE_DEFAULTS.items():
        op.execute(f"""
            DO $$ BEGIN
              IF NOT EXISTS (SELECT FROM pg_db_role_setting s JOIN pg_roles r ON r.oid = s.setrole
                             WHERE r.rolname = '{SQL_READER_ROLE}' AND s.setdatabase = 0
                               AND '{name}={value}' = ANY (s.setconfig)) THEN
                ALTER ROLE {SQL_READER_ROLE} SET {name} = '{value}';
              END IF;
            END $$""")
    # a member of no role: SET ROLE / set_config('role', ...) have nothing to switch to
    op.execute(f"""
        DO $$ DECLARE granted record; BEGIN
          FOR granted IN SELECT roleid::regrole::text AS name FROM pg_auth_members
                         WHERE member = '{SQL_READER_ROLE}'::regrole LOOP
            EXECUTE format('REVOKE %s FROM {SQL_READER_ROLE}', granted.name);
          END LOOP;
        END $$""")
    op.execute(f"GRANT USAGE ON SCHEMA {schema} TO {SQL_READER_ROLE}")
    op.execute(f"GRANT SELECT ON ALL TABLES IN SCHEMA {schema} TO {SQL_READER_ROLE}")
    op.execute(f"REVOKE ALL ON ALL SEQUENCES IN SCHEMA {schema} FROM {SQL_READER_ROLE}")
    op.execute(f"ALTER DEFAULT PRIVILEGES IN SCHEMA {schema} GRANT SELECT ON TABLES TO {SQL_READER_ROLE}")


def downgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    schema = op.get_bind().exec_driver_sql("SELECT current_schema()").scalar_one()
    op.execute(f"ALTER DEFAULT PRIVILEGES IN SCHEMA {schema} REVOKE SELECT ON TABLES FROM {SQL_READER_ROLE}")
