"""The fault-injection suite's harness (tests/service/test_fault_injection.py): the server as a real process,
agents that record every answer, content with a fingerprint per (agent, seq), reading the store back, mounts."""
from __future__ import annotations

import hashlib
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import grpc
import numpy as np
import pytest
import sqlalchemy as sa
from scipy.spatial.transform import Rotation

from graph_store import open_store
from ingest.client import CODE_BY_NUMBER, AgentClient
from urbansg.core.geometry import matrix_from_tq, tq_from_matrix
from urbansg.procs import free_port, wait_healthy


# -- knobs -------------------------------------------------------------------------------------------------
KILL_CYCLES = {"duckdb": 50, "postgresql": 20}  # SIGKILL + restart cycles per backend
STREAM_WINDOW_S = (0.2, 1.5)  # streaming time between the server answering again and the next SIGKILL
KILL_AGENTS = ("a1", "a2", "a3")
N_POINTS = 2000  # points per keyframe scan (32 KB)
AGENT_RATE_HZ = 20.0  # keyframes/s each agent of the kill test offers (the rest of the suite sends unpaced)
DISK_SIZE = "64m"  # the tmpfs the disk-full test fills
FILLER_BYTES = 16 << 20  # of it, taken by a file before the server starts, deleted to free space mid-test
LOAD_AGENTS = 12
LOAD_SECONDS = float(os.environ.get("URBANSG_FAULTS_LOAD_SECONDS", "60"))  # streaming time of the load test
LOAD_POINTS = 5000
LOAD_MEMORY_LIMIT = "1GB"  # URBANSG_STORE__DUCKDB_MEMORY_LIMIT of the load test's server
LOAD_MEMORY_LIMIT_BYTES = 10**9  # DuckDB reads "GB" as 1000^3 bytes ("GiB" would be 1024^3)
# RSS beyond DuckDB's cap: the interpreter with grpc, numpy, pyarrow, scipy, open3d... imported (about 0.3 GB
# idle, measured), the messages the server may hold (write queue 512 + 64 per stream x 12 streams, 80 KB each:
# about 0.1 GB, plus gRPC's receive buffers) and allocator slack. 1.5 GB is several times that: a breach means
# memory that nothing bounds (a leak, or DuckDB not honouring its limit), not a tight estimate.
RSS_ALLOWANCE_BYTES = int(1.5 * 2**30)
FLUSH_TIMEOUT_S = 300.0  # for every client to have all its messages answered at the end
SERVER_START_TIMEOUT_S = 180.0  # a restart replays DuckDB's WAL; generous on a loaded machine
TOKENS = {f"a{i}": f"tok-a{i}" for i in range(1, LOAD_AGENTS + 1)}
STAMP_BASE = time.time() - 86_400.0  # stamps 0.1 s apart from a day ago: inside the accepted window (10 years back)
BAD_CODES = {grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN}



# -- content: distinct per (agent, seq), and its fingerprint -------------------------------------------------
def keyframe(agent: str, seq: int, n_points: int = N_POINTS) -> tuple[float, np.ndarray, np.ndarray]:
    """(stamp, T_odom_keyframe, points) of one keyframe, a function of (agent, seq) only."""
    seed = int.from_bytes(hashlib.sha256(f"{agent}/{seq}".encode()).digest()[:8], "little")
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed % 2**32).as_matrix()
    T[:3, 3] = rng.uniform(-500, 500, 3)
    return STAMP_BASE + 0.1 * seq, T, rng.normal(0, 10, (n_points, 4)).astype("<f4")


def fingerprint(scan: bytes, T: np.ndarray, stamp: float) -> str:
    return hashlib.sha256(scan + np.ascontiguousarray(T, dtype="<f8").tobytes() + struct.pack("<d", stamp)).hexdigest()


def sent_fingerprint(stamp: float, T: np.ndarray, points: np.ndarray) -> str:
    """What the store must give back: it keeps a pose as translation + quaternion (graph_store.columns), so the
    pose read back is matrix_from_tq(tq_from_matrix(T)), deterministically; the scan is kept byte for byte."""
    return fingerprint(points.tobytes(), matrix_from_tq(*tq_from_matrix(T)), stamp)


