"""THE SLOW END-TO-END TEST: a small `urbansg demo` - the real server (SLAM worker + scene-graph builder) and
two real `urbansg agent` processes streaming a simulated city over gRPC on loopback - checked against the
simulator's ground truth. It fails when SLAM (maps not joined, wrong loop closures, drift), fusion (objects
not where the simulator put them) or roads (a junction where an agent turned is missed) break."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    from urbansg.demo import DemoConfig, run_demo

    out = tmp_path_factory.mktemp("demo")
    # blocks=3, seed=14, meeting routes: the agents start 128 m apart with headings 103 degrees apart, neither told
    # where the other is; agent 1 drives a side street, then joins agent 0's route behind it (the maps can join)
    config = DemoConfig(agents=2, seed=14, blocks=3, frames=250, routes="meeting", camera_width=192,
                        camera_height=108, launch_stagger_s=2.0, out=str(out))
    report = run_demo(config)
    return out, report


def test_the_demo_leaves_its_files(demo_run):
    out, report = demo_run
    for name in ("urbansg.duckdb", "report.json", "server.log", "gt/static_objects.json", "gt/intersections.json",
                 "trajectories/agent0.tum", "trajectories/agent0.gt.tum", "trajectories/agent1.tum",
                 "trajectories/agent1.gt.tum", "trajectories/pose_graph.g2o", "config.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "config.json").read_text())["slam"]["sc_threshold"] == 0.35  # the configuration it ran
    assert json.loads((out / "report.json").read_text()) == json.loads(json.dumps(report))
    assert report["files"]["map.png"] == "written" and (out / "map.png").stat().st_size > 1000
    assert report["files"]["viewer.html"] == "written" and (out / "viewer.html").is_file()
    assert report["run"]["builder_steps_after_stop"] == 0  # the server's builder had caught up: the graph settled


def test_slam_joins_the_maps_without_wrong_closures_and_tracks_ground_truth(demo_run):
    out, report = demo_run
    assert report["scenario"]["start_separation_m"]["agent0-agent1"] > 100.0  # the maps start apart
    assert report["maps_joined"] and report["loop_closures"]["inter"] >= 1
    assert report["loop_closures"]["wrong_inter"] == 0
    assert all(a["keyframes"] >= 12 for a in report["agents"].values())  # ~170 m each, one per 8 m
    assert report["ate_m"] < 1.0
    # the exported estimate and the aligned ground truth agree (an independent read of the TUM files)
    est = np.loadtxt(out / "trajectories" / "agent1.tum")[:, 1:4]
    gt = np.loadtxt(out / "trajectories" / "agent1.gt.tum")[:, 1:4]
    assert len(est) == len(gt) and np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=1))) < 1.0


def test_roads_find_every_turn_and_objects_are_where_the_simulator_put_them(demo_run):
    _, report = demo_run
    turned = report["intersections"]["turned"]
    assert turned["reference"] >= 1 and turned["recall"] == 1.0, report["intersections"]
    so = report["static_objects"]
    assert so["reference"] >= 4 and so["count"] >= 3
    # measured: precision 1.00, recall 0.65 (evidence: >= 3 keyframes); broken fusion or frames give ~0
    assert so["precision"] >= 0.8 and so["recall"] >= 0.5, so
    assert report["dynamic_tracks"]["count"] > 0


def test_the_join_merges_objects_both_agents_saw_judged_right_and_roads_cover_the_drive(demo_run):
    """The join brings agent 1's views of agent 0's objects into one frame: merges, each judged against ground
    truth (the GT object of every observation from its points). Every driven street is a road (dead ends too).
    Splits: none is expected here (no wrong merge forms on this drive), and any that happens must be right."""
    _, report = demo_run
    merges, splits = report["events_judged"]["merge"], report["events_judged"]["split"]
    assert merges[1] >= 1 and merges[0] >= 0.95 * merges[1], merges
    assert splits[0] == splits[1], splits
    roads = report["roads"]
    assert roads["count"] >= 2 and roads["length_m"] >= 150.0, roads  # agent 0 drives ~170 m, agent 1 ~180 m
