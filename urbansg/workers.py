"""Background workers that `urbansg serve` hosts next to the gRPC services: the SLAM worker, the scene-graph builder.

DuckDB allows one writing process, so on DuckDB a worker runs as a thread of the server process, on the
server's own Store (it then shares the GIL with ingest: GTSAM and small_gicp hold it while they run).
On PostgreSQL each worker is a child process (`urbansg slam --db URL`), which is what REFERENCE advises; it dies
with the server (urbansg.lifeline). ``WorkerSupervisor`` starts them, restarts a failed one and reports.
"""
from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

from graph_store.store import Store
from urbansg.core.config import Settings
from graph_store.worker_lock import holder_is, lease_holder
from urbansg.core.errors import UrbansgError
from urbansg.lifeline import child_env

log = logging.getLogger(__name__)


class HostedWorker:
    """One worker: ``start()`` (again, to restart it) and ``stop()``; ``alive`` says whether it still runs,
    ``failure`` why it ended."""

    def __init__(self, name: str, store: Store, stopping: threading.Event, cli_args: list[str], make_runner):
        self.name = name
        self.store = store
        self.stopping = stopping
        self.cli_args = cli_args
        self.make_runner = make_runner  # store -> callable(stop_event); used in-process on DuckDB
        self._thread: threading.Thread | None = None
        self._process: subprocess.Popen | None = None
        self._failure = "returned without being asked to stop"

    def start(self) -> "HostedWorker":
        if self.store.dialect == "duckdb":
            self._thread = threading.Thread(target=self._run_thread, name=f"{self.name}-worker", daemon=True)
            self._thread.start()
        else:
            # no preexec_fn: the child asks for the parent-death signal itself (see urbansg/lifeline.py)
            # --wait: where another server's worker leads the role, this one stands by to take over
            self._process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", *self.cli_args,
                                              "--db", self.store.url, "--wait"], env=child_env())
        log.info("%s worker started (%s)", self.name, "thread" if self._thread else f"pid {self._process.pid}")
        return self

    def _run_thread(self) -> None:
        self._failure = "returned without being asked to stop"
        try:
            self.make_runner(self.store)(self.stopping)
        except UrbansgError as exc:  # a known refusal (e.g. another worker holds the lock): one line is enough
            self._failure = f"refused: {exc}"
            log.error("%s worker stopped: %s; ingest continues", self.name, exc)
        except Exception as exc:  # noqa: BLE001 - a failing worker must not take the ingest server down
            self._failure = f"raised {exc!r}"
            log.exception("%s worker stopped with an error; ingest continues", self.name)

    @property
    def alive(self) -> bool:
        if self._thread is not None:
            return self._thread.is_alive()
        return self._process is not None and self._process.poll() is None

    @property
    def leads(self) -> bool:
        """Whether it runs and holds its role's lease (a hosted process with --wait may be standing by)."""
        if not self.alive:
            return False
        if self._thread is not None:  # DuckDB: the role's lock is this process's, and this thread took it
            return True
        return holder_is(lease_holder(self.store, self.name), self._process.pid)

    @property
    def pid(self) -> int | None:
        """The child process's id (PostgreSQL); None for a thread."""
        return self._process.pid if self._process is not None else None

    @property
    def failure(self) -> str:
        """Why the worker ended (meaningful once ``alive`` is False)."""
        if self._process is None:
            return self._failure
        code = self._process.poll()
        if code is not None and code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exited with code {code}" + (" (its 'error:' line is in this log)" if code == 2 else "")

    def stop(self, timeout_s: float = 30.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()
            try:
                self._process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._process.kill()


@dataclass
class _Watched:
    worker: HostedWorker
    failures: int = 0  # in a row; forgiven once the worker has stayed up for stable_s
    started_at: float = 0.0
    restart_at: float | None = None
    gave_up: bool = False


class WorkerSupervisor:
    """Starts the hosted workers and checks ``alive`` every ``check_s``: a dead one is logged with its reason and
    restarted after a backoff (doubling from ``backoff_s`` up to ``max_backoff_s``), at most ``max_restarts``
    times in a row. ``on_change(all_alive)`` is called whenever that changes (the server's health follows it).

    It starts the workers on its own thread too: Linux sends a child the parent-death signal when the thread that
    forked it ends, and this thread lives until ``stop()``.
    """

    def __init__(self, workers: list[HostedWorker], stopping: threading.Event, on_change, *, check_s: float = 0.5,
                 max_restarts: int = 5, backoff_s: float = 1.0, max_backoff_s: float = 30.0, stable_s: float = 60.0,
                 on_check=None):
        self.watched = [_Watched(worker) for worker in workers]
        self.stopping = stopping
        self.on_change = on_change
        self.on_check = on_check  # called with the workers after every check (per-role health)
        self.check_s, self.max_restarts, self.stable_s = check_s, max_restarts, stable_s
        self.backoff_s, self.max_backoff_s = backoff_s, max_backoff_s
        self.all_alive = True  # as the server reports when it starts
        self._halt = threading.Event()
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, name="worker-supervisor", daemon=True)

    def start(self) -> "WorkerSupervisor":
        """Returns once every worker has been started."""
        self._thread.start()
        self._started.wait()
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop supervising. Linux then SIGTERMs the child processes this thread forked; the owner still calls
        each worker's ``stop()`` (threads, and waiting for the processes)."""
        self._halt.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            for watched in self.watched:
                self._start(watched)
        finally:
            self._started.set()
        while not self._halt.wait(self.check_s):  # not on `stopping`: ending early would SIGTERM the children
            self._check()

    def _start(self, watched: _Watched) -> None:
        watched.started_at, watched.restart_at = time.monotonic(), None
        try:
            watched.worker.start()
        except Exception:  # noqa: BLE001 - e.g. no resources to fork: counted as a failure at the next check
            log.exception("%s worker could not be started", watched.worker.name)

    def _check(self) -> None:
        if self.stopping.is_set():  # workers end on purpose during shutdown
            return
        now = time.monotonic()
        for watched in self.watched:
            if watched.worker.alive:
                if watched.failures and now - watched.started_at > self.stable_s:
                    watched.failures = 0
            elif watched.restart_at is None and not watched.gave_up:
                self._failed(watched, now)
            elif watched.restart_at is not None and now >= watched.restart_at:
                self._start(watched)
        all_alive = all(watched.worker.alive for watched in self.watched)
        if all_alive != self.all_alive:
            self.all_alive = all_alive
            self.on_change(all_alive)
        if self.on_check is not None:
            try:
                self.on_check([watched.worker for watched in self.watched])
            except Exception as exc:  # noqa: BLE001 - e.g. the database is briefly unreachable: next check
                log.warning("worker health check failed: %s", exc)

    def _failed(self, watched: _Watched, now: float) -> None:
        name, reason = watched.worker.name, watched.worker.failure
        watched.failures += 1
        if watched.failures > self.max_restarts:
            watched.gave_up = True
            log.error("%s worker failed (%s) %d times in a row: giving up; ingest continues without it, health "
                      "stays NOT_SERVING until the server is restarted", name, reason, watched.failures)
            return
        delay = min(self.backoff_s * 2 ** (watched.failures - 1), self.max_backoff_s)
        log.error("%s worker failed (%s): restarting it in %.1f s (restart %d of at most %d in a row)",
                  name, reason, delay, watched.failures, self.max_restarts)
        watched.restart_at = now + delay


def slam_worker(store: Store, stopping: threading.Event, settings: Settings) -> HostedWorker:
    """The SLAM worker with the server's configuration (a child process reads the same file and environment)."""
    def make_runner(shared_store: Store):
        from slam.worker import SlamWorker

        return SlamWorker(shared_store, settings.slam).run

    return HostedWorker("slam", store, stopping, ["slam"], make_runner)


def scene_graph_builder(store: Store, stopping: threading.Event, settings: Settings) -> HostedWorker:
    def make_runner(shared_store: Store):
        from scenegraph.builder import run_builder_on

        return lambda stop: run_builder_on(shared_store, stop, config=settings.scenegraph)

    return HostedWorker("scenegraph", store, stopping, ["scenegraph"], make_runner)
