"""Open-vocabulary 2-D detectors behind one interface (see ``base.Detector``)."""
from agent.detectors.base import Detector, DetectorError

__all__ = ["Detector", "DetectorError"]
