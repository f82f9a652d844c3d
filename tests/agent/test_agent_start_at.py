"""--start-at on a simulated dataset: frame k is the same whether the frames before it were generated
or skipped, and skipped frames are not ray-cast. Uses the session's simulated drive (generated from
frame 0 in order) as the reference."""
from __future__ import annotations

import numpy as np

from agent.runner import frames_from, run
from urbansg.sources.simsource import SimAgentSource


def same_frame(a, b) -> None:
    assert (a.index, a.stamp, a.agent_id) == (b.index, b.stamp, b.agent_id)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.gt_T_world_lidar, b.gt_T_world_lidar)
    for ca, cb in zip(a.cameras, b.cameras, strict=True):
        np.testing.assert_array_equal(ca.instance_mask, cb.instance_mask)
        da, db = a.detections[ca.camera_id], b.detections[cb.camera_id]
        assert [(d.label, d.score, d.box_xyxy, d.track_id) for d in da] == [(d.label, d.score, d.box_xyxy, d.track_id)
                                                                          for d in db]
        for x, y in zip(da, db):
            np.testing.assert_array_equal(x.mask, y.mask)


def tracked(frames) -> list[int]:
    return [d.track_id for f in frames for ds in f.detections.values() for d in ds if d.track_id is not None]


def test_skipping_reaches_the_same_frames_without_ray_casting_the_skipped_ones(sim_drive, monkeypatch):
    full = sim_drive.frames
    source = SimAgentSource(sim_drive.sim, 0, "sim:procedural")
    casts = []
    original = sim_drive.sim.lidar.sweep
    monkeypatch.setattr(sim_drive.sim.lidar, "sweep", lambda *a, **k: casts.append(a[1]) or original(*a, **k))

    skipped = list(frames_from(source, start_at=24, max_frames=3))
    assert [f.index for f in skipped] == [24, 25, 26]
    assert casts == [full[24].stamp, full[25].stamp, full[26].stamp]  # frames 0..23 were never generated
    for a, b in zip(skipped, full[24:27]):
        same_frame(a, b)
    assert tracked(skipped)  # moving actors in view: their track ids (and switch history) agree too
    same_frame(source.frame(20), full[20])  # random access, fresh detector state

    summary = run(source, start_at=len(full) - 2, max_frames=5)
    assert [index for index, _, _ in summary.trajectory] == [len(full) - 2, len(full) - 1]
