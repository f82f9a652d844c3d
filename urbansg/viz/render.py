"""A top-down picture of the scene graph (matplotlib, Agg): roads and intersections, static objects by class,
dynamic tracks (parked / moving), each agent's pose graph in its own colour, loop closures (intra / inter agent).

``render_map(db_url, out_png, as_of)`` opens the store read-only; ``render_store`` takes an open Store;
``draw_scene`` draws a ``SceneData`` on a fresh Figure and returns (figure, axes), so a caller can map world
coordinates to pixels (``axes.transData``; the PNG is saved without cropping at the figure's dpi).
"""
from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass, field

import numpy as np

from urbansg.viz.scene_data import SceneData, scene_as_of

SIZE_PX = (1600, 1200)
DPI = 120
AGENT_COLOURS = ("#1f77b4", "#ff7f0e", "#9467bd", "#17becf", "#e377c2", "#8c564b", "#bcbd22", "#7f7f7f")
CLASS_STYLE = {  # class -> (colour, marker)
    "tree": ("#2ca02c", "o"),
    "traffic light": ("#d62728", "^"),
    "traffic sign": ("#f5c200", "s"),
    "pole": ("#4d4d4d", "."),
}
OTHER_CLASS_COLOURS = ("#a6761d", "#66a61e", "#e7298a", "#1b9e77", "#7570b3")
ROAD_COLOUR = "#c9c9c9"
INTER_LOOP_COLOUR = "#e6007e"
INTRA_LOOP_COLOUR = "#202020"
PARKED_COLOUR = "#6e6e6e"
MOVING_COLOUR = "#111111"


def agent_colour(index: int) -> str:
    return AGENT_COLOURS[index % len(AGENT_COLOURS)]


def class_style(name: str, order: list[str]) -> tuple[str, str]:
    if name in CLASS_STYLE:
        return CLASS_STYLE[name]
    return OTHER_CLASS_COLOURS[order.index(name) % len(OTHER_CLASS_COLOURS)], "D"


def _nice_length(span_m: float) -> float:
    """A round scale-bar length near a fifth of the span (1, 2, 5 x 10^k metres)."""
    target = max(span_m / 5.0, 1e-3)
    base = 10 ** math.floor(math.log10(target))
    return max(m * base for m in (1, 2, 5) if m * base <= target) if target >= base else base


def _extent(scene: SceneData) -> tuple[float, float, float, float]:
    b = scene.bounds()
    if b is None:
        return (-50.0, -50.0, 50.0, 50.0)
    xmin, ymin, xmax, ymax = b
    span = max(xmax - xmin, ymax - ymin, 20.0)
    pad = 0.05 * span
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    half_w, half_h = (xmax - xmin) / 2 + pad, (ymax - ymin) / 2 + pad
    half = max(half_w, half_h, 10.0)
    return (cx - half, cy - half, cx + half, cy + half)


@dataclass(frozen=True)
class Annotations:
    """What the store says beyond SceneData: which agents share a map, merges and splits (with positions)."""

    maps: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (map id, its agents), largest first
    merges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (N,2) where a merge left its node
    splits: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    owner: dict = field(default_factory=dict)  # node id -> agents that observed it (for drawing maps apart)


