"""map.png (viz/render.py): maps not joined are drawn apart, one panel (own frame) each, and say so; joined maps
are drawn in one frame. (Here rather than in tests/urbansg/viz: the demo's picture is part of the simulator showcase.)"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_hex

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "viz"))


@pytest.fixture()
def two_agent_store(tmp_path):
    from graph_store import open_store, slam_tables
    from graph_store.migrate import upgrade_to_head
    from urbansg.core.records import AgentTransformRecord, KeyframePoseRecord
    from viz_city import ingest, keyframe, yaw_pose

    url = f"duckdb:///{tmp_path / 'maps.duckdb'}"
    upgrade_to_head(url)

    def publish(store, maps: dict, poses: dict) -> int:
        return slam_tables.commit_slam_batch(
            store, "test", [AgentTransformRecord(a, maps[a], np.eye(4)) for a in sorted(maps)],
            [KeyframePoseRecord(a, s, T) for (a, s), T in sorted(poses.items())], {}, [], [])

    with open_store(url) as store:
        for agent in ("a", "b"):
            store.register_agent(agent)
            ingest(store, [keyframe(agent, s) for s in range(6)])
        # both unjoined maps start at their own origin: drawn in one frame they would lie on top of each other
        poses = {(a, s): yaw_pose(10.0 * s, 0.0) for a in ("a", "b") for s in range(6)}
        apart = publish(store, {"a": "map-a", "b": "map-b"}, poses)
        joined = publish(store, {"a": "map-a", "b": "map-a"}, {("b", s): yaw_pose(10.0 * s, 30.0) for s in range(6)})
    return url, apart, joined


def _line_colours(ax) -> set:
    return {to_hex(line.get_color()) for line in ax.lines}


def test_unjoined_maps_are_drawn_apart_and_joined_ones_in_one_frame(two_agent_store, tmp_path):
    from graph_store import open_store
    from urbansg.viz import render
    from urbansg.viz.scene_data import SceneData

    url, apart, joined = two_agent_store
    with open_store(url, read_only=True) as store:
        # the scene as of the first pose revision: two maps
        scene = render.scene_as_of(store)
        first = SceneData(**{**scene.__dict__, "pose_revision": apart})
        notes = render.annotations_of(store, first)
        assert [agents for _, agents in notes.maps] == [("a",), ("b",)]
        fig, axes = render.draw_maps_apart(first, notes)
        assert len(axes) == 2
        a_colour, b_colour = render.agent_colour(0), render.agent_colour(1)
        assert a_colour in _line_colours(axes[0]) and b_colour not in _line_colours(axes[0])
        assert b_colour in _line_colours(axes[1]) and a_colour not in _line_colours(axes[1])
        texts = " ".join(t.get_text() for t in fig.texts) + " ".join(ax.get_title() for ax in axes)
        assert "NOT joined" in texts and "own frame" in texts
        # now: one map, one frame
        notes = render.annotations_of(store, scene)
        assert [agents for _, agents in notes.maps] == [("a", "b")]
        fig, ax = render.draw_scene(scene, annotations=notes)
        assert {a_colour, b_colour} <= _line_colours(ax)
        assert "maps joined: a, b" in " ".join(t.get_text() for t in fig.texts)
        out = render.render_store(store, tmp_path / "map.png")
    assert out.stat().st_size > 1000
