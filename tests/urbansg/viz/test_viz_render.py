"""The PNG: size, not blank, each agent's colour where its poses are (world -> pixel through the axes transform),
classes where the objects are, as-of changes the picture; the command's errors."""
from __future__ import annotations

import numpy as np
from matplotlib.colors import to_rgb
from matplotlib.image import imread

from graph_store import open_store
from urbansg.viz import render
from urbansg.viz.scene_data import scene_as_of


def colour_near(img: np.ndarray, ax, xy, colour: str, radius: int = 3, tol: float = 0.08) -> bool:
    """Whether a pixel within ``radius`` of world point ``xy`` has ``colour`` (PNG rows count from the top)."""
    px, py = ax.transData.transform(np.asarray(xy, dtype=float))
    col, row = int(round(px)), int(round(img.shape[0] - py))
    window = img[max(row - radius, 0):row + radius + 1, max(col - radius, 0):col + radius + 1, :3]
    return bool((np.abs(window - np.array(to_rgb(colour))).max(axis=2) < tol).any())


def picture(store, revision, path):
    fig, ax = render.draw_scene(scene_as_of(store, revision))
    render.save(fig, path)  # drawing fixes the axes position (equal aspect): transform after saving
    return imread(path), ax


def test_the_picture_shows_every_layer_where_it_is(tiny_store, tmp_path):
    url, g = tiny_store
    with open_store(url, read_only=True) as store:
        img2, ax2 = picture(store, g["r2"], tmp_path / "r2.png")
        img1, ax1 = picture(store, g["r1"], tmp_path / "r1.png")
        scene2 = scene_as_of(store, g["r2"])
    assert img2.shape[:2] == (render.SIZE_PX[1], render.SIZE_PX[0])
    assert len(np.unique(img2[..., :3].reshape(-1, 3), axis=0)) > 50  # not blank
    colours = {a.agent_id: render.agent_colour(i) for i, a in enumerate(scene2.agents)}
    junctions = scene2.intersections.xy
    for a in scene2.agents:  # the intersection markers cover the keyframes they sit on
        free = [xy for xy in a.xyz[:, :2] if np.hypot(*(junctions - xy).T).min() > 2.0]
        assert len(free) >= 4 and all(colour_near(img2, ax2, xy, colours[a.agent_id]) for xy in free), a.agent_id
    a, _, c = g["lights"]
    light, _ = render.CLASS_STYLE["traffic light"]
    for node in (a, c):
        assert colour_near(img2, ax2, scene2.statics.xy[list(scene2.statics.node_ids).index(node)], light)
    # as of r1 agent b was 5 m further west (pose revision p1): its first keyframe's pixel changes colour
    b0 = g["poses"][("b", 0)][:2, 3]
    assert colour_near(img1, ax1, b0, colours["b"]) and not colour_near(img2, ax2, b0, colours["b"], radius=2)
    assert colour_near(img2, ax2, b0 + (5.0, 0.0), colours["b"])
    # the inter-agent loop closure of p2 is drawn only from r2 on
    inter = next(lp for lp in scene2.loops if lp.inter_agent)
    mid = (np.array(inter.xy_source) + np.array(inter.xy_target)) / 2
    inter_colour = render.INTER_LOOP_COLOUR
    assert colour_near(img2, ax2, mid, inter_colour) and not colour_near(img1, ax1, mid, inter_colour)


def test_render_map_and_the_command(tiny_store, tmp_path):
    from typer.testing import CliRunner

    from urbansg.cli import app

    url, g = tiny_store
    out = render.render_map(url, tmp_path / "sub" / "map.png")
    assert out.exists() and imread(out).shape[:2] == (render.SIZE_PX[1], render.SIZE_PX[0])
    runner = CliRunner()
    ok = runner.invoke(app, ["render", "--db", url, "--out", str(tmp_path / "cli.png"), "--as-of", str(g["r1"])])
    assert ok.exit_code == 0 and (tmp_path / "cli.png").exists(), ok.output
    bad = runner.invoke(app, ["render", "--db", url, "--out", str(tmp_path / "x.png"), "--as-of", str(g["r3"] + 1)])
    assert bad.exit_code == 2 and "--as-of" in bad.output and "out of range" in bad.output
    missing = runner.invoke(app, ["viewer", "--db", f"duckdb:///{tmp_path / 'none.duckdb'}", "--out",
                                  str(tmp_path / "v.html")])
    assert missing.exit_code == 2 and "no database" in missing.output and not (tmp_path / "v.html").exists()
    assert not (tmp_path / "x.png").exists()


def test_a_simulated_city_before_and_after_the_join(city_store, tmp_path):
    url, g = city_store
    with open_store(url, read_only=True) as store:
        before, after = scene_as_of(store, g["r1"]), scene_as_of(store, g["r2"])
        events = [e for e in store.events(g["r1"], g["r2"])]
        static_ids = {v.node_id for r in (g["r1"], g["r2"]) for v in store.nodes_as_of(r, layer="static")}
        img, ax = picture(store, g["r2"], tmp_path / "city.png")
    # the join merges objects seen by both agents: the count drops by what the event log says
    absorbed = sum(role == "absorbed" for e in events if e.kind == "merge" for n, role in e.nodes if n in static_ids)
    parts = sum(role == "part" for e in events if e.kind == "split" for n, role in e.nodes if n in static_ids)
    ends = sum(1 for e in events if e.kind == "delete" for n, _ in e.nodes if n in static_ids)
    starts = sum(1 for e in events if e.kind == "create" for n, _ in e.nodes if n in static_ids)
    assert absorbed > 0 and len(before.statics) - len(after.statics) == absorbed + ends - parts - starts
    assert after.pose_revision == g["p2"] and len(after.loops) == len(g["loops"]) > 0 and not before.loops
    for a_index, agent in enumerate(after.agents):  # most keyframes show their agent's colour (markers cover some)
        seen = [colour_near(img, ax, xy, render.agent_colour(a_index)) for xy in agent.xyz[:, :2]]
        assert np.mean(seen) > 0.8, (agent.agent_id, np.mean(seen))
