"""Workers live and die with their owner: no orphans after a SIGKILLed server, one worker of each role per store,
and hosted workers restarted (health NOT_SERVING while one is down)."""
from __future__ import annotations

import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from graph_store import open_store
from graph_store.migrate import upgrade_to_head
from helpers import TOKENS, make_settings
from urbansg.server import IngestServer
from urbansg.workers import WorkerSupervisor
from urbansg.core.errors import WorkerLockedError
from urbansg.procs import free_port, wait_healthy

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


# -- helpers ---------------------------------------------------------------------------------------
def children_of(pid: int) -> list[int]:
    """Live (not zombie) child processes of ``pid``, from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            state_ppid = _state_and_ppid(int(entry.name))
            if state_ppid and state_ppid[1] == pid and state_ppid[0] != "Z":
                found.append(int(entry.name))
    return found


def running(pid: int) -> bool:
    state_ppid = _state_and_ppid(pid)
    return state_ppid is not None and state_ppid[0] != "Z"


def _state_and_ppid(pid: int) -> tuple[str, int] | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # the command name may hold spaces and parentheses
    return fields[0], int(fields[1])


def wait_until(predicate, timeout_s: float, what: str, interval_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def kill_all(pids) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


class HealthWatch:
    """Every overall ('') health status the server sends, through a real gRPC Health.Watch stream."""

    def __init__(self, address: str):
        self.channel = grpc.insecure_channel(address)
        self.statuses: queue.Queue[int] = queue.Queue()
        self.stream = health_pb2_grpc.HealthStub(self.channel).Watch(health_pb2.HealthCheckRequest(service=""))
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        try:
            for response in self.stream:
                self.statuses.put(response.status)
        except grpc.RpcError:
            pass

    def expect(self, status: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                if self.statuses.get(timeout=left) == status:
                    return
            except queue.Empty:
                break
        raise AssertionError(f"health never became {health_pb2.HealthCheckResponse.ServingStatus.Name(status)}")

    def close(self) -> None:
        self.stream.cancel()
        self.channel.close()


def worker_process(role: str, db_url: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "urbansg.cli", role, "--db", db_url, *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def read_until(process: subprocess.Popen, needle: str, timeout_s: float) -> list[str]:
    """Lines of the process's stderr up to the first holding ``needle``."""
    lines: list[str] = []
    found = threading.Event()

    def pump():
        for line in process.stderr:
            lines.append(line)
            if needle in line:
                found.set()
                return

    threading.Thread(target=pump, daemon=True).start()
    if not found.wait(timeout_s):
        raise AssertionError(f"{needle!r} never appeared in {process.args[3]}'s log: {''.join(lines)[-2000:]}")
    return lines


