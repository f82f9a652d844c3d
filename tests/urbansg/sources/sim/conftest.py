from __future__ import annotations

import pytest

from urbansg.sources.sim.lidar import LidarModel
from urbansg.sources.sim.procedural import procedural_layout
from urbansg.sources.sim.run import SimConfig, Simulation
from urbansg.sources.sim.world import WorldParams, build_world


@pytest.fixture(scope="session")
def small_world():
    return build_world(procedural_layout(seed=5, blocks=(3, 3)), seed=5, params=WorldParams(street_tree_probability=0.25))


@pytest.fixture(scope="session")
def small_sim(small_world):
    cfg = SimConfig(seed=5, agents=2, frames=3, cameras=4, camera_width=240, camera_height=135,
                    lidar=LidarModel(azimuth_steps=1000, range_noise_std=0.0, dropout=0.0))
    return Simulation(small_world, cfg)
