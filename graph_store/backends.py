"""The few places where DuckDB and PostgreSQL need different SQL."""
from __future__ import annotations

import sqlalchemy as sa

KNOWN_TABLES = frozenset({
    "agents", "keyframes", "observation_batches", "observations", "pose_revisions", "pose_revision_agents",
    "keyframe_poses", "graph_revisions", "graph_nodes", "graph_node_versions", "graph_edges", "graph_events",
    "graph_event_nodes", "graph_current_nodes",
})

# Mirrors migrations/versions/0001_initial.py (the CHECK constraint there verifies it).
EVENT_ROW_HASH_SQL = (
    "sha256(concat_ws(chr(31), event_id::VARCHAR, revision::VARCHAR, kind, cause_kind, cause_ref, "
    "created_at::VARCHAR, details))"
)


def next_ids(conn: sa.Connection, sequence: str, n: int) -> list[int]:
    """Reserve ``n`` values of a sequence in one round trip."""
    if n <= 0:
        return []
    source = f"range({n})" if conn.dialect.name == "duckdb" else f"generate_series(1, {n})"
    rows = conn.execute(sa.text(f"SELECT nextval('{sequence}') AS v FROM {source}")).all()
    return sorted(r.v for r in rows)
