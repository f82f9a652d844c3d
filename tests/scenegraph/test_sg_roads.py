"""Roads and intersections: hand-verifiable L/T/X shapes, DBSCAN against brute force, stable ids,
real KITTI trajectories against an independent scipy turn detector, simulated routes against the
simulator's junctions."""
from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.interpolate import interp1d
from scipy.ndimage import label
from scipy.signal import savgol_filter

from scenegraph.config import RoadParams
from scenegraph.dbscan import dbscan
from scenegraph.evaluate import intersection_scores
from scenegraph.roads import build_road_graph, match_intersections


def polyline(*waypoints, spacing=0.7, radius=0.0) -> np.ndarray:
    """Dense samples along straight legs through ``waypoints``; corners rounded with ``radius``."""
    w = np.array(waypoints, dtype=float)
    pts = [w[0]]
    for i in range(1, len(w)):
        a, b = w[i - 1], w[i]
        n = max(int(np.linalg.norm(b - a) / spacing), 1)
        pts += [a + (b - a) * t for t in np.linspace(0, 1, n + 1)[1:]]
    xy = np.array(pts)
    if radius > 0:  # a moving average over the corner's arc length rounds it
        k = max(int(radius / spacing), 1)
        xy = np.array([xy[max(0, i - k):i + k + 1].mean(0) for i in range(len(xy))])
    return np.column_stack([xy, np.zeros(len(xy))])


def positions(graph) -> np.ndarray:
    return np.array([i.position for i in graph.intersections.values()]).reshape(-1, 3)


# --- synthetic shapes with known junctions -------------------------------------------------------------
@pytest.mark.parametrize("radius", [0.0, 8.0, 15.0])
def test_an_l_turn_is_one_intersection_at_the_corner(radius):
    g = build_road_graph({"a": polyline((0, 0), (150, 0), (150, 150), radius=radius)})
    (found,) = positions(g)
    assert math.dist(found[:2], (150, 0)) < 8.0
    assert g.roads == {}  # one intersection: no road between two


def test_straight_and_gently_curved_paths_have_no_intersection():
    arc = np.linspace(0, 1.2, 400)  # 240 m of a 200 m radius curve: 69 degrees in total, slowly
    curve = np.column_stack([200 * np.sin(arc), 200 * (1 - np.cos(arc)), np.zeros_like(arc)])
    g = build_road_graph({"straight": polyline((0, 0), (500, 0)), "curve": curve})
    assert len(g.intersections) == 0 and len(g.turn_points) == 0


def test_t_junction_from_three_agents():
    # junction at (0, 0): two agents turn into the stem, the third drives straight through
    g = build_road_graph({"west_to_south": polyline((-150, 0), (0, 0), (0, -150)),
                          "east_to_south": polyline((150, 0), (0, 0), (0, -150)),
                          "straight": polyline((-150, 2), (150, 2))})
    (found,) = positions(g)
    assert np.linalg.norm(found[:2]) < 8.0
    assert set(g.intersections[next(iter(g.intersections))].agents) == {"west_to_south", "east_to_south"}


def test_two_junctions_give_one_road_deduplicated_across_agents_and_directions():
    a, b = (0.0, 0.0), (200.0, 0.0)
    there = polyline((0, -150), a, b, (200, 150))
    back = polyline((200, 150), b, a, (0, -150))
    g = build_road_graph({"there": there, "back": back, "again": there + [0.5, 0.0, 0.0]})
    assert len(g.intersections) == 2
    (road,) = g.roads.values()
    assert road.traversals == 3 and road.agents == ("again", "back", "there")
    assert 190 < road.length_m < 215
    ends = [g.intersections[i].position[:2] for i in road.ends]
    assert {tuple(np.round(e, -1)) for e in ends} == {(0.0, 0.0), (200.0, 0.0)}
    assert nx.number_connected_components(g.to_networkx()) == 1


def test_an_x_grid_route_yields_a_chain_of_roads():
    corners = [(0, 0), (200, 0), (200, 200), (400, 200), (400, 400)]
    g = build_road_graph({"a": polyline((0, -150), *corners, (550, 400))})
    assert len(g.intersections) == 5
    chain = g.to_networkx()
    assert chain.number_of_edges() == 4 and all(d <= 2 for _, d in chain.degree())
    found = positions(g)[:, :2]
    assert np.max(np.min(np.linalg.norm(found[:, None] - np.array(corners)[None], axis=2), axis=0)) < 8.0


def test_stops_and_frame_rate_do_not_matter():
    path = polyline((0, 0), (150, 0), (150, 150), spacing=0.3)
    stopped = np.vstack([path[:200], np.repeat(path[200:201], 500, axis=0), path[200:]])  # waiting at a light
    sparse = path[::10]
    ref = positions(build_road_graph({"a": path}))
    for variant in (stopped, sparse):
        got = positions(build_road_graph({"a": variant}))
        assert len(got) == len(ref) == 1 and math.dist(got[0], ref[0]) < 3.0


