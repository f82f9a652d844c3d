"""Fault injection on the server as a real process: SIGKILL cycles, a full disk, a read-only file system, load.

The long suite of issue 13: ``make test-faults`` runs it and ``make test`` leaves it out (marker ``faults``).
Every wait is on a condition with a generous limit (the machine is shared and may be loaded); nothing asserts
on speed. What every test checks in the end is the ingest contract: every keyframe a client saw acknowledged
is stored, once, with exactly the scan bytes, pose and stamp the client sent for its (agent, seq).

Mounting (disk full, read-only) needs root; those tests skip with the reason otherwise. The read-only test
cannot use ``mount -o remount,ro`` on a tmpfs: Linux refuses it (EBUSY) while any file on it is open for
writing, which DuckDB's database file always is. It mounts a small ext4 image with ``errors=remount-ro`` instead
and makes the kernel flip it read-only under the running server (``/sys/fs/ext4/DEV/trigger_fs_error``) - the
way a real disk goes read-only after an I/O error; open files then fail with EROFS/EIO.
"""
from __future__ import annotations

import os
import threading
import time
from collections import Counter

import grpc
import numpy as np
import pytest

from graph_store.migrate import upgrade_to_head
from urbansg.procs import rss_bytes, wait_healthy

from fault_harness import (
    AGENT_RATE_HZ,
    BAD_CODES,
    DISK_SIZE,
    DUCKDB_WAL_ABORT,
    FILLER_BYTES,
    FLUSH_TIMEOUT_S,
    KILL_AGENTS,
    KILL_CYCLES,
    LOAD_AGENTS,
    LOAD_MEMORY_LIMIT,
    LOAD_MEMORY_LIMIT_BYTES,
    LOAD_POINTS,
    LOAD_SECONDS,
    N_POINTS,
    RSS_ALLOWANCE_BYTES,
    RecordingClient,
    STREAM_WINDOW_S,
    ServerProcess,
    Streamer,
    run_command,
    unmount,
    close_all,
    ext4_image,
    flush_all,
    force_read_only,
    keyframe,
    pending_report,
    processes_mentioning,
    sent_and_acked,
    sent_fingerprint,
    store_url_for,
    tmpfs,
    total_acked,
    verify_store,
    wait_for,
)

pytestmark = [pytest.mark.faults, pytest.mark.slow]


# -- 1. SIGKILL cycles -------------------------------------------------------------------------------------
@pytest.mark.timeout(1500)
@pytest.mark.parametrize("backend", ["duckdb", pytest.param("postgresql", marks=pytest.mark.postgres)])
def test_sigkill_cycles_under_live_streams_lose_duplicate_and_corrupt_nothing(backend, request, tmp_path):
    """Three agents stream while the server is SIGKILLed and restarted on the same port and database, again and
    again; then every message is answered (the clients reconnect and resend), each keyframe is stored once and
    exactly as sent, and no process outlives a killed server. A failed flush that lists unacknowledged seqs
    while the server is idle means a client lost track of a message across a reconnect."""
    url = store_url_for(backend, request, tmp_path / "kill.duckdb")
    upgrade_to_head(url)
    server = ServerProcess(url, tmp_path / "server.log").start()
    rng = np.random.default_rng(20260513)
    clients = [RecordingClient(server.address, agent) for agent in KILL_AGENTS]
    streamers: list[Streamer] = []
    try:
        for client in clients:
            client.register()
        streamers = [Streamer(client, AGENT_RATE_HZ).start() for client in clients]
        for cycle in range(KILL_CYCLES[backend]):
            # the restarted server acknowledges again before it is killed (a cycle that wrote nothing tests nothing)
            before = total_acked(clients)
            wait_for(lambda: total_acked(clients) > before, 120, f"acks after restart {cycle}", server=server)
            time.sleep(float(rng.uniform(*STREAM_WINDOW_S)))  # messages are in flight and queued now
            server.kill()
            server.start()
        wait_for(lambda: total_acked(clients) > before, 120, "acks after the last restart", server=server)
        for streamer in streamers:
            streamer.stop()
        flush_all(clients)
    finally:
        for streamer in streamers:
            streamer._stop.set()
        close_all(clients)
        exit_code = server.stop()
    sent, acked = sent_and_acked(streamers)
    for client in clients:
        assert client.stats.rejected == [], f"{client.agent_id}: rejected {client.stats.rejected[:3]}"
        assert not client.non_ok_codes() & BAD_CODES, f"{client.agent_id}: {client.messages}"
        assert not set(client.break_codes) & BAD_CODES, f"{client.agent_id}: {client.messages}"
    assert acked == set(sent), f"{len(set(sent) - acked)} keyframes sent but never acknowledged"
    assert exit_code == 0, f"the server did not drain on SIGTERM (exit {exit_code}); log:\n{server.log_tail()}"
    figures = verify_store(url, sent, acked)
    assert server.orphans == [], f"processes outlived a SIGKILLed server: {server.orphans}"
    assert processes_mentioning(server.address) == []
    reconnects = sum(c.stats.reconnects for c in clients)
    resent = sum(c.stats.resent for c in clients)
    assert reconnects >= KILL_CYCLES[backend]  # every agent noticed the kills (each counts its own)
    print(f"\n{backend}: {server.starts - 1} SIGKILLs, {figures['stored']} keyframes stored = acked, "
          f"{reconnects} reconnects, {resent} resent, {sum(c.stats.duplicates for c in clients)} duplicate acks")


