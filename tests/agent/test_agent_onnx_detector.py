"""The ONNX detector's real pre- and post-processing on a tiny OWL-ViT-shaped graph built here.

The graph: 32x32 input, 4x4 patches of 8x8 pixels; a patch's logit for a prompt is
5 * (mean normalised red of the patch) - 6 when the prompt's second token is CAR_TOKEN, else -12;
pred_boxes are the patch boxes. So a red block on one patch must come back as one "car" box at
that patch, mapped to the original image, with score sigmoid(5 * red - 6).
"""
from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from agent.detectors.base import DetectorError
from agent.detectors.onnx_owlvit import CLIP_MEAN, CLIP_STD, OnnxDetectorConfig, OnnxOpenVocabDetector, PromptTokens

CAR_TOKEN = 1615
SIDE, PATCH = 32, 8


def patch_boxes() -> np.ndarray:
    n = SIDE // PATCH
    rows, cols = np.divmod(np.arange(n * n), n)
    return np.column_stack([(cols + 0.5) / n, (rows + 0.5) / n, np.full(n * n, 1 / n), np.full(n * n, 1 / n)])


def build_model(path, caption=False):
    n = (SIDE // PATCH) ** 2
    init = [helper.make_tensor("boxes", TensorProto.FLOAT, [1, n, 4], patch_boxes().ravel().tolist()),
            helper.make_tensor("one", TensorProto.INT64, [], [1]),
            helper.make_tensor("zero", TensorProto.INT64, [], [0]),
            helper.make_tensor("car", TensorProto.INT64, [], [CAR_TOKEN]),
            helper.make_tensor("shape_p", TensorProto.INT64, [3], [1, n, 1]),
            helper.make_tensor("shape_q", TensorProto.INT64, [3], [1, 1, -1]),
            helper.make_tensor("gain", TensorProto.FLOAT, [], [5.0]),
            helper.make_tensor("bias", TensorProto.FLOAT, [], [-6.0]),
            helper.make_tensor("off", TensorProto.FLOAT, [], [6.0])]
    # caption mode: the query axis is the token axis; a token "is car" when it equals CAR_TOKEN
    token_of_query = [helper.make_node("Gather", ["input_ids", "zero"], ["tok"], axis=0)] if caption else \
        [helper.make_node("Gather", ["input_ids", "one"], ["tok"], axis=1)]
    nodes = [
        helper.make_node("AveragePool", ["pixel_values"], ["pooled"], kernel_shape=[PATCH, PATCH], strides=[PATCH, PATCH]),
        helper.make_node("Gather", ["pooled", "zero"], ["red"], axis=1),
        helper.make_node("Reshape", ["red", "shape_p"], ["red_p"]),
        *token_of_query,
        helper.make_node("Equal", ["tok", "car"], ["is_car"]),
        helper.make_node("Cast", ["is_car"], ["sel"], to=TensorProto.FLOAT),
        helper.make_node("Reshape", ["sel", "shape_q"], ["sel_q"]),
        helper.make_node("Mul", ["red_p", "gain"], ["scaled"]),
        helper.make_node("Sub", ["sel_q", "one_f"], ["minus"]),  # 0 for car prompts, -1 otherwise
        helper.make_node("Mul", ["minus", "off"], ["penalty"]),
        helper.make_node("Add", ["scaled", "penalty"], ["raw"]),
        helper.make_node("Add", ["raw", "bias"], ["logits"]),
        helper.make_node("Identity", ["boxes"], ["pred_boxes"]),
    ]
    init.append(helper.make_tensor("one_f", TensorProto.FLOAT, [], [1.0]))
    ids_shape = [1, "L"] if caption else ["Q", "L"]
    graph = helper.make_graph(
        nodes, "tiny_owl",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, SIDE, SIDE]),
         helper.make_tensor_value_info("input_ids", TensorProto.INT64, ids_shape),
         helper.make_tensor_value_info("attention_mask", TensorProto.INT64, ids_shape)],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, n, "Q"]),
         helper.make_tensor_value_info("pred_boxes", TensorProto.FLOAT, [1, n, 4])], init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def red_norm() -> float:
    return (1.0 - CLIP_MEAN[0]) / CLIP_STD[0]


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + np.exp(-x))


TOKENS = PromptTokens({"car": (49406, CAR_TOKEN, 49407), "pole": (49406, 8565, 49407)})


def test_a_red_patch_is_found_where_it_is_stretch_mode(tmp_path):
    detector = OnnxOpenVocabDetector(build_model(tmp_path / "m.onnx"), TOKENS)
    image = np.zeros((48, 64, 3), np.uint8)  # H 48, W 64: stretched to 32x32 (x / 2, y / 1.5)
    image[12:24, 32:48, 0] = 255  # -> model pixels y 8..16, x 16..24 = patch row 1, column 2
    detections = detector.detect_image(image, ["car", "pole"])
    assert len(detections) == 1
    det = detections[0]
    assert det.label == "car"
    np.testing.assert_allclose(det.box_xyxy, (32.0, 12.0, 48.0, 24.0), atol=1e-3)
    assert det.score == pytest.approx(sigmoid(5 * red_norm() - 6), abs=1e-3)
    assert det.mask is None


def test_pad_mode_maps_boxes_through_the_padded_square(tmp_path):
    config = OnnxDetectorConfig(resize="pad")
    detector = OnnxOpenVocabDetector(build_model(tmp_path / "m.onnx"), TOKENS, config)
    image = np.zeros((48, 64, 3), np.uint8)  # padded to 64x64, then halved
    image[16:32, 32:48, 0] = 255  # -> model y 8..16, x 16..24
    (det,) = detector.detect_image(image, ["car"])
    np.testing.assert_allclose(det.box_xyxy, (32.0, 16.0, 48.0, 32.0), atol=1e-3)


def test_only_prompts_asked_for_are_reported(tmp_path):
    detector = OnnxOpenVocabDetector(build_model(tmp_path / "m.onnx"), TOKENS)
    image = np.zeros((32, 32, 3), np.uint8)
    image[:8, :8, 0] = 255
    assert detector.detect_image(image, ["pole"]) == ()
    with pytest.raises(DetectorError, match="has token ids"):
        detector.detect_image(image, ["traffic light"])


def test_caption_mode_scores_a_prompt_by_its_token_span(tmp_path):
    path = build_model(tmp_path / "c.onnx", caption=True)
    prompts = tmp_path / "prompts.json"
    prompts.write_text(json.dumps({"caption": [101, 8565, 1012, CAR_TOKEN, 1012, 102],
                                   "spans": {"pole": [[1, 2]], "car": [[3, 4]]}, "onnx": {"mode": "caption"}}))
    detector = OnnxOpenVocabDetector.from_files(path, prompts)
    image = np.zeros((32, 32, 3), np.uint8)
    image[24:32, 8:16, 0] = 255  # patch row 3, column 1
    (det,) = detector.detect_image(image, ["pole", "car"])
    assert det.label == "car"
    np.testing.assert_allclose(det.box_xyxy, (8.0, 24.0, 16.0, 32.0), atol=1e-3)


def test_a_missing_model_file_says_no_weights_ship(tmp_path):
    with pytest.raises(DetectorError, match="ships no weights"):
        OnnxOpenVocabDetector(tmp_path / "absent.onnx", TOKENS)
