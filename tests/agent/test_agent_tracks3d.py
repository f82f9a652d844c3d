"""agent.tracks3d: one 3-D track per object across cameras and 2-D identity switches (issue 14, track fragmentation)."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.tracks3d import Sighting2D, Tracker3D
from urbansg.core.agent_config import Tracking3DConfig


def at(camera, track, x, y, kind="car"):
    return Sighting2D(camera, track, kind, np.array([x, y, 0.5]))


def tracker(**config) -> Tracker3D:
    """Every track reported from its first frame (``min_hits`` has its own test)."""
    return Tracker3D(Tracking3DConfig(**{"min_hits": 1, **config}))


def test_a_parked_car_passed_by_three_cameras_is_one_track():
    t = tracker()
    ids = []
    for k in range(30):  # 3 s at 10 Hz: front camera, then both front and left, then left, then rear
        s = []
        if k < 15:
            s.append(at("front", 7, 10.0 + 0.3 * np.sin(k), 3.0))
        if 10 <= k < 25:
            s.append(at("left", 2, 10.2, 3.1 + 0.2 * np.cos(k)))
        if k >= 22:
            s.append(at("rear", 5, 9.8, 2.9))
        ids += t.update(k * 0.1, s)
    assert set(ids) == {1}


def test_a_2d_identity_switch_keeps_the_3d_track_and_a_moving_car_is_followed_at_speed():
    t = tracker()
    ids = [t.update(k * 0.1, [at("front", 1 if k < 20 else 9, 1.2 * k, 0.0)])[0] for k in range(40)]  # 12 m/s
    assert set(ids) == {1}


def test_a_flickering_label_and_a_sparsely_seen_mover_keep_their_track():
    """The detector calls one box car, cyclist, pedestrian in turn; a far car at 10 m/s is seen every 0.7 s."""
    t = tracker()
    kinds = ["car", "cyclist", "car", "pedestrian", "car", "car"]
    ids = [t.update(k * 0.7, [at("front", 1, 17.0 + 7.0 * k, 4.0, kinds[k])])[0] for k in range(6)]
    assert set(ids) == {1}
    (other,) = t.update(4.2, [at("left", 3, 59.5, 4.0, "car")])  # another camera sees it where it has driven to
    assert other == 1


def test_two_cars_in_one_image_stay_two_tracks_however_close():
    t = tracker()
    for k in range(20):
        a, b = t.update(k * 0.1, [at("front", 1, 10.0, 0.0), at("front", 2, 11.0, 0.0)])
        assert a != b
    # a third camera's view between them joins the nearer one only
    (c,) = t.update(2.0, [at("left", 4, 10.3, 0.0)])
    assert c == a


def test_neighbouring_parked_cars_beyond_the_gate_are_never_joined_and_classes_never_mix():
    t = tracker(gate_m=2.5)
    first = t.update(0.0, [at("front", 1, 0.0, 0.0), at("front", 2, 5.5, 0.0), at("left", 3, 0.5, 0.0, "pedestrian")])
    assert len(set(first)) == 3
    later = t.update(0.1, [at("left", 8, 5.0, 0.0), at("rear", 9, 0.3, 0.0, "cyclist")])
    assert later[0] == first[1] and later[1] not in first


def test_a_track_ends_after_max_age_and_a_reused_2d_id_far_away_is_bound_anew():
    t = tracker(max_age_s=1.0, rebind_m=5.0)
    (a,) = t.update(0.0, [at("front", 1, 0.0, 0.0)])
    (b,) = t.update(0.5, [at("front", 1, 30.0, 0.0)])  # the camera's tracker re-used id 1 for another car
    assert b != a
    (c,) = t.update(2.0, [at("left", 3, 30.0, 0.0)])  # b not seen for 1.5 s: ended
    assert c not in (a, b)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 31 - 1))
def test_parked_cars_seen_through_random_cameras_and_switches_give_one_track_each(seed):
    """Oracle: cars parked at least 6 m apart, each seen every frame by one or two of four cameras with position noise
    of 0.3 m and 2-D ids that switch at random: every car gets exactly one 3-D id, and no id is shared."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 6))
    cars = np.column_stack([np.arange(n) * rng.uniform(6.0, 9.0), rng.uniform(-1, 1, n)])
    ids2d = {(c, cam): int(rng.integers(1 << 20)) for c in range(n) for cam in range(4)}
    t, got = tracker(), {c: set() for c in range(n)}
    for k in range(30):
        sightings, owner = [], []
        for c in range(n):
            for cam in rng.choice(4, size=int(rng.integers(1, 3)), replace=False):
                if rng.random() < 0.05:
                    ids2d[(c, cam)] = int(rng.integers(1 << 20))
                x, y = cars[c] + rng.normal(0, 0.3, 2)
                sightings.append(at(f"cam{cam}", ids2d[(c, cam)], x, y))
                owner.append(c)
        for c, tid in zip(owner, t.update(k * 0.1, sightings)):
            got[c].add(tid)
    assert all(len(v) == 1 for v in got.values()), got
    assert len(set().union(*got.values())) == n


def test_a_track_is_reported_from_its_second_frame_and_a_one_frame_track_never():
    t = Tracker3D(Tracking3DConfig(min_hits=2))
    assert t.update(0.0, [at("front", 1, 0.0, 0.0), at("left", 2, 40.0, 0.0)]) == [None, None]
    assert t.update(0.1, [at("front", 1, 0.1, 0.0)]) == [1]
    assert t.update(0.2, [at("front", 1, 0.2, 0.0), at("rear", 7, 0.3, 0.2)]) == [1, 1]  # another camera joins it
