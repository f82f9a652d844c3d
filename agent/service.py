"""The agent as a networked process: dataset -> pipeline -> server, plus the transforms subscription.
The library function behind ``urbansg agent``."""
from __future__ import annotations

import logging
from dataclasses import dataclass

from urbansg.core.agent_config import AgentConfig
from agent.runner import RunSummary, default_detector_kind, make_detector, run
from agent.streaming import GrpcSink, choose_time_offset
from ingest.transforms_client import TransformsFollower, WorldTransform
from urbansg.sources.spec import open_dataset
from ingest.client import AgentClient, ClientStats

log = logging.getLogger(__name__)
NOMINAL_FRAME_PERIOD_S = 0.1  # LiDAR at 10 Hz, for the expected run duration behind the time offset


@dataclass(frozen=True)
class StreamReport:
    summary: RunSummary
    client: ClientStats
    flushed: bool
    time_offset_s: float
    world: WorldTransform | None  # the latest T_world_odom received (None: no revision yet)


def stream_agent(address: str, agent_id: str, token: str | None, dataset: str, agent_index: int = 0,
                 config: AgentConfig | None = None, detector: str | None = None, start_at: int = 0,
                 max_frames: int | None = None, time_offset_s: float | None = None, progress: bool = False,
                 onnx_model: str | None = None, onnx_prompts: str | None = None,
                 flush_timeout_s: float = 120.0, status_file: str | None = None) -> StreamReport:
    config = config or AgentConfig()
    source = open_dataset(dataset, agent=agent_index)
    det = make_detector(detector or default_detector_kind(dataset), onnx_model, onnx_prompts)
    n = max(0, (len(source) if max_frames is None else min(len(source), start_at + max_frames)) - start_at)
    offset = time_offset_s
    with AgentClient(address, agent_id, token) as client:
        registered = client.register(f"urbansg agent on {dataset} (agent {agent_index})")
        first = client.addresses.index(client.address)  # the server it registered with, then the other replicas
        follower = TransformsFollower(client.addresses[first:] + client.addresses[:first], agent_id, token).start()
        sink = _OffsetOnFirstFrame(client, offset, n * NOMINAL_FRAME_PERIOD_S, config.projection.max_object_points,
                                   registered.limits.max_observations or 1000)
        try:
            summary = run(source, config, det, sink, start_at, max_frames, progress, status_file=status_file)
            flushed = client.flush(flush_timeout_s)
        finally:
            follower.close()
        return StreamReport(summary, client.stats, flushed, sink.time_offset_s, follower.latest)


class _OffsetOnFirstFrame(GrpcSink):
    """A GrpcSink whose time offset is fixed by the first keyframe's stamp unless given."""

    def __init__(self, client, offset, expected_duration_s, max_object_points, max_observations):
        super().__init__(client, 0.0 if offset is None else offset, max_object_points, max_observations)
        self._pending = offset is None
        self._expected = expected_duration_s

    def keyframe(self, keyframe) -> None:
        if self._pending:
            self.time_offset_s = choose_time_offset(keyframe.stamp, self._expected)
            self._pending = False
        super().keyframe(keyframe)
