"""The agent streaming to the real ingest server over gRPC: keyframes and observations arrive in
the store with epoch stamps; the transforms subscription tolerates none and then follows one."""
from __future__ import annotations

import time

import numpy as np
from typer.testing import CliRunner

from urbansg.core.agent_config import AgentConfig, KeyframeConfig
from agent.detectors.sim import SimulatedDetector
from agent.runner import run
from agent.sink import MemorySink
from agent.streaming import GrpcSink, choose_time_offset
from ingest.transforms_client import TransformsFollower
from urbansg.core.records import AgentTransformRecord
from helpers import TOKENS
from ingest.client import AgentClient


class Tee:
    def __init__(self, *sinks):
        self.sinks = sinks

    def keyframe(self, keyframe):
        for s in self.sinks:
            s.keyframe(keyframe)

    def observations(self, *args):
        for s in self.sinks:
            s.observations(*args)


def test_a_simulated_run_arrives_in_the_store(sim_drive, agent_server):
    server, address = agent_server()
    frames = type(sim_drive)(sim_drive.frames[:12])
    offset = choose_time_offset(frames.frames[0].stamp, 1.2)
    config = AgentConfig(keyframes=KeyframeConfig(distance_m=3.0))  # more keyframes from a short drive
    memory = MemorySink()
    with AgentClient(address, "a1", TOKENS["a1"]) as client:
        client.register("test vehicle")
        follower = TransformsFollower(address, "a1", TOKENS["a1"]).start()
        summary = run(frames, config, SimulatedDetector(), Tee(memory, GrpcSink(client, offset)))
        assert client.flush(60)
        time.sleep(0.3)
        assert follower.latest is None  # no SLAM worker: no transform, and no error
        T_world_odom = np.eye(4)
        T_world_odom[:3, 3] = (500.0, 200.0, 0.0)
        server.store.write_pose_revision("test", [AgentTransformRecord("a1", "map-1", T_world_odom)], [])
        deadline = time.monotonic() + 5
        while follower.latest is None and time.monotonic() < deadline:
            time.sleep(0.05)
        follower.close()
    assert client.stats.rejected == []
    assert summary.keyframes == len(memory.keyframes) >= 3
    assert server.store.keyframe_counts() == {"a1": len(memory.keyframes)}
    n_obs = sum(len(s) + len(d) for _, _, s, d in memory.batches)
    assert n_obs > 0 and server.store.count_rows("observations") == n_obs
    assert server.store.count_rows("observation_batches") == len(memory.batches)
    for sent in memory.keyframes:
        stored = server.store.get_keyframe("a1", sent.seq)
        np.testing.assert_allclose(stored.T_odom_keyframe, sent.T_odom_keyframe, atol=1e-9)
        np.testing.assert_array_equal(stored.points(), sent.points)
        assert abs(stored.stamp - (sent.stamp + offset)) < 1e-6 and stored.stamp <= time.time()
    assert follower.latest is not None and follower.latest.map_id == "map-1"
    np.testing.assert_allclose(follower.latest.T_world_odom, T_world_odom)


def test_the_agent_command_streams_kitti_frames(shared_data, agent_server):
    from urbansg.cli import app

    server, address = agent_server()
    dataset = f"kitti:{shared_data / 'kitti_mini' / '09'}"
    result = CliRunner().invoke(app, ["agent", "--server", address, "--agent-id", "a2", "--dataset", dataset,
                                      "--token", TOKENS["a2"], "--start-at", "6", "--max-frames", "3", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "3 frames" in result.output and "rejected 0" in result.output
    assert server.store.keyframe_counts() == {"a2": 1}  # 3 frames travel less than 8 m
    assert server.store.count_rows("observations") > 0
    labels = np.frombuffer(server.store.get_keyframe("a2", 0).scan_labels, "<u4")
    assert np.isin(labels & 0xFFFF, [10, 80]).any()  # labelled car and pole points


def test_a_wrong_token_fails_the_command_clearly(agent_server, shared_data):
    from urbansg.cli import app

    _, address = agent_server()
    dataset = f"kitti:{shared_data / 'kitti_mini' / '07'}"
    result = CliRunner().invoke(app, ["agent", "--server", address, "--agent-id", "a1", "--dataset", dataset,
                                      "--token", "wrong", "--max-frames", "1", "--no-progress"])
    assert result.exit_code == 2
    assert "UNAUTHENTICATED" in result.output
