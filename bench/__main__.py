"""Every benchmark in bench/, one after the other, into one results file (what ``make bench`` runs).

Each module's ``main(argv) -> dict | list`` prints its own table (figure and ratio against the alternative
measured in the same run) and returns the figures; this driver adds the machine and the run time and writes
them all to ``bench/results.json`` (or ``--out``). Benchmarks run one at a time: they share two cores.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path

# (module, arguments): the defaults are the figures quoted in docs/BENCHMARKS.md
BENCHMARKS: dict[str, list[str]] = {
    "ingest": [],
    "bench_sim": [],
    "agent": [],
    "odometry": [],
    "odometry_peers": [],  # the agent's odometry next to kiss-icp, same frames and threads
    "slam": [],
    "scenegraph": [],
    "query": [],
    "demo": [],
    "load": ["--seconds", "120"],  # the 10-minute run: python -m bench.load --seconds 600
    "text": [],
    "fleet": [],  # 3 / 10 / 30 agents x one server / 1 / 2 ingest replicas (records the drives first if needed)
}
# smaller sizes for a quick look (--quick): same code paths, minutes instead of tens of minutes
QUICK: dict[str, list[str]] = {
    "ingest": ["--keyframes", "100"],
    "bench_sim": ["--sweeps", "20"],
    "agent": ["--repeats", "1", "--sim-frames", "20"],
    "odometry": ["--quick", "--variants", "default,previous"],
    "odometry_peers": ["--quick", "--repeats", "1"],
    "slam": ["--sizes", "5000,20000"],  # the ratio at 20k; 50k in the full run
    "scenegraph": ["--observations", "10000", "--moves", "1000,10000"],
    "query": ["--versions", "200000", "--queries", "100"],
    "demo": ["--frames", "200"],
    "load": ["--seconds", "20"],
    "text": ["--repeats", "20"],
    "fleet": ["--agents", "3", "--configs", "one,r2"],
}


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    return {"python": sys.version.split()[0], "platform": platform.platform(), "cpu_model": cpu_model(),
            "cpus": os.cpu_count(),
            "memory_gib": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
            "load_average_at_start": os.getloadavg()}


def run_one(name: str, argv: list[str]) -> dict:
    print(f"\n=== bench.{name} {' '.join(argv)}", flush=True)
    t0 = time.perf_counter()
    try:
        module = importlib.import_module(f"bench.{name}")
        figures = module.main(argv)
        return {"args": argv, "wall_s": round(time.perf_counter() - t0, 1), "figures": figures}
    except Exception as exc:  # one broken benchmark must not hide the others' figures
        traceback.print_exc()
        return {"args": argv, "wall_s": round(time.perf_counter() - t0, 1), "error": f"{type(exc).__name__}: {exc}"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="comma-separated subset of " + ",".join(BENCHMARKS))
    parser.add_argument("--quick", action="store_true", help="smaller sizes (same code paths)")
    parser.add_argument("--out", default=str(Path(__file__).with_name("results.json")))
    parser.add_argument("--write-docs", action=argparse.BooleanOptionalAction, default=True,
                        help="put the peers-and-floors table into docs/BENCHMARKS.md (bench/summary.py)")
    args = parser.parse_args(argv)
    names = args.only.split(",") if args.only else list(BENCHMARKS)
    unknown = set(names) - set(BENCHMARKS)
    if unknown:
        parser.error(f"unknown benchmark(s) {sorted(unknown)}; choose from {','.join(BENCHMARKS)}")
    table = QUICK if args.quick else BENCHMARKS
    results = {"started": datetime.now(timezone.utc).isoformat(timespec="seconds"), "quick": args.quick,
               "machine": machine(), "benchmarks": {}}
    for name in names:
        results["benchmarks"][name] = run_one(name, table[name])
        Path(args.out).write_text(json.dumps(results, indent=1, default=_jsonable))  # partial results survive
    from bench.summary import table, write_docs

    summary = table(results)
    print("\n" + summary)
    if args.write_docs:
        write_docs(summary)
    failed = [n for n, r in results["benchmarks"].items() if "error" in r]
    print(f"\nresults: {args.out}" + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


def _jsonable(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "__dataclass_fields__"):
        return {k: getattr(value, k) for k in value.__dataclass_fields__}
    return str(value)


if __name__ == "__main__":
    sys.exit(main())
