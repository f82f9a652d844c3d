"""The open-vocabulary text model: all-MiniLM-L6-v2 on onnxruntime (one thread) against the numpy forward pass,
same machine, same run. Prints the median ms for one text and for a batch of 64 labels, and the ratio.

    .venv/bin/python -m bench.text [--repeats 50]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

LABELS = [f"{adjective} {noun}" for adjective in ("red", "parked", "tall", "broken", "small", "old", "new", "wet")
          for noun in ("car", "tree", "traffic light", "pole", "sign", "bicycle", "bus stop", "pedestrian")]


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args(argv)
    from api.text_embedding import TextEmbedder

    load = os.getloadavg()
    models = {name: TextEmbedder(backend=name) for name in ("numpy", "onnx")}
    figures = {}
    for name, model in models.items():
        model.encode(["warm up"])
        figures[name] = {"one_text_ms": _median_ms(lambda: model.encode(["traffic signal"]), args.repeats),
                         "64_labels_ms": _median_ms(lambda: model.encode(LABELS), max(5, args.repeats // 5))}
    figures["speedup_one"] = figures["numpy"]["one_text_ms"] / figures["onnx"]["one_text_ms"]
    figures["speedup_64"] = figures["numpy"]["64_labels_ms"] / figures["onnx"]["64_labels_ms"]
    figures["load_average"] = load
    print("| backend | one text (median) | 64 labels (median) |\n|---|---|---|")
    for name in ("numpy", "onnx"):
        print(f"| {name} | {figures[name]['one_text_ms']:.2f} ms | {figures[name]['64_labels_ms']:.1f} ms |")
    print(f"onnxruntime {figures['speedup_one']:.1f}x faster for one text, {figures['speedup_64']:.1f}x for 64 labels; "
          f"load {load[0]:.2f}")
    return figures


if __name__ == "__main__":
    main()
