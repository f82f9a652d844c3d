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

from urbansg.core.scenegraph_config import RoadParams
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


def found_id(graph) -> int:
    (iid,) = graph.intersections
    return iid


def through(graph) -> list:
    return [r for r in graph.roads.values() if None not in r.ends]


def positions(graph) -> np.ndarray:
    return np.array([i.position for i in graph.intersections.values()]).reshape(-1, 3)


# --- synthetic shapes with known junctions -------------------------------------------------------------
@pytest.mark.parametrize("radius", [0.0, 8.0, 15.0])
def test_an_l_turn_is_one_intersection_at_the_corner(radius):
    g = build_road_graph({"a": polyline((0, 0), (150, 0), (150, 150), radius=radius)})
    (found,) = positions(g)
    assert math.dist(found[:2], (150, 0)) < 8.0
    # one intersection: no through road; each leg is a dead-end road to the end of the drive (issue 14)
    assert sorted(r.ends for r in g.roads.values()) == [(found_id(g), None)] * 2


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
    (road,) = through(g)  # plus the dead-end legs before a and after b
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
    from urbansg.sources.sim.procedural import procedural_layout
    from urbansg.sources.sim.routes import overlapping_routes
    from urbansg.sources.sim.world import cluster_junctions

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


# --- the complete road layer (issue 14): dead ends, free roads, stable road ids -------------------------
def _road_at(graph, end_xy) -> "Road":
    """The road whose free end (its polyline's last vertex) is nearest ``end_xy``."""
    return min(graph.roads.values(), key=lambda r: math.dist(r.polyline[-1, :2], end_xy))


def _analytic(graph, road, corner, end) -> float:
    """Oracle: the arm is straight, so its length from the intersection is the distance from the found centre
    (checked to be near the true ``corner``) to the free ``end``."""
    centre = graph.intersections[road.ends[0]].position[:2]
    assert math.dist(centre, corner) < 8.0
    return math.dist(centre, end)


def _snapshot(graph) -> dict:
    return {i: (r.ends, round(r.length_m, 6), r.traversals, r.agents, r.polyline.round(6).tolist())
            for i, r in graph.roads.items()}


T_DRIVES = {"west_to_south": polyline((-150, 0), (0, 0), (0, -120)),
            "east_to_south": polyline((150, 0), (0, 0), (0, -120))}  # the south arm ends at (0, -120)


def test_a_t_junction_with_a_dead_end_arm_has_three_dead_end_roads():
    g = build_road_graph(T_DRIVES)
    iid = found_id(g)
    assert len(g.roads) == 3 and all(r.ends == (iid, None) and r.kind == "dead_end" for r in g.roads.values())
    for end, agents in (((-150, 0), ("west_to_south",)), ((150, 0), ("east_to_south",)),
                        ((0, -120), ("east_to_south", "west_to_south"))):
        road = _road_at(g, end)
        assert road.agents == agents and road.traversals == len(agents)
        assert np.allclose(road.polyline[0], g.intersections[iid].position)  # starts at its intersection
        assert math.dist(road.polyline[-1, :2], end) < 1e-6  # ends where the drive did (the true last pose)
        assert abs(road.length_m - _analytic(g, road, (0, 0), end)) < 1.0
        stored = np.sum(np.linalg.norm(np.diff(road.polyline[:, :2], axis=0), axis=1))  # thinned to 5 m vertices
        assert road.length_m == pytest.approx(stored, abs=1.0)
    assert nx.number_of_edges(g.to_networkx()) == 0  # no two intersections are joined


def test_an_l_turn_with_both_ends_free_is_two_roads_of_the_legs_lengths():
    g = build_road_graph({"a": polyline((0, 0), (150, 0), (150, 150))})
    iid = found_id(g)
    for end in ((0, 0), (150, 150)):
        road = _road_at(g, end)
        assert road.ends == (iid, None) and abs(road.length_m - _analytic(g, road, (150, 0), end)) < 1.0
    assert sum(r.length_m for r in g.roads.values()) == pytest.approx(300, abs=10)  # the corner is cut


@pytest.mark.parametrize("length", [50.0, 73.0, 300.0])
def test_a_straight_street_with_no_intersection_is_one_free_road(length):
    g = build_road_graph({"a": polyline((0, 0), (length, 0))})
    (road,) = g.roads.values()
    assert not g.intersections and road.ends == (None, None) and road.kind == "free"
    assert road.length_m == pytest.approx(length, abs=1e-6)  # straight: the analytic length exactly
    assert math.dist(road.polyline[0, :2], (0, 0)) < 1e-9 and math.dist(road.polyline[-1, :2], (length, 0)) < 1e-6
    assert build_road_graph({"a": polyline((0, 0), (40, 0))}).roads == {}  # shorter than min_free_road_m


@pytest.mark.parametrize("legs", [(25, 25), (30, 20), (40, 10), (12.5, 37.5)])
def test_every_drive_of_50_m_gives_a_road(legs):
    a, b = legs
    g = build_road_graph({"a": polyline((0, 0), (a, 0), (a, b))})
    assert g.roads, (legs, len(g.intersections))


