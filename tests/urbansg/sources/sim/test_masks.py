"""The fast camera masks (coarse rays + exact rays at edges and objects) against one ray per pixel."""
from __future__ import annotations

import numpy as np
import pytest

from urbansg.sources.sim.camera import MaskRenderer, projected_rects
from urbansg.sources.sim.geometry import box_corners


def _poses(sim, picks):
    for i, k in picks:
        t = float(sim.stamps(i)[k])
        yield t, sim.routes[i].T_world_vehicle(t)


@pytest.fixture(scope="module")
def demo_like_sim():
    """The default demo's city and cameras (256x144), a few frames along the three routes."""
    from urbansg.sources.spec import build_simulation

    return build_simulation("sim:procedural?blocks=3&seed=14&agents=3&frames=300&width=256&height=144")


@pytest.mark.parametrize("which", ["small", "demo"])
def test_fast_masks_agree_with_one_ray_per_pixel(small_sim, demo_like_sim, which):
    sim = small_sim if which == "small" else demo_like_sim
    picks = [(0, 0), (0, 2), (1, 1)] if which == "small" else [(0, 40), (1, 150), (2, 260)]
    ious, n_instances, differing = [], 0, 0
    for t, T_world_vehicle in _poses(sim, picks):
        corners = sim.caster.object_corners(t)
        for cam, renderer in zip(sim.cameras, sim.renderers):
            assert renderer.stride > 1  # the simulation uses the fast path by default
            T = T_world_vehicle @ cam.T_vehicle_camera
            fast, ref = renderer.render(T, t, corners), renderer.render_raycast(T, t)
            differing += int(np.sum(fast.instance != ref.instance))
            for inst in np.union1d(np.unique(fast.instance), np.unique(ref.instance)):
                if inst == 0:
                    continue
                a, b = ref.instance == inst, fast.instance == inst
                ious.append((a & b).sum() / (a | b).sum())
                n_instances += 1
            assert np.mean(fast.semantic == ref.semantic) > 0.995
    assert n_instances > 20
    assert min(ious) >= 0.9, sorted(ious)[:5]
    assert differing / (len(ious) + 1) < 5  # a handful of pixels at most per instance


def test_without_given_corners_the_caster_supplies_them(small_sim):
    t, T_world_vehicle = next(_poses(small_sim, [(0, 1)]))
    cam, renderer = small_sim.cameras[0], small_sim.renderers[0]
    T = T_world_vehicle @ cam.T_vehicle_camera
    assert np.array_equal(renderer.render(T, t).instance, renderer.render(T, t, small_sim.caster.object_corners(t)).instance)


def test_stride_one_is_the_reference(small_sim):
    t, T_world_vehicle = next(_poses(small_sim, [(1, 0)]))
    cam = small_sim.cameras[1]
    T = T_world_vehicle @ cam.T_vehicle_camera
    r1 = MaskRenderer(small_sim.caster, cam, stride=1)
    assert np.array_equal(r1.render(T, t).instance, r1.render_raycast(T, t).instance)


def test_projected_rects_cover_the_box_even_beside_the_camera():
    K = np.array([[100.0, 0, 64], [0, 100.0, 36], [0, 0, 1]])
    T_camera_world = np.eye(4)  # camera at the origin looking along +z
    ahead = box_corners((0.0, 0.0, 10.0), (1.0, 1.0, 1.0), 0.0)
    around = box_corners((0.0, 0.0, 0.0), (4.0, 4.0, 4.0), 0.0)  # straddles the camera
    behind = box_corners((0.0, 0.0, -10.0), (1.0, 1.0, 1.0), 0.0)
    rects, vis = projected_rects(np.array([ahead, around, behind]), T_camera_world, K, 128, 72)
    assert vis.tolist() == [True, True, False]
    x0, y0, x1, y1 = rects[0]
    assert x0 <= 64 - 100 * 0.5 / 10.5 and x1 >= 64 + 100 * 0.5 / 10.5 and y0 <= 31 and y1 >= 41
    assert rects[1].tolist() == [0, 0, 128, 72]
