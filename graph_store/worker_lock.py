"""One SLAM worker and one scene-graph builder per store at a time: the elected leader of its role.

Two workers of one role on one store would each publish revisions from their own state and interleave them.
PostgreSQL: a session-level advisory lock on a fixed key per role, held on a dedicated connection for the
worker's lifetime (the server drops it when that connection or its process dies, and a waiting standby takes
it). DuckDB: only one process can open the file anyway, so a process-wide registry (keyed by the database file)
covers the rest. Taking the lock also takes a **lease**: the role's epoch in ``worker_leases`` grows by one, and
the worker's revisions are written only while it still holds that epoch (:func:`check_lease`, inside the
revision's transaction). A leader whose lock connection dropped without it noticing is fenced off the moment a
standby takes over: its next revision is refused (StaleLeaseError) and nothing of it is written.
"""
from __future__ import annotations

import hashlib
import logging
import os
import socket
import threading
import time
from contextlib import contextmanager
from typing import Iterator

import sqlalchemy as sa

from graph_store.engine import duckdb_path
from dataclasses import dataclass

from urbansg.core.errors import StaleLeaseError, WorkerLockedError

log = logging.getLogger(__name__)

ROLES = {"slam": "SLAM worker", "scenegraph": "scene-graph builder"}


def advisory_key(role: str) -> int:
    """A fixed, positive 63-bit key per role (pg_try_advisory_lock takes a bigint)."""
    return int.from_bytes(hashlib.sha256(f"urbansg:{role}".encode()).digest()[:8], "big") >> 1


def _describe_self() -> str:
    return f"pid {os.getpid()} on {socket.gethostname()}, thread {threading.current_thread().name}"


class _PostgresLock:
    def __init__(self, store, role: str):
        self.store, self.role, self.key = store, role, advisory_key(role)
        self.conn: sa.Connection | None = None

    def try_acquire(self) -> bool:
        self.conn = self.store.engine.connect().execution_options(isolation_level="AUTOCOMMIT")
        try:
            if self.conn.execute(sa.text("SELECT pg_try_advisory_lock(:key)"), {"key": self.key}).scalar():
                # names the holder in the message a second worker prints (application_name: at most 63 bytes)
                name = f"urbansg {self.role}: {_describe_self()}"[:63]
                self.conn.execute(sa.text("SELECT set_config('application_name', :name, false)"), {"name": name})
                return True
        except BaseException:
            self.release()
            raise
        self.conn.close()  # holds nothing: back into the pool
        self.conn = None
        return False

    def holder(self) -> str:
        with self.store.engine.connect() as conn:
            row = conn.execute(sa.text(
                "SELECT a.pid, a.application_name, a.client_addr, a.backend_start FROM pg_locks l "
                "JOIN pg_stat_activity a ON a.pid = l.pid "
                "WHERE l.locktype = 'advisory' AND l.granted AND l.objsubid = 1 "
                "AND l.database = (SELECT oid FROM pg_database WHERE datname = current_database()) "
                "AND l.classid::bigint = :hi AND l.objid::bigint = :lo"),
                {"hi": self.key >> 32, "lo": self.key & 0xFFFFFFFF}).first()
        if row is None:
            return "a session that has just let go (try again)"
        since = row.backend_start.strftime("%Y-%m-%d %H:%M:%S") if row.backend_start else "?"
        return (f"'{row.application_name or 'unnamed'}' (PostgreSQL backend {row.pid}, "
                f"client {row.client_addr or 'local socket'}, since {since})")

    def release(self) -> None:
        if self.conn is not None:
            try:  # unlocked before the session closes: closing ends the lock only once the backend has exited,
                # and a worker taking the role right after would find it still held
                self.conn.execute(sa.text("SELECT pg_advisory_unlock(:key)"), {"key": self.key})
            except sa.exc.DBAPIError:
                pass  # the session is gone already (terminated): so is its lock
            self.conn.invalidate()  # closes the session; never back into the pool
            self.conn.close()
            self.conn = None


_held_in_process: dict[tuple[str, str], str] = {}
_registry_lock = threading.Lock()


class _ProcessLock:
    def __init__(self, store, role: str):
        path = duckdb_path(store.url)
        self.key = (os.path.realpath(path) if path else f"memory:{id(store)}", role)

    def try_acquire(self) -> bool:
        with _registry_lock:
            if self.key in _held_in_process:
                return False
            _held_in_process[self.key] = f"{_describe_self()}, since {time.strftime('%H:%M:%S')}"
            return True

    def holder(self) -> str:
        with _registry_lock:
            return _held_in_process.get(self.key, "a worker that has just let go (try again)")

    def release(self) -> None:
        with _registry_lock:
            _held_in_process.pop(self.key, None)


