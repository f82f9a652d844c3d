"""The builder's incremental paths give the graph the full computations give: tracks rebuilt from the observations
it keeps in memory are those read back from the store, roads found through the index link every track as
measuring every road does, and a builder restarted at any step (state rebuilt from the store) continues
identically. Input: ``sg_fleet_scenario`` (three agents, drift corrections, waiting observations, a late join)."""
from __future__ import annotations

import pytest

from graph_store import open_store
from graph_store import scene_inputs as inputs
from graph_store.migrate import upgrade_to_head
from scenegraph import builder_sync, tracks
from scenegraph.builder import SceneGraphBuilder
from scenegraph.builder_state import dynamic_rows_of
from sg_fleet_scenario import dump, feed


def _stored_rows_match_memory(store, builder) -> None:
    """Independent oracle for the kept observations: the store's own rows of every track key."""
    state = builder.state
    keys = set(state.dynamic_rows)
    with store.read() as conn:
        stored = inputs.dynamic_observations_of(conn, keys, state.progress.last_obs_id)
    by_key = sorted(stored, key=lambda o: ((o.keyframe[0], o.track_instance_id, o.camera_id), o.obs_id))
    assert dynamic_rows_of(state, keys) == by_key


def _run(url: str, restart_every_step: bool = False, check_memory: bool = False) -> dict:
    upgrade_to_head(url)
    with open_store(url) as store:
        holder = [SceneGraphBuilder(store)]

        def step():
            if restart_every_step:
                holder[0] = SceneGraphBuilder(store)
            holder[0].step()
            if check_memory:
                _stored_rows_match_memory(store, holder[0])
        feed(store, step)
        return dump(store)


def _link_every_road(monkeypatch) -> None:
    """The reference linking: each track's distance to every road and intersection, one track at a time."""
    monkeypatch.setattr(builder_sync, "link_many",
                        lambda ts, roads, params: [tracks.link_track(t, roads, params) for t in ts])


@pytest.fixture(scope="module")
def incremental(tmp_path_factory) -> dict:
    return _run(f"duckdb:///{tmp_path_factory.mktemp('incremental') / 'store.duckdb'}", check_memory=True)


def test_the_scenario_exercises_tracks_roads_merges_and_waiting(incremental):
    layers = {n.layer for n in incremental["versions"].values()}
    kinds = {e[2] for e in incremental["events"]}
    links = {e.kind for e in incremental["edges"].values()}
    assert {"dynamic", "static", "road", "map"} <= layers
    assert {"create", "retransform", "merge"} <= kinds and "on" in links
    segments = {n.attributes["segment"] for n in incremental["versions"].values() if n.layer == "dynamic"}
    assert segments >= {0, 1}  # reused tracker ids were split at their jump
    causes = {c for _, c, _ in incremental["revisions"]}
    assert causes == {"pose_revision", "observation"}
    assert any(ref.startswith("waited") for _, _, ref in incremental["revisions"])


def test_index_links_like_measuring_every_road(incremental, tmp_path, monkeypatch):
    _link_every_road(monkeypatch)
    assert _run(f"duckdb:///{tmp_path / 'reference.duckdb'}") == incremental


def _events_by_revision(events) -> dict:
    out: dict = {}
    for _, revision, *event in events:
        out.setdefault(revision, []).append(repr(event))
    return {r: sorted(e) for r, e in out.items()}


def test_a_builder_restarted_at_every_step_builds_the_same_graph(incremental, tmp_path):
    """The same nodes, versions, edges and members, and each revision the same events; only the order of two
    merges within one revision may differ (static fusion lists them in the order of its restored objects; so
    did the builder before the incremental paths)."""
    restarted = _run(f"duckdb:///{tmp_path / 'restarted.duckdb'}", restart_every_step=True)
    assert {k: v for k, v in restarted.items() if k != "events"} == \
        {k: v for k, v in incremental.items() if k != "events"}
    assert _events_by_revision(restarted["events"]) == _events_by_revision(incremental["events"])
