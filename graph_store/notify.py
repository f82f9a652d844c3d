"""Wake-ups instead of polling, on PostgreSQL: a write that gives a worker something to do sends a notification
(``pg_notify``, delivered when its transaction commits) and the worker waits on ``LISTEN`` for it.

Channels: ``ingest`` (keyframes and observation batches stored: the SLAM worker and the builder), ``pose_revisions``
(the builder, the transforms streams), ``graph_revisions`` (the event streams). A waiter still wakes after its
poll interval without a notification (a missed one costs one interval, never a stall); on DuckDB, where readers
and writers share one process, waiting is that poll interval alone.
"""
from __future__ import annotations

import logging
import threading
import time

import sqlalchemy as sa

log = logging.getLogger(__name__)

CHANNELS = {"ingest": "urbansg_ingest", "pose_revisions": "urbansg_pose_revisions",
            "graph_revisions": "urbansg_graph_revisions"}


def notify(conn: sa.Connection, channel: str) -> None:
    """Inside a write transaction: wake the listeners of ``channel`` when it commits (PostgreSQL; no-op on DuckDB)."""
    if conn.dialect.name == "postgresql":
        conn.execute(sa.text("SELECT pg_notify(:channel, '')"), {"channel": CHANNELS[channel]})


def _listening(store, channels):
    """A psycopg connection of its own, listening on ``channels`` (PostgreSQL); None on DuckDB and on a hot
    standby (notifications are not replicated and a standby cannot LISTEN: its readers poll)."""
    if store.dialect != "postgresql":
        return None
    raw = store.engine.raw_connection()
    conn = raw.driver_connection
    raw.detach()  # its own session for as long as it listens, never back into the pool
    conn.autocommit = True
    if conn.execute("SELECT pg_is_in_recovery()").fetchone()[0]:
        log.info("a hot standby cannot LISTEN: %s polled", ", ".join(channels))
        conn.close()
        return None
    for channel in channels:
        conn.execute(f"LISTEN {CHANNELS[channel]}")
    return conn


class Waiter:
    """Waits for a notification on any of ``channels``, for at most a fallback interval, then the caller looks
    anyway. Holds one dedicated PostgreSQL connection (``close()`` it); without one (DuckDB, or the connection
    was lost) ``listening`` is False and the caller waits its poll interval instead. Notifications that arrived
    while nobody waited are taken by the next wait, so work committed between two waits is never slept through."""

    def __init__(self, store, *channels: str):
        self._conn = _listening(store, channels)

    @property
    def listening(self) -> bool:
        return self._conn is not None

    def wait(self, poll_s: float, fallback_s: float, stop: threading.Event) -> bool:
        """An idle worker's wait: ``poll_s`` at least (a worker woken by every commit would split its work into
        many small revisions), then until a notification (True), ``fallback_s`` in all, or ``stop`` (seen within
        half a second). Without a listening connection: ``poll_s``, as polling does."""
        if stop.wait(poll_s) or self._conn is None:
            return False
        deadline = time.monotonic() + fallback_s - poll_s
        while not stop.is_set() and (remaining := deadline - time.monotonic()) > 0:
            if self._conn is None:
                stop.wait(remaining)
                return False
            try:
                if any(True for _ in self._conn.notifies(timeout=min(remaining, 0.5), stop_after=1)):
                    for _ in self._conn.notifies(timeout=0):  # the others queued meanwhile: one step serves all
                        pass
                    return True
            except Exception as exc:  # noqa: BLE001 - a lost listening connection falls back to polling
                log.warning("lost the notification connection (%s); polling from now on", exc)
                self.close()
        return False

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None


class Broadcast:
    """One listening connection per Store and channel, shared by any number of waiters (a server's transforms and
    event streams: one connection for all their subscribers, not one each). ``generation`` counts the
    notifications seen; a waiter reads it before it reads the store and waits for it to change, so a notification
    that lands between its read and its wait is not slept through. Without a listening connection (DuckDB, or it
    was lost) a wait is the caller's poll interval."""

    def __init__(self, store, channel: str):
        self.generation = 0
        self._changed = threading.Condition()
        self._closed = threading.Event()
        self._thread = None
        self._conn = _listening(store, (channel,))
        if self._conn is not None:
            self._thread = threading.Thread(target=self._pump, name=f"listen-{channel}", daemon=True)
            self._thread.start()

    @property
    def listening(self) -> bool:
        return self._conn is not None

    def _pump(self) -> None:
        while not self._closed.is_set():
            try:
                woken = any(True for _ in self._conn.notifies(timeout=0.5, stop_after=1))
                if woken:
                    for _ in self._conn.notifies(timeout=0):
                        pass
            except Exception as exc:  # noqa: BLE001 - waiters fall back to polling
                if not self._closed.is_set():
                    log.warning("lost the notification connection (%s); streams poll from now on", exc)
                self._conn = None
                woken = True  # wake everyone so they see the fallback
            if woken:
                with self._changed:
                    self.generation += 1
                    self._changed.notify_all()
            if self._conn is None:
                return

    def wait(self, seen: int, poll_s: float, fallback_s: float, stop: threading.Event) -> None:
        """Until ``generation`` differs from ``seen`` (at most ``fallback_s``), or ``stop``; ``poll_s`` when not
        listening."""
        if self._conn is None:
            stop.wait(poll_s)
            return
        deadline = time.monotonic() + fallback_s
        with self._changed:
            while self.generation == seen and not stop.is_set() and (left := deadline - time.monotonic()) > 0:
                self._changed.wait(min(left, 0.5))

    def close(self) -> None:
        self._closed.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self._conn is not None:
            self._conn.close()
            self._conn = None
