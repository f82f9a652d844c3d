"""Replay recorded agents into a fresh store and run the SLAM worker and scene-graph builder in-process.

Records go through the server's validation (``ingest.validate``) and the store's ingest write, in the order
a live run would deliver them (by source stamp across agents); every ``chunk_keyframes`` keyframes the SLAM
worker consumes what arrived and the builder catches up, as the live services interleave.
"""
from __future__ import annotations

import heapq
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from urbansg.evaluation.record import Recording


@dataclass(frozen=True)
class ReplayResult:
    store_url: str
    keyframes: int
    wall_s: float
    slam_s: float
    builder_s: float


def _requests(recording: Recording, agents: list[str]):
    """All messages of ``agents`` merged by source stamp (each agent's own order kept)."""
    from urbansg.v1 import ingest_pb2

    streams = [[(stamp, agent, n, data) for n, (stamp, data) in enumerate(recording.agents[agent].messages)]
               for agent in agents]
    for stamp, agent, n, data in heapq.merge(*streams):
        request = ingest_pb2.IngestRequest()
        request.ParseFromString(data)
        yield request


def replay(recording: Recording, agents: list[str], store_url: str | None = None, chunk_keyframes: int = 10,
           workdir: str | Path | None = None) -> ReplayResult:
    from graph_store import open_store
    from graph_store.migrate import upgrade_to_head
    from ingest.validate import keyframe_record, observation_batch_record
    from scenegraph.builder import SceneGraphBuilder
    from slam.worker import SlamWorker
    from urbansg.core.config import load_settings

    if store_url is None:
        folder = Path(tempfile.mkdtemp(prefix="urbansg-replay-", dir=workdir))
        store_url = f"duckdb:///{folder / 'replay.duckdb'}"
    upgrade_to_head(store_url)
    settings = load_settings()  # the one configuration: ingest limits, SLAM and scene-graph parameters
    limits = settings.ingest
    t0 = time.perf_counter()
    slam_s = builder_s = 0.0
    n_keyframes = 0
    with open_store(store_url) as store:
        for agent in agents:
            store.register_agent(agent, "replayed simulated agent")
        worker, builder = SlamWorker(store, settings.slam), SceneGraphBuilder(store, settings.scenegraph)
        pending, in_chunk = [], 0

        def catch_up():
            nonlocal slam_s, builder_s, pending
            if pending:
                store.write_ingest(pending)
                pending = []
            t = time.perf_counter()
            while worker.step():
                pass
            slam_s += time.perf_counter() - t
            t = time.perf_counter()
            while builder.step().changed:
                pass
            builder_s += time.perf_counter() - t

        for request in _requests(recording, agents):
            if request.HasField("keyframe"):
                pending.append(keyframe_record(request.keyframe, limits, time.time()))
                n_keyframes += 1
                in_chunk += 1
            else:
                pending.append(observation_batch_record(request.observations, limits))
            if in_chunk >= chunk_keyframes:
                catch_up()
                in_chunk = 0
        catch_up()
    return ReplayResult(store_url, n_keyframes, time.perf_counter() - t0, slam_s, builder_s)
