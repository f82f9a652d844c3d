"""LiDAR and camera geometry against independent computation."""
from __future__ import annotations

import numpy as np
import pytest

from urbansg.sources.base import project_points
from urbansg.sources.sim.geometry import MeshBuilder, Polyline
from urbansg.sources.sim.lidar import Lidar, LidarModel
from urbansg.sources.sim.raycast import WorldCaster
from urbansg.sources.sim.traffic import Actor
from urbansg.sources.sim.world import World

EXACT = LidarModel(azimuth_steps=360, range_noise_std=0.0, dropout=0.0)


def tiny_world(builder: MeshBuilder, actors=()) -> World:
    return World(layout=None, mesh=builder.build(), objects=(), actors=tuple(actors), junctions=(), bounds=(0, 0, 1, 1), seed=0)


def ground(size=500.0) -> MeshBuilder:
    mb = MeshBuilder()
    mb.add([[-size, -size, 0], [size, -size, 0], [size, size, 0], [-size, size, 0]], [[0, 1, 2], [0, 2, 3]], 48)
    return mb


@pytest.mark.parametrize("height", [1.8, 2.5])
def test_beams_hit_the_ground_plane_at_the_analytic_range(height):
    lidar = Lidar(WorldCaster(tiny_world(ground())), EXACT)
    T = np.eye(4)
    T[2, 3] = height
    sweep = lidar.sweep(T, 0.0, np.random.default_rng(0))
    r = np.linalg.norm(sweep.points[:, :3], axis=1)
    elev = np.arcsin(sweep.points[:, 2] / r)
    assert np.all(elev < 0)  # only downward beams can hit the ground
    expected = height / np.sin(-elev)
    reachable = expected <= EXACT.max_range
    assert np.allclose(r, expected, rtol=1e-4, atol=1e-3)
    assert np.allclose(sweep.points[:, 2], -height, atol=1e-3)
    # every downward beam within range returns, at every azimuth
    elevations = np.radians(np.linspace(EXACT.elevation_max_deg, EXACT.elevation_min_deg, EXACT.beams))
    n_expected = int(np.sum((elevations < 0) & (height / np.sin(-np.minimum(elevations, -1e-9)) <= EXACT.max_range)))
    assert len(r) == n_expected * EXACT.azimuth_steps == reachable.sum()
    assert np.all((sweep.labels & 0xFFFF) == 48)


def test_a_wall_is_hit_at_its_distance_over_the_ray_cosines():
    mb = MeshBuilder()
    mb.add([[20, -50, -10], [20, 50, -10], [20, 50, 30], [20, -50, 30]], [[0, 1, 2], [0, 2, 3]], 50, instance=7)
    lidar = Lidar(WorldCaster(tiny_world(mb)), EXACT)
    T = np.eye(4)
    T[:3, 3] = [3.0, 1.0, 1.8]
    pts = lidar.sweep(T, 0.0, np.random.default_rng(0))
    assert np.allclose(pts.points[:, 0], 17.0, atol=1e-3)
    assert np.all(pts.labels >> 16 == 7)


