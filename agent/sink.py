"""Where the pipeline's output goes: the server (``agent.streaming.GrpcSink``) or memory (tests)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence

from agent.keyframes import Keyframe
from agent.projection import ObjectObservation


@dataclass(frozen=True)
class DynamicSighting:
    """A tracked dynamic object in one frame, expressed in a keyframe's frame."""

    observation: ObjectObservation  # points/box already in the keyframe frame
    track_id: int
    stamp: float  # source time of the frame it was seen in


class Sink(Protocol):
    def keyframe(self, keyframe: Keyframe) -> None: ...

    def observations(self, keyframe_seq: int, batch: int, static: Sequence[ObjectObservation],
                     dynamic: Sequence[DynamicSighting]) -> None: ...


@dataclass
class MemorySink:
    keyframes: list[Keyframe] = field(default_factory=list)
    batches: list[tuple[int, int, tuple[ObjectObservation, ...], tuple[DynamicSighting, ...]]] = field(default_factory=list)

    def keyframe(self, keyframe: Keyframe) -> None:
        self.keyframes.append(keyframe)

    def observations(self, keyframe_seq, batch, static, dynamic) -> None:
        self.batches.append((keyframe_seq, batch, tuple(static), tuple(dynamic)))
