"""An open-vocabulary detector running a user-supplied ONNX export with onnxruntime.

No weights ship with urbansg and nothing is downloaded: the user supplies the model file and a JSON
file of token ids for the prompts (made once with the model's own tokenizer). docs/AGENT.md shows
the formats. Two output conventions are understood:

- "queries" (OWL-ViT / OWLv2, e.g. a Hugging Face optimum export): inputs ``pixel_values``
  [1,3,H,W] float32, ``input_ids`` and ``attention_mask`` [P,L] int64 (one row per prompt);
  outputs ``logits`` [1,N,P] and ``pred_boxes`` [1,N,4] (cx, cy, w, h in 0..1 of the model input).
- "caption" (Grounding-DINO style): one caption holding every prompt, ``input_ids`` [1,L]; outputs
  ``logits`` [1,N,L] per token and ``pred_boxes`` [1,N,4]; a prompt's score is the maximum over its
  token span. Inputs named ``token_type_ids``, ``position_ids`` or ``text_token_mask`` are filled in.
Scores are sigmoid(logit); boxes are kept above ``score_threshold`` and de-duplicated per label by NMS.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, Sequence

import cv2
import numpy as np

from agent.detectors.base import DetectorError
from agent.vocabulary import normalise
from urbansg.sources.base import CameraFrame, Detection2D, Frame

log = logging.getLogger(__name__)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass(frozen=True)
class OnnxDetectorConfig:
    mode: Literal["queries", "caption"] = "queries"
    image_input: str = "pixel_values"
    ids_input: str = "input_ids"
    mask_input: str | None = "attention_mask"
    logits_output: str = "logits"
    boxes_output: str = "pred_boxes"
    image_size: tuple[int, int] | None = None  # (H, W) of the model input; None: from the model's input shape
    resize: Literal["stretch", "pad"] = "stretch"  # OWL-ViT stretches; OWLv2 pads to a square (bottom/right)
    mean: tuple[float, float, float] = CLIP_MEAN
    std: tuple[float, float, float] = CLIP_STD
    sequence_length: int | None = None  # pad token rows to this length (None: the longest prompt)
    pad_token_id: int = 0
    score_threshold: float = 0.1
    nms_iou: float = 0.5
    num_threads: int = 1


@dataclass(frozen=True)
class PromptTokens:
    ids: dict[str, tuple[int, ...]]  # queries mode: prompt -> token ids
    caption: tuple[int, ...] = ()  # caption mode: the whole caption's token ids
    spans: dict[str, tuple[tuple[int, int], ...]] | None = None  # caption mode: prompt -> [start, end) spans

    @classmethod
    def from_json(cls, data: dict) -> "PromptTokens":
        spans = {k: tuple(tuple(s) for s in v) for k, v in data.get("spans", {}).items()} or None
        return cls({k: tuple(int(i) for i in v) for k, v in data.get("prompts", {}).items()},
                   tuple(int(i) for i in data.get("caption", ())), spans)

    def known(self) -> list[str]:
        return list(self.spans) if self.spans else list(self.ids)


class OnnxOpenVocabDetector:
    name = "onnx"

    def __init__(self, model_path: str | Path, tokens: PromptTokens,
                 config: OnnxDetectorConfig = OnnxDetectorConfig()) -> None:
        import onnxruntime as ort

        if not Path(model_path).is_file():
            raise DetectorError(f"{model_path}: no such ONNX model file (urbansg ships no weights; see docs/AGENT.md)")
        options = ort.SessionOptions()
        options.intra_op_num_threads = config.num_threads
        self.session = ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])
        self.inputs = {i.name: i for i in self.session.get_inputs()}
        for needed in (config.image_input, config.ids_input):
            if needed not in self.inputs:
                raise DetectorError(f"{model_path}: model has no input {needed!r} (inputs: {sorted(self.inputs)})")
        if config.image_size is None:
            shape = self.inputs[config.image_input].shape
            if not all(isinstance(d, int) for d in shape[2:4]):
                raise DetectorError(f"{model_path}: dynamic image size; set image_size in the prompts file's 'onnx'")
            config = replace(config, image_size=(int(shape[2]), int(shape[3])))
        self.config = config
        self.tokens = tokens
        self._warned: set[str] = set()

    @classmethod
    def from_files(cls, model_path: str | Path, prompts_path: str | Path) -> "OnnxOpenVocabDetector":
        """``prompts_path``: JSON with "prompts" (or "caption" + "spans") and optional "onnx" config overrides."""
        data = json.loads(Path(prompts_path).read_text())
        overrides = data.get("onnx", {})
        for key in ("image_size", "mean", "std"):
            if key in overrides:
                overrides[key] = tuple(overrides[key])
        return cls(model_path, PromptTokens.from_json(data), OnnxDetectorConfig(**overrides))

    # -- pre-processing ----------------------------------------------------------------------
    def preprocess(self, image: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
        """(pixel tensor [1,3,H,W], (x scale, y scale) from normalised box coordinates to image pixels)."""
        h, w = image.shape[:2]
        model_h, model_w = self.config.image_size
        if self.config.resize == "pad":
            side = max(h, w)
            canvas = np.full((side, side, 3), 127, np.uint8)
            canvas[:h, :w] = image
            image, scale = canvas, (float(side), float(side))
        else:
            scale = (float(w), float(h))
        resized = cv2.resize(image, (model_w, model_h), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255.0
        tensor = (resized - np.array(self.config.mean, np.float32)) / np.array(self.config.std, np.float32)
        return np.ascontiguousarray(tensor.transpose(2, 0, 1)[None]), scale

    def _text_feeds(self, prompts: list[str]) -> dict[str, np.ndarray]:
        if self.config.mode == "caption":
            rows = [list(self.tokens.caption)]
        else:
            rows = [list(self.tokens.ids[p]) for p in prompts]
        length = self.config.sequence_length or max(len(r) for r in rows)
        ids = np.full((len(rows), length), self.config.pad_token_id, np.int64)
        mask = np.zeros((len(rows), length), np.int64)
        for i, row in enumerate(rows):
            ids[i, : len(row)] = row[:length]
            mask[i, : len(row)] = 1
        feeds = {self.config.ids_input: ids}
        if self.config.mask_input and self.config.mask_input in self.inputs:
            feeds[self.config.mask_input] = mask
        extra = {"token_type_ids": np.zeros_like(ids), "position_ids": np.tile(np.arange(length), (len(rows), 1)),
                 "text_token_mask": mask.astype(bool)}
        feeds.update({k: v for k, v in extra.items() if k in self.inputs and k not in feeds})
        return feeds

    # -- detection ---------------------------------------------------------------------------
    def detect(self, frame: Frame, camera: CameraFrame, prompts: Sequence[str]) -> tuple[Detection2D, ...]:
        if camera.image is None:
            raise DetectorError(f"camera {camera.camera_id} of frame {frame.index} has no image")
        return self.detect_image(camera.image, prompts)

    def detect_image(self, image: np.ndarray, prompts: Sequence[str]) -> tuple[Detection2D, ...]:
        usable = self._usable(prompts)
        pixels, (sx, sy) = self.preprocess(image)
        feeds = {self.config.image_input: pixels, **self._text_feeds(usable)}
        logits, boxes = self.session.run([self.config.logits_output, self.config.boxes_output], feeds)
        scores = self._prompt_scores(np.asarray(logits)[0], usable)  # (N, P)
        best = scores.argmax(axis=1)
        best_score = scores[np.arange(len(scores)), best]
        keep = np.flatnonzero(best_score >= self.config.score_threshold)
        cx, cy, bw, bh = np.asarray(boxes, np.float64)[0][keep].T
        h, w = image.shape[:2]
        xyxy = np.column_stack([np.clip((cx - bw / 2) * sx, 0, w), np.clip((cy - bh / 2) * sy, 0, h),
                                np.clip((cx + bw / 2) * sx, 0, w), np.clip((cy + bh / 2) * sy, 0, h)])
        out = []
        for p in np.unique(best[keep]):
            rows = np.flatnonzero(best[keep] == p)
            for r in _nms(xyxy[rows], best_score[keep][rows], self.config.nms_iou):
                i = rows[r]
                out.append(Detection2D(usable[p], float(best_score[keep][i]), tuple(float(v) for v in xyxy[i]), None))
        return tuple(sorted(out, key=lambda d: -d.score))

    def _usable(self, prompts: Sequence[str]) -> list[str]:
        known = {normalise(k): k for k in self.tokens.known()}
        usable = [known[normalise(p)] for p in prompts if normalise(p) in known]
        for p in prompts:
            if normalise(p) not in known and p not in self._warned:
                self._warned.add(p)
                log.warning("onnx detector: no token ids for prompt %r; it is skipped", p)
        if not usable:
            raise DetectorError(f"none of the prompts {list(prompts)} has token ids (known: {self.tokens.known()})")
        return usable

    def _prompt_scores(self, logits: np.ndarray, prompts: list[str]) -> np.ndarray:
        probs = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
        if self.config.mode != "caption":
            return probs
        columns = [np.max([probs[:, a:b].max(axis=1) for a, b in self.tokens.spans[p]], axis=0) for p in prompts]
        return np.column_stack(columns)


def _nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> list[int]:
    xywh = [[float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])] for b in boxes]
    kept = cv2.dnn.NMSBoxes(xywh, scores.astype(float).tolist(), 0.0, iou)
    return [int(k) for k in np.asarray(kept).ravel()]