def test_a_rolling_sweep_sees_the_wall_from_where_the_sensor_was_when_each_column_fired():
    """Driving at 0.8 m per sweep towards a wall at x = 20: column j fires at fraction (j + 1) / steps of the
    sweep, from x = 0.8 (j + 1) / steps, and reports the point in that moment's frame (no compensation): its x
    is 20 minus that. Turning by 30 degrees during the sweep: column j's beam is turned by 30 (j + 1) / steps
    degrees, so a point's x over its ray cosines gives where it fired from. Without motion: the instant sweep."""
    from scipy.spatial.transform import Rotation

    mb = MeshBuilder()
    mb.add([[20, -80, -10], [20, 80, -10], [20, 80, 30], [20, -80, 30]], [[0, 1, 2], [0, 2, 3]], 50, instance=7)
    model = LidarModel(azimuth_steps=360, range_noise_std=0.0, dropout=0.0, rolling=True)
    lidar = Lidar(WorldCaster(tiny_world(mb)), model)
    start, end = np.eye(4), np.eye(4)
    end[0, 3] = 0.8
    sweep = lidar.sweep(end, 0.0, np.random.default_rng(0), start)
    az = np.arctan2(sweep.points[:, 1], sweep.points[:, 0]) % (2 * np.pi)
    column = np.rint(az / (2 * np.pi / model.azimuth_steps)).astype(int) % model.azimuth_steps
    assert len(sweep.points) > 1000
    assert np.allclose(sweep.points[:, 0], 20.0 - 0.8 * (column + 1) / model.azimuth_steps, atol=1e-3)

    turned = end.copy()
    turned[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    sweep = lidar.sweep(turned, 0.0, np.random.default_rng(0), start)
    local = sweep.points[:, :3].astype(float)
    az = np.arctan2(local[:, 1], local[:, 0]) % (2 * np.pi)
    column = np.rint(az / (2 * np.pi / model.azimuth_steps)).astype(int) % model.azimuth_steps
    f = (column + 1) / model.azimuth_steps
    yaw = np.radians(30.0) * f
    world_x = np.cos(yaw) * local[:, 0] - np.sin(yaw) * local[:, 1] + 0.8 * f  # the firing pose, by hand
    assert np.allclose(world_x, 20.0, atol=1e-3)

    still = lidar.sweep(end, 0.0, np.random.default_rng(0), end)
    instant = Lidar(WorldCaster(tiny_world(mb)), EXACT).sweep(end, 0.0, np.random.default_rng(0))
    assert np.allclose(np.sort(still.points[:, 0]), np.sort(instant.points[:, 0]), atol=1e-4)


def test_range_noise_and_dropout_follow_their_parameters():
    model = LidarModel(azimuth_steps=720, range_noise_std=0.05, dropout=0.2)
    lidar = Lidar(WorldCaster(tiny_world(ground())), model)
    T = np.eye(4)
    T[2, 3] = 1.8
    exact = Lidar(WorldCaster(tiny_world(ground())), LidarModel(azimuth_steps=720, range_noise_std=0.0, dropout=0.0))
    n_all = len(exact.sweep(T, 0.0, np.random.default_rng(0)).points)
    sw = lidar.sweep(T, 0.0, np.random.default_rng(1))
    p = 1 - len(sw.points) / n_all
    assert abs(p - 0.2) < 4 * np.sqrt(0.2 * 0.8 / n_all)
    r = np.linalg.norm(sw.points[:, :3], axis=1)
    elev_true = np.arcsin(sw.points[:, 2] / r)  # noise is along the ray, so the direction is exact
    err = r - 1.8 / np.sin(-elev_true)
    assert abs(err.std() - 0.05) < 0.005 and abs(err.mean()) < 0.005


def test_a_moving_actor_is_seen_where_it_is_at_that_time():
    path = Polyline(np.array([[5.0, -40.0], [5.0, 40.0]]))
    actor = Actor(id=9, kind="car", semantic=252, size=(4.4, 1.8, 1.5), path=path, speed=10.0, s0=0.0)
    lidar = Lidar(WorldCaster(tiny_world(ground(), [actor]), ego_clearance=0.0), EXACT)
    T = np.eye(4)
    T[2, 3] = 1.8
    for t in (3.0, 5.0):
        sw = lidar.sweep(T, t, np.random.default_rng(0))
        car = sw.points[(sw.labels >> 16) == 9]
        assert len(car) > 10
        y_expected = -40.0 + 10.0 * t
        # every hit lies on the box surface at the position the actor's path gives for time t
        assert np.all(np.abs(car[:, 1] - y_expected) <= 2.2 + 1e-3)
        assert np.all(np.abs(car[:, 0] - 5.0) <= 0.9 + 1e-3)
        assert np.isclose(np.abs(car[:, 1] - y_expected).max(), 2.2, atol=1e-3)  # the near face is seen
        assert np.all((sw.labels[(sw.labels >> 16) == 9] & 0xFFFF) == 252)


def test_actor_table_matches_each_actor_state():
    from urbansg.sources.sim.raycast import ActorTable

    rng = np.random.default_rng(3)
    actors = []
    for i in range(5):
        xy = np.cumsum(rng.uniform(-20, 20, (6, 2)), axis=0)
        actors.append(Actor(i + 1, "car", 252, (4, 2, 1.5), Polyline(xy), float(rng.uniform(1, 10)), float(rng.uniform(0, 20))))
    table = ActorTable(tuple(actors))
    for t in (0.0, 1.7, 33.3):
        xy, yaw = table.states(t)
        for k, a in enumerate(actors):
            axy, ayaw = a.state(t)
            assert np.allclose(xy[k], axy, atol=1e-6)
            assert abs(np.angle(np.exp(1j * (yaw[k] - ayaw)))) < 1e-6


def test_camera_masks_agree_with_projected_lidar_points(small_sim):
    frame = next(iter(small_sim.frames(0)))
    agree = total = 0
    for cam in frame.cameras:
        uv, depth = project_points(frame.points, cam)
        h, w = cam.instance_mask.shape
        inside = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        u = uv[inside, 0].astype(int)
        v = uv[inside, 1].astype(int)
        inst = (frame.labels[inside] >> 16).astype(np.int32)
        obj = inst > 0
        # compare away from mask borders, where a pixel and a LiDAR ray may see different surfaces
        pad = np.pad(cam.instance_mask, 1, mode="edge")
        stable = np.ones(len(u), bool)
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                stable &= pad[v + 1 + dv, u + 1 + du] == cam.instance_mask[v, u]
        sel = obj & stable
        agree += int(np.sum(cam.instance_mask[v[sel], u[sel]] == inst[sel]))
        total += int(sel.sum())
    assert total > 200
    assert agree / total > 0.9
