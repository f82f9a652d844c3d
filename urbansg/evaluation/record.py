"""Run each simulated agent's pipeline ONCE and record what it would stream, for replay (no gRPC).

The simulator renders every frame once; the same frame goes through one agent pipeline per setting
(dynamic-point removal off / on), so both settings see identical data. Each pipeline's output is kept
as the ingest protobuf messages the agent would send (``ingest.client.keyframe_request``,
``agent.streaming.static_message``/``dynamic_message``), so a replay goes through the server's own
validation. Ground-truth instance of each static observation: the majority simulator instance id among
the LiDAR points the observation was made of (the sweep's labels carry ``class | instance << 16``;
0 or a non-object instance = false positive, ``None``).
"""
from __future__ import annotations

import pickle
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

NOMINAL_OFFSET_AGE_S = 86_400.0  # recorded stamps end a day before recording: inside any server's window


@dataclass
class AgentRecording:
    agent_id: str
    agent_index: int
    messages: list = field(default_factory=list)  # (source stamp, serialized IngestRequest) in emission order
    static_instance: dict = field(default_factory=dict)  # (keyframe_seq, batch, idx) -> GT instance or None
    frames: int = 0
    keyframes: int = 0
    wall_s: float = 0.0


@dataclass
class Recording:
    spec: str
    remove_dynamic: bool
    time_offset_s: float
    agents: dict  # agent_id -> AgentRecording


class RecordingSink:
    """A pipeline sink that keeps the IngestRequests an agent would send, and the GT instance of each
    static observation (from the frame being processed)."""

    def __init__(self, rec: AgentRecording, time_offset_s: float, object_ids: set[int], preprocess_config,
                 max_object_points: int = 5000, max_observations: int = 1000):
        self.rec, self.offset, self.object_ids = rec, time_offset_s, object_ids
        self.preprocess_config = preprocess_config
        self.max_object_points, self.max_observations = max_object_points, max_observations
        self.frame = None
        self._rng = np.random.default_rng(0)
        self._cropped_index = None

    def keyframe(self, keyframe) -> None:
        from ingest.client import keyframe_request

        request = keyframe_request(self.rec.agent_id, keyframe.seq, keyframe.stamp + self.offset,
                                   keyframe.T_odom_keyframe, keyframe.points, keyframe.labels)
        self.rec.messages.append((keyframe.stamp, request.SerializeToString()))
        self.rec.keyframes += 1

    def observations(self, keyframe_seq, batch, static, dynamic) -> None:
        from agent.streaming import dynamic_message, static_message
        from urbansg.v1 import ingest_pb2

        static = list(static)[: self.max_observations]
        statics = [static_message(o, self.max_object_points, self._rng) for o in static]
        dynamics = [dynamic_message(s, self.offset) for s in dynamic][: self.max_observations - len(statics)]
        for idx, obs in enumerate(static):
            self.rec.static_instance[(keyframe_seq, batch, idx)] = self._instance(obs)
        request = ingest_pb2.IngestRequest(observations=ingest_pb2.ObservationBatch(
            agent_id=self.rec.agent_id, keyframe_seq=keyframe_seq, batch=batch, static_objects=statics,
            dynamic_objects=dynamics))
        self.rec.messages.append((self.frame.stamp, request.SerializeToString()))

    def _instance(self, obs) -> int | None:
        """Majority GT instance of the raw points behind the observation (static observations come from
        the keyframe itself, whose cropped cloud the indices refer to)."""
        frame = self.frame
        if frame is None or frame.labels is None:
            return None
        if self._cropped_index is None or self._cropped_index[0] is not frame:
            from agent.preprocess import crop_range

            c = self.preprocess_config
            self._cropped_index = (frame, crop_range(frame.points, c.min_range_m, c.max_range_m))
        raw = self._cropped_index[1][np.asarray(obs.point_index, int)]
        instances = Counter(int(v) >> 16 for v in np.asarray(frame.labels)[raw])
        instance, _ = max(instances.items(), key=lambda kv: (kv[1], -kv[0])) if instances else (0, 0)
        return instance if instance in self.object_ids else None


def record(spec: str, n_agents: int, frames: int, settings=(False, True), progress=None) -> dict[bool, Recording]:
    """Record every agent of ``spec`` once per setting (remove_dynamic_points); ``progress(agent, frame)``."""
    from urbansg.core.config import load_settings
    from agent.detectors.sim import SimulatedDetector
    from agent.pipeline import AgentPipeline
    from agent.runner import frames_from
    from urbansg.sources.spec import open_agents
    from urbansg.evaluation.groundtruth import furniture

    sources = open_agents(spec, agents=n_agents, frames=frames)
    sim = sources[0].sim if hasattr(sources[0], "sim") else None
    object_ids = {o.id for o in furniture(sim.world)} if sim is not None else set()
    offset = time.time() - NOMINAL_OFFSET_AGE_S
    out = {s: Recording(spec, s, offset, {}) for s in settings}
    for i, source in enumerate(sources[:n_agents]):
        agent_id = f"agent{i}"
        lanes = []
        for s in settings:
            base = load_settings().agent
            config = base.model_copy(update={"perception": base.perception.model_copy(update={"remove_dynamic_points": s})})
            rec = AgentRecording(agent_id, i)
            out[s].agents[agent_id] = rec
            sink = RecordingSink(rec, offset, object_ids, config.preprocess, config.projection.max_object_points)
            lanes.append((AgentPipeline(config, SimulatedDetector(), sink), sink, rec))
        t0 = time.perf_counter()
        for k, frame in enumerate(frames_from(source, 0, frames)):
            for pipeline, sink, rec in lanes:
                sink.frame = frame
                pipeline.process(frame)
                rec.frames += 1
            if progress is not None:
                progress(agent_id, k + 1)
        for _, _, rec in lanes:
            rec.wall_s = time.perf_counter() - t0
    return out


def save(recordings: dict[bool, Recording], path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(recordings, f, protocol=pickle.HIGHEST_PROTOCOL)


def load(path: str | Path) -> dict[bool, Recording]:
    with open(path, "rb") as f:
        return pickle.load(f)
