"""The detector interface: a camera image (and its frame) plus text prompts -> labelled boxes/masks.

Implementations: ``onnx_owlvit.OnnxOpenVocabDetector`` (a user-supplied OWL-ViT / Grounding-DINO
style ONNX file), ``urbansg.sources.sim.SimulatedDetector`` (the simulator's detections), ``semantic_kitti.LabelDetector``
(instance masks from SemanticKITTI point labels projected into the image).
"""
from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

from urbansg.sources.base import CameraFrame, Detection2D, Frame
from urbansg.core.errors import UrbansgError


class DetectorError(UrbansgError):
    """A detector cannot run on this input (missing image, model file, token ids ...)."""


@runtime_checkable
class Detector(Protocol):
    name: str

    def detect(self, frame: Frame, camera: CameraFrame, prompts: Sequence[str]) -> tuple[Detection2D, ...]:
        """Detections in ``camera`` of ``frame`` whose labels are among (or synonyms of) ``prompts``."""
        ...