# -- 2. disk full ------------------------------------------------------------------------------------------
def _assert_only_unavailable(clients, server: ServerProcess) -> None:
    for client in clients:
        codes = client.non_ok_codes()
        assert codes, f"{client.agent_id} was never refused"
        assert codes <= {grpc.StatusCode.UNAVAILABLE}, f"{client.agent_id}: answered {codes}: {client.messages}"
        assert not set(client.break_codes) & BAD_CODES, f"{client.agent_id}: stream broke with {client.messages}"
        assert all(r.code is grpc.StatusCode.UNAVAILABLE for r in client.stats.rejected), client.stats.rejected[:3]
    assert server.alive(), f"the server died (exit {server.process.returncode}); log:\n{server.log_tail()}"
    wait_healthy(server.address, server.process, timeout_s=60)  # and still answers


def _refused_everywhere(clients) -> bool:
    return all(client.non_ok_codes() for client in clients)


def _resume_and_verify(url: str, server: ServerProcess, clients, streamers, more: int = 20) -> dict:
    """After the fault is gone and the server restarted: everything still pending is answered, new keyframes
    are accepted, and every acknowledged keyframe is stored intact."""
    flush_all(clients)
    resumed = [Streamer(client, n_points=N_POINTS, first_seq=s.next_seq) for client, s in zip(clients, streamers)]
    for streamer in resumed:
        for seq in range(streamer.next_seq, streamer.next_seq + more):
            stamp, T, points = keyframe(streamer.client.agent_id, seq)
            streamer.client.send_keyframe(seq, stamp, T, points)
            streamer.sent[seq] = sent_fingerprint(stamp, T, points)
    for client, streamer in zip(clients, resumed):
        assert client.flush(FLUSH_TIMEOUT_S), pending_report(client)
        assert set(streamer.sent) <= client.acked_seqs, f"{client.agent_id}: keyframes after recovery not acked"
    close_all(clients)
    assert server.stop() == 0, f"the server did not drain on SIGTERM; log:\n{server.log_tail()}"
    sent = {}
    for s in [*streamers, *resumed]:
        sent.update({(s.client.agent_id, seq): digest for seq, digest in s.sent.items()})
    acked = {(c.agent_id, seq) for c in clients for seq in c.acked_seqs}
    return verify_store(url, sent, acked)


def _unavailable(clients) -> list[int]:
    return [client.ack_codes[grpc.StatusCode.UNAVAILABLE] for client in clients]


