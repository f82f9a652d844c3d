"""Background workers that `urbansg serve` hosts next to the gRPC services: the SLAM worker, the scene-graph builder.

DuckDB allows one writing process, so on DuckDB a worker runs as a thread of the server process, on the
server's own Store (it then shares the GIL with ingest: GTSAM and small_gicp hold it while they run).
On PostgreSQL each worker is a child process (`urbansg slam --db URL`), which is what REFERENCE advises.
"""
from __future__ import annotations

import logging
import subprocess
import sys
import threading

from graph_store.store import Store

log = logging.getLogger(__name__)


class HostedWorker:
    """One worker: ``start()`` and ``stop()``; ``alive`` says whether it still runs."""

    def __init__(self, name: str, store: Store, stopping: threading.Event, cli_args: list[str], make_runner):
        self.name = name
        self.store = store
        self.stopping = stopping
        self.cli_args = cli_args
        self.make_runner = make_runner  # store -> callable(stop_event); used in-process on DuckDB
        self._thread: threading.Thread | None = None
        self._process: subprocess.Popen | None = None

    def start(self) -> "HostedWorker":
        if self.store.dialect == "duckdb":
            self._thread = threading.Thread(target=self._run_thread, name=f"{self.name}-worker", daemon=True)
            self._thread.start()
        else:
            self._process = subprocess.Popen([sys.executable, "-m", "urbansg.cli", *self.cli_args,
                                              "--db", self.store.url])
        log.info("%s worker started (%s)", self.name, "thread" if self._thread else f"pid {self._process.pid}")
        return self

    def _run_thread(self) -> None:
        try:
            self.make_runner(self.store)(self.stopping)
        except Exception:  # noqa: BLE001 - a failing worker must not take the ingest server down
            log.exception("%s worker stopped with an error; ingest continues", self.name)

    @property
    def alive(self) -> bool:
        if self._thread is not None:
            return self._thread.is_alive()
        return self._process is not None and self._process.poll() is None

    def stop(self, timeout_s: float = 30.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()
            try:
                self._process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._process.kill()


def slam_worker(store: Store, stopping: threading.Event) -> HostedWorker:
    def make_runner(shared_store: Store):
        from slam.worker import SlamWorker

        return SlamWorker(shared_store).run

    return HostedWorker("slam", store, stopping, ["slam"], make_runner)


def scene_graph_builder(store: Store, stopping: threading.Event) -> HostedWorker:
    def make_runner(shared_store: Store):
        from scenegraph.builder import run_builder_on

        return lambda stop: run_builder_on(shared_store, stop)

    return HostedWorker("scenegraph", store, stopping, ["scenegraph"], make_runner)