# --- DBSCAN -------------------------------------------------------------------------------------------
def _brute_force_dbscan(points, eps, min_samples):
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    core = (d <= eps).sum(1) >= min_samples
    g = nx.Graph()
    g.add_nodes_from(np.flatnonzero(core))
    g.add_edges_from((i, j) for i in np.flatnonzero(core) for j in np.flatnonzero(core) if i < j and d[i, j] <= eps)
    clusters = {frozenset(c) for c in nx.connected_components(g)}
    border = {i for i in np.flatnonzero(~core) if (d[i, core] <= eps).any()}
    noise = set(range(len(points))) - set(np.flatnonzero(core)) - border
    return clusters, border, noise


@pytest.mark.parametrize("seed", range(5))
def test_dbscan_matches_a_brute_force_definition(seed):
    rng = np.random.default_rng(seed)
    pts = np.vstack([rng.normal(c, 6, (20, 2)) for c in rng.uniform(0, 300, (6, 2))] + [rng.uniform(0, 300, (30, 2))])
    labels = dbscan(pts, 15.0, 2)
    clusters, border, noise = _brute_force_dbscan(pts, 15.0, 2)
    core_of = {}
    for c in set(labels) - {-1}:
        core_of[c] = frozenset(i for i in np.flatnonzero(labels == c) if i not in border)
    assert set(core_of.values()) == clusters
    assert set(np.flatnonzero(labels == -1)) == noise
    assert np.array_equal(dbscan(pts[::-1], 15.0, 2)[::-1] >= 0, labels >= 0)


# --- stable identities ---------------------------------------------------------------------------------
def test_match_intersections_keeps_moves_and_reports_created_and_deleted():
    previous = {1: (0.0, 0.0, 0.0), 2: (100.0, 0.0, 0.0), 3: (0.0, 300.0, 0.0)}
    diff = match_intersections(previous, np.array([[102.0, 1.0, 0.0], [0.0, 0.0, 0.0], [500.0, 500.0, 0.0]]))
    assert diff.ids == (2, 1, 4)
    assert set(diff.moved) == {2} and diff.unchanged == (1,)
    assert diff.created == {4: (500.0, 500.0, 0.0)} and diff.deleted == (3,)
    # the nearest new centre takes the id; the other one, also in range, is new
    crowded = match_intersections({7: (0.0, 0.0, 0.0)}, np.array([[10.0, 0.0, 0.0], [3.0, 0.0, 0.0]]))
    assert crowded.ids == (8, 7)


def test_recomputation_keeps_ids_and_diffs_what_changed():
    rng = np.random.default_rng(1)
    corners = [(0, 0), (200, 0), (200, 200)]
    base = {"a": polyline((-150, 0), *corners, (350, 200)), "b": polyline((0, -150), (0, 0), (-150, 0))}
    first = build_road_graph(base)
    noisy = {k: v + rng.normal(0, 0.1, v.shape) for k, v in base.items()}
    second = build_road_graph(noisy, previous=first)
    assert set(second.intersections) == set(first.intersections)
    assert not second.diff.created and not second.diff.deleted and not second.roads_added
    assert max(math.dist(first.intersections[i].position, second.intersections[i].position)
               for i in first.intersections) < 3.0
    (b_corner,) = [i for i, x in first.intersections.items() if math.dist(x.position[:2], (0, 0)) < 10]
    third = build_road_graph({"a": noisy["a"], "c": polyline((400, 200), (400, 0), (600, 0))}, previous=second)
    assert third.diff.deleted == (b_corner,)  # only agent b turned at (0, 0); a drives straight through
    (new_id,) = third.diff.created
    assert new_id > max(first.intersections) and math.dist(third.diff.created[new_id][:2], (400, 0)) < 8
    fourth = build_road_graph({"c": noisy["a"][:10]}, previous=third)
    assert len(fourth.intersections) == 0 and set(fourth.diff.deleted) == set(third.intersections)
    assert set(fourth.roads_removed) == set(third.roads)
    fifth = build_road_graph(base, previous=fourth)
    assert not set(fifth.intersections) & set(third.intersections)  # deleted ids are not reused


# --- real KITTI trajectories ------------------------------------------------------------------------------
def kitti_positions(path) -> np.ndarray:
    """KITTI camera frame (x right, y down, z forward) -> z-up world (x forward, y left, z up)."""
    t = np.loadtxt(path)[:, [4, 8, 12]]
    return np.column_stack([t[:, 2], -t[:, 0], -t[:, 1]])


def scipy_turns(xyz: np.ndarray, min_deg: float, half_arc_m: float = 20.0) -> np.ndarray:
    """Independent turn detector: heading from a Savitzky-Golay derivative over arc length, change over
    +-20 m of arc, peaks of the runs above ``min_deg``, peaks within 30 m merged (single linkage)."""
    xy = xyz[:, :2]
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    q = np.arange(0, s[-1], 1.0)
    r = interp1d(s[keep], xy[keep], axis=0)(q)
    psi = np.unwrap(np.arctan2(savgol_filter(r[:, 1], 11, 2, deriv=1), savgol_filter(r[:, 0], 11, 2, deriv=1)))
    k = int(half_arc_m)
    change = np.zeros(len(q))
    change[k:-k] = np.degrees(np.abs(psi[2 * k:] - psi[:-2 * k]))
    runs, n = label(change > min_deg)
    peaks = np.array([r[np.flatnonzero(runs == i)[np.argmax(change[runs == i])]] for i in range(1, n + 1)]).reshape(-1, 2)
    if len(peaks) > 1:
        groups = fcluster(linkage(peaks, "single"), 30.0, "distance")
        peaks = np.array([peaks[groups == g].mean(0) for g in np.unique(groups)])
    return peaks


