"""Helpers for starting and waiting on server processes on loopback."""
from __future__ import annotations

import socket
import subprocess
import time
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def rss_bytes(pid: int) -> int | None:
    """Resident memory of a process (Linux /proc), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def _stat_fields(pid: int) -> list[str] | None:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()  # after the command name, which may hold spaces


def cpu_by_command(pids, classify) -> dict[str, float]:
    """CPU seconds of the process trees of ``pids``, summed per ``classify(cmdline)`` (a name, or None to leave a
    process out; its children are still walked)."""
    import os

    tick = os.sysconf("SC_CLK_TCK")
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (fields := _stat_fields(int(entry.name))) is not None:
            children.setdefault(int(fields[1]), []).append(int(entry.name))
    totals: dict[str, float] = {}
    todo = list(pids)
    while todo:
        current = todo.pop()
        fields = _stat_fields(current)
        if fields is None:
            continue
        try:
            cmdline = Path(f"/proc/{current}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            cmdline = ""
        name = classify(cmdline)
        if name is not None:
            # utime, stime, and what its reaped children used (they are no longer in /proc to be walked)
            totals[name] = totals.get(name, 0.0) + sum(int(v) for v in fields[11:15]) / tick
        todo += children.get(current, [])
    return totals


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_healthy(address: str, process: subprocess.Popen | None = None, timeout_s: float = 30.0) -> None:
    """Block until the gRPC health check answers SERVING (or the process dies / time runs out)."""
    channel = grpc.insecure_channel(address)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if process is not None and process.poll() is not None:
                raise RuntimeError(f"the server process exited with code {process.returncode}")
            try:
                response = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=0.5)
                if response.status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                time.sleep(0.1)
        raise RuntimeError(f"the server at {address} was not healthy within {timeout_s:g} s")
    finally:
        channel.close()
