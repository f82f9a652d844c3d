"""The simulator's detections (``Frame.detections``) behind the Detector interface."""
from __future__ import annotations

from typing import Sequence

from agent.detectors.base import DetectorError
from agent.vocabulary import kind_of
from urbansg.sources.base import CameraFrame, Detection2D, Frame


class SimulatedDetector:
    """Passes the simulated open-vocabulary detections through, keeping those a prompt asks for.

    The simulator's own tracker ids are dropped: the agent's tracker assigns ids (set
    ``keep_track_ids=True`` to evaluate against them).
    """

    name = "sim"

    def __init__(self, keep_track_ids: bool = False) -> None:
        self.keep_track_ids = keep_track_ids

    def detect(self, frame: Frame, camera: CameraFrame, prompts: Sequence[str]) -> tuple[Detection2D, ...]:
        if frame.detections is None:
            raise DetectorError(f"frame {frame.index} of {frame.agent_id} carries no simulated detections "
                                "(a real dataset needs the onnx or labels detector)")
        wanted = {kind_of(p) or p for p in prompts}
        out = []
        for det in frame.detections.get(camera.camera_id, ()):
            if (kind_of(det.label) or det.label) not in wanted:
                continue
            out.append(det if self.keep_track_ids or det.track_id is None else
                       Detection2D(det.label, det.score, det.box_xyxy, det.mask, None))
        return tuple(out)
