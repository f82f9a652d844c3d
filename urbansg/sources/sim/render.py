"""Top-down PNG of a world and the agents' routes, so a person can see what was simulated."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402

from urbansg.sources.sim.run import Simulation  # noqa: E402

KIND_STYLE = {"tree": ("tab:green", "o", 12), "pole": ("dimgray", ".", 6), "traffic_sign": ("tab:orange", "^", 10),
              "traffic_light": ("red", "s", 16), "parked_car": ("tab:blue", "s", 4)}


def render_topdown(sim: Simulation, path: str | Path, dpi: int = 120) -> Path:
    w = sim.world
    fig, ax = plt.subplots(figsize=(10, 10))
    ax.add_collection(LineCollection([s.xy for s in w.layout.streets],
                                     linewidths=[max(s.width / 3, 0.5) for s in w.layout.streets], colors="0.75", zorder=1))
    ax.add_collection(PolyCollection(list(w.layout.footprints), facecolors="0.45", edgecolors="none", zorder=2))
    for kind, (color, marker, size) in KIND_STYLE.items():
        pts = np.array([o.center[:2] for o in w.objects if o.kind == kind]).reshape(-1, 2)
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 1], c=color, marker=marker, s=size, label=f"{kind} ({len(pts)})", zorder=3)
    if w.junctions:
        j = np.array([c.xy for c in w.junctions])
        ax.scatter(j[:, 0], j[:, 1], facecolors="none", edgecolors="magenta", s=60, label=f"junctions ({len(j)})", zorder=4)
    if w.actors:
        xy, _ = sim.caster.actors.states(0.0)
        ax.scatter(xy[:, 0], xy[:, 1], c="black", marker="x", s=8, label=f"moving actors at t=0 ({len(xy)})", zorder=4)
    colors = plt.cm.tab10(np.arange(max(sim.n_agents, 1)) % 10)
    for i in range(sim.n_agents):
        p = np.array([sim.gt_T_world_lidar(i, float(t))[:2, 3] for t in sim.stamps(i)])
        ax.plot(p[:, 0], p[:, 1], color=colors[i], lw=2.5, label=f"{sim.agent_id(i)} ({len(p)} frames)", zorder=5)
        ax.scatter(p[:1, 0], p[:1, 1], color=colors[i], marker="*", s=150, edgecolors="k", zorder=6)
    x0, y0, x1, y1 = w.bounds
    ax.set_xlim(x0 - 20, x1 + 20)
    ax.set_ylim(y0 - 20, y1 + 20)
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title(f"{w.layout.name}: {len(w.layout.footprints)} buildings, {len(w.objects)} static objects")
    ax.legend(loc="upper right", fontsize=7)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return Path(path)