@pytest.mark.timeout(900)
def test_disk_full_answers_unavailable_recovers_and_loses_nothing_acknowledged(tmp_path):
    """Fill the disk: UNAVAILABLE only, the server stays up. Free some space (a filler file made beforehand):
    the running server acknowledges again by itself. Fill it again and stop the server while full: it drains and
    exits. Then, with space (the tmpfs grown), a fresh server: every keyframe acknowledged at any point is
    stored intact, and new ones are accepted."""
    with tmpfs(tmp_path / "disk", DISK_SIZE) as disk:
        url = f"duckdb:///{disk / 'store.duckdb'}"
        upgrade_to_head(url)
        (disk / "filler").write_bytes(b"\0" * FILLER_BYTES)
        server = ServerProcess(url, tmp_path / "server.log").start()
        clients = [RecordingClient(server.address, agent) for agent in KILL_AGENTS]
        streamers: list[Streamer] = []
        try:
            for client in clients:
                client.register()
            streamers = [Streamer(client).start() for client in clients]
            wait_for(lambda: _refused_everywhere(clients), 600, "every agent refused (the disk full)", server=server)
            acked_when_full = total_acked(clients)
            used_when_full = run_command("df", "-B1", "--output=used,size", str(disk)).stdout.split()[-2:]
            time.sleep(5)  # keep streaming into the full disk: still answered, still UNAVAILABLE, still up
            _assert_only_unavailable(clients, server)
            (disk / "filler").unlink()  # space again, the server still running: it acknowledges again by itself
            wait_for(lambda: total_acked(clients) > acked_when_full + 100, 300,
                     "acks without a restart once space was freed", server=server)
            refused = _unavailable(clients)  # and fills the freed space, and is refused again
            wait_for(lambda: all(n > r for n, r in zip(_unavailable(clients), refused)), 600,
                     "every agent refused again (the disk full again)", server=server)
            for streamer in streamers:
                streamer.stop()
            _assert_only_unavailable(clients, server)
            exit_code = server.stop()  # SIGTERM with the disk full
            assert exit_code == 0, f"SIGTERM on the full disk: exit {exit_code}; log:\n{server.log_tail()}"
            assert run_command("mount", "-o", "remount,size=1g", str(disk)).returncode == 0
            server.start()
            figures = _resume_and_verify(url, server, clients, streamers)
        finally:
            for streamer in streamers:
                streamer._stop.set()
            close_all(clients)
            server.stop()
    assert processes_mentioning(server.address) == []
    print(f"\ndisk full at {used_when_full[0]} of {used_when_full[1]} bytes used: {acked_when_full} keyframes acked "
          f"before, {figures['stored']} stored after recovery; answers {sum((c.ack_codes for c in clients), Counter())}")


# -- 3. read-only file system ------------------------------------------------------------------------------
@pytest.mark.timeout(900)
def test_read_only_file_system_answers_unavailable_and_loses_nothing_acknowledged(tmp_path):
    """The file system under a streaming server goes read-only: UNAVAILABLE only, the server stays up and stops
    cleanly; mounted read-write again, a fresh server has every acknowledged keyframe intact and takes new ones."""
    with ext4_image(tmp_path / "fs.img", tmp_path / "fs", 256) as (fs, mount_again):
        url = f"duckdb:///{fs / 'store.duckdb'}"
        upgrade_to_head(url)
        server = ServerProcess(url, tmp_path / "server.log").start()
        clients = [RecordingClient(server.address, agent) for agent in KILL_AGENTS]
        streamers: list[Streamer] = []
        try:
            for client in clients:
                client.register()
            streamers = [Streamer(client, AGENT_RATE_HZ).start() for client in clients]
            wait_for(lambda: all(len(c.acked_seqs) >= 50 for c in clients), 300, "50 acks per agent", server=server)
            force_read_only(fs)
            acked_at_fault = {(c.agent_id, s) for c in clients for s in c.acked_seqs}
            aborted = False
            try:
                wait_for(lambda: _refused_everywhere(clients), 300, "every agent refused (read-only)", server=server)
                time.sleep(5)
            except AssertionError:
                # Known (docs/SECURITY.md): a commit that is under way when the file system turns read-only can make
                # DuckDB 1.5 abort the process (it cannot truncate its WAL, std::terminate). Only that abort is
                # accepted here, and durability is still checked below after a restart.
                aborted = not server.alive() and DUCKDB_WAL_ABORT in server.log_tail(200)
                if not aborted:
                    raise
            for streamer in streamers:
                streamer.stop()
            if not aborted:
                _assert_only_unavailable(clients, server)
            exit_code = 0 if aborted else server.stop()
            unmount(fs)  # and mount it again: read-write, the journal replayed
            mount_again()
            server.start()
            figures = _resume_and_verify(url, server, clients, streamers)
        finally:
            for streamer in streamers:
                streamer._stop.set()
            close_all(clients)
            server.stop()
    assert exit_code == 0, f"SIGTERM on the read-only file system: exit {exit_code}; log:\n{server.log_tail()}"
    assert processes_mentioning(server.address) == []
    print(f"\nread-only{' (DuckDB aborted on its WAL: the known race)' if aborted else ''}: "
          f"{len(acked_at_fault)} keyframes acked before the fault, {figures['stored']} stored after "
          f"recovery; answers {sum((c.ack_codes for c in clients), Counter())}")


