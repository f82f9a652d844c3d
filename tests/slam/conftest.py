"""Simulated keyframes shared by the SLAM tests (built once per session: ~10 s of ray casting)."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def sim_keyframes(pytestconfig):
    """Three agents on overlapping routes, odometry with drift in frames offset by hundreds of metres.

    Cached in pytest's cache folder (keyed by the parameters and the simulator's source): ray casting costs ~20 s.
    """
    import hashlib
    import pickle
    from pathlib import Path

    import urbansg.evaluation.slam_sim
    from urbansg.evaluation.slam_sim import simulate_keyframes

    # Windows chosen around the routes' overlaps (agent0 meets agent1 at its keyframes ~43-111, agent2 ~110-183).
    params = dict(spec="sim:procedural?seed=3", agents=3, spacing=4.0, max_keyframes=(85, 50, 40), azimuth_steps=700,
                  start_keyframe=(35, 15, 80), seed=1)
    import urbansg.sources.sim as sim

    sources = [Path(urbansg.evaluation.slam_sim.__file__), *sorted(Path(sim.__file__).parent.glob("*.py"))]
    source = b"".join(p.read_bytes() for p in sources)
    digest = hashlib.sha256(repr(sorted(params.items())).encode() + source + simulate_keyframes.__module__.encode()).hexdigest()[:16]  # pickles name their module
    path = pytestconfig.cache.mkdir("urbansg-slam-sim") / f"{digest}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    data = simulate_keyframes(**params)
    path.write_bytes(pickle.dumps(data))
    return data


@pytest.fixture(scope="session")
def clean_run(sim_keyframes):
    """The engine over the simulated keyframes (no store), for tests that compare against it."""
    from urbansg.core.slam_config import SlamConfig
    from slam_testkit import run_engine

    return run_engine(sim_keyframes, SlamConfig())


@pytest.fixture(scope="session")
def subset_run(sim_keyframes):
    """The engine over the first 120 keyframes (batch size 8), the reference of the store and restart tests."""
    from urbansg.core.slam_config import SlamConfig
    from slam_testkit import SUBSET, run_engine

    return run_engine(sim_keyframes, SlamConfig(batch_keyframes=8), records=sim_keyframes.records[:SUBSET])


@pytest.fixture(scope="session")
def opposite_keyframes(pytestconfig):
    """Two agents whose only overlap is one ~260 m street driven in opposite directions (procedural city,
    seed 3: agent0 drives the street x ~ 90 m northwards from y = 0, agent1 comes from y = 371 southwards
    and drives the whole of it), default drift, odometry frames offset like the other tests'. Cached (~5 s)."""
    import hashlib
    import pickle
    from pathlib import Path

    import urbansg.sources.sim as sim
    import urbansg.evaluation.slam_sim
    from urbansg.evaluation.slam_sim import simulate_keyframes

    params = dict(spec="sim:procedural?seed=3", agents=2, spacing=4.0, max_keyframes=200, azimuth_steps=700,
                  seed=1, route_nodes=((6, 7, 8, 9), (10, 9, 8, 7, 6)), start_keyframe=(0, 20))
    sources = [Path(urbansg.evaluation.slam_sim.__file__), *sorted(Path(sim.__file__).parent.glob("*.py"))]
    source = b"".join(p.read_bytes() for p in sources)
    digest = hashlib.sha256(repr(sorted(params.items())).encode() + source + simulate_keyframes.__module__.encode()).hexdigest()[:16]  # pickles name their module
    path = pytestconfig.cache.mkdir("urbansg-slam-sim") / f"opposite-{digest}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    data = simulate_keyframes(**params)
    path.write_bytes(pickle.dumps(data))
    return data