def draw_scene(scene: SceneData, size_px: tuple[int, int] = SIZE_PX, dpi: int = DPI, title: str | None = None,
               annotations: Annotations | None = None):
    """A Figure (Agg canvas attached) with the scene drawn in one frame; returns (figure, axes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.07, 0.07, 0.64, 0.83))  # the legend goes to the right of the map
    handles = _draw_layers(ax, scene, annotations, colour_of={a.agent_id: agent_colour(k)
                                                               for k, a in enumerate(scene.agents)})
    span = ax.get_xlim()[1] - ax.get_xlim()[0]
    _scale_bar(ax, span)
    head = title or "urbansg scene graph"
    if annotations is not None and len(annotations.maps) == 1 and len(annotations.maps[0][1]) > 1:
        head += f" — maps joined: {', '.join(annotations.maps[0][1])} in one frame"
    _titles(fig, scene, head)
    if not handles:
        ax.text(0.5, 0.5, "empty scene graph", transform=ax.transAxes, ha="center", va="center", fontsize=16,
                color="#888888")
    else:
        fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.73, 0.90), frameon=True, fontsize=10,
                   title="layers", title_fontsize=11, borderpad=0.8, labelspacing=0.7)
    return fig, ax


def _titles(fig, scene: SceneData, head: str) -> None:
    counts = scene.counts()
    rev = (f"graph revision {scene.graph_revision} of {scene.current_revision}" if scene.current_revision
           else "no graph revision yet")
    pose = f"pose revision {scene.pose_revision}" if scene.pose_revision is not None else "no poses"
    fig.text(0.07, 0.955, f"{head} — {rev}, {pose}", fontsize=15 if len(head) < 60 else 12, weight="bold", ha="left")
    candidates = f" (+{counts['candidates']} unconfirmed)" if counts.get("candidates") else ""
    fig.text(0.07, 0.925, f"{counts['static']} static objects{candidates} · {counts['dynamic']} tracks ({counts['parked']} parked)"
                          f" · {counts['intersections']} intersections · {counts['roads']} roads · "
                          f"{len(scene.agents)} agents, {counts['keyframes']} keyframes · {counts['loops']} loop "
                          f"closures ({counts['inter_agent_loops']} inter-agent)"
                          + (f" · map layer: {counts['map']} keyframe nodes" if counts["map"] else ""),
             fontsize=10, ha="left", color="#333333")


def _draw_layers(ax, scene: SceneData, annotations: Annotations | None, colour_of: dict, legend_prefix: str = "",
                 show_starts: bool = True) -> list:
    """Everything of ``scene`` on ``ax`` (its extent, roads, poses, loops, objects, tracks, merges/splits);
    returns the legend handles."""
    from matplotlib.lines import Line2D

    xmin, ymin, xmax, ymax = _extent(scene)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal", adjustable="box")
    ax.set_facecolor("#fbfbf8")
    ax.grid(True, color="#e6e6e6", linewidth=0.6, zorder=0)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    span = xmax - xmin
    handles: list = []
    small = span < 600.0  # boxes are visible at their true size up to a city of a few blocks

    # roads under everything, intersections on top of the roads
    for r in scene.roads:
        if len(r.polyline) > 1:
            ax.plot(r.polyline[:, 0], r.polyline[:, 1], color=ROAD_COLOUR, linewidth=9, solid_capstyle="round",
                    zorder=1)
    if scene.roads:
        handles.append(Line2D([], [], color=ROAD_COLOUR, linewidth=7, label=f"road ({len(scene.roads)})"))

    # pose graphs: one colour per agent; odometry chain as a line, keyframes as dots. Agents often drive the same
    # street: earlier agents are drawn wider underneath, so shared stretches show every agent's colour as stripes
    n_agents = len(scene.agents)
    step = min(0.9, 5.0 / max(n_agents - 1, 1))
    for k, a in enumerate(scene.agents):
        c, width = colour_of.get(a.agent_id, agent_colour(k)), 1.4 + step * (n_agents - 1 - k)
        ax.plot(a.xyz[:, 0], a.xyz[:, 1], color=c, linewidth=width, zorder=3 + k * 0.01, solid_capstyle="round")
        ax.scatter(a.xyz[:, 0], a.xyz[:, 1], s=(width + 0.4) ** 2, color=c, linewidths=0, zorder=3 + k * 0.01)
        handles.append(Line2D([], [], color=c, linewidth=2, marker="o", markersize=3,
                              label=f"pose graph {a.agent_id} ({len(a.seqs)} keyframes)"))

    # loop closures
    for inter, colour, style, width, name in ((False, INTRA_LOOP_COLOUR, (0, (3, 2)), 1.0, "intra-agent"),
                                              (True, INTER_LOOP_COLOUR, "-", 1.8, "inter-agent")):
        loops = [lp for lp in scene.loops if lp.inter_agent == inter]
        for lp in loops:
            (x0, y0), (x1, y1) = lp.xy_target, lp.xy_source
            # under the pose graphs: the keyframes stay visible inside the closure's end rings
            ax.plot([x0, x1], [y0, y1], color=colour, linestyle=style, linewidth=width, zorder=2.5)
            ax.scatter([x0, x1], [y0, y1], s=30, facecolors="none", edgecolors=colour, linewidths=1.1, zorder=2.5)
        if loops:
            handles.append(Line2D([], [], color=colour, linestyle=style, linewidth=width,
                                  label=f"{name} loop closure ({len(loops)})"))

    if len(scene.intersections):
        ax.scatter(scene.intersections.xy[:, 0], scene.intersections.xy[:, 1], s=90, marker="o", facecolors="white",
                   edgecolors="black", linewidths=1.6, zorder=5)
        handles.append(Line2D([], [], linestyle="none", marker="o", markersize=8, markerfacecolor="white",
                              markeredgecolor="black", markeredgewidth=1.6,
                              label=f"intersection ({len(scene.intersections)})"))

    # static objects by class: the believed ones; unconfirmed candidates (too little evidence yet) as faint dots
    believed = scene.statics.believed
    if (~believed).any():
        xy = scene.statics.xy[~believed]
        ax.scatter(xy[:, 0], xy[:, 1], s=6, color="#b0b0b0", linewidths=0, zorder=4)
        handles.append(Line2D([], [], linestyle="none", marker="o", markersize=3, color="#b0b0b0",
                              label=f"unconfirmed candidate ({int((~believed).sum())})"))
    classes = sorted(set(np.array(scene.statics.classes, dtype=object)[believed]))
    others = [c for c in classes if c not in CLASS_STYLE]
    cls = np.array(scene.statics.classes, dtype=object)
    for name in classes:
        colour, marker = class_style(name, others)
        sel = (cls == name) & believed
        xy = scene.statics.xy[sel]
        if small:
            _draw_boxes(ax, xy, scene.statics.size[sel], scene.statics.yaw[sel], colour)
        ax.scatter(xy[:, 0], xy[:, 1], s=22, marker=marker, color=colour, edgecolors="black", linewidths=0.35,
                   zorder=6)
        handles.append(Line2D([], [], linestyle="none", marker=marker, markersize=6, color=colour,
                              markeredgecolor="black", markeredgewidth=0.35, label=f"{name} ({int(sel.sum())})"))

    # dynamic tracks: parked (hollow squares) and moving (filled triangles)
    t = scene.tracks
    for parked, colour, marker, face, name in ((True, PARKED_COLOUR, "s", "none", "parked"),
                                               (False, MOVING_COLOUR, ">", MOVING_COLOUR, "moving")):
        sel = t.parked == parked
        if sel.any():
            ax.scatter(t.xy[sel, 0], t.xy[sel, 1], s=16 if span < 200 else 8, marker=marker, facecolors=face,
                       edgecolors=colour, linewidths=0.9 if span < 200 else 0.6, zorder=7)
            kinds = sorted(set(np.array(t.classes, dtype=object)[sel]))
            handles.append(Line2D([], [], linestyle="none", marker=marker, markersize=5, markerfacecolor=face,
                                  markeredgecolor=colour, label=f"{name} {'/'.join(kinds)} ({int(sel.sum())})"))

    if len(scene.other):
        ax.scatter(scene.other.xy[:, 0], scene.other.xy[:, 1], s=12, marker="x", color="#999999", zorder=2)
        handles.append(Line2D([], [], linestyle="none", marker="x", color="#999999",
                              label=f"other nodes ({len(scene.other)})"))

    if show_starts:  # where each agent started: routes from different starts converge where the maps joined
        for k, a in enumerate(scene.agents):
            if len(a.xyz):
                c = colour_of.get(a.agent_id, agent_colour(k))
                ax.scatter(a.xyz[:1, 0], a.xyz[:1, 1], s=170, marker="*", color=c, edgecolors="black",
                           linewidths=0.9, zorder=8)
                ax.annotate(f"{a.agent_id} start", (a.xyz[0, 0], a.xyz[0, 1]), xytext=(7, 7),
                            textcoords="offset points", fontsize=9, weight="bold", color=c, zorder=9)
                if len(a.xyz) > 1:  # heading at the end: an arrow over the last keyframes
                    tail, head = a.xyz[max(len(a.xyz) - 3, 0), :2], a.xyz[-1, :2]
                    ax.annotate("", head, xytext=tail, arrowprops=dict(arrowstyle="-|>", color=c, lw=1.6), zorder=8)
        if scene.agents:
            handles.append(Line2D([], [], linestyle="none", marker="*", markersize=11, color="#888888",
                                  markeredgecolor="black", label="agent start (arrow: end)"))
    if annotations is not None:
        for xy, marker, colour, name in ((annotations.merges, "P", "#e6007e", "merge"),
                                         (annotations.splits, "X", "#0a7d00", "split")):
            if len(xy):
                ax.scatter(xy[:, 0], xy[:, 1], s=80, marker=marker, color=colour, edgecolors="white",
                           linewidths=0.8, zorder=9)
            handles.append(Line2D([], [], linestyle="none", marker=marker, markersize=8, color=colour,
                                  label=f"{name} recorded ({len(xy)})"))
    if legend_prefix:
        for h in handles:
            h.set_label(legend_prefix + h.get_label())
    return handles


def draw_maps_apart(scene: SceneData, annotations: Annotations, size_px: tuple[int, int] = SIZE_PX, dpi: int = DPI,
                    title: str | None = None):
    """Maps that have not been joined, each in its own panel and its own frame (their coordinates are not
    comparable): a failed join can never look like a successful one. Returns (figure, list of axes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    groups = annotations.maps
    n = len(groups)
    cols = n if n <= 3 else math.ceil(n / 2)
    rows = math.ceil(n / cols)
    colour_of = {a.agent_id: agent_colour(k) for k, a in enumerate(scene.agents)}
    axes, all_handles = [], {}
    left, right, bottom, top, gap = 0.05, 0.75, 0.06, 0.86, 0.04
    w = (right - left - gap * (cols - 1)) / cols
    h = (top - bottom - gap * 1.5 * (rows - 1)) / rows
    for i, (map_id, agents) in enumerate(groups):
        r, c = divmod(i, cols)
        ax = fig.add_axes((left + c * (w + gap), top - (r + 1) * h - r * gap * 1.5, w, h))
        sub = _subscene(scene, set(agents), annotations.owner)
        merges = _inside(annotations.merges, sub)
        splits = _inside(annotations.splits, sub)
        handles = _draw_layers(ax, sub, Annotations(annotations.maps, merges, splits, annotations.owner), colour_of)
        span = ax.get_xlim()[1] - ax.get_xlim()[0]
        _scale_bar(ax, span)
        ax.set_title(f"map {i + 1} of {n}: {', '.join(agents)}\n(own frame: not joined with the other panels)",
                     fontsize=10, color="#b00020", weight="bold")
        for hd in handles:
            all_handles.setdefault(hd.get_label().split(" (")[0], hd)
        axes.append(ax)
    head = (title or "urbansg scene graph") + f" — {n} maps, NOT joined"
    _titles(fig, scene, head)
    fig.text(0.05, 0.895, "Each panel is one map in its own coordinate frame; positions in different panels are "
                          "unrelated (the SLAM worker has not joined them).",
             fontsize=10, color="#b00020", ha="left")
    fig.legend(handles=list(all_handles.values()), loc="upper left", bbox_to_anchor=(0.765, 0.86), frameon=True,
               fontsize=8, title="layers", title_fontsize=10)
    return fig, axes


def _inside(xy: np.ndarray, scene: SceneData) -> np.ndarray:
    """Marks of nodes that belong to ``scene`` (by position match with its objects)."""
    if not len(xy):
        return xy
    pts = [p for p in (scene.statics.xy, scene.tracks.xy, scene.intersections.xy) if len(p)]
    if not pts:
        return np.zeros((0, 2))
    ref = np.vstack(pts)
    d = np.hypot(*(xy[:, None, :] - ref[None, :, :]).transpose(2, 0, 1)).min(axis=1)
    return xy[d < 0.5]


def _subscene(scene: SceneData, agents: set, owner: dict) -> SceneData:
    """The part of ``scene`` that one map's agents made: their pose graphs and loops, and the nodes their
    observations (or traversals) built."""
    from dataclasses import replace

    def mine(node_id) -> bool:
        who = owner.get(int(node_id))
        return bool(who) and bool(set(who) & agents)

    def keep_points(layer):
        sel = np.array([mine(i) for i in layer.node_ids], bool) if len(layer) else np.zeros(0, bool)
        return sel

    st = scene.statics
    sel = keep_points(st)
    statics = replace(st, node_ids=st.node_ids[sel], xy=st.xy[sel], classes=tuple(np.array(st.classes, object)[sel]),
                      size=st.size[sel], yaw=st.yaw[sel], confirmed=st.believed[sel]) if len(st) else st
    tr = scene.tracks
    tsel = np.array([a in agents for a in tr.agents], bool) if len(tr) else np.zeros(0, bool)
    tracks = replace(tr, node_ids=tr.node_ids[tsel], xy=tr.xy[tsel], classes=tuple(np.array(tr.classes, object)[tsel]),
                     parked=tr.parked[tsel], agents=tuple(np.array(tr.agents, object)[tsel])) if len(tr) else tr
    it = scene.intersections
    isel = keep_points(it)
    inter = replace(it, node_ids=it.node_ids[isel], xy=it.xy[isel], kinds=tuple(np.array(it.kinds, object)[isel])) \
        if len(it) else it
    mk = scene.map_keyframes
    msel = np.array([k in agents for k in mk.kinds], bool) if len(mk) else np.zeros(0, bool)
    mapk = replace(mk, node_ids=mk.node_ids[msel], xy=mk.xy[msel], kinds=tuple(np.array(mk.kinds, object)[msel])) \
        if len(mk) else mk
    return replace(scene, intersections=inter, roads=tuple(r for r in scene.roads if mine(r.node_id)), statics=statics,
                   tracks=tracks, map_keyframes=mapk, other=replace(scene.other, node_ids=scene.other.node_ids[:0],
                                                                    xy=scene.other.xy[:0], kinds=()),
                   agents=tuple(a for a in scene.agents if a.agent_id in agents),
                   loops=tuple(lp for lp in scene.loops if lp.target[0] in agents and lp.source[0] in agents))


def _draw_boxes(ax, xy, size, yaw, colour) -> None:
    from matplotlib.collections import PolyCollection

    polys = []
    for (x, y), (sx, sy, _), a in zip(xy, size, yaw):
        if sx <= 0 or sy <= 0:
            continue
        c, s = math.cos(a), math.sin(a)
        corners = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2
        polys.append(corners @ np.array([[c, s], [-s, c]]) + (x, y))
    if polys:
        ax.add_collection(PolyCollection(polys, facecolors=colour, edgecolors="black", linewidths=0.5, alpha=0.35,
                                         zorder=6))


def _scale_bar(ax, span: float) -> None:
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    length = _nice_length(span)
    label = f"{length / 1000:g} km" if length >= 1000 else f"{length:g} m"
    ax.add_artist(AnchoredSizeBar(ax.transData, length, label, "lower left", pad=0.4, borderpad=0.8, sep=4,
                                  frameon=True, size_vertical=span / 250, color="black"))


def save(fig, out_png) -> pathlib.Path:
    out = pathlib.Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=fig.dpi, format="png")  # no bbox cropping: pixels follow axes.transData
    return out


