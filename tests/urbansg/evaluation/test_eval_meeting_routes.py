"""urbansg.sources.sim.routes.meeting_routes (the Oxford demo's and grid's routes): later agents start later and elsewhere, and
meet agent 0's route only after a while, at a place agent 0 has already passed (checked on the sampled paths)."""
from __future__ import annotations

import numpy as np
import pytest

from urbansg.sources.sim.procedural import procedural_layout
from urbansg.sources.sim.routes import meeting_routes
from urbansg.sources.sim.world import build_world


@pytest.mark.parametrize("seed, blocks, length", [(3, 4, 200.0), (14, 4, 200.0), (14, 7, 980.0)])
def test_later_agents_start_elsewhere_and_meet_agent0_after_it_passed(seed, blocks, length):
    """The 980 m case is ``--frames 1200`` at 8 m/s: the meeting junction is far along agent 0's route, so the
    later agents must start later than the stagger (they were refused before: no hub admitted meeting routes)."""
    world = build_world(procedural_layout(seed, blocks=(blocks, blocks)), seed=seed)
    speed = 8.0
    routes = meeting_routes(world.graph, 3, np.random.default_rng([seed, 7]), "right", length, speed=speed,
                            stagger_s=3.0, hotspots=np.array([o.center[:2] for o in world.objects if o.kind == "tree"]))
    t = np.arange(0.0, length / speed, 0.1)
    xy = [np.array([r.T_world_vehicle(r.t_start + ti)[:2, 3] for ti in t]) for r in routes]
    for i, r in enumerate(routes):
        assert r.lane.length >= length and r.t_start >= 3.0 * i - 1e-9
        if i == 0:
            continue
        d = np.linalg.norm(xy[i][:, None] - xy[0][None], axis=2)  # (frame of agent i, frame of agent 0)
        near = d.min(axis=1) < 4.0
        first = int(np.argmax(near))
        assert near.any() and near[first:].mean() > 0.8  # it meets agent 0's route and then stays on it
        assert first * speed * 0.1 >= 40.0  # ... but only after driving tens of metres elsewhere
        k0 = int(np.argmin(d[first]))  # agent 0 was at the meeting point before agent i
        assert t[k0] + routes[0].t_start < t[first] + r.t_start
    assert np.linalg.norm(xy[1][0] - xy[2][0]) > 10.0  # the later agents do not start together
