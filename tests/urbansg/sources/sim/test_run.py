"""Runs: determinism, routes, trajectories, ground-truth export, the CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from urbansg.sources.tum import read_tum, write_tum
from urbansg.sources.sim.lidar import LidarModel
from urbansg.sources.sim.procedural import procedural_layout
from urbansg.sources.sim.routes import GraphRoute, plan_route
from urbansg.sources.sim.run import SimConfig, Simulation
from urbansg.sources.sim.world import build_world

FAST = dict(agents=2, frames=2, cameras=1, camera_width=64, camera_height=36, lidar=LidarModel(azimuth_steps=300))


def frames_of(seed: int):
    world = build_world(procedural_layout(seed=seed, blocks=(2, 2)), seed=seed)
    sim = Simulation(world, SimConfig(seed=seed, **FAST))
    return [f for i in range(sim.n_agents) for f in sim.frames(i)]


def test_same_seed_same_run_other_seed_other_run():
    a, b, c = frames_of(4), frames_of(4), frames_of(8)
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.points, fb.points) and np.array_equal(fa.labels, fb.labels)
        assert np.array_equal(fa.cameras[0].instance_mask, fb.cameras[0].instance_mask)
        assert [d.box_xyxy for d in fa.detections["front"]] == [d.box_xyxy for d in fb.detections["front"]]
    assert not np.array_equal(a[0].gt_T_world_lidar, c[0].gt_T_world_lidar)


def test_agents_start_at_different_places_and_times_on_overlapping_routes(small_sim):
    r0, r1 = small_sim.routes
    assert r1.t_start > r0.t_start
    assert not np.allclose(small_sim.gt_T_world_lidar(0, r0.t_start), small_sim.gt_T_world_lidar(1, r1.t_start))
    assert set(r0.nodes) & set(r1.nodes)
    f = next(iter(small_sim.frames(1)))
    assert f.stamp == r1.t_start and f.agent_id == "agent1"
    assert np.isclose(f.gt_T_world_lidar[2, 3], 1.8)  # sensor 1.8 m above the ground


def test_planned_route_turns_at_junctions(small_world):
    g = small_world.graph
    corners = [n for n in g.nodes if g.degree(n) >= 3]
    a, b = corners[0], corners[-1]
    nodes = plan_route(g, [a, b])
    route = GraphRoute.from_nodes(g, nodes, "right")
    headings = route.lane.heading(np.linspace(5, route.lane.length - 5, 200))
    turn = np.abs(np.angle(np.exp(1j * np.diff(headings)))).sum()
    straight_line = np.linalg.norm(g.nodes[a]["xy"] - g.nodes[b]["xy"])
    assert route.lane.length >= straight_line
    if abs(g.nodes[a]["xy"] - g.nodes[b]["xy"]).min() > 30:  # diagonal trip on a grid: must turn
        assert turn > np.radians(60)


def test_planned_routes_slow_down_for_corners_like_a_car(small_world):
    """Speed and yaw rate measured from the poses by finite differences: full speed on the straights, lateral
    acceleration (speed x yaw rate) within the route's limit in the corners, no jump in speed."""
    g = small_world.graph
    corners = [n for n in g.nodes if g.degree(n) >= 3]
    route = next(r for r in (GraphRoute.from_nodes(g, plan_route(g, [a, b]), "right", speed=10.0)
                             for a in corners for b in corners[::-1] if a != b)
                 if _total_turn(r) > np.radians(60))
    t = np.arange(route.t_start, route.t_start + route.duration, 0.05)
    T = [route.T_world_vehicle(x) for x in t]
    xy = np.array([p[:2, 3] for p in T])
    yaw = np.unwrap([np.arctan2(p[1, 0], p[0, 0]) for p in T])
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.05
    lateral = speed * np.abs(np.diff(yaw)) / 0.05
    assert speed.max() == pytest.approx(10.0, rel=0.02)  # straights at full speed
    assert speed.min() < 7.0  # slowed for the corner
    assert np.percentile(lateral, 99) < 1.25 * route.max_lateral_accel
    # (percentiles: at a polyline vertex one finite-difference chord cuts the corner)
    assert np.percentile(np.abs(np.diff(speed)), 99) / 0.05 < 1.25 * route.max_longitudinal_accel
    assert route.duration > route.lane.length / route.speed  # the corners cost time
    end = route.T_world_vehicle(route.t_start + route.duration)[:2, 3]
    assert np.linalg.norm(end - route.lane.at(route.lane.length)) < 1e-6  # and the route is driven to its end