def _near(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """For each row of a: is some row of b within radius?"""
    if len(a) == 0:
        return np.zeros(0, dtype=bool)
    if len(b) == 0:
        return np.zeros(len(a), dtype=bool)
    return np.linalg.norm(a[:, None, :2] - b[None, :, :2], axis=2).min(axis=1) < radius


def _rigid(xyz, yaw, shift):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([c * xyz[:, 0] - s * xyz[:, 1] + shift[0], s * xyz[:, 0] + c * xyz[:, 1] + shift[1], xyz[:, 2]])


@pytest.mark.parametrize("seq, low, high", [("07", 4, 7), ("09", 2, 4)])
def test_kitti_intersections_agree_with_an_independent_turn_detector_and_are_stable(shared_data, seq, low, high):
    xyz = kitti_positions(shared_data / "kitti_gt_poses" / f"{seq}.txt")
    strong, weak = scipy_turns(xyz, 88.0), scipy_turns(xyz, 45.0)
    rng = np.random.default_rng(0)
    variants = {"as recorded": xyz, "every 3rd pose": xyz[::3], "noise 0.1 m": xyz + rng.normal(0, 0.1, xyz.shape),
                "turned and moved": _rigid(xyz, 0.8, (500.0, 200.0))}
    at_strong = {}
    for name, path in variants.items():
        found = positions(build_road_graph({"a": path}))
        if name == "turned and moved":  # compare in the original frame
            found = _rigid(_rigid(found, 0.0, (-500.0, -200.0)), -0.8, (0.0, 0.0))
        assert low <= len(found) <= high, (name, len(found))
        assert _near(found, weak, 30.0).all(), f"{name}: an intersection where the path does not turn"
        # each right-angle turn is exactly one intersection in every variant; only marginal turns
        # (45-88 degrees by the oracle) may come and go with noise
        per_strong = (np.linalg.norm(strong[:, None] - found[None, :, :2], axis=2) < 30.0).sum(axis=1)
        at_strong[name] = per_strong.tolist()
    assert all(v == [1] * len(strong) for v in at_strong.values()), at_strong
    assert len(strong) >= low - 1


# --- simulated routes against the simulator's junctions ---------------------------------------------------
@pytest.fixture(scope="module")
def simulated_routes():
    from sim.procedural import procedural_layout
    from sim.routes import overlapping_routes
    from sim.world import cluster_junctions

    out = {}
    for seed in (3, 5):
        layout = procedural_layout(seed, blocks=(5, 5))
        routes = overlapping_routes(layout.graph, 3, np.random.default_rng([seed, 7]), layout.drive_side)
        trajectories = {f"agent{k}": np.array([r.T_world_vehicle(t)[:3, 3] for t in np.arange(r.t_start, r.t_start + r.duration, 0.1)])
                        for k, r in enumerate(routes)}
        out[seed] = (layout, routes, cluster_junctions(layout.graph, 20.0), trajectories)
    return out


def _turned_nodes(layout, routes, min_deg=45.0):
    """Route nodes where the planned path turns by more than ``min_deg`` (from the road graph alone)."""
    out = []
    for r in routes:
        xy = np.array([layout.graph.nodes[n]["xy"] for n in r.nodes])
        for i in range(1, len(xy) - 1):
            u, v = xy[i] - xy[i - 1], xy[i + 1] - xy[i]
            if math.degrees(math.acos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))) > min_deg:
                out.append(r.nodes[i])
    return out


@pytest.mark.parametrize("seed", [3, 5])
def test_simulated_routes_find_the_junctions_where_the_cars_turned(simulated_routes, seed):
    layout, routes, junctions, trajectories = simulated_routes[seed]
    cluster_of = {n: j for j in junctions for n in j.nodes}
    turned = _turned_nodes(layout, routes)
    reference = np.array(sorted({tuple(cluster_of[n].xy) for n in turned if n in cluster_of}))
    corners = np.array([layout.graph.nodes[n]["xy"] for n in turned])
    g = build_road_graph(trajectories)
    found = positions(g)
    scores = intersection_scores(found, reference)
    assert scores.recall == 1.0, scores
    assert _near(found, corners, 15.0).all()  # every detection is at a turn of a planned route
    assert scores.precision == pytest.approx(_near(found, reference, 50.0).mean())
    assert len(g.roads) >= len(found) - 1 - len(trajectories)  # connected along each route


def test_turn_points_of_one_agent_alone_form_an_intersection():
    params = RoadParams()
    g = build_road_graph({"a": polyline((0, 0), (150, 0), (150, 150))}, params)
    assert g.intersections[next(iter(g.intersections))].n_turn_points >= params.dbscan_min_samples
