"""Issue 16, item 3: one elected SLAM worker and one elected builder per store. Each leadership takes the next
epoch of its role (worker_leases); a revision is written only under the role's current epoch, so a leader that
lost its lock without noticing is fenced off; a standby takes over from a SIGKILLed leader within seconds."""
from __future__ import annotations

import logging
import signal
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest

from graph_store import open_store, slam_tables
from graph_store.migrate import upgrade_to_head
from graph_store.worker_lock import _take_lease, advisory_key, worker_lock
from helpers import keyframe_record, pg_admin_connection
from scenegraph.builder import SceneGraphBuilder
from slam.worker import SlamWorker
from test_worker_lifecycle import read_until, run_in_thread, wait_until, worker_process
from urbansg.core.errors import StaleLeaseError
from urbansg.core.scenegraph_config import SceneGraphConfig
from urbansg.core.slam_config import SlamConfig


def _write_keyframes(store, agent: str, seqs, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    store.register_agent(agent) if store.get_agent(agent) is None else None
    store.write_ingest([keyframe_record(agent, s, rng) for s in seqs])


def _epochs(store) -> list:
    return [r.diagnostics.get("epoch") for r in store.pose_revisions_after(0)]


@pytest.mark.parametrize("role", ["slam", "scenegraph"])
def test_each_leadership_takes_the_next_epoch(store_url, role):
    with open_store(store_url) as store:
        with worker_lock(store, role) as first:
            pass
        with worker_lock(store, role) as second:
            pass
    assert first.role == second.role == role and second.epoch == first.epoch + 1


def test_a_slam_revision_under_a_lost_lease_is_refused_and_writes_nothing(store_url):
    with open_store(store_url) as store:
        _write_keyframes(store, "a1", range(3))
        worker = SlamWorker(store, SlamConfig())
        with worker_lock(store, "slam") as lease:
            worker.lease = lease
            _take_lease(store, "slam")  # a standby took the role while this leader's lock connection was gone
            with pytest.raises(StaleLeaseError, match=f"epoch {lease.epoch}\\) lost its lease to epoch {lease.epoch + 1}"):
                worker.step()
        assert store.latest_pose_revision() is None and slam_tables.consumed_keyframes(store) == []
        worker.lease = None
        worker.restore()
        assert worker.step() == 3  # the same batch goes through under no lease: the refusal left nothing behind


def test_a_builder_revision_under_a_lost_lease_is_refused_and_writes_nothing(store_url):
    with open_store(store_url) as store:
        _write_keyframes(store, "a1", range(3))
        SlamWorker(store, SlamConfig()).step()  # a pose revision for the builder to apply
        graph_before = store.current_graph_revision()
        with worker_lock(store, "scenegraph") as lease:
            _take_lease(store, "scenegraph")
            with pytest.raises(StaleLeaseError, match="lost its lease"):
                SceneGraphBuilder(store, SceneGraphConfig(), lease).step()
        assert store.current_graph_revision() == graph_before
        with worker_lock(store, "scenegraph") as lease:  # the current lease writes
            assert SceneGraphBuilder(store, SceneGraphConfig(), lease).step().revisions


def _terminate_lock_session(db: str, role: str) -> int:
    """End the PostgreSQL session that holds ``role``'s advisory lock (a dropped connection, as a partition
    would): the leader's process lives on and does not know."""
    key = advisory_key(role)
    admin = pg_admin_connection()
    try:
        pids = [r[0] for r in admin.execute(
            "SELECT l.pid FROM pg_locks l JOIN pg_database d ON d.oid = l.database WHERE l.locktype = 'advisory' "
            "AND l.granted AND d.datname = %s AND l.classid::bigint = %s AND l.objid::bigint = %s",
            (db, key >> 32, key & 0xFFFFFFFF)).fetchall()]
        for pid in pids:
            admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
    finally:
        admin.close()
    return len(pids)


@pytest.mark.postgres
def test_a_leader_whose_lock_dropped_is_fenced_off_and_stands_by_again(pg_url, caplog):
    """Two SLAM workers with --wait on one PostgreSQL store. The leader's lock session is terminated; the standby
    takes the role (the next epoch); the old leader, still running, has its next revision refused and goes back
    to standing by. Revisions are written in epoch order: never one of the old epoch after one of the new."""
    caplog.set_level(logging.INFO)
    upgrade_to_head(pg_url)
    db = pg_url.rsplit("/", 1)[-1]
    config = SlamConfig(poll_interval_s=0.05)
    with open_store(pg_url) as first_store, open_store(pg_url) as second_store, open_store(pg_url) as store:
        _write_keyframes(store, "a1", range(5))
        stop = threading.Event()
        first = SlamWorker(first_store, config)
        running_first, raised_first = run_in_thread(first.run, stop, wait=True)
        wait_until(lambda: store.latest_pose_revision() is not None, 30, "the leader's first revision")
        epoch = _epochs(store)[-1]
        running_second, raised_second = run_in_thread(SlamWorker(second_store, config).run, stop, wait=True)
        wait_until(lambda: "waiting for the slam lock" in caplog.text, 10, "the standby to wait")
        assert _terminate_lock_session(db, "slam") == 1
        wait_until(lambda: f"(epoch {epoch + 1})" in caplog.text, 15, "the standby to take the role")
        _write_keyframes(store, "a1", range(5, 10), seed=1)
        wait_until(lambda: epoch + 1 in _epochs(store), 30, "a revision of the new leader")
        wait_until(lambda: "lost its lease" in caplog.text, 30, "the old leader to be refused")
        wait_until(lambda: caplog.text.count("waiting for the slam lock") >= 2, 30, "the old leader to stand by")
        _write_keyframes(store, "a1", range(10, 15), seed=2)
        wait_until(lambda: store.latest_pose_revision().diagnostics.get("consumed_arrival", 0) >= 15, 30,
                   "the new leader to go on")
        stop.set()
        running_first.join(30)
        running_second.join(30)
        epochs = _epochs(store)
        consumed = sorted(k.seq for k in slam_tables.consumed_keyframes(store))
    assert not raised_first and not raised_second
    assert epochs == sorted(epochs) and epochs[0] == epoch and epochs[-1] == epoch + 1, epochs
    assert consumed == list(range(15))  # each keyframe consumed once, by one leader or the other


@contextmanager
def _leader_and_standby(role: str, pg_url: str):
    """`urbansg ROLE` as leader and `urbansg ROLE --wait` as standby; yields kill_leader() -> the time of the SIGKILL."""
    upgrade_to_head(pg_url)
    leader, standby = worker_process(role, pg_url), None
    try:
        read_until(leader, f"holds the {role} lock", 60)
        standby = worker_process(role, pg_url, "--wait")
        read_until(standby, f"waiting for the {role} lock", 60)

        def kill_leader() -> float:
            leader.send_signal(signal.SIGKILL)
            leader.wait(10)
            return time.monotonic()

        yield kill_leader
    finally:
        for process in (leader, standby):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait(10)


@pytest.mark.postgres
def test_a_standby_takes_over_within_seconds_of_a_sigkilled_leader(pg_url):
    """`urbansg slam` processes: the leader is SIGKILLed; the standby (--wait) publishes the next revision, under the
    next epoch, in less than 10 s (issue 16's target), resuming from the store as a restart does."""
    with _leader_and_standby("slam", pg_url) as kill_leader, open_store(pg_url) as store:
        _write_keyframes(store, "a1", range(5))
        wait_until(lambda: store.latest_pose_revision() is not None, 60, "the leader's first revision")
        epoch = _epochs(store)[-1]
        killed = kill_leader()
        _write_keyframes(store, "a1", range(5, 8), seed=1)
        wait_until(lambda: epoch + 1 in _epochs(store), 10, "the standby's first revision")
        took_over_s = time.monotonic() - killed
        assert store.pose_revisions_after(0)[-1].diagnostics["consumed_arrival"] == 8
    print(f"standby's first revision {took_over_s:.2f} s after the leader's SIGKILL")
    assert took_over_s < 10.0


@pytest.mark.postgres
def test_a_standby_builder_takes_over_within_seconds_of_a_sigkilled_leader(pg_url):
    """The same for `urbansg scenegraph`: after the leader's SIGKILL the standby applies the next pose revision
    (a new graph revision) in less than 10 s."""
    with _leader_and_standby("scenegraph", pg_url) as kill_leader, open_store(pg_url) as store:
        slam = SlamWorker(store, SlamConfig())
        _write_keyframes(store, "a1", range(5))
        slam.step()
        wait_until(lambda: store.current_graph_revision() > 0, 60, "the leader's first graph revision")
        before = store.current_graph_revision()
        killed = kill_leader()
        _write_keyframes(store, "a1", range(5, 8), seed=1)
        slam.step()
        wait_until(lambda: store.current_graph_revision() > before, 10, "the standby's first graph revision")
        took_over_s = time.monotonic() - killed
    print(f"standby builder's first revision {took_over_s:.2f} s after the leader's SIGKILL")
    assert took_over_s < 10.0


@pytest.mark.postgres
@pytest.mark.timeout(180)
def test_a_second_server_hosts_a_standby_that_health_shows_and_that_takes_over(start_server, pg_url):
    """Two `serve --roles slam` on one PostgreSQL database: the second's hosted worker stands by (health
    `urbansg.worker.slam` SERVING, `urbansg.worker.slam.leader` NOT_SERVING) and leads once the first's worker is
    SIGKILLed; the first server restarts its worker, which now stands by."""
    import os

    from test_roles import _health

    first, first_address = start_server(pg_url, roles=("slam",))
    wait_until(lambda: _health(first_address, "urbansg.worker.slam.leader") == "SERVING", 60, "the first to lead")
    second, second_address = start_server(pg_url, roles=("slam",))
    wait_until(lambda: _health(second_address, "urbansg.worker.slam") == "SERVING", 60, "the standby to run")
    time.sleep(1.0)  # a few health checks
    assert _health(second_address, "urbansg.worker.slam.leader") == "NOT_SERVING"
    os.kill(first.workers[0].pid, signal.SIGKILL)
    killed = time.monotonic()
    wait_until(lambda: _health(second_address, "urbansg.worker.slam.leader") == "SERVING", 10, "the standby to lead")
    print(f"the second server's worker leads {time.monotonic() - killed:.2f} s after the first's was SIGKILLed")
    wait_until(lambda: _health(first_address, "urbansg.worker.slam") == "SERVING", 30, "the first to restart its worker")
    time.sleep(1.0)
    assert _health(first_address, "urbansg.worker.slam.leader") == "NOT_SERVING"