def run_in_thread(target, *args, **kwargs) -> tuple[threading.Thread, list]:
    """Start ``target`` on a thread; the list receives the exception it raised, if any."""
    raised: list = []

    def body():
        try:
            target(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - the test inspects it
            raised.append(exc)

    thread = threading.Thread(target=body, daemon=True)
    thread.start()
    return thread, raised


def slam_runner(store, stop, **kwargs):
    from slam.worker import SlamWorker

    SlamWorker(store).run(stop, **kwargs)


def builder_runner(store, stop, **kwargs):
    from scenegraph.builder import run_builder_on

    run_builder_on(store, stop, 0.2, **kwargs)


RUNNERS = {"slam": slam_runner, "scenegraph": builder_runner}


# -- 1. children die with the server ---------------------------------------------------------------
@pytest.mark.postgres
def test_hosted_worker_processes_die_with_a_sigkilled_server(pg_url):
    upgrade_to_head(pg_url)
    port = free_port()
    env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in TOKENS.items())}
    server = subprocess.Popen([sys.executable, "-m", "urbansg.cli", "serve", "--db", pg_url, "--listen",
                               f"127.0.0.1:{port}", "--slam", "--scenegraph"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        wait_healthy(f"127.0.0.1:{port}", server)
        workers = wait_until(lambda: (found := children_of(server.pid)) and len(found) == 2 and found, 30,
                             "the SLAM worker and the scene-graph builder processes")
        server.send_signal(signal.SIGKILL)
        server.wait(10)
        wait_until(lambda: not any(running(pid) for pid in workers), 30,
                   f"the worker processes {workers} to exit after their server was SIGKILLed")
    finally:
        kill_all([server.pid, *workers])
        server.wait(10)


# -- 2. one worker of each role per store ----------------------------------------------------------
@pytest.mark.parametrize("role", ["slam", "scenegraph"])
def test_a_second_worker_on_the_same_store_is_refused(store_url, role, caplog):
    """The second worker fails at once (DuckDB: a second Store on the same file in the same process)."""
    runner = RUNNERS[role]
    caplog.set_level(logging.INFO)
    with open_store(store_url) as first, open_store(store_url) as second:
        stop_first, stop_second = threading.Event(), threading.Event()
        running_first, raised_first = run_in_thread(runner, first, stop_first)
        wait_until(lambda: f"holds the {role} lock" in caplog.text, 10, "the first worker to hold the lock")
        running_second, raised_second = run_in_thread(runner, second, stop_second)
        running_second.join(10)
        for stop, thread in ((stop_first, running_first), (stop_second, running_second)):
            stop.set()
            thread.join(30)
    assert not raised_first
    assert len(raised_second) == 1 and isinstance(raised_second[0], WorkerLockedError), raised_second
    message = str(raised_second[0])
    assert role in message and "\n" not in message


@pytest.mark.parametrize("role", ["slam", "scenegraph"])
def test_a_waiting_worker_takes_over_when_the_holder_stops(store_url, role, caplog):
    runner = RUNNERS[role]
    caplog.set_level(logging.INFO)
    with open_store(store_url) as first, open_store(store_url) as second:
        stop_first, stop_second = threading.Event(), threading.Event()
        running_first, raised_first = run_in_thread(runner, first, stop_first)
        wait_until(lambda: f"holds the {role} lock" in caplog.text, 10, "the first worker to hold the lock")
        running_second, raised_second = run_in_thread(runner, second, stop_second, wait=True)
        wait_until(lambda: "waiting" in caplog.text, 10, "the second worker to say it waits")
        assert running_second.is_alive()
        stop_first.set()
        running_first.join(30)
        wait_until(lambda: caplog.text.count(f"holds the {role} lock") == 2, 10, "the second worker to take over")
        stop_second.set()
        running_second.join(30)
    assert not raised_first and not raised_second


@pytest.mark.postgres
@pytest.mark.parametrize("role", ["slam", "scenegraph"])
def test_a_second_worker_process_fails_with_one_line(pg_url, role):
    upgrade_to_head(pg_url)
    first = worker_process(role, pg_url)
    second = None
    try:
        read_until(first, f"holds the {role} lock", 60)
        started = time.monotonic()
        second = worker_process(role, pg_url)
        _, stderr = second.communicate(timeout=60)
        assert second.returncode != 0
        assert time.monotonic() - started < 30
        assert "Traceback" not in stderr
        errors = [line for line in stderr.splitlines() if line.startswith("error:")]  # its log has INFO lines too
        assert len(errors) == 1 and role in errors[0] and "--wait" in errors[0], stderr
        assert stderr.rstrip().endswith(errors[0])
    finally:
        for process in (first, second):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait(10)


# -- 3. supervision and health ---------------------------------------------------------------------
class FakeWorker:
    """Stands in for a HostedWorker: dies when told to, counts its starts."""

    name = "fake"

    def __init__(self, fail_after_starts: int = 0):
        self.starts = 0
        self.fail_after_starts = fail_after_starts
        self.alive = False
        self.failure = "exited with code 1"

    def start(self):
        self.starts += 1
        self.alive = self.starts > self.fail_after_starts
        return self


def test_supervisor_restarts_with_backoff_then_gives_up(caplog):
    caplog.set_level(logging.INFO)
    worker, stopping, changes = FakeWorker(fail_after_starts=100), threading.Event(), []
    supervisor = WorkerSupervisor([worker], stopping, changes.append, check_s=0.02, max_restarts=3,
                                  backoff_s=0.05).start()
    wait_until(lambda: "giving up" in caplog.text, 10, "the supervisor to give up")
    stopping.set()
    supervisor.stop()
    assert worker.starts == 4  # the first start and three restarts
    assert changes == [False]
    assert caplog.text.count("exited with code 1") >= 3


def test_supervisor_reports_down_then_up_after_a_successful_restart():
    worker, stopping, changes = FakeWorker(fail_after_starts=1), threading.Event(), []
    supervisor = WorkerSupervisor([worker], stopping, changes.append, check_s=0.02, backoff_s=0.05).start()
    wait_until(lambda: changes == [False, True], 10, "down, then up")
    stopping.set()
    supervisor.stop()
    assert worker.starts == 2


def test_health_is_not_serving_while_a_hosted_thread_worker_is_down(tmp_path):
    url = f"duckdb:///{tmp_path / 'supervised.duckdb'}"
    upgrade_to_head(url)
    fail_now, runs = threading.Event(), []

    def make_failing_runner(_store):
        def run(stop):
            runs.append(1)
            if len(runs) == 1:  # the first run fails when told to, the restarted one runs until stopped
                fail_now.wait(30)
                raise RuntimeError("injected failure")
            stop.wait()
        return run

    server = IngestServer(make_settings(url, slam=True), open_store(url))
    server.workers[0].make_runner = make_failing_runner
    server.start()
    watch = HealthWatch(f"127.0.0.1:{server.port}")
    try:
        watch.expect(SERVING, 10)
        fail_now.set()
        watch.expect(NOT_SERVING, 10)
        watch.expect(SERVING, 15)
        assert len(runs) == 2 and all(w.alive for w in server.workers)
    finally:
        watch.close()
        server.stop(grace_s=1.0)


@pytest.mark.postgres
def test_health_is_not_serving_while_a_hosted_worker_process_is_down(start_server, pg_url):
    server, address = start_server(pg_url, slam=True)
    slam = server.workers[0]
    killed = slam.pid
    watch = HealthWatch(address)
    try:
        watch.expect(SERVING, 10)
        os.kill(killed, signal.SIGKILL)
        watch.expect(NOT_SERVING, 10)
        watch.expect(SERVING, 30)
        assert slam.alive and slam.pid != killed
    finally:
        watch.close()
