"""Where a store's database stands in replication: a PostgreSQL hot standby replays the primary's WAL, so what it
answers trails the primary by the replay lag. Query answers say which graph revision they reflect; a standby asked
for a revision it has not replayed says so (urbansg.core.errors.ReplicaLagError) instead of answering older.
"""
from __future__ import annotations

from dataclasses import dataclass

import sqlalchemy as sa

from graph_store.scene_reads import current_revision

_STANDBY_SQL = """
SELECT pg_is_in_recovery(),
       extract(epoch FROM clock_timestamp() - pg_last_xact_replay_timestamp()),
       CASE WHEN pg_is_in_recovery() THEN pg_is_wal_replay_paused() ELSE false END,
       CASE WHEN pg_is_in_recovery() THEN pg_wal_lsn_diff(pg_last_wal_receive_lsn(), pg_last_wal_replay_lsn()) END
"""


@dataclass(frozen=True)
class ReplayState:
    standby: bool  # a PostgreSQL server in recovery (read-only, replaying a primary's WAL)
    revision: int  # the newest graph revision this database has
    last_replay_age_s: float | None = None  # since the newest replayed commit was made on the primary
    paused: bool = False  # replay paused (pg_wal_replay_pause)
    unreplayed_bytes: int | None = None  # WAL received but not replayed yet

    def describe(self) -> str:
        if not self.standby:
            return f"primary at graph revision {self.revision}"
        parts = [f"standby at graph revision {self.revision}"]
        if self.last_replay_age_s is not None:
            parts.append(f"its newest replayed commit is {self.last_replay_age_s:.1f} s old")
        if self.unreplayed_bytes:
            parts.append(f"{self.unreplayed_bytes} bytes of WAL wait for replay")
        if self.paused:
            parts.append("replay is paused")
        return ", ".join(parts)


def replay_state(conn: sa.Connection) -> ReplayState:
    revision = current_revision(conn)
    if conn.dialect.name != "postgresql":
        return ReplayState(False, revision)
    standby, age, paused, behind = conn.exec_driver_sql(_STANDBY_SQL).one()
    return ReplayState(bool(standby), revision, None if age is None or not standby else max(0.0, float(age)),
                       bool(paused), None if behind is None else int(behind))