def test_two_agents_driving_one_dead_end_street_in_opposite_directions_make_one_road():
    # the street north of (0, 0) ends at (0, 120): "in" drives into it, "out" drives out of it and turns east
    g = build_road_graph({"in": polyline((-150, 0), (0, 0), (0, 120)), "out": polyline((0, 118), (0, 0), (150, 0))})
    iid = found_id(g)
    north = [r for r in g.roads.values() if r.polyline[-1, 1] > 100]
    assert len(g.roads) == 3 and len(north) == 1
    (road,) = north
    assert road.ends == (iid, None) and road.agents == ("in", "out") and road.traversals == 2
    assert abs(road.length_m - _analytic(g, road, (0, 0), (0, 120))) < 1.0  # the longer traversal


def test_the_same_street_without_an_intersection_from_two_agents_is_one_road():
    g = build_road_graph({"a": polyline((0, 0), (300, 0)), "b": polyline((250, 1.5), (-20, 1.5))})
    (road,) = g.roads.values()
    assert road.ends == (None, None) and road.agents == ("a", "b") and road.length_m == pytest.approx(300)


def test_road_ids_survive_a_small_pose_perturbation():
    rng = np.random.default_rng(4)
    first = build_road_graph(first_inputs())
    # the east arm of the T is the start of the street to (200, 0): driven part way, it is that through road
    assert sorted(str(r.ends) for r in first.roads.values()) == ["(1, 2)", "(1, None)", "(1, None)", "(2, None)"]
    moved = {k: v + rng.normal(0, 0.1, v.shape) + [0.7, -0.4, 0.0] for k, v in first_inputs().items()}
    second = build_road_graph(moved, previous=first)
    assert second.roads_added == () and second.roads_removed == ()  # the diff is empty
    assert set(second.roads) == set(first.roads)
    for i, r in first.roads.items():
        assert second.roads[i].ends == r.ends and abs(second.roads[i].length_m - r.length_m) < 3.0
        assert math.dist(second.roads[i].polyline[-1, :2], r.polyline[-1, :2]) < 2.0
    third = build_road_graph(moved, previous=second)
    assert _snapshot(third) == _snapshot(second)  # recomputing the same input changes nothing


def first_inputs() -> dict:
    return {**T_DRIVES, "through": polyline((-150, 2), (150, 2)),
            "x": polyline((0, -150), (0, 0), (200, 0), (200, 150))}


def test_a_dead_end_keeps_its_id_as_the_drive_goes_on_and_when_it_becomes_a_through_road():
    path = polyline((0, -150), (0, 0), (200, 0), (200, 150))
    k = next(i for i, p in enumerate(path) if p[0] >= 120)  # stopped 120 m down the second street
    first = build_road_graph({"a": path[:k]})
    east = _road_at(first, (120, 0))
    assert east.ends == (found_id(first), None) and abs(east.length_m - 120) < 4
    second = build_road_graph({"a": path[:k + 40]}, previous=first)  # 28 m further
    assert second.roads_added == second.roads_removed == () and second.roads[east.road_id].length_m > east.length_m + 20
    third = build_road_graph({"a": path}, previous=second)  # turns at (200, 0): a second intersection
    assert third.roads[east.road_id].kind == "through" and len(third.intersections) == 2
    assert third.roads_removed == () and len(third.roads_added) == 1  # only the new leg north of (200, 0)
    assert third.roads[third.roads_added[0]].ends[1] is None


def test_deleted_road_ids_are_not_reused():
    first = build_road_graph({"a": polyline((0, 0), (300, 0))})
    gone = build_road_graph({"a": polyline((0, 500), (0, 800))}, previous=first)
    assert gone.roads_removed == tuple(first.roads) and not set(gone.roads) & set(first.roads)
    back = build_road_graph({"a": polyline((0, 0), (300, 0))}, previous=gone)
    assert not set(back.roads) & set(first.roads)


def test_roads_do_not_depend_on_agent_order_or_driving_direction():
    drives = first_inputs()
    ref = _snapshot(build_road_graph(drives))
    for order in (list(drives)[::-1], sorted(drives, key=lambda k: k[::-1])):
        assert _snapshot(build_road_graph({k: drives[k] for k in order})) == ref
    # driven backwards: the same streets; lengths within the 1-2 m by which a reversed turn's centre may shift
    back = sorted(build_road_graph({k: v[::-1] for k, v in drives.items()}).roads.values(), key=lambda r: r.road_id)
    fwd = sorted(build_road_graph(drives).roads.values(), key=lambda r: r.road_id)
    assert [(r.ends, r.agents, r.traversals) for r in back] == [(r.ends, r.agents, r.traversals) for r in fwd]
    assert np.allclose([r.length_m for r in back], [r.length_m for r in fwd], atol=2.0)
