"""ISAM2 failures do not stop the worker: the pose graph re-solves in batch and continues with QR."""
from __future__ import annotations

import numpy as np

from urbansg.core.slam_config import SlamConfig
from slam.posegraph import PoseGraph
from urbansg.core.geometry import pose_from_xy_yaw


class _FailingOnce:
    """Wraps an ISAM2 whose next update raises like GTSAM's IndeterminantLinearSystem."""

    def __init__(self, isam):
        self.isam, self.failed = isam, False

    def update(self, *args):
        if not self.failed:
            self.failed = True
            raise RuntimeError("Indeterminant linear system detected while working near variable 3")
        return self.isam.update(*args)

    def __getattr__(self, name):
        return getattr(self.isam, name)


def test_failed_isam2_update_falls_back_to_batch_and_qr():
    graph = PoseGraph(SlamConfig())
    truth = [np.eye(4)]
    graph.add_pose(0, truth[0])
    graph.add_prior(0, truth[0])
    for key in range(1, 4):
        step = pose_from_xy_yaw(2.0, 0.0, 0.1)
        truth.append(truth[-1] @ step)
        graph.add_pose(key, truth[-1])
        graph.add_between("odometry", key - 1, key, step)
    graph.update()
    graph._isam = _FailingOnce(graph._isam)
    step = pose_from_xy_yaw(2.0, 0.0, 0.1)
    truth.append(truth[-1] @ step)
    graph.add_pose(4, truth[-1] @ pose_from_xy_yaw(0.5, 0.2, 0.0))  # a poor initial guess the solver must correct
    graph.add_between("odometry", 3, 4, step)
    graph.update()
    assert graph.factorization == "QR"
    np.testing.assert_allclose(graph.pose(4), truth[-1], atol=1e-6)
