"""Run the pipeline over a FrameSource: frame selection (--start-at, --max-frames), progress, summary."""
from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from urbansg.core.agent_config import AgentConfig
from agent.detectors.base import Detector, DetectorError
from agent.pipeline import AgentPipeline, FrameResult
from agent.progress import RunProgress
from agent.sink import Sink
from urbansg.sources.base import Frame, FrameSource


@dataclass
class RunSummary:
    frames: int = 0
    keyframes: int = 0
    odometry_failures: int = 0
    wide_retries: int = 0  # registrations that lost track and were recovered by the wide retry
    degenerate_frames: int = 0  # frames that kept the prediction along an unconstrained direction
    static_observations: int = 0
    dynamic_observations: int = 0
    wall_s: float = 0.0
    stage_s: dict[str, float] = field(default_factory=lambda: {"preprocess": 0.0, "odometry": 0.0, "perception": 0.0})
    # CPU time of the thread that ran each stage (time.thread_time; perception may run in a worker thread)
    stage_cpu_s: dict[str, float] = field(default_factory=lambda: {"preprocess": 0.0, "odometry": 0.0, "perception": 0.0})
    trajectory: list[tuple[int, float, np.ndarray]] = field(default_factory=list)  # (frame index, stamp, T_odom_lidar)

    def add(self, result: FrameResult) -> None:
        self.frames += 1
        self.keyframes += result.keyframe_seq is not None
        self.odometry_failures += not result.odometry.ok
        self.wide_retries += result.odometry.wide_retry
        self.degenerate_frames += result.odometry.degenerate_directions > 0
        self.static_observations += len(result.static)
        self.dynamic_observations += len(result.dynamic)
        self.stage_s["preprocess"] += result.times.preprocess_s
        self.stage_s["odometry"] += result.times.odometry_s
        self.stage_s["perception"] += result.times.perception_s
        self.stage_cpu_s["preprocess"] += result.times.preprocess_cpu_s
        self.stage_cpu_s["odometry"] += result.times.odometry_cpu_s
        self.stage_cpu_s["perception"] += result.times.perception_cpu_s
        self.trajectory.append((result.index, result.stamp, result.T_odom_lidar))

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0


def frames_from(source: FrameSource, start_at: int = 0, max_frames: int | None = None) -> Iterator[Frame]:
    """Frames start_at, start_at+1, ...: a source's ``frames_from(start)`` (the simulator: jumps, its
    frames do not depend on the skipped ones), else random access by ``frame(i)`` (KITTI), else iteration
    that drops the first ``start_at``."""
    stop = len(source) if max_frames is None else min(len(source), start_at + max_frames)
    if hasattr(source, "frames_from"):
        return itertools.islice(source.frames_from(start_at), max(stop - start_at, 0))
    if hasattr(source, "frame"):
        return (source.frame(i) for i in range(start_at, stop))
    return itertools.islice(iter(source), start_at, stop)


def run(source: FrameSource, config: AgentConfig | None = None, detector: Detector | None = None,
        sink: Sink | None = None, start_at: int = 0, max_frames: int | None = None, progress: bool = False,
        on_frame: Callable[[FrameResult], None] | None = None, status_file: str | None = None) -> RunSummary:
    """``progress``: a bar on stderr; ``status_file``: the same figures as JSON for a program to read."""
    pipeline = AgentPipeline(config, detector, sink)
    summary = RunSummary()
    total = max(0, (len(source) if max_frames is None else min(len(source), start_at + max_frames)) - start_at)
    shown = RunProgress(total, getattr(source, "name", "agent"), progress, status_file)
    started = time.perf_counter()
    try:
        for frame in frames_from(source, start_at, max_frames):
            result = pipeline.process(frame)
            summary.add(result)
            if on_frame is not None:
                on_frame(result)
            shown.update(summary)
    finally:
        summary.wall_s = time.perf_counter() - started
        pipeline.close()
        shown.close(summary)
    return summary


def make_detector(kind: str, onnx_model: str | None = None, onnx_prompts: str | None = None) -> Detector | None:
    """``none`` | ``sim`` | ``labels`` | ``onnx`` (needs the model file and its token-ids JSON)."""
    if kind == "none":
        return None
    if kind == "sim":
        from agent.detectors.sim import SimulatedDetector

        return SimulatedDetector()
    if kind == "labels":
        from agent.detectors.semantic_kitti import LabelDetector

        return LabelDetector()
    if kind == "onnx":
        from agent.detectors.onnx_owlvit import OnnxOpenVocabDetector

        if not onnx_model or not onnx_prompts:
            raise DetectorError("the onnx detector needs --onnx-model FILE and --onnx-prompts FILE (token ids JSON)")
        return OnnxOpenVocabDetector.from_files(onnx_model, onnx_prompts)
    raise DetectorError(f"unknown detector {kind!r}: expected none, sim, labels or onnx")


def default_detector_kind(spec: str) -> str:
    """sim for simulated datasets, labels for KITTI (SemanticKITTI), none otherwise."""
    return "sim" if spec.startswith("sim:") else "labels" if spec.startswith("kitti:") else "none"