# -- the server as a real process --------------------------------------------------------------------------
def _proc_stat(pid: int) -> tuple[str, int, int] | None:
    """(state, parent pid, start time) of a process, None when it is gone."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = raw[raw.rindex(")") + 2:].split()
    return fields[0], int(fields[1]), int(fields[19])


def _descendants(pid: int) -> set[tuple[int, int]]:
    """(pid, start time) of every live descendant of ``pid``."""
    children: dict[int, list[tuple[int, int]]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _proc_stat(int(entry.name))) is not None:
            children.setdefault(stat[1], []).append((int(entry.name), stat[2]))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child[0])
    return found


def _alive(process: tuple[int, int]) -> bool:
    stat = _proc_stat(process[0])
    return stat is not None and stat[2] == process[1] and stat[0] != "Z"


def processes_mentioning(text: str) -> list[str]:
    """Command lines of live processes that contain ``text`` (e.g. a test's database path or port)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        stat = _proc_stat(int(entry.name))
        if text in cmdline and stat is not None and stat[0] != "Z":
            found.append(f"{entry.name}: {cmdline.strip()}")
    return found


class ServerProcess:
    """`urbansg serve --no-slam --no-scenegraph` on a fixed port and database, restartable; output to a log."""

    def __init__(self, db_url: str, log_path: Path, env: dict[str, str] | None = None, port: int | None = None):
        self.db_url = db_url
        self.port = port or free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.log_path = log_path
        self.env = {**os.environ, "URBANSG_TOKENS": ",".join(f"{a}={t}" for a, t in TOKENS.items()), **(env or {})}
        self.process: subprocess.Popen | None = None
        self.starts = 0
        self.orphans: list[str] = []  # descendants that outlived a SIGKILL of the server

    def start(self) -> "ServerProcess":
        with open(self.log_path, "ab") as log:
            log.write(f"\n==== start {self.starts} at {time.strftime('%H:%M:%S')}\n".encode())
            log.flush()
            self.process = subprocess.Popen(
                [sys.executable, "-m", "urbansg.cli", "serve", "--db", self.db_url, "--listen", self.address,
                 "--no-slam", "--no-scenegraph"], env=self.env, stdout=log, stderr=subprocess.STDOUT)
        self.starts += 1
        try:
            wait_healthy(self.address, self.process, timeout_s=SERVER_START_TIMEOUT_S)
        except RuntimeError as exc:
            raise AssertionError(f"{exc}; server log:\n{self.log_tail()}") from None
        return self

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def kill(self) -> None:
        """SIGKILL the server, then check that nothing it started outlives it."""
        children = _descendants(self.pid)
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(60)
        deadline = time.monotonic() + 30
        while any(_alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        self.orphans += [f"pid {pid}" for pid, start in children if _alive((pid, start))]

    def stop(self, timeout_s: float = 120.0) -> int | None:
        """SIGTERM and wait (the server drains); SIGKILL if it has not exited by then. Its exit code, or None
        when it had to be killed."""
        if not self.alive():
            return None if self.process is None else self.process.returncode
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(60)
            return None

    def log_tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except FileNotFoundError:
            return "(no log)"


# -- agents: the real client, with what it was answered recorded ---------------------------------------------
class _RecordingStub:
    """The client's stub, noting the status of every broken Stream call."""

    def __init__(self, stub, on_break):
        self._stub = stub
        self._on_break = on_break

    def __getattr__(self, name):
        return getattr(self._stub, name)

    def Stream(self, requests, **kwargs):
        call = self._stub.Stream(requests, **kwargs)

        def acks():
            try:
                yield from call
            except grpc.RpcError as error:
                self._on_break(error.code(), error.details())
                raise

        return acks()


class RecordingClient(AgentClient):
    """AgentClient (reconnect, resend, retry) that also records which seqs were acknowledged OK, every ack
    code and every code a stream broke with."""

    def __init__(self, address: str, agent_id: str, **kwargs):
        kwargs.setdefault("reconnect_backoff_s", 0.05)
        kwargs.setdefault("max_backoff_s", 0.5)
        super().__init__(address, agent_id, TOKENS[agent_id], **kwargs)
        self.acked_seqs: set[int] = set()
        self.ack_codes: Counter = Counter()
        self.break_codes: Counter = Counter()
        self.messages: dict[grpc.StatusCode, str] = {}  # one message per non-OK code, for failure reports
        self._stub = _RecordingStub(self._stub, self._on_break)

    def _on_break(self, code: grpc.StatusCode, details: str | None) -> None:
        with self._lock:
            self.break_codes[code] += 1
            self.messages.setdefault(code, f"stream broke: {details}")

    def _on_ack(self, ack) -> None:
        code = CODE_BY_NUMBER.get(ack.code, grpc.StatusCode.UNKNOWN)
        with self._lock:  # re-entrant: the base class takes it again; no other ack can interleave
            entry = self._unacked.get(ack.request_id)
            self.ack_codes[code] += 1
            if code is not grpc.StatusCode.OK:
                self.messages.setdefault(code, ack.message)
            super()._on_ack(ack)
            if entry is not None and code is grpc.StatusCode.OK and entry[0].WhichOneof("payload") == "keyframe":
                self.acked_seqs.add(entry[0].keyframe.seq)

    def non_ok_codes(self) -> set[grpc.StatusCode]:
        with self._lock:
            return {c for c in self.ack_codes if c is not grpc.StatusCode.OK}


class Streamer:
    """A thread feeding one client keyframes seq 0, 1, 2, ... (paced at ``rate_hz``, or as fast as the client's
    bounded queue takes them) until stopped; ``sent`` maps each seq queued to its fingerprint."""

    def __init__(self, client: RecordingClient, rate_hz: float = 0.0, n_points: int = N_POINTS, first_seq: int = 0):
        self.client = client
        self.rate_hz = rate_hz
        self.n_points = n_points
        self.next_seq = first_seq
        self.sent: dict[int, str] = {}
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"streamer-{client.agent_id}", daemon=True)

    def start(self) -> "Streamer":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 60.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), f"streamer of {self.client.agent_id} did not stop"
        if self.error is not None:
            raise self.error

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                seq = self.next_seq
                stamp, T, points = keyframe(self.client.agent_id, seq, self.n_points)
                while not self._stop.is_set():
                    try:
                        self.client.send_keyframe(seq, stamp, T, points, timeout=0.5)
                        break
                    except queue.Full:  # backpressure (the server is down or refusing): check stop, then retry
                        continue
                else:
                    return
                self.sent[seq] = sent_fingerprint(stamp, T, points)
                self.next_seq = seq + 1
                if self.rate_hz:
                    self._stop.wait(1.0 / self.rate_hz)
        except BaseException as exc:  # noqa: BLE001 - reported by stop()
            self.error = exc