def _total_turn(route) -> float:
    headings = route.lane.heading(np.linspace(5, route.lane.length - 5, 200))
    return float(np.abs(np.angle(np.exp(1j * np.diff(headings)))).sum())


def test_a_trajectory_file_is_followed_as_given(small_world, tmp_path):
    t = np.linspace(0, 4, 9)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, 0, 3] = 3.0 * t
    poses[:, 1, 3] = 0.5 * t**2
    poses[:, :3, :3] = Rotation.from_euler("z", 0.2 * t[:, None]).as_matrix()
    write_tum(tmp_path / "route.tum", t, poses)
    sim = Simulation(small_world, SimConfig(seed=1, agents=1, frames=5, cameras=0, trajectories=(str(tmp_path / "route.tum"),),
                                            lidar=LidarModel(azimuth_steps=100)))
    for k, s in enumerate(sim.stamps(0)):
        T = sim.gt_T_world_lidar(0, float(s))
        assert np.allclose(T[:2, 3], [3.0 * s, 0.5 * s**2], atol=0.06)  # linear interpolation between 0.5 s samples
        assert np.isclose(Rotation.from_matrix(T[:3, :3]).as_euler("xyz")[2], 0.2 * s, atol=1e-6)


def test_ground_truth_export(small_sim, tmp_path):
    from urbansg.sources.sim.groundtruth import export_ground_truth

    gt = export_ground_truth(small_sim, tmp_path)
    traj = read_tum(gt / "trajectories" / "agent0.tum")
    assert np.allclose(traj.poses[0], small_sim.gt_T_world_lidar(0, float(traj.stamps[0])), atol=1e-5)
    objs = json.loads((gt / "static_objects.json").read_text())
    assert objs["version"] == 1 and len(objs["objects"]) == len(small_sim.world.objects)
    assert {"id", "class_id", "center", "size", "yaw"} <= set(objs["objects"][0])
    junctions = json.loads((gt / "intersections.json").read_text())["intersections"]
    assert len(junctions) == len(small_sim.world.junctions) > 0
    tracks = json.loads((gt / "dynamic_tracks.json").read_text())["tracks"]
    assert len(tracks) == len(small_sim.world.actors)
    samples = np.array(tracks[0]["samples"])
    steps = np.linalg.norm(np.diff(samples[:, 1:3], axis=0), axis=1)
    assert steps.max() < 30.0  # tracks never jump (a jump would start a new track downstream)


def test_cli_renders_a_run(tmp_path):
    from urbansg.cli import app

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["sim", "--dataset", "sim:procedural?seed=2&blocks=2", "--agents", "2", "--frames", "2",
                                      "--cameras", "1", "--width", "64", "--height", "36", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert (out / "world.png").stat().st_size > 10_000
    pts = np.fromfile(out / "agent1" / "velodyne" / "000001.bin", np.float32).reshape(-1, 4)
    labels = np.fromfile(out / "agent1" / "labels" / "000001.label", np.uint32)
    assert len(pts) == len(labels) > 1000
    assert (out / "agent0" / "masks" / "000000.npz").exists()
    assert (out / "gt" / "trajectories" / "agent1.tum").exists()
    bad = CliRunner().invoke(app, ["sim", "--dataset", "sim:nowhere", "--out", str(out)])
    assert bad.exit_code == 2