def annotations_of(store, scene: SceneData, as_of: int | None = None) -> Annotations:
    """Map membership of the agents (the pose revision the scene was drawn from), the merges and splits up to
    the drawn revision, and which agents each node came from."""
    from graph_store import report_reads

    map_of = {} if scene.pose_revision is None else report_reads.agent_maps(store, scene.pose_revision)
    owner = report_reads.agents_of_nodes(store, scene.graph_revision)
    for layer in ("road",):  # intersections and roads carry the agents that drove them
        for n in store.nodes_as_of(None if as_of is None else scene.graph_revision, layer=layer):
            owner.setdefault(int(n.node_id), set()).update(n.typed.agents if n.typed is not None else ())
    for a in scene.agents:
        map_of.setdefault(a.agent_id, f"unplaced-{a.agent_id}")
    groups: dict[str, list[str]] = {}
    for agent, m in sorted(map_of.items()):
        if any(a.agent_id == agent for a in scene.agents):
            groups.setdefault(m, []).append(agent)
    maps = tuple(sorted(((m, tuple(a)) for m, a in groups.items()), key=lambda g: (-len(g[1]), g[1])))
    merges, splits = [], []
    events = store.events(0, None if as_of is None else scene.graph_revision)
    for e in events:
        if e.kind not in ("merge", "split"):
            continue
        for node_id, _role in e.nodes:
            if node_id in scene.node_positions:
                (merges if e.kind == "merge" else splits).append(scene.node_positions[node_id])
                break
    as_xy = lambda v: np.array(v, float).reshape(-1, 2)
    return Annotations(maps, as_xy(merges), as_xy(splits), {k: tuple(v) for k, v in owner.items()})


def render_store(store, out_png, as_of: int | None = None, **kwargs) -> pathlib.Path:
    """Draw ``store``'s scene graph as of graph revision ``as_of`` (default: current) into ``out_png``:
    in one frame when every agent is in one map, otherwise one panel per map (``draw_maps_apart``)."""
    scene = scene_as_of(store, as_of)
    notes = annotations_of(store, scene, as_of)
    if len(notes.maps) > 1:
        fig, _ = draw_maps_apart(scene, notes, **kwargs)
    else:
        fig, _ = draw_scene(scene, annotations=notes, **kwargs)
    return save(fig, out_png)


def render_map(db_url: str, out_png, as_of: int | None = None) -> pathlib.Path:
    """Open the store at ``db_url`` read-only and draw its scene graph into ``out_png``."""
    from graph_store import open_store

    with open_store(db_url, read_only=True) as store:
        return render_store(store, out_png, as_of)