def pending_report(client: RecordingClient) -> str:
    """What a client still waits for, for a failed flush (seqs sent but unanswered, pausing, queued)."""
    with client._lock:
        unacked = sorted(request.keyframe.seq for request, _ in client._unacked.values())
        return (f"{client.agent_id}: {client.pending()} messages never answered (unacknowledged seqs {unacked[:10]}, "
                f"{client._retrying} pausing before a resend, {client._send_queue.qsize()} queued; "
                f"{client.stats.reconnects} reconnects, {client.stats.resent} resent)")


def flush_all(clients) -> None:
    for client in clients:
        assert client.flush(FLUSH_TIMEOUT_S), pending_report(client)


def total_acked(clients) -> int:
    return sum(len(c.acked_seqs) for c in clients)


DUCKDB_WAL_ABORT = "Could not truncate file"


def wait_for(condition, timeout_s: float, what: str, poll_s: float = 0.05, server: ServerProcess | None = None):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if server is not None and not server.alive():
            raise AssertionError(f"the server exited (code {server.process.returncode}) while waiting for {what}; "
                                 f"log:\n{server.log_tail()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def close_all(clients, timeout_s: float = 5.0) -> None:
    for client in clients:
        try:
            client.close(timeout_s)
        except Exception:  # noqa: BLE001 - cleanup
            pass


# -- reading back ------------------------------------------------------------------------------------------
def verify_store(db_url: str, sent: dict[tuple[str, int], str], acked: set[tuple[str, int]]) -> dict:
    """Every acknowledged keyframe stored exactly as sent; nothing stored twice; nothing stored that was not sent.
    Returns a few figures."""
    with open_store(db_url) as store:
        with store.read() as conn:
            rows = conn.execute(sa.text("SELECT count(*) FROM keyframes")).scalar_one()
            distinct = conn.execute(sa.text(
                "SELECT count(*) FROM (SELECT DISTINCT agent_id, seq FROM keyframes) AS k")).scalar_one()
        assert rows == distinct, f"{rows} keyframe rows but {distinct} distinct (agent, seq): stored twice"
        stored: dict[tuple[str, int], str] = {}
        arrival = 0
        while page := store.keyframes_after(arrival, limit=500):
            for k in page:
                key = (k.agent_id, k.seq)
                assert key not in stored, f"keyframe {key} read twice"
                stored[key] = fingerprint(k.scan_xyzi, k.T_odom_keyframe, k.stamp)
            arrival = page[-1].arrival
    assert len(stored) == rows
    lost = sorted(acked - stored.keys())
    assert not lost, f"{len(lost)} acknowledged keyframes are not stored, e.g. {lost[:10]}"
    unknown = sorted(stored.keys() - sent.keys())
    assert not unknown, f"{len(unknown)} stored keyframes were never sent, e.g. {unknown[:10]}"
    corrupt = sorted(key for key, digest in stored.items() if digest != sent[key])
    assert not corrupt, f"{len(corrupt)} stored keyframes differ from what was sent, e.g. {corrupt[:10]}"
    return {"stored": rows, "acked": len(acked)}


def sent_and_acked(streamers) -> tuple[dict[tuple[str, int], str], set[tuple[str, int]]]:
    sent = {(s.client.agent_id, seq): digest for s in streamers for seq, digest in s.sent.items()}
    acked = {(s.client.agent_id, seq) for s in streamers for seq in s.client.acked_seqs}
    return sent, acked


def store_url_for(backend: str, request, path: Path) -> str:
    if backend == "postgresql":
        return request.getfixturevalue("pg_url")
    return f"duckdb:///{path}"


# -- mounts ------------------------------------------------------------------------------------------------
def run_command(*cmd: str) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(list(cmd), capture_output=True, text=True, timeout=60)
    except FileNotFoundError as exc:  # no such tool here: the callers skip with its message
        return subprocess.CompletedProcess(list(cmd), 127, "", str(exc))


def _need_root(what: str) -> None:
    if os.geteuid() != 0:
        pytest.skip(f"{what} needs root (mount); run the fault suite as root")


def unmount(path: Path) -> None:
    if run_command("umount", str(path)).returncode != 0:
        run_command("umount", "-l", str(path))  # still busy: detach it, the kernel frees it when the last file closes


@contextmanager
def tmpfs(path: Path, size: str):
    _need_root("a size-limited tmpfs")
    path.mkdir(parents=True, exist_ok=True)
    mounted = run_command("mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path))
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mounted.stderr.strip()})")
    try:
        yield path
    finally:
        unmount(path)