# -- 4. load -----------------------------------------------------------------------------------------------
class RssSampler:
    """VmRSS of one process, every ``interval_s``."""

    def __init__(self, pid: int, interval_s: float = 1.0):
        self.pid = pid
        self.interval_s = interval_s
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def start(self) -> "RssSampler":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        t0 = time.monotonic()
        while True:
            if (rss := rss_bytes(self.pid)) is not None:
                self.samples.append((time.monotonic() - t0, rss))
            if self._stop.wait(self.interval_s):
                return


@pytest.mark.timeout(int(LOAD_SECONDS) + 900)
def test_load_of_twelve_agents_stores_everything_within_the_memory_bound(tmp_path):
    """12 agents stream unpaced for LOAD_SECONDS: everything acknowledged is stored intact, and the server's RSS
    (sampled every second) stays below DuckDB's memory limit plus RSS_ALLOWANCE_BYTES. The latency and RSS
    figures are printed (pytest -rP or -s); bench/load.py is the benchmark form of this load."""
    url = f"duckdb:///{tmp_path / 'load.duckdb'}"
    upgrade_to_head(url)
    server = ServerProcess(url, tmp_path / "server.log", env={"URBANSG_STORE__DUCKDB_MEMORY_LIMIT": LOAD_MEMORY_LIMIT})
    server.start()
    sampler = RssSampler(server.pid).start()
    agents = [f"a{i}" for i in range(1, LOAD_AGENTS + 1)]
    clients = [RecordingClient(server.address, agent, max_backoff_s=2.0) for agent in agents]
    streamers: list[Streamer] = []
    try:
        for client in clients:
            client.register()
        streamers = [Streamer(client, n_points=LOAD_POINTS) for client in clients]
        t0 = time.monotonic()
        for streamer in streamers:
            streamer.start()
        while time.monotonic() - t0 < LOAD_SECONDS:
            assert server.alive(), f"the server died under load; log:\n{server.log_tail()}"
            time.sleep(0.5)
        for streamer in streamers:
            streamer.stop()
        flush_all(clients)
        wall = time.monotonic() - t0
    finally:
        for streamer in streamers:
            streamer._stop.set()
        sampler.stop()
        close_all(clients)
        exit_code = server.stop()
    sent, acked = sent_and_acked(streamers)
    for client in clients:
        assert client.stats.rejected == [], f"{client.agent_id}: rejected {client.stats.rejected[:3]}"
        assert not (client.non_ok_codes() | set(client.break_codes)) & BAD_CODES, client.messages
    assert acked == set(sent), f"{len(set(sent) - acked)} keyframes sent but never acknowledged"
    assert exit_code == 0, f"the server did not drain on SIGTERM (exit {exit_code}); log:\n{server.log_tail()}"
    assert processes_mentioning(server.address) == []
    verify_store(url, sent, acked)
    rss = [r for _, r in sampler.samples]
    bound = LOAD_MEMORY_LIMIT_BYTES + RSS_ALLOWANCE_BYTES
    assert rss and max(rss) < bound, f"server RSS reached {max(rss) / 2**30:.2f} GiB (bound {bound / 2**30:.2f} GiB)"
    latencies = np.array([x for c in clients for x in c.stats.ack_latencies_s]) * 1000
    codes = sum((c.ack_codes for c in clients), Counter())
    p50, p95, p99 = np.percentile(latencies, [50, 95, 99])
    print(f"\nload: {LOAD_AGENTS} agents x {LOAD_SECONDS:g} s, {LOAD_POINTS} points: {len(acked)} keyframes acked in "
          f"{wall:.0f} s ({len(acked) / wall:.0f}/s); ack latency p50 {p50:.0f} ms, p95 {p95:.0f} ms, p99 {p99:.0f} ms; "
          f"server RSS start {rss[0] / 2**20:.0f} MiB, max {max(rss) / 2**20:.0f} MiB, end {rss[-1] / 2**20:.0f} MiB; "
          f"answers {dict(codes)}; load average {os.getloadavg()}")
