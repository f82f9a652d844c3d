"""The single writer: a bounded queue of validated records, committed in groups.

Handlers enqueue and wait for their record's future; the writer thread takes up to
``batch_max`` queued records, commits them in one transaction, and resolves the futures only
after the commit. A group that fails as a whole is retried record by record, so one poisoned
record cannot take the others down with it. A record the store refuses for its own data resolves to a
ValidationError (INVALID_ARGUMENT: resending it cannot help); any other store failure stays the
exception itself (UNAVAILABLE: a resend may succeed once the store recovers).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future

from urbansg.core.records import KeyframeRecord, WriteOutcome
from graph_store.driver_errors import refused_for_its_data, store_refusal
from graph_store.store import Store
from urbansg.core.errors import OverloadedError

log = logging.getLogger(__name__)
IDLE_CHECKPOINT_S = 1.0  # checkpoint after this long without writes


class IngestWriter:
    def __init__(self, store: Store, queue_size: int = 512, batch_max: int = 64, queue_wait_s: float = 0.5):
        self.store = store
        self.batch_max = batch_max
        self.queue_wait_s = queue_wait_s
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ingest-writer", daemon=True)
        self.commits = 0

    @property
    def depth(self) -> int:
        """Records waiting to be written (the metrics' write-queue depth)."""
        return self._queue.qsize()

    def start(self) -> "IngestWriter":
        self._thread.start()
        return self

    def submit(self, record) -> Future:
        """Queue one record; its future resolves to a WriteOutcome after commit."""
        if self._stopping.is_set():
            raise OverloadedError("the server is shutting down")
        future: Future = Future()
        try:
            self._queue.put((record, future), timeout=self.queue_wait_s)
        except queue.Full:
            raise OverloadedError(f"the write queue is full ({self._queue.maxsize} waiting); retry later") from None
        return future

    def stop(self, timeout: float = 30.0) -> None:
        """Commit what is queued, then stop."""
        self._stopping.set()
        self._thread.join(timeout)

    def _take_group(self) -> list:
        try:
            group = [self._queue.get(timeout=0.1)]
        except queue.Empty:
            return []
        while len(group) < self.batch_max:
            try:
                group.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return group

    def _run(self) -> None:
        idle_since = time.monotonic()
        while not (self._stopping.is_set() and self._queue.empty()):
            group = self._take_group()
            if group:
                self._commit(group)
                idle_since = time.monotonic()
            elif time.monotonic() - idle_since > IDLE_CHECKPOINT_S:
                self._checkpoint()
                idle_since = time.monotonic()

    def _checkpoint(self) -> None:
        try:
            # re-cluster the current scene graph when its unclustered tail has grown (DuckDB; a no-op otherwise)
            self.store.compact_current_nodes()
        except Exception:  # noqa: BLE001 - only query speed depends on it: retried at the next idle moment
            log.exception("idle compaction of graph_current_nodes failed")
        try:
            self.store.checkpoint()
        except Exception:  # noqa: BLE001 - a failed checkpoint is retried at the next idle moment
            log.exception("idle checkpoint failed")

    def _commit(self, group: list) -> None:
        records = [record for record, _ in group]
        try:
            outcomes = self.store.write_ingest(records)
        except Exception:  # noqa: BLE001 - fall back to one transaction per record
            log.exception("group commit of %d records failed; retrying one by one", len(records))
            outcomes = [self._commit_one(record) for record in records]
        self.commits += 1
        for (_, future), outcome in zip(group, outcomes):
            if isinstance(outcome, WriteOutcome):
                future.set_result(outcome)
            else:
                future.set_exception(outcome)

    def _commit_one(self, record):
        try:
            return self.store.write_ingest([record])[0]
        except Exception as exc:  # noqa: BLE001 - reported to that record's caller only
            if refused_for_its_data(exc):
                log.warning("the store refused a record for its data: %s", exc)
                return store_refusal(exc, "keyframe" if isinstance(record, KeyframeRecord) else "observations")
            return exc