@contextmanager
def ext4_image(image: Path, mountpoint: Path, size_mb: int):
    """A small ext4 file system in a loop-mounted image, errors=remount-ro."""
    _need_root("a loop-mounted ext4 image")
    mountpoint.mkdir(parents=True, exist_ok=True)
    with open(image, "wb") as f:
        f.truncate(size_mb << 20)
    made = run_command("mkfs.ext4", "-q", "-F", str(image))
    if made.returncode != 0:
        pytest.skip(f"cannot make an ext4 image ({made.stderr.strip()})")

    def mount() -> subprocess.CompletedProcess:
        return run_command("mount", "-o", "loop,errors=remount-ro", str(image), str(mountpoint))

    def mount_again() -> None:  # after the fault: this one must work
        mounted = mount()
        assert mounted.returncode == 0, f"mounting the image again failed: {mounted.stderr.strip()}"

    if (mounted := mount()).returncode != 0:
        pytest.skip(f"cannot loop-mount an ext4 image here ({mounted.stderr.strip()})")
    try:
        yield mountpoint, mount_again
    finally:
        unmount(mountpoint)


def force_read_only(mountpoint: Path) -> None:
    """Make the kernel take the ext4 file system read-only now, as after an I/O error (errors=remount-ro)."""
    device = run_command("findmnt", "-no", "SOURCE", str(mountpoint)).stdout.strip()
    trigger = Path("/sys/fs/ext4") / Path(device).name / "trigger_fs_error"
    if not trigger.exists():
        pytest.skip(f"this kernel has no {trigger} to make ext4 read-only on demand")
    trigger.write_text("fault injection: go read-only\n")
    probe = mountpoint / f"probe-{time.monotonic_ns()}"
    try:
        probe.write_bytes(b"x")
    except OSError:
        return
    raise AssertionError(f"{mountpoint} still accepts writes after the triggered error")