@dataclass(frozen=True)
class Lease:
    """The role's epoch this worker took with its lock: what its revisions are fenced by."""
    role: str
    epoch: int
    holder: str


@contextmanager
def worker_lock(store, role: str, *, wait: bool = False, stop: threading.Event | None = None,
                poll_s: float = 1.0) -> Iterator[Lease | None]:
    """Hold the store's lock for ``role`` ('slam' | 'scenegraph') over the body.

    Taken: yields the new Lease. Held by another worker: raises WorkerLockedError at once, or with ``wait`` polls
    every ``poll_s`` until it is free (yields the Lease) or ``stop`` is set (yields None: do not run).
    """
    lock = _PostgresLock(store, role) if store.dialect == "postgresql" else _ProcessLock(store, role)
    what = ROLES[role]
    if not _acquire(lock, role, wait, stop or threading.Event(), poll_s):
        yield None
        return
    try:
        lease = _take_lease(store, role)
        log.info("this %s holds the %s lock of %s (epoch %d)", what, role, store.url.rsplit("@", 1)[-1], lease.epoch)
        yield lease
    finally:
        lock.release()


def lead(store, role: str, body, *, wait: bool, stop: threading.Event) -> None:
    """Run ``body(lease)`` while leading ``role`` until ``stop``. A leader that loses its lease (StaleLeaseError
    from a fenced revision) stops writing: with ``wait`` it stands by for the role again, without it the error
    goes to the caller."""
    what = ROLES[role]
    while not stop.is_set():
        with worker_lock(store, role, wait=wait, stop=stop) as lease:
            if lease is None:
                return
            try:
                body(lease)
                return
            except StaleLeaseError as exc:
                log.error("%s: %s", what, exc)
                if not wait:
                    raise


def _take_lease(store, role: str) -> Lease:
    """The next epoch of ``role``; only the lock holder gets here, so the read and the write do not race."""
    holder = _describe_self()
    with store.write() as conn:
        epoch = conn.execute(sa.text("SELECT epoch FROM worker_leases WHERE role = :role"), {"role": role}).scalar()
        params = {"role": role, "epoch": (epoch or 0) + 1, "holder": holder, "at": time.time()}
        if epoch is None:
            conn.execute(sa.text("INSERT INTO worker_leases (role, epoch, holder, acquired_at) "
                                 "VALUES (:role, :epoch, :holder, :at)"), params)
        else:
            conn.execute(sa.text("UPDATE worker_leases SET epoch = :epoch, holder = :holder, acquired_at = :at "
                                 "WHERE role = :role"), params)
    return Lease(role, params["epoch"], holder)


def lease_holder(store, role: str) -> str | None:
    """Who took ``role``'s newest lease ('pid N on HOST, thread T'); it may have ended since (see the lock)."""
    with store.read() as conn:
        return conn.execute(sa.text("SELECT holder FROM worker_leases WHERE role = :role"), {"role": role}).scalar()


def holder_is(holder: str | None, pid: int) -> bool:
    """Whether a lease holder string names process ``pid`` on this host."""
    return holder is not None and holder.startswith(f"pid {pid} on {socket.gethostname()},")


def check_lease(conn, lease: Lease | None) -> None:
    """Inside a revision's transaction: refuse it unless ``lease`` is still the role's current one. On PostgreSQL
    the row stays locked until the transaction ends, so a standby taking over waits for this revision (or this
    revision sees its epoch); ``None`` (a worker run without a lock, as in tests) checks nothing."""
    if lease is None:
        return
    lock = " FOR UPDATE" if conn.dialect.name == "postgresql" else ""
    row = conn.execute(sa.text(f"SELECT epoch, holder FROM worker_leases WHERE role = :role{lock}"),
                       {"role": lease.role}).first()
    if row is None or row.epoch != lease.epoch:
        now = "nobody" if row is None else f"epoch {row.epoch} ({row.holder})"
        raise StaleLeaseError(f"this {ROLES[lease.role]} (epoch {lease.epoch}) lost its lease to {now}: another "
                              f"worker leads the role now; this one stops writing")


def _acquire(lock, role: str, wait: bool, stop: threading.Event, poll_s: float) -> bool:
    what = ROLES[role]
    if lock.try_acquire():
        return True
    if not wait:
        raise WorkerLockedError(f"the {role} lock of this store is held by {lock.holder()}: another {what} "
                                f"already runs on it. Stop that one first (one per store), or start this one "
                                f"with --wait to take over when it stops")
    log.info("waiting for the %s lock of this store (another %s holds it: %s)", role, what, lock.holder())
    while not stop.wait(poll_s):
        if lock.try_acquire():
            return True
    return False
