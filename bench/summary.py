"""The peers-and-floors table: every figure next to what a user would use instead, or the hardware's limit, from one
``bench/results.json`` (what ``python -m bench`` writes), with the ratio, the target, the machine and the load.

``python -m bench`` rewrites the table in docs/BENCHMARKS.md between the markers below after every run;
``python -m bench.summary [RESULTS] [--write]`` prints it (and with ``--write`` puts it in the docs) by hand.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs" / "BENCHMARKS.md"
BEGIN, END = "<!-- bench:summary begin -->", "<!-- bench:summary end -->"


def _f(x, fmt: str = ".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def odometry_rows(fig: dict) -> list[tuple]:
    s = fig["summary"]
    drift = s["median_drift_percent"]
    return [("odometry frames/s, agent vs kiss-icp (same frames, same threads; median over routes)",
             f"median drift {_f(drift['agent'])} % (simulated)", f"kiss-icp median drift {_f(drift['kiss-icp'])} %",
             f"x{_f(s['median_frames_per_s_ratio'])} frames/s, x{_f(s['median_cpu_ratio_kiss_over_agent'])} less CPU",
             ">= 1.5x at equal or better drift")]


def ingest_rows(fig: list) -> list[tuple]:
    rows = []
    stream = {r["backend"]: r for r in fig if r.get("mode") == "stream"}
    loop = next((r for r in fig if r.get("floor") == "grpc_loopback"), None)
    for r in (r for r in fig if r.get("floor") == "store"):
        b = r["backend"]
        kfs = stream[b]["keyframes_per_s"] if b in stream else float("nan")
        rows.append((f"ingest {b}, gRPC stream vs the store's raw bulk insert of the same keyframes",
                     f"{_f(kfs, '.0f')} keyframes/s", f"raw insert {_f(r['raw_bulk_insert']['keyframes_per_s'], '.0f')}/s",
                     f"{_f(100 * r['stream_fraction_of_raw'], '.0f')} % of the floor", ">= 50 %"))
        if loop is not None:
            rows.append((f"ingest {b}, gRPC stream vs gRPC loopback (same message size)", f"{_f(kfs, '.0f')} keyframes/s",
                         f"loopback {_f(loop['messages_per_s'], '.0f')} messages/s",
                         f"{_f(100 * r['stream_fraction_of_grpc'], '.0f')} %", "-"))
    return rows


def query_rows(fig: dict) -> list[tuple]:
    rows = []
    for backend, r in fig.items():
        for key, what in (("radius_50m", "radius 50 m"), ("as_of_radius_50m", "as-of radius 50 m"),
                          ("nearest_10", "10 nearest")):
            if f"{key}_vs_probe" not in r:
                continue
            rows.append((f"query {backend} {what} ({r['versions']:,} versions), query layer vs one direct index probe",
                         f"p50 {_f(r[key]['p50_ms'])} ms (CPU {_f(r[key]['cpu_p50_ms'])})",
                         f"probe {_f(r['probe_' + key]['p50_ms'])} ms (CPU {_f(r['probe_' + key]['cpu_p50_ms'])})",
                         f"x{_f(r[key + '_vs_probe'])} wall, x{_f(r[key + '_cpu_vs_probe'])} CPU", "<= 2x"))
    return rows


def slam_rows(fig: dict) -> list[tuple]:
    ratios = {int(n): r for n, r in (fig.get("per_keyframe_ratio_to_smallest") or {}).items()}  # JSON keys: str
    if not ratios:
        return []
    per = {int(n): r["per_keyframe_ms"] for n, r in fig["sizes"].items() if "per_keyframe_ms" in r}
    small, large = min(ratios), max(ratios)
    return [(f"SLAM per-keyframe cost at {large:,} vs {small:,} keyframes", f"{_f(per[large], '.1f')} ms",
             f"{_f(per[small], '.1f')} ms", f"x{_f(ratios[large])}", "<= 1.5x")]


def agent_rows(fig: dict) -> list[tuple]:
    rows = []
    for dataset, variants in fig.get("speed", {}).items():
        floor, current = variants.get("floor_small_gicp_alone"), variants.get("current (defaults)")
        if floor is None or current is None:
            continue
        rows.append((f"agent {dataset}: preprocessing + odometry CPU vs small_gicp alone on the same scans",
                     f"{_f(current['stage_cpu_ms']['preprocess'] + current['stage_cpu_ms']['odometry'], '.1f')} ms/frame "
                     f"(whole pipeline {_f(current['process_cpu_ms'], '.1f')}, {_f(current['frames_per_s'], '.1f')} frames/s)",
                     f"{_f(floor['cpu_ms_per_frame'], '.1f')} ms/frame", f"x{_f(floor['odometry_stages_vs_floor'])}", "-"))
    return rows


ROWS = {"odometry_peers": odometry_rows, "agent": agent_rows, "ingest": ingest_rows, "query": query_rows, "slam": slam_rows}


def table(results: dict) -> str:
    m = results["machine"]
    head = (f"Run {results['started']} ({'quick sizes' if results.get('quick') else 'full sizes'}) on {m.get('cpu_model', '?')}, "
            f"{m['cpus']} cores, load average at start {m['load_average_at_start'][0]:.1f}; `python -m bench` writes this "
            "table (bench/summary.py).\n\n| figure | urbansg | peer or floor, same run | ratio | target |\n|---|---|---|---|---|")
    lines = [head]
    for name, rows_of in ROWS.items():
        entry = results["benchmarks"].get(name)
        if not entry:
            continue
        if "error" in entry:
            lines.append(f"| bench.{name} | failed: {entry['error'][:80]} | | | |")
            continue
        lines += ["| " + " | ".join(row) + " |" for row in rows_of(entry["figures"])]
    return "\n".join(lines)


def write_docs(text: str, docs: Path = DOCS) -> None:
    doc = docs.read_text()
    if BEGIN not in doc or END not in doc:
        raise SystemExit(f"{docs}: no {BEGIN} ... {END} markers to put the table between")
    before, rest = doc.split(BEGIN, 1)
    docs.write_text(before + BEGIN + "\n" + text + "\n" + END + rest.split(END, 1)[1])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", nargs="?", type=Path, default=Path(__file__).with_name("results.json"))
    parser.add_argument("--write", action="store_true", help=f"put the table into {DOCS.name}")
    args = parser.parse_args(argv)
    text = table(json.loads(args.results.read_text()))
    print(text)
    if args.write:
        write_docs(text)


if __name__ == "__main__":
    main()
