"""One GTSAM pose graph over every agent: ISAM2 for each new keyframe, batch LM on demand.

Keys are plain integers (the worker's node numbers), so nothing depends on GTSAM's Symbol
characters. Every factor is also kept as a small spec so the graph can be rebuilt without some
factors: a map's anchor prior is dropped when that map joins another (the loop edge then fixes it).
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import logging

import numpy as np

from urbansg.core.slam_config import SlamConfig


@dataclass(frozen=True)
class FactorSpec:
    kind: str  # "prior" | "odometry" | "loop"
    keys: tuple[int, ...]
    T: np.ndarray  # prior: T_world_key; between: T_key0_key1


log = logging.getLogger(__name__)


def _sigmas(rot: float, trans: float) -> np.ndarray:
    return np.array([rot] * 3 + [trans] * 3)  # Pose3 tangent order: rotation, then translation


class PoseGraph:
    def __init__(self, config: SlamConfig = SlamConfig()):
        self.config = config
        self.factors: list[FactorSpec] = []
        self._prior_index: dict[int, int] = {}  # anchor key -> index into factors
        self._dropped: set[int] = set()
        self.factorization = "CHOLESKY"  # switched to QR for good if Cholesky ever fails (see update)
        self._isam = self._new_isam()
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_keys: dict[int, np.ndarray] = {}
        self._estimate = gtsam.Values()
        self._dirty = False
        odo = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(config.odom_sigma_r, config.odom_sigma_t))
        loop = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(config.loop_sigma_r, config.loop_sigma_t))
        self._noise = {"odometry": odo, "loop": self._robust(loop),
                       "prior": gtsam.noiseModel.Isotropic.Sigma(6, config.prior_sigma)}

    def _robust(self, base):
        kind = self.config.robust_kernel
        if kind == "none":
            return base
        est = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy, "huber": gtsam.noiseModel.mEstimator.Huber}[kind]
        return gtsam.noiseModel.Robust.Create(est.Create(self.config.robust_k), base)

    @staticmethod
    def _new_isam(factorization: str = "CHOLESKY") -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.05)
        params.relinearizeSkip = 5
        params.setFactorization(factorization)
        return gtsam.ISAM2(params)

    # -- building --------------------------------------------------------------------------
    def add_pose(self, key: int, T_world_key: np.ndarray) -> None:
        self._pending_values.insert(key, gtsam.Pose3(T_world_key))
        self._pending_keys[key] = T_world_key

    def add_prior(self, key: int, T_world_key: np.ndarray) -> None:
        self._prior_index[key] = len(self.factors)
        self._add(FactorSpec("prior", (key,), np.asarray(T_world_key, dtype=np.float64)))

    def drop_prior(self, key: int) -> None:
        """Takes effect at the next :meth:`rebuild` (ISAM2 keeps the factor until then)."""
        self._dropped.add(self._prior_index.pop(key))

    def add_between(self, kind: str, key0: int, key1: int, T_key0_key1: np.ndarray) -> None:
        self._add(FactorSpec(kind, (key0, key1), np.asarray(T_key0_key1, dtype=np.float64)))

    def _add(self, spec: FactorSpec) -> None:
        self.factors.append(spec)
        self._pending_graph.add(self._gtsam_factor(spec))

    def _gtsam_factor(self, spec: FactorSpec):
        if spec.kind == "prior":
            return gtsam.PriorFactorPose3(spec.keys[0], gtsam.Pose3(spec.T), self._noise["prior"])
        return gtsam.BetweenFactorPose3(spec.keys[0], spec.keys[1], gtsam.Pose3(spec.T), self._noise[spec.kind])

    # -- optimising ------------------------------------------------------------------------
    def update(self, extra_iterations: int = 0) -> None:
        """Push pending factors and values into ISAM2."""
        try:
            if self._pending_graph.size() or self._pending_values.size():
                self._isam.update(self._pending_graph, self._pending_values)
                self._pending_graph = gtsam.NonlinearFactorGraph()
                self._pending_values = gtsam.Values()
                self._pending_keys = {}
            for _ in range(extra_iterations):
                self._isam.update()
        except RuntimeError as error:
            # Cholesky reported IndeterminantLinearSystem on a well-constrained 20k-keyframe city graph (ill
            # conditioning over km-long chains); QR is slower (42 vs ~2 ms an update there) but stays solvable.
            if self.factorization == "QR":
                raise
            log.warning("ISAM2 (Cholesky) failed: %s; switching to QR and re-solving in batch",
                        (str(error).splitlines() or [type(error).__name__])[0])
            self.factorization = "QR"
            self.rebuild()
        self._dirty = True

    def rebuild(self, initial: dict[int, np.ndarray] | None = None) -> float:
        """Batch LM over all live factors from the current estimate (``initial`` overrides some poses),
        then restart ISAM2 at the optimum. Returns the final graph error."""
        values = gtsam.Values(self.estimate_values())
        for key, T in self._pending_keys.items():
            if not values.exists(key):
                values.insert(key, gtsam.Pose3(T))
        for key, T in (initial or {}).items():
            values.update(key, gtsam.Pose3(T))
        graph = gtsam.NonlinearFactorGraph()
        for i, spec in enumerate(self.factors):
            if i not in self._dropped:
                graph.add(self._gtsam_factor(spec))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        self._isam = self._new_isam(self.factorization)
        self._isam.update(graph, result)
        self._pending_graph, self._pending_values, self._pending_keys = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        self._dirty = True
        return float(graph.error(result))

    # -- reading ----------------------------------------------------------------------------
    def estimate_values(self) -> gtsam.Values:
        if self._dirty:
            self._estimate = self._isam.calculateEstimate()
            self._dirty = False
        return self._estimate

    def pose(self, key: int) -> np.ndarray:
        if key in self._pending_keys:
            return self._pending_keys[key]
        return self._isam.calculateEstimatePose3(key).matrix()

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(keys (N,), T_world_key (N, 4, 4)) of every optimised pose, keys ascending."""
        values = self.estimate_values()
        rows = gtsam.utilities.extractPose3(values)
        keys = np.array(sorted(values.keys()), dtype=np.int64)
        T = np.tile(np.eye(4), (len(keys), 1, 1))
        T[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
        T[:, :3, 3] = rows[:, 9:]
        return keys, T

    def live_factors(self) -> list[FactorSpec]:
        return [f for i, f in enumerate(self.factors) if i not in self._dropped]
