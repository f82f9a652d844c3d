"""all-MiniLM-L6-v2 on onnxruntime: the ONNX graph is built here from the installed safetensors weights (no
network, no torch), once, and cached on disk; it computes the same thing as the numpy forward pass of
``api.text_embedding`` (attention-masked mean of the last hidden states, L2-normalised).

Inputs ``input_ids`` (int64, n x length) and ``attention_mask`` (float32, n x length); output ``embedding``
(float32, n x hidden). The cache file is named by a digest of the weights, the configuration and this builder's
version, so a changed model or builder builds a new one.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

BUILDER_VERSION = 1
OPSET = 17  # LayerNormalization


def cache_dir() -> Path:
    return Path(os.environ.get("URBANSG_CACHE") or Path.home() / ".cache" / "urbansg")


def model_digest(directory: Path) -> str:
    h = hashlib.sha256(f"builder {BUILDER_VERSION}".encode())
    for name in ("config.json", "model.safetensors"):
        with open(directory / name, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


class _Graph:
    """A small helper that names nodes and keeps initializers."""

    def __init__(self):
        self.nodes, self.inits, self._n = [], [], 0

    def const(self, value, dtype=np.float32) -> str:
        from onnx import numpy_helper

        name = f"c{len(self.inits)}"
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, kind: str, *inputs: str, **attrs) -> str:
        from onnx import helper

        self._n += 1
        out = f"t{self._n}"
        self.nodes.append(helper.make_node(kind, list(inputs), [out], **attrs))
        return out


def build_model(weights: dict[str, np.ndarray], layers: int, hidden: int, heads: int, eps: float):
    """The encoder as an onnx.ModelProto; ``weights`` as stored (dense weights [out, in], as in PyTorch)."""
    from onnx import TensorProto, helper

    g = _Graph()
    made: dict[str, str] = {}

    def weight(name: str, transposed: bool = False) -> str:  # an initializer the first time it is used
        if name not in made:
            made[name] = g.const(np.ascontiguousarray(weights[name].T if transposed else weights[name]))
        return made[name]

    def layer_norm(x, prefix):
        return g.op("LayerNormalization", x, weight(prefix + ".weight"), weight(prefix + ".bias"), axis=-1, epsilon=eps)

    def dense(x, prefix):  # x @ W^T + b, the weight stored transposed: one MatMul
        return g.op("Add", g.op("MatMul", x, weight(prefix + ".weight", transposed=True)), weight(prefix + ".bias"))

    head = hidden // heads
    length = g.op("Gather", g.op("Shape", "input_ids"), g.const(1, np.int64), axis=0)
    positions = g.op("Range", g.const(0, np.int64), length, g.const(1, np.int64))
    x = g.op("Add", g.op("Gather", weight("embeddings.word_embeddings.weight"), "input_ids"),
             g.op("Gather", weight("embeddings.position_embeddings.weight"), positions))
    x = g.op("Add", x, g.const(weights["embeddings.token_type_embeddings.weight"][0]))
    x = layer_norm(x, "embeddings.LayerNorm")
    # padded keys get no attention: (1 - mask) * -1e9, shaped n x 1 x 1 x length
    bias = g.op("Unsqueeze", g.op("Mul", g.op("Sub", g.const(1.0), "attention_mask"), g.const(-1e9)),
                g.const([1, 2], np.int64))
    split_shape, merge_shape = g.const([0, 0, heads, head], np.int64), g.const([0, 0, hidden], np.int64)
    scale = g.const(1.0 / np.sqrt(head))
    for i in range(layers):
        p = f"encoder.layer.{i}."
        q, k, v = (g.op("Reshape", dense(x, p + f"attention.self.{m}"), split_shape) for m in ("query", "key", "value"))
        q, v = (g.op("Transpose", a, perm=[0, 2, 1, 3]) for a in (q, v))
        k = g.op("Transpose", k, perm=[0, 2, 3, 1])
        scores = g.op("Add", g.op("Mul", g.op("MatMul", q, k), scale), bias)
        context = g.op("MatMul", g.op("Softmax", scores, axis=-1), v)
        context = g.op("Reshape", g.op("Transpose", context, perm=[0, 2, 1, 3]), merge_shape)
        x = layer_norm(g.op("Add", x, dense(context, p + "attention.output.dense")), p + "attention.output.LayerNorm")
        inner = dense(x, p + "intermediate.dense")  # BERT's exact (erf) gelu
        inner = g.op("Mul", g.op("Mul", inner, g.const(0.5)),
                     g.op("Add", g.const(1.0), g.op("Erf", g.op("Mul", inner, g.const(1.0 / np.sqrt(2.0))))))
        x = layer_norm(g.op("Add", x, dense(inner, p + "output.dense")), p + "output.LayerNorm")
    mask3 = g.op("Unsqueeze", "attention_mask", g.const([2], np.int64))
    summed = g.op("ReduceSum", g.op("Mul", x, mask3), g.const([1], np.int64), keepdims=0)
    count = g.op("Max", g.op("ReduceSum", "attention_mask", g.const([1], np.int64), keepdims=1), g.const(1e-9))
    mean = g.op("Div", summed, count)
    norm = g.op("Max", g.op("ReduceL2", mean, axes=[1], keepdims=1), g.const(1e-12))  # opset 17: axes attribute
    g.nodes.append(helper.make_node("Div", [mean, norm], ["embedding"]))
    graph = helper.make_graph(
        g.nodes, "all_minilm_l6_v2",
        [helper.make_tensor_value_info("input_ids", TensorProto.INT64, ["n", "length"]),
         helper.make_tensor_value_info("attention_mask", TensorProto.FLOAT, ["n", "length"])],
        [helper.make_tensor_value_info("embedding", TensorProto.FLOAT, ["n", hidden])], g.inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="urbansg")


def cached_model_path(directory: Path, layers: int, hidden: int, heads: int, eps: float) -> Path:
    """The ONNX file for the model in ``directory``, built and written (atomically) the first time."""
    path = cache_dir() / f"all-minilm-l6-v2-{model_digest(directory)}.onnx"
    if path.exists():
        return path
    import onnx
    from safetensors.numpy import load_file

    model = build_model(load_file(str(directory / "model.safetensors")), layers, hidden, heads, eps)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.name}.{os.getpid()}.part")
    onnx.save(model, str(partial))
    os.replace(partial, path)
    return path


def session(path: Path, threads: int = 1):
    """An onnxruntime session of its own thread count (the matrices are tiny: one thread is fastest on a busy
    machine, and nothing process-wide is changed)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # errors only
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
